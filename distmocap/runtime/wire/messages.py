"""Typed messages: frozen dataclasses whose fields are checked against one schema per protocol.

A message class names its ``kind`` and declares each field with `required` or `optional` and
what it holds (a `Check`). A `Schema` is the versioned set of kinds of one protocol (the worker
protocol, the fork server's pipe); it turns a received map into the typed message or raises
`SchemaError` naming the kind and the field, and checks a message before it is sent.

A field's check is a type, or ``(int, lo, hi)`` (inclusive), ``(float, lo, hi)`` (finite,
``lo < x <= hi``), ``(str, most characters)``, or ``dict`` (a map, bounded by the size limit of
the header that carries it). A ``bytes`` field travels outside the map (as a blob of the
worker protocol); `Schema` only counts those.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from math import isfinite
from typing import ClassVar

from .protocol import _INT64_MAX
from .schema import _show

__all__ = ["Schema", "SchemaError", "TypedMessage", "optional", "required"]


class SchemaError(ValueError):
    """A map that is not a message of the schema (one line: the kind and the field)."""


def required(check, blob: bool = False):
    """A field every message of its kind carries."""
    return dataclasses.field(metadata={"check": check, "blob": blob})


def optional(check, default=None):
    """A field a message may leave out (then `default`; None is never sent)."""
    return dataclasses.field(default=default, metadata={"check": check, "blob": False})


@dataclass(frozen=True)
class TypedMessage:
    """Base of the typed messages: ``kind`` (a class attribute) and the fields of the kind."""

    kind: ClassVar[str] = ""

    def fields(self) -> dict:
        """The map fields (not the blobs) that are set, in declaration order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if not f.metadata["blob"] and getattr(self, f.name) is not None}

    def blobs(self) -> tuple:
        """The blob fields, in declaration order."""
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self)
                     if f.metadata["blob"])


class Schema:
    """The kinds of one protocol, at one version.

    Parameters
    ----------
    name : str, the protocol in error messages ("worker", "fork server")
    version : int
    classes : TypedMessage subclasses, one per kind
    """

    def __init__(self, name: str, version: int, classes):
        self.name = name
        self.version = version
        self.classes = {cls.kind: cls for cls in classes}
        if len(self.classes) != len(classes):
            raise ValueError(f"{name}: two message classes share a kind")
        self._fields = {k: {f.name: f for f in dataclasses.fields(cls)}
                        for k, cls in self.classes.items()}

    @property
    def kinds(self) -> tuple:
        return tuple(self.classes)

    def check_version(self, header) -> None:
        """SchemaError unless `header` is a map of this protocol's version."""
        if type(header) is not dict:
            raise SchemaError(f"header must be a map, got {type(header).__name__}")
        v = header.get("v")
        if v != self.version or type(v) is not int:
            raise SchemaError(f"speaks {self.name} protocol v{_show(v)}, expected "
                              f"v{self.version} (the two ends run different distmocap "
                              "versions)")

    def kind_of(self, header) -> str:
        """The kind a header names; SchemaError if it is none of this schema's."""
        kind = header.get("kind")
        if type(kind) is not str or kind not in self.classes:
            raise SchemaError(f"unknown {self.name} message kind {_show(kind)}, expected one of "
                              f"{', '.join(self.classes)}")
        return kind

    def parse(self, header: dict, blobs: tuple = (), max_text: int = _INT64_MAX):
        """The typed message of a received map (with ``kind``; ``v`` is checked by
        `check_version`); SchemaError (one line) when any field breaks the schema."""
        kind = self.kind_of(header)
        fields = self._fields[kind]
        values = {}
        for key, value in header.items():
            if key in ("v", "kind"):
                continue
            f = fields.get(key) if type(key) is str else None
            if f is None or f.metadata["blob"]:
                raise SchemaError(f"unknown field {_show(key)}")
            _check(key, value, f.metadata["check"], max_text)
            values[key] = value
        missing = [name for name, f in fields.items() if not f.metadata["blob"]
                   and f.default is dataclasses.MISSING and name not in values]
        if missing:
            raise SchemaError(f"lacks {', '.join(missing)}")
        names = [name for name, f in fields.items() if f.metadata["blob"]]
        if len(blobs) != len(names):
            raise SchemaError(f"carries {len(names)} blobs, got {len(blobs)}")
        values.update(zip(names, blobs))
        return self.classes[kind](**values)

    def header(self, msg: TypedMessage) -> dict:
        """The map of `msg` to send (``v``, ``kind``, its fields); ValueError when a field breaks
        the schema (the sender's bug)."""
        if self.classes.get(msg.kind) is not type(msg):
            raise ValueError(f"{type(msg).__name__} is not a {self.name} message")
        header = {"v": self.version, "kind": msg.kind, **msg.fields()}
        try:
            self.parse(header, msg.blobs())
        except SchemaError as e:
            raise ValueError(f"cannot send a {self.name} {msg.kind} message: {e}") from None
        return header


def _check(key, value, want, max_text):
    what, bounds = (want[0], want[1:]) if type(want) is tuple else (want, ())
    ok = type(value) is what or (what is float and type(value) is int)
    if what is int and type(value) is int:
        lo, hi = bounds or (-_INT64_MAX - 1, _INT64_MAX)
        if not lo <= value <= hi:
            raise SchemaError(f"{key} must be an integer in [{lo}, {hi}], got "
                              f"{_show(value)}")
    if not ok:
        raise SchemaError(f"{key} must be {what.__name__}, got {_show(value)}")
    if what is float:
        if not isfinite(value):
            raise SchemaError(f"{key} must be finite, got {_show(value)}")
        if bounds and not bounds[0] < value <= bounds[1]:
            raise SchemaError(f"{key} must be > {bounds[0]:g} and <= {bounds[1]:g}, "
                              f"got {_show(value)}")
    if what is str:
        most = min(bounds[0], max_text) if bounds else max_text
        if len(value) > most:
            raise SchemaError(f"{key} has {len(value)} characters, limit {most}")
