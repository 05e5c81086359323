"""A small XML element tree that remembers the line of each element (for one-line errors).

The calibration files of other systems (Vicon ``.xcp``, Qualisys ``.qca.txt``) are XML whose
values sit in attributes. `parse_xml` reads one into `Element` nodes with their tag, attributes,
children and line; `Element.numbers` and friends read an attribute and raise `FormatError`
naming the file, the line and the element when it is missing or malformed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from xml.parsers import expat
from xml.sax.saxutils import quoteattr

import numpy as np

from distmocap.errors import FormatError
from distmocap.io._tables import _AtomicFile


@dataclass
class Element:
    tag: str
    attrib: dict
    line: int
    children: list = field(default_factory=list)

    def find_all(self, tag: str) -> list:
        return [c for c in self.children if c.tag == tag]

    def find(self, tag: str):
        for c in self.children:
            if c.tag == tag:
                return c
        return None


class XmlFile:
    """A parsed XML file: its root `Element` and the readers of attributes that name the file."""

    def __init__(self, path, data: bytes):
        self.path = path
        self.root = _parse(path, data)

    def fail(self, element: Element, reason: str, camera: str | None = None):
        raise FormatError(self.path, f"<{element.tag}> {reason}", line=element.line,
                          camera=camera)

    def text(self, element: Element, key: str, camera=None, default=None) -> str:
        value = element.attrib.get(key)
        if value is None:
            if default is not None:
                return default
            self.fail(element, f"has no {key} attribute", camera)
        return value

    def numbers(self, element: Element, key: str, count: int | None = None, camera=None,
                default=None, skip_words: bool = False) -> list:
        """An attribute holding whitespace-separated finite numbers (`count` of them if given).

        `skip_words`: leading words that are not numbers are dropped (a model name before the
        coefficients, as in Vicon's ``VICON_RADIAL2="ThreeParameter ..."``).
        """
        raw = element.attrib.get(key)
        if raw is None:
            if default is not None:
                return default
            self.fail(element, f"has no {key} attribute", camera)
        words = raw.split()
        if skip_words:
            while words and not _is_float(words[0]):
                words = words[1:]
        try:
            values = [float(w) for w in words]
        except ValueError:
            self.fail(element, f"{key} must be numbers, got {_short(raw)}", camera)
        if count is not None and len(values) != count:
            self.fail(element, f"{key} must be {count} number{'s' if count > 1 else ''}, "
                               f"got {_short(raw)}", camera)
        if not all(math.isfinite(v) for v in values):
            self.fail(element, f"{key} must be finite, got {_short(raw)}", camera)
        return values

    def number(self, element: Element, key: str, camera=None, default=None) -> float:
        values = self.numbers(element, key, 1, camera,
                              default=None if default is None else [default])
        return values[0]


def _is_float(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _short(text: str) -> str:
    return repr(text if len(text) <= 60 else text[:57] + "...")


def _parse(path, data: bytes) -> Element:
    parser = expat.ParserCreate()
    stack: list[Element] = []
    root: list[Element] = []

    def start(tag, attrib):
        element = Element(tag, dict(attrib), parser.CurrentLineNumber)
        if stack:
            stack[-1].children.append(element)
        else:
            root.append(element)
        stack.append(element)

    def end(tag):
        stack.pop()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    # no DTDs or entities: a calibration has no use for them
    parser.SetParamEntityParsing(expat.XML_PARAM_ENTITY_PARSING_NEVER)

    def no_entities(*args):
        raise FormatError(path, "XML entity declarations are not accepted",
                          line=parser.CurrentLineNumber)

    parser.EntityDeclHandler = no_entities
    try:
        parser.Parse(data, True)
    except expat.ExpatError as e:
        raise FormatError(path, f"XML syntax error: {expat.ErrorString(e.code)} "
                                f"(column {e.offset + 1})", line=e.lineno) from None
    if not root:
        raise FormatError(path, "no XML element")
    return root[0]


def number_text(v) -> str:
    """A finite float as the shortest text that reads back to it (integers without ``.0``)."""
    v = float(v)
    return repr(int(v)) if v == int(v) and abs(v) < 2 ** 53 else repr(v)


def numbers_text(values) -> str:
    return " ".join(number_text(v) for v in np.asarray(values).ravel())


def attrs_text(attrs: dict) -> str:
    """``key="value"`` pairs of an element, values quoted and escaped."""
    return " ".join(f"{k}={quoteattr(str(v))}" for k, v in attrs.items())


def write_text(path, text: str) -> None:
    """Write a text file atomically (see docs/formats.md)."""
    out = _AtomicFile(path)
    try:
        out.write(text.encode("utf-8"))
    except BaseException:
        out.abort()
        raise
    out.commit()
