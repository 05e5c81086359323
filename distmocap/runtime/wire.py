"""The wire format of the distributed runtime: one versioned schema for every message.

A message is a list of parts (the runtime sends it as one multipart ZeroMQ message)::

    [PROTOCOL, header, *array_parts]

- ``PROTOCOL`` is ``b"DMC/1"``: protocol id and version, checked before anything else is parsed.
- ``header`` is a msgpack map: schema version ``v``, ``kind``, sender ``node`` (-1 for the
  coordinator, source or sink), the capture ``frames`` the message covers (a message may carry a
  batch of frames), ``t_send_ns`` (the run clock `clock_ns`: the coordinator's monotonic clock,
  in ns), the dtype and shape of every array part (``arrays``), and the small fields of its kind.
- every array travels as one part of raw C-contiguous little-endian bytes: no per-element lists,
  zero-copy on both sides (a memoryview of the array when encoding, a read-only
  ``np.frombuffer`` view of the part when decoding).

`decode` validates everything against the schema and against `Limits` (sizes, counts, dtypes,
shapes, finiteness, ray pointers, frames of rows within the message's frames) and raises
`RejectedMessage` (a `WireError`) with a one-line reason naming the sender when it is known, and
nothing else, on any input. Headers are parsed with one-shot ``msgpack.unpackb`` per part
(``strict_map_key=True``, ``raw=False``, extension types refused); there is no streaming
``Unpacker`` and never pickle. docs/wire.md describes the format for implementers.
"""

from __future__ import annotations

import logging
import operator
import os
import re
import reprlib
import time
from dataclasses import dataclass, field
from itertools import pairwise
from math import isfinite

import msgpack
import numpy as np

from ..errors import WireError
from ..reconstruct.frame import Centroids, Hypotheses

__all__ = [
    "PROTOCOL", "SCHEMA_VERSION", "DATA_KINDS", "CONTROL_KINDS", "KINDS", "Limits",
    "DEFAULT_LIMITS", "Message", "RejectedMessage", "encode_message", "encode_centroids",
    "encode_node_output", "encode_points", "encode_control", "decode", "message_centroids",
    "message_hypotheses", "parts_nbytes", "WireError", "clock_ns", "set_clock_offset",
    "MAX_TIMEOUT_S", "WORKER_OPS", "WORKER_SCHEMA_VERSION", "WorkerMessage", "encode_worker",
    "decode_worker",
]

log = logging.getLogger(__name__)

PROTOCOL_NAME = "DMC"
SCHEMA_VERSION = 1
PROTOCOL = f"{PROTOCOL_NAME}/{SCHEMA_VERSION}".encode("ascii")
COORDINATOR = -1

DATA_KINDS = ("centroids", "node_output", "points")
CONTROL_KINDS = ("ready", "start", "stop", "heartbeat", "stats", "error", "credit", "lost")
KINDS = DATA_KINDS + CONTROL_KINDS

_INT64_MAX = 2 ** 63 - 1
_NODE_MAX = 2 ** 31 - 1


# --- the run clock ----------------------------------------------------------------------------
# Every timestamp on the wire (``t_send_ns``, the nodes' timing records) is on the *run clock*:
# the coordinator's ``time.monotonic_ns()``. A process on another host reads its own monotonic
# clock and subtracts the offset its coordinator measured for that host (`set_clock_offset`), so
# that send -> receive differences across hosts stay meaningful. On the coordinator's host the
# offset is 0.

_clock_offset_ns = 0
_HOST_SKEW_NS = int(os.environ.get("DISTMOCAP_CLOCK_SKEW_NS", "0") or 0)
"""Added to this host's monotonic clock: simulates a host whose clock differs from the
coordinator's (``distmocap worker --clock-skew-ms``), to test the offset estimate."""


def set_host_clock_skew(skew_ns: int) -> None:
    """Simulate a host whose clock is off by `skew_ns` (this process and the processes it
    starts: the variable ``DISTMOCAP_CLOCK_SKEW_NS`` is inherited)."""
    global _HOST_SKEW_NS
    _HOST_SKEW_NS = int(skew_ns)
    os.environ["DISTMOCAP_CLOCK_SKEW_NS"] = str(_HOST_SKEW_NS)


def host_clock_ns() -> int:
    """This host's monotonic clock, nanoseconds (what the coordinator's offset estimate reads)."""
    return time.monotonic_ns() + _HOST_SKEW_NS


def clock_ns() -> int:
    """The run clock (the coordinator's monotonic clock), nanoseconds."""
    return time.monotonic_ns() + _HOST_SKEW_NS - _clock_offset_ns


def set_clock_offset(offset_ns: int) -> None:
    """This process's host clock minus the coordinator's (measured by the coordinator)."""
    global _clock_offset_ns
    _clock_offset_ns = int(offset_ns)


@dataclass(frozen=True)
class Limits:
    """Upper bounds a decoder enforces before it trusts a message (all inclusive).

    Attributes
    ----------
    max_parts : parts per message (protocol + header + arrays)
    max_message_bytes : bytes of all parts together
    max_header_bytes : bytes of the msgpack header part
    max_array_bytes : bytes of one array part
    max_elements : elements of one array (product of its shape)
    max_frames : frames one message covers (length of ``frames``)
    max_centroids : centroid rows (K) of one message
    max_hypotheses : hypotheses (H) of one message
    max_rays : rays (R) of one message
    max_cameras : camera indices in headers are below this
    max_text : characters of one text field (reason, traceback, host...)
    max_stats : entries of a ``stats`` map
    """

    max_parts: int = 32
    max_message_bytes: int = 16 * 2 ** 20
    max_header_bytes: int = 64 * 2 ** 10
    max_array_bytes: int = 16 * 2 ** 20
    max_elements: int = 4 * 2 ** 20
    max_frames: int = 1024
    max_centroids: int = 2 ** 20
    max_hypotheses: int = 2 ** 19
    max_rays: int = 2 ** 21
    max_cameras: int = 2 ** 16
    max_text: int = 16384
    max_stats: int = 256

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if type(value) is not int or value < 0:
                raise ValueError(f"Limits.{name} must be an int >= 0, got {value!r}")
        if self.max_parts < 2:
            raise ValueError(f"Limits.max_parts must be >= 2, got {self.max_parts}")


DEFAULT_LIMITS = Limits()
# what an encoder checks: the schema, not the receiver's size limits
_UNLIMITED = Limits(**{name: 2 ** 62 for name in Limits.__dataclass_fields__})


class RejectedMessage(WireError):
    """A message that `decode` refused. One line; names the sender when the header told it.

    Attributes
    ----------
    reason : str, what is wrong
    node : int or None, sender node id (-1 the coordinator), None when unknown
    kind : str or None, message kind, None when unknown
    """

    def __init__(self, reason: str, node: int | None = None, kind: str | None = None):
        self.reason = reason
        self.node = node
        self.kind = kind
        if node is None:
            who = "message"
        elif node == COORDINATOR:
            who = "message from the coordinator"
        else:
            who = f"message from node {node}"
        if kind is not None:
            who += f" ({kind})"
        super().__init__(f"{who} rejected: {reason}")


@dataclass(frozen=True, eq=False)
class Message:
    """A decoded, validated message.

    Attributes
    ----------
    kind : str, one of `KINDS`
    version : int, schema version (`SCHEMA_VERSION`)
    node : int, sender node id, -1 for the coordinator (source, sink)
    frames : tuple of int, capture frames the message covers, strictly increasing
    t_send_ns : int, run clock (`clock_ns`) when the sender encoded the message
    fields : dict, the other header fields (kind-specific ones, ``seq``, ``t_recv_ns``...);
        ``cams`` as a tuple, ``incomplete`` as a dict frame -> tuple of cameras
    arrays : dict name -> read-only ndarray viewing the received parts (no copy)
    nbytes : int, bytes of all parts together
    """

    kind: str
    version: int
    node: int
    frames: tuple
    t_send_ns: int
    fields: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)
    nbytes: int = 0


# --- schema -----------------------------------------------------------------------------------

class _Bad(Exception):
    """Internal: a rule was broken; `decode` turns it into a `RejectedMessage`."""


_I64 = ("<i8", "<i4")
_CAM = ("<i4", "<i2", "<u2", "|u1")
_F64 = ("<f8",)

# name -> (allowed dtype strings, canonical first; shape template: ints are fixed, "K" symbols)
CENTROID_ARRAYS = {
    "c.frame": (_I64, ("K",)),
    "c.cam": (_CAM, ("K",)),
    "c.uv": (_F64, ("K", 2)),
    "c.gid": (_I64, ("K",)),
}
HYPOTHESIS_ARRAYS = {
    "h.frame": (_I64, ("H",)),
    "h.X": (_F64, ("H", 3)),
    "h.rms_px": (_F64, ("H",)),
    "h.ray_ptr": (_I64, ("H+1",)),
    "h.ray_gid": (_I64, ("R",)),
    "h.ray_cam": (_CAM, ("R",)),
    "h.ray_uv": (_F64, ("R", 2)),
}
_KIND_ARRAYS = {
    "centroids": CENTROID_ARRAYS,
    "node_output": {**CENTROID_ARRAYS, **HYPOTHESIS_ARRAYS},
    "points": HYPOTHESIS_ARRAYS,
}
_TABLE_DTYPES = ("<i8", "<f8")
_TABLE_NAME = re.compile(r"[a-z][a-z0-9_]{0,63}")
_STAT_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.]{0,63}")
_DTYPES = {s: np.dtype(s) for s in set(_I64 + _CAM + _F64 + _TABLE_DTYPES)}


_REPR = reprlib.Repr()  # keyword arguments only from Python 3.12
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict = 2, 4, 4
_REPR.maxstring = _REPR.maxother = 32
_REPR.maxlong = 24


def _show(value, n=40) -> str:
    """Short one-line repr of a received value for error messages (bounded work and depth)."""
    text = _REPR.repr(value)
    return text if len(text) <= n else text[:n] + "..."


def _int(name, lo, hi):
    def check(value, limits):
        if type(value) is not int or not lo <= value <= hi:
            raise _Bad(f"{name} must be an int in [{lo}, {hi}], got {_show(value)}")
        return value
    return check


def _text(name):
    def check(value, limits):
        if type(value) is not str:
            raise _Bad(f"{name} must be a string, got {_show(value)}")
        if len(value) > limits.max_text:
            raise _Bad(f"{name} has {len(value)} characters, limit {limits.max_text}")
        return value
    return check


def _increasing_ints(name, values, hi, max_len):
    if type(values) is not list:
        raise _Bad(f"{name} must be a list of ints, got {_show(values)}")
    if len(values) > max_len:
        raise _Bad(f"{name} has {len(values)} entries, limit {max_len}")
    if not all(type(v) is int for v in values):
        raise _Bad(f"{name} must hold ints only, got {_show(values)}")
    if values and (values[0] < 0 or values[-1] > hi):
        raise _Bad(f"{name} must lie in [0, {hi}], got {_show(values)}")
    if not all(a < b for a, b in pairwise(values)):
        raise _Bad(f"{name} must be strictly increasing, got {_show(values)}")
    return tuple(values)


def _frames(value, limits):
    return _increasing_ints("frames", value, _INT64_MAX, limits.max_frames)


def _cams(value, limits):
    return _increasing_ints("cams", value, limits.max_cameras - 1, limits.max_cameras)


def _incomplete(value, limits):
    if type(value) is not list:
        raise _Bad(f"incomplete must be a list of [frame, cams], got {_show(value)}")
    if len(value) > limits.max_frames:
        raise _Bad(f"incomplete has {len(value)} entries, limit {limits.max_frames}")
    out = {}
    last = -1
    for entry in value:
        if type(entry) is not list or len(entry) != 2:
            raise _Bad(f"incomplete entries must be [frame, cams], got {_show(entry)}")
        frame, cams = entry
        if type(frame) is not int or not last < frame <= _INT64_MAX:
            raise _Bad(f"incomplete frames must be strictly increasing ints, got {_show(frame)}")
        cams = _increasing_ints(f"incomplete cams of frame {frame}", cams,
                                limits.max_cameras - 1, limits.max_cameras)
        if not cams:
            raise _Bad(f"incomplete frame {frame} names no camera")
        out[frame] = cams
        last = frame
    return out


def _stats(value, limits):
    if type(value) is not dict:
        raise _Bad(f"stats must be a map of name -> number, got {_show(value)}")
    if len(value) > limits.max_stats:
        raise _Bad(f"stats has {len(value)} entries, limit {limits.max_stats}")
    for key, number in value.items():
        if type(key) is not str or not _STAT_NAME.fullmatch(key):
            raise _Bad(f"stats name {_show(key)} is not an identifier of at most 64 characters")
        if type(number) is int:
            if not -_INT64_MAX - 1 <= number <= _INT64_MAX:
                raise _Bad(f"stats {key!r} = {_show(number)} is out of the int64 range")
        elif type(number) is float:
            if not isfinite(number):
                raise _Bad(f"stats {key!r} = {number!r} is not finite")
        else:
            raise _Bad(f"stats {key!r} must be a number, got {_show(number)}")
    return dict(value)


def _arrays_list(value, limits):
    if type(value) is not list:
        raise _Bad(f"arrays must be a list of {{name, dtype, shape}}, got {_show(value)}")
    return value


_COMMON_REQUIRED = {
    "v": _int("v", 0, _NODE_MAX),
    "kind": _text("kind"),
    "node": _int("node", COORDINATOR, _NODE_MAX),
    "frames": _frames,
    "t_send_ns": _int("t_send_ns", 0, _INT64_MAX),
}
_COMMON_OPTIONAL = {
    "seq": _int("seq", 0, _INT64_MAX),
    "t_recv_ns": _int("t_recv_ns", 0, _INT64_MAX),
}
# kind -> (required fields, optional fields) beyond the common ones
_KIND_FIELDS = {
    "centroids": ({"arrays": _arrays_list, "cams": _cams}, {"incomplete": _incomplete}),
    "node_output": ({"arrays": _arrays_list}, {"incomplete": _incomplete}),
    "points": ({"arrays": _arrays_list}, {"incomplete": _incomplete}),
    "ready": ({}, {"pid": _int("pid", 0, _NODE_MAX), "host": _text("host")}),
    "start": ({}, {}),
    "stop": ({}, {"reason": _text("reason")}),
    "heartbeat": ({}, {"t_echo_ns": _int("t_echo_ns", 0, _INT64_MAX)}),
    "stats": ({"stats": _stats}, {"arrays": _arrays_list}),
    "error": ({"exc_type": _text("exc_type"), "reason": _text("reason")},
              {"traceback": _text("traceback")}),
    "credit": ({"credits": _int("credits", 0, _NODE_MAX)}, {}),
    "lost": ({"reason": _text("reason")},
             {"cams": _cams, "lost_node": _int("lost_node", COORDINATOR, _NODE_MAX)}),
}


# kind -> (all required fields, all optional fields)
_SCHEMA = {kind: ({**_COMMON_REQUIRED, **required}, {**_COMMON_OPTIONAL, **optional})
           for kind, (required, optional) in _KIND_FIELDS.items()}


def _check_header(header, limits, n_arrays, who):
    """Validate a decoded header map; returns (kind, node, frames, t_send_ns, fields, specs).

    `who` is a two-item list filled with the sender node and kind as soon as they are known, so
    that the caller can name them in its error.
    """
    if type(header) is not dict:
        raise _Bad(f"header must be a map, got {type(header).__name__}")
    node = header.get("node")
    if type(node) is int and COORDINATOR <= node <= _NODE_MAX:
        who[0] = node
    version = header.get("v")
    if "v" in header and version != SCHEMA_VERSION:
        raise _Bad(f"speaks schema v{_show(version)}, expected v{SCHEMA_VERSION}")
    kind = header.get("kind")
    if "kind" in header and kind not in KINDS:
        raise _Bad(f"unknown kind {_show(kind)}, expected one of {', '.join(KINDS)}")
    if kind is not None:
        who[1] = kind
    required, optional = _SCHEMA.get(kind, (_COMMON_REQUIRED, _COMMON_OPTIONAL))
    missing = [k for k in required if k not in header]
    if missing:
        raise _Bad(f"header lacks {', '.join(missing)}")
    unknown = [k for k in header if k not in required and k not in optional]
    if unknown:
        raise _Bad(f"unknown header key {_show(unknown[0])}"
                   + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
    values = {}
    for key, value in header.items():
        values[key] = (required.get(key) or optional[key])(value, limits)
    frames = values.pop("frames")
    t_send_ns = values.pop("t_send_ns")
    del values["v"], values["kind"], values["node"]
    specs = values.pop("arrays", [])
    if kind in DATA_KINDS and not frames:
        raise _Bad(f"a {kind} message must cover at least one frame")
    if kind == "lost" and not frames:
        raise _Bad("a lost message must name at least one frame")
    incomplete = values.get("incomplete")
    if incomplete:
        outside = set(incomplete).difference(frames)
        if outside:
            raise _Bad(f"incomplete names frame {min(outside)}, not among the message's frames")
    if len(specs) != n_arrays:
        raise _Bad(f"header describes {len(specs)} arrays but the message has {n_arrays} "
                   "array parts")
    return kind, node, frames, t_send_ns, values, specs


def _compile(template):
    """Shape template ("K", 2) or ("H+1",) -> ((symbol or None, fixed size or offset), ...)."""
    out = []
    for t in template:
        if type(t) is int:
            out.append((None, t))
        else:
            sym, _, offset = t.partition("+")
            out.append((sym, int(offset or 0)))
    return tuple(out)


_COMPILED = {kind: {name: (frozenset(allowed), template, _compile(template))
                    for name, (allowed, template) in arrays.items()}
             for kind, arrays in _KIND_ARRAYS.items()}
_TABLE_SCHEMA = (frozenset(_TABLE_DTYPES), ("N",), _compile(("N",)))
_SPEC_KEYS = frozenset(("name", "dtype", "shape"))
_ROW_LIMITS = (("K", "max_centroids", "centroids"), ("H", "max_hypotheses", "hypotheses"),
               ("R", "max_rays", "rays"))


_LAYOUTS: dict = {}
"""(kind, name and dtype of every array in order) -> that layout's checks, ``((name, dtype, dims,
itemsize), ...)``, stored once a message of the layout passed `_check_specs` in full. A sender
repeats one layout (a node's output always has the same 11 arrays), so that later messages check
only their shapes against the limits; anything else goes through the full check."""
_MAX_LAYOUTS = 64


def _layout_of(kind, specs):
    """The layout key of `specs` (see `_LAYOUTS`), or None when they are not maps of exactly a
    string name, a string dtype and a shape."""
    key = [kind]
    for spec in specs:
        if type(spec) is not dict or len(spec) != 3 or "shape" not in spec:
            return None
        name, dtype = spec.get("name"), spec.get("dtype")
        if type(name) is not str or type(dtype) is not str:
            return None
        key.append(name)
        key.append(dtype)
    return tuple(key)


def _check_specs(kind, specs, limits):
    """Validate array descriptions; returns [(name, dtype, shape, nbytes)] (dtype a numpy
    dtype) and the sizes of the shape symbols (K centroids, H hypotheses, R rays, N table
    rows)."""
    if type(specs) is not list:
        return _check_specs_full(kind, specs, limits)
    layout = _layout_of(kind, specs)
    checks = _LAYOUTS.get(layout) if layout is not None else None
    if checks is not None:
        checked = _check_shapes(checks, specs, limits)
        if checked is not None:
            return checked
        return _check_specs_full(kind, specs, limits)  # raises, naming what is wrong
    out, sizes = _check_specs_full(kind, specs, limits)
    if layout is not None and len(_LAYOUTS) < _MAX_LAYOUTS:
        schema = _COMPILED.get(kind)
        _LAYOUTS[layout] = tuple(
            (name, dtype, (schema[name] if schema is not None else _TABLE_SCHEMA)[2],
             dtype.itemsize) for name, dtype, _, _ in out)
    return out, sizes


def _check_shapes(checks, specs, limits):
    """`_check_specs` for a known layout: the shapes only. Returns what it returns, or None
    where any rule is broken (the full check then names it)."""
    out = []
    sizes = {}
    max_elements = limits.max_elements
    max_array_bytes = limits.max_array_bytes
    for (name, dtype, dims, itemsize), spec in zip(checks, specs):
        shape = spec["shape"]
        if type(shape) is not list or len(shape) != len(dims):
            return None
        elements = 1
        for d, (sym, n) in zip(shape, dims):
            if type(d) is not int or not 0 <= d <= max_elements:
                return None
            if sym is None:
                if d != n:
                    return None
            else:
                rows = d - n
                if rows < 0 or sizes.setdefault(sym, rows) != rows:
                    return None
            elements *= d
        nbytes = elements * itemsize
        if elements > max_elements or nbytes > max_array_bytes:
            return None
        out.append((name, dtype, shape, nbytes))
    for sym, limit, _ in _ROW_LIMITS:
        if sizes.get(sym, 0) > getattr(limits, limit):
            return None
    return out, sizes


def _check_specs_full(kind, specs, limits):
    """`_check_specs`, every rule."""
    schema = _COMPILED.get(kind)
    out = []
    sizes = {}
    max_elements = limits.max_elements
    for spec in specs:
        if type(spec) is not dict or spec.keys() != _SPEC_KEYS:
            raise _Bad(f"array descriptions must be maps of exactly name, dtype, shape, got "
                       f"{_show(spec)}")
        name = spec["name"]
        dtype = spec["dtype"]
        shape = spec["shape"]
        if type(name) is not str:
            raise _Bad(f"array name must be a string, got {_show(name)}")
        if schema is None:
            if not _TABLE_NAME.fullmatch(name):
                raise _Bad(f"stats column name {_show(name)} is not a lowercase identifier")
            allowed, template, dims = _TABLE_SCHEMA
        elif name in schema:
            allowed, template, dims = schema[name]
        else:
            raise _Bad(f"unknown array {_show(name)} in a {kind} message")
        if type(dtype) is not str or dtype not in allowed:
            raise _Bad(f"array {name!r} has dtype {_show(dtype)}, allowed "
                       f"{', '.join(sorted(allowed))}")
        if type(shape) is not list or len(shape) != len(dims):
            raise _Bad(f"array {name!r} must have shape {_template(template)}, got {_show(shape)}")
        elements = 1
        for d, (sym, n) in zip(shape, dims):
            if type(d) is not int or not 0 <= d <= max_elements:
                raise _Bad(f"array {name!r} has dimension {_show(d)}, expected an int in "
                           f"[0, {max_elements}]")
            if sym is None:
                if d != n:
                    raise _Bad(f"array {name!r} must have shape {_template(template)}, "
                               f"got {_show(shape)}")
            else:
                rows = d - n
                if rows < 0:
                    raise _Bad(f"array {name!r} must have at least {n} rows, got "
                               f"{_show(shape)}")
                if sizes.setdefault(sym, rows) != rows:
                    raise _Bad(f"array {name!r} has shape {_show(shape)}, inconsistent with "
                               f"{sym} = {sizes[sym]} of the arrays before it")
            elements *= d
        if elements > max_elements:
            raise _Bad(f"array {name!r} has {elements} elements, limit {max_elements}")
        nbytes = elements * _DTYPES[dtype].itemsize
        if nbytes > limits.max_array_bytes:
            raise _Bad(f"array {name!r} has {nbytes} bytes, limit {limits.max_array_bytes}")
        out.append((name, _DTYPES[dtype], shape, nbytes))
    names = [o[0] for o in out]
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise _Bad(f"array {_show(twice)} appears twice")
    if schema is not None and len(names) != len(schema):
        absent = [n for n in schema if n not in names]
        raise _Bad(f"a {kind} message lacks array{'s' if len(absent) > 1 else ''} "
                   f"{', '.join(absent)}")
    for sym, limit, what in _ROW_LIMITS:
        if sizes.get(sym, 0) > getattr(limits, limit):
            raise _Bad(f"{sizes[sym]} {what}, limit {getattr(limits, limit)}")
    return out, sizes


def _template(template) -> str:
    return "(" + ", ".join(str(t) for t in template) + ("," if len(template) == 1 else "") + ")"


# --- content checks ----------------------------------------------------------------------------

def _finite(name, a):
    if a.size and not np.isfinite(a).all():
        raise _Bad(f"array {name!r} holds non-finite values")


def _non_negative(name, a):
    if a.size and a.dtype.kind == "i" and a.min() < 0:
        raise _Bad(f"array {name!r} holds negative values")


def _within_frames(name, rows, frames):
    """Every row's frame is one of the message's (sorted) frames."""
    if not rows.size:
        return
    lo, hi = int(rows.min()), int(rows.max())
    if lo < frames[0] or hi > frames[-1]:
        bad = lo if lo < frames[0] else hi
        raise _Bad(f"array {name!r} holds frame {bad}, not among the message's frames")
    if frames[-1] - frames[0] + 1 == len(frames):
        return  # consecutive frames: the range check is enough
    fa = np.asarray(frames, dtype=np.int64)
    idx = np.searchsorted(fa, rows)
    miss = fa[np.minimum(idx, len(fa) - 1)] != rows
    if miss.any():
        raise _Bad(f"array {name!r} holds frame {int(rows[np.argmax(miss)])}, not among the "
                   "message's frames")


def _check_cams(cam, cams):
    """Every row's camera (cam, (K,)) is one of the header's `cams` (sorted tuple)."""
    if not cam.size:
        return
    low, top = int(cam.min()), int(cam.max())
    if not cams or top > cams[-1] or low < cams[0]:
        bad = low if cams and low < cams[0] else top
        raise _Bad(f"centroid of camera {bad}, which is not in the message's cams")
    if cams[-1] - cams[0] + 1 == len(cams):
        return  # consecutive cameras: the range check is enough
    listed = np.zeros(cams[-1] + 1, dtype=bool)
    listed[list(cams)] = True
    inside = listed[cam]
    if not inside.all():
        bad = int(cam[np.argmin(inside)])
        raise _Bad(f"centroid of camera {bad}, which is not in the message's cams")


def _check_content(kind, arrays, frames, fields, sizes):
    if "c.cam" in arrays:
        _within_frames("c.frame", arrays["c.frame"], frames)
        _non_negative("c.cam", arrays["c.cam"])
        _non_negative("c.gid", arrays["c.gid"])
        _finite("c.uv", arrays["c.uv"])
    if kind == "centroids":
        _check_cams(arrays["c.cam"], fields["cams"])
    if "h.X" in arrays:
        _within_frames("h.frame", arrays["h.frame"], frames)
        _finite("h.X", arrays["h.X"])
        rms = arrays["h.rms_px"]
        _finite("h.rms_px", rms)
        if rms.size and rms.min() < 0:
            raise _Bad("array 'h.rms_px' holds negative values")
        ptr = arrays["h.ray_ptr"]
        if ptr[0] != 0 or ptr[-1] != sizes["R"] or (len(ptr) > 2 and np.diff(ptr).min() < 0):
            raise _Bad(f"h.ray_ptr must be non-decreasing from 0 to {sizes['R']} (rays)")
        _non_negative("h.ray_gid", arrays["h.ray_gid"])
        _non_negative("h.ray_cam", arrays["h.ray_cam"])
        _finite("h.ray_uv", arrays["h.ray_uv"])
    if kind == "stats":
        for name, a in arrays.items():
            if a.dtype.kind == "f":
                _finite(name, a)


# --- decode ------------------------------------------------------------------------------------

def _ext_refused(code, data):
    raise _Bad(f"header holds a msgpack extension type {code}, which this protocol refuses")


def _unique_keys(pairs):
    out = dict(pairs)
    if len(out) != len(pairs):
        raise _Bad("header holds a map with a repeated key")
    return out


def _unpack(view):
    """The msgpack object of a header part: maps with a repeated key and extension types are
    refused (`_Bad`).

    A map with a repeated key would decode to a dict that silently keeps one of its values, so
    every map goes through `_unique_keys` (a Python call per map) -- unless the part is exactly
    what ``packb`` makes of the object it decodes to: then it is the canonical encoding of an
    object made of dicts, which cannot repeat a key. Every header this runtime writes is
    canonical (one ``packb``), so the check in C is the common case; any other encoder's
    header takes the checked path.
    """
    obj = _unpackb(view, None)
    try:
        canonical = msgpack.packb(obj, use_bin_type=True) == view
    except (ValueError, TypeError, OverflowError):  # e.g. nested deeper than packb goes
        canonical = False
    return obj if canonical else _unpackb(view, _unique_keys)


def _unpackb(view, pairs_hook):
    return msgpack.unpackb(view, raw=False, strict_map_key=True, ext_hook=_ext_refused,
                           object_pairs_hook=pairs_hook, use_list=True)


def _as_view(part, i):
    try:
        view = memoryview(part)
    except (TypeError, ValueError, BufferError):
        raise _Bad(f"part {i} is {type(part).__name__}, not bytes-like") from None
    if view.ndim == 1 and view.format == "B":
        return view
    if not view.c_contiguous:
        raise _Bad(f"part {i} is not a contiguous buffer")
    if not view.nbytes:
        return memoryview(b"")
    try:
        return view.cast("B")
    except (TypeError, ValueError):
        raise _Bad(f"part {i} is a buffer of format {_show(view.format)}, not bytes") from None


def _protocol_error(views, limits):
    got = bytes(views[0][:24])
    node = None
    if len(views) > 1 and views[1].nbytes <= limits.max_header_bytes:
        try:
            header = _unpack(views[1])
        except Exception:  # best effort only: the header of another protocol may be anything
            header = None
        if type(header) is dict and type(header.get("node")) is int:
            node = header["node"] if COORDINATOR <= header["node"] <= _NODE_MAX else None
    m = re.fullmatch(rb"DMC/(\d{1,9})", got)
    if m:
        reason = f"speaks {got.decode('ascii')}, expected {PROTOCOL.decode('ascii')}"
    else:
        reason = f"unknown protocol id {_show(got)}, expected {PROTOCOL!r}"
    return node, reason


def decode(parts, limits: Limits = DEFAULT_LIMITS) -> Message:
    """Validate and decode a message received as a list of parts.

    Parameters
    ----------
    parts : list or tuple of bytes-like (bytes, memoryview, zmq.Frame...), as received
    limits : Limits

    Returns
    -------
    Message, whose arrays are read-only views of `parts` (keep the parts alive while using them)

    Raises
    ------
    RejectedMessage (a WireError), and no other exception, for anything that is not a valid
    message of this protocol version within `limits`.
    """
    who = [None, None]
    try:
        return _decode(parts, limits, who)
    except _Bad as e:
        raise RejectedMessage(str(e), who[0], who[1]) from None
    except Exception as e:  # never let a malformed message crash a node, whatever it holds
        log.exception("decoder fault on a received message")
        raise RejectedMessage(f"decoder fault ({type(e).__name__}: {_show(str(e), 80)})",
                              who[0], who[1]) from e


def _decode(parts, limits, who):
    if not isinstance(parts, (list, tuple)):
        raise _Bad(f"parts must be a list of bytes-like parts, got {type(parts).__name__}")
    if len(parts) < 2:
        raise _Bad(f"message has {len(parts)} part{'s' if len(parts) != 1 else ''}, expected at "
                   "least 2 (protocol, header)")
    if len(parts) > limits.max_parts:
        raise _Bad(f"message has {len(parts)} parts, limit {limits.max_parts}")
    views = [memoryview(p) if type(p) is bytes else _as_view(p, i) for i, p in enumerate(parts)]
    nbytes = sum(v.nbytes for v in views)
    if nbytes > limits.max_message_bytes:
        raise _Bad(f"message has {nbytes} bytes, limit {limits.max_message_bytes}")
    if views[0] != PROTOCOL:
        who[0], reason = _protocol_error(views, limits)
        raise _Bad(reason)
    if views[1].nbytes > limits.max_header_bytes:
        raise _Bad(f"header has {views[1].nbytes} bytes, limit {limits.max_header_bytes}")
    try:
        header = _unpack(views[1])
    except _Bad:
        raise
    except Exception as e:  # msgpack's ValueError family, UnicodeDecodeError, ...
        raise _Bad(f"header is not valid msgpack ({type(e).__name__}: {_show(str(e), 60)})") \
            from None
    kind, node, frames, t_send_ns, fields, specs = _check_header(header, limits, len(views) - 2,
                                                                 who)
    specs, sizes = _check_specs(kind, specs, limits)
    arrays = {}
    for (name, dtype, shape, size), view in zip(specs, views[2:]):
        if view.nbytes != size:
            raise _Bad(f"array {name!r} of shape {list(shape)} and dtype {dtype.str} needs "
                       f"{size} bytes, its part has {view.nbytes}")
        a = np.frombuffer(view, dtype=dtype)
        if len(shape) != 1:
            a = a.reshape(shape)
        if not view.readonly:  # a view of bytes is read-only already
            a.flags.writeable = False
        arrays[name] = a
    _check_content(kind, arrays, frames, fields, sizes)
    return Message(kind, SCHEMA_VERSION, node, frames, t_send_ns, fields, arrays, nbytes)


# --- encode ------------------------------------------------------------------------------------

def parts_nbytes(parts) -> int:
    """Bytes of a message's parts together (what travels on the edge, before ZeroMQ framing)."""
    return sum(memoryview(p).nbytes for p in parts)


def _as_part(name, a, allowed):
    a = np.asarray(a)
    if a.dtype.str not in allowed:
        canonical = np.dtype(allowed[0])
        if not np.can_cast(a.dtype, canonical, casting="safe"):
            raise ValueError(f"array {name!r} has dtype {a.dtype}, allowed "
                             f"{', '.join(allowed)}")
        a = a.astype(canonical)
    a = np.ascontiguousarray(a)
    part = memoryview(a).cast("B") if a.size else b""
    return {"name": name, "dtype": a.dtype.str, "shape": list(a.shape)}, part


def _header_value(key, value):
    """Plain msgpack-able value of a header field given by a caller (numpy ints, tuples, sets)."""
    if key in ("cams",):
        return [operator.index(c) for c in sorted(value)]
    if key == "incomplete":
        items = value.items() if isinstance(value, dict) else value
        return [[operator.index(f), [operator.index(c) for c in sorted(cams)]]
                for f, cams in sorted(items)]
    if key == "stats":
        return {k: _stat_value(v) for k, v in value.items()}
    if isinstance(value, np.integer):
        return int(value)
    return value


def _stat_value(v):
    if isinstance(v, (bool, np.bool_)):
        raise TypeError(f"a stats value must be a number, got {v!r}")
    return float(v) if isinstance(v, (float, np.floating)) else operator.index(v)


def encode_message(kind: str, node: int, frames=(), arrays=None, *, t_send_ns: int | None = None,
                   **fields) -> list:
    """Encode any message; the typed `encode_*` helpers below are what the runtime calls.

    Parameters
    ----------
    kind : str, one of `KINDS`
    node : int, sender node id, -1 for the coordinator
    frames : iterable of int, capture frames covered, strictly increasing
    arrays : dict name -> ndarray or None; an array whose dtype the schema does not allow is
        cast to the canonical dtype when that cast is safe (else ValueError)
    t_send_ns : int, default `clock_ns()` now
    **fields : the kind's header fields (see docs/wire.md), e.g. ``reason=``, ``seq=``

    Returns
    -------
    parts : list, ``[PROTOCOL, header bytes, *memoryviews of the arrays]``. The array parts view
        the caller's arrays (zero-copy): do not modify them until the message is sent.

    Raises
    ------
    ValueError for a message the schema does not allow (the decoder would reject it).
    """
    return _encode(kind, node, frames, arrays, t_send_ns, fields, check_arrays=True)


def _encode(kind, node, frames, arrays, t_send_ns, fields, check_arrays):
    """`encode_message`; `check_arrays` False where the arrays come from a Centroids or
    Hypotheses, whose constructors already checked their shapes and dtypes."""
    try:
        node = operator.index(node)
        frames = [operator.index(f) for f in frames]
    except TypeError as e:
        raise ValueError(f"cannot encode a {kind} message: node and frames must be ints ({e})") \
            from None
    header = {"v": SCHEMA_VERSION, "kind": kind, "node": node, "frames": frames,
              "t_send_ns": clock_ns() if t_send_ns is None else int(t_send_ns)}
    try:
        for key, value in fields.items():
            header[key] = _header_value(key, value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"cannot encode a {kind} message: field {key!r}: {e}") from None
    bufs = []
    if arrays is not None or kind in DATA_KINDS:
        schema = _KIND_ARRAYS.get(kind, {})
        specs = []
        for name, a in (arrays or {}).items():
            allowed = schema[name][0] if name in schema else _TABLE_DTYPES
            spec, part = _as_part(name, a, allowed)
            specs.append(spec)
            bufs.append(part)
        header["arrays"] = specs
    try:
        _check_header(header, _UNLIMITED, len(bufs), [None, None])
        if check_arrays:
            _check_specs(kind, header.get("arrays", []), _UNLIMITED)
    except _Bad as e:
        raise ValueError(f"cannot encode a {kind} message: {e}") from None
    return [PROTOCOL, msgpack.packb(header, use_bin_type=True), *bufs]


def _centroid_arrays(cent: Centroids) -> dict:
    return {"c.frame": cent.frame, "c.cam": cent.cam, "c.uv": cent.uv, "c.gid": cent.gid}


def _hypothesis_arrays(hyp: Hypotheses) -> dict:
    return {"h.frame": hyp.frame, "h.X": hyp.X, "h.rms_px": hyp.rms_px, "h.ray_ptr": hyp.ray_ptr,
            "h.ray_gid": hyp.ray_gid, "h.ray_cam": hyp.ray_cam, "h.ray_uv": hyp.ray_uv}


def encode_centroids(cent: Centroids, frames, node: int, *, cams=None,
                     t_send_ns: int | None = None, **fields) -> list:
    """Camera data entering a leaf: the centroids of some cameras for a batch of frames.

    Parameters
    ----------
    cent : Centroids (K rows), ideal pixels, rows' frames among `frames`
    frames : iterable of int, the frames the message covers (including frames without rows)
    node : int, sender (-1 for the coordinator or a camera adapter without a node id)
    cams : iterable of int, cameras whose data the message carries, so that a camera that saw
        nothing is *present, empty* rather than missing; default the cameras of `cent`'s rows
    **fields : optional ``seq``, ``t_recv_ns``, ``incomplete`` ({frame: cameras missing})
    """
    if cams is None:
        cams = np.unique(cent.cam).tolist()
    return _encode("centroids", node, frames, _centroid_arrays(cent), t_send_ns,
                   {"cams": cams, **fields}, check_arrays=False)


def encode_node_output(cent: Centroids, hyp: Hypotheses, frames, node: int, *,
                       t_send_ns: int | None = None, **fields) -> list:
    """A node's result for its parent: the centroids still alive and the hypotheses (a batch).

    ``**fields``: optional ``seq``, ``t_recv_ns``, ``incomplete`` ({frame: cameras missing}).
    """
    return _encode("node_output", node, frames,
                   {**_centroid_arrays(cent), **_hypothesis_arrays(hyp)}, t_send_ns, fields,
                   check_arrays=False)


def encode_points(hyp: Hypotheses, frames, node: int, *, t_send_ns: int | None = None,
                  **fields) -> list:
    """The root's reconstructed points (hypotheses with their rays) for the sink."""
    return _encode("points", node, frames, _hypothesis_arrays(hyp), t_send_ns, fields,
                   check_arrays=False)


def encode_control(kind: str, node: int, *, frames=(), t_send_ns: int | None = None,
                   table: dict | None = None, **fields) -> list:
    """A control message: ready, start, stop, heartbeat, stats, error, credit or lost.

    Parameters
    ----------
    kind : str, one of `CONTROL_KINDS`
    node : int, sender
    frames : iterable of int, frames concerned (``lost``: the frames lost, ``credit``: the frames
        done)
    table : dict name -> (N,) int64 or float64 ndarray, ``stats`` only: per-frame columns of
        equal length (e.g. ``frame``, ``compute_ns``), sent as array parts
    **fields : the kind's fields: ``stats={...}``, ``exc_type=``, ``reason=``, ``credits=``...
    """
    if kind not in CONTROL_KINDS:
        raise ValueError(f"{kind!r} is not a control kind ({', '.join(CONTROL_KINDS)})")
    if table is not None and kind != "stats":
        raise ValueError(f"only stats messages carry a table, not {kind}")
    return encode_message(kind, node, frames, table, t_send_ns=t_send_ns, **fields)


# --- typed views of decoded messages -------------------------------------------------------------

def _check_cameras(msg: Message, n_cameras, name):
    """Camera indices of array `name` and of the header are below the rig size `n_cameras`."""
    if n_cameras is None:
        return
    n_cameras = operator.index(n_cameras)
    try:
        a = msg.arrays[name]
        if a.size and int(a.max()) >= n_cameras:
            raise _Bad(f"array {name!r} holds camera {int(a.max())}, the rig has "
                       f"{n_cameras} cameras")
        cams = list(msg.fields.get("cams", ()))
        for cs in msg.fields.get("incomplete", {}).values():
            cams.extend(cs)
        if cams and max(cams) >= n_cameras:
            raise _Bad(f"header names camera {max(cams)}, the rig has {n_cameras} cameras")
    except _Bad as e:
        raise RejectedMessage(str(e), msg.node, msg.kind) from None


def message_centroids(msg: Message, n_cameras: int | None = None,
                      copy: bool = False) -> Centroids:
    """The centroid table of a decoded ``centroids`` or ``node_output`` message (no copy when the
    dtypes are canonical; the arrays stay read-only).

    Parameters
    ----------
    msg : Message from `decode`
    n_cameras : int, rig size: every camera index must be below it (RejectedMessage otherwise)
    copy : bool, instead: writable arrays of the canonical dtypes that own their data (one copy
        of each), without the table constructor's shape checks (`decode` made them)
    """
    if "c.cam" not in msg.arrays:
        raise RejectedMessage("carries no centroids", msg.node, msg.kind)
    _check_cameras(msg, n_cameras, "c.cam")
    a = msg.arrays
    if copy:
        return Centroids._raw(np.array(a["c.frame"], np.int64), np.array(a["c.cam"], np.int32),
                              np.array(a["c.uv"], np.float64), np.array(a["c.gid"], np.int64))
    return Centroids(_readonly(a["c.frame"], np.int64), _readonly(a["c.cam"], np.int32),
                     a["c.uv"], _readonly(a["c.gid"], np.int64))


def message_hypotheses(msg: Message, n_cameras: int | None = None,
                       copy: bool = False) -> Hypotheses:
    """The hypotheses of a decoded ``node_output`` or ``points`` message (see
    `message_centroids`)."""
    if "h.X" not in msg.arrays:
        raise RejectedMessage("carries no hypotheses", msg.node, msg.kind)
    _check_cameras(msg, n_cameras, "h.ray_cam")
    a = msg.arrays
    if copy:
        return Hypotheses._raw(
            np.array(a["h.frame"], np.int64), np.array(a["h.X"], np.float64),
            np.array(a["h.rms_px"], np.float64), np.array(a["h.ray_ptr"], np.int64),
            np.array(a["h.ray_gid"], np.int64), np.array(a["h.ray_cam"], np.int32),
            np.array(a["h.ray_uv"], np.float64))
    return Hypotheses(_readonly(a["h.frame"], np.int64), a["h.X"], a["h.rms_px"],
                      _readonly(a["h.ray_ptr"], np.int64), _readonly(a["h.ray_gid"], np.int64),
                      _readonly(a["h.ray_cam"], np.int32), a["h.ray_uv"])


def _readonly(a, dtype):
    if a.dtype == dtype:
        return a
    out = a.astype(dtype)
    out.flags.writeable = False
    return out


# --- worker messages ---------------------------------------------------------------------------
# Between a coordinator and a `distmocap worker` (a host that runs a share of the tree's nodes):
# ``[PROTOCOL, b"W", header, *blobs]``, the header a msgpack map ``{"v", "op", ...fields}``. The
# fields of each op are checked by type; nested maps (a node spec, a fork-server notice, a
# program reference) are bounded by the header size limit; blobs (the rig, the plan) by
# `Limits.max_array_bytes` each. docs/wire.md lists the ops.

WORKER_TAG = b"W"
WORKER_SCHEMA_VERSION = 2
"""Version of the worker messages (``v`` of their header), apart from the node messages' own:
2 names programs by registry name and bounds every field; a v1 message is refused naming both."""
MAX_TIMEOUT_S = 3600.0
"""Longest heartbeat interval or coordinator timeout a worker accepts, seconds."""
_ANY_MAP = dict
_SECONDS = (float, 0.0, MAX_TIMEOUT_S)  # > 0 and <= MAX_TIMEOUT_S
_PID = (int, 1, 2 ** 31 - 1)
_NAME = (str, 64)
# op -> (required {field: kind}, optional {field: kind}, number of blobs); a kind is a type, or
# (int, lo, hi) inclusive, (float, lo, hi) for lo < x <= hi, (str, most characters)
_WORKER_SCHEMA = {
    "hello": ({"run": _NAME}, {}, 0),                                     # coordinator -> worker
    "welcome": ({"pid": _PID, "host": str, "cpus": (int, 1, 2 ** 20), "protocol": _NAME}, {},
                0),                                                       # reply
    "busy": ({"reason": str}, {}, 0),                                     # reply: refused
    "refused": ({"reason": str}, {}, 0),                # reply: a message refused, run ended
    "clock": ({"t0_ns": int}, {"t_host_ns": int}, 0),                     # both ways
    "setup": ({"program": _ANY_MAP, "preload_kernels": bool, "heartbeat_interval_s": _SECONDS,
               "coordinator_timeout_s": _SECONDS},
              {}, 2),                                                     # blobs: rig npz, plan
    "ready": ({"ok": bool}, {"error": str, "preload_s": float, "warm_s": float}, 0),
    "spawn": ({"spec": _ANY_MAP}, {}, 0),
    "notice": ({"note": _ANY_MAP}, {}, 0),                                # spawned / exit / bye
    "kill": ({"pid": _PID}, {}, 0),
    "beat": ({}, {}, 0),                                                  # both ways
    "close": ({}, {"reason": str}, 0),
    "bye": ({}, {"cpu_user_s": float, "cpu_sys_s": float, "maxrss_kb": int}, 0),
}
WORKER_OPS = tuple(_WORKER_SCHEMA)


@dataclass(frozen=True, eq=False)
class WorkerMessage:
    """A decoded coordinator <-> worker message: ``op``, its ``fields`` and its ``blobs``."""

    op: str
    fields: dict
    blobs: tuple = ()


def encode_worker(op: str, blobs=(), **fields) -> list:
    """Encode a worker message (see the section comment); ValueError if the schema forbids it."""
    blobs = tuple(blobs)
    header = {"v": WORKER_SCHEMA_VERSION, "op": op, **fields}
    try:
        _check_worker(header, len(blobs), _UNLIMITED)
    except _Bad as e:
        raise ValueError(f"cannot encode a worker {op!r} message: {e}") from None
    return [PROTOCOL, WORKER_TAG, msgpack.packb(header, use_bin_type=True), *blobs]


def decode_worker(parts, limits: Limits = DEFAULT_LIMITS) -> WorkerMessage:
    """Decode and validate a worker message; raises `RejectedMessage` (one line) on any input."""
    try:
        if not isinstance(parts, (list, tuple)) or len(parts) < 3:
            raise _Bad("a worker message has at least 3 parts (protocol, tag, header)")
        if len(parts) > limits.max_parts:
            raise _Bad(f"message has {len(parts)} parts, limit {limits.max_parts}")
        views = [_as_view(p, i) for i, p in enumerate(parts)]
        if views[0] != PROTOCOL:
            raise _Bad(_protocol_error(views, limits)[1])
        if views[1] != WORKER_TAG:
            raise _Bad("not a worker message")
        if views[2].nbytes > limits.max_header_bytes:
            raise _Bad(f"header has {views[2].nbytes} bytes, limit {limits.max_header_bytes}")
        for i, v in enumerate(views[3:]):
            if v.nbytes > limits.max_array_bytes:
                raise _Bad(f"blob {i} has {v.nbytes} bytes, limit {limits.max_array_bytes}")
        try:
            header = _unpack(views[2])
        except _Bad:
            raise
        except Exception as e:
            raise _Bad(f"header is not valid msgpack ({type(e).__name__})") from None
        _check_worker(header, len(views) - 3, limits)
    except _Bad as e:
        raise RejectedMessage(str(e), None, "worker") from None
    except Exception as e:  # never let a malformed message crash a worker
        log.exception("decoder fault on a worker message")
        raise RejectedMessage(f"decoder fault ({type(e).__name__})", None, "worker") from e
    fields = {k: v for k, v in header.items() if k not in ("v", "op")}
    return WorkerMessage(header["op"], fields, tuple(bytes(v) for v in views[3:]))


def _check_worker(header, n_blobs, limits):
    if type(header) is not dict:
        raise _Bad(f"header must be a map, got {type(header).__name__}")
    v = header.get("v")
    if v != WORKER_SCHEMA_VERSION or type(v) is not int:
        raise _Bad(f"speaks worker protocol v{_show(v)}, expected v{WORKER_SCHEMA_VERSION} "
                   "(coordinator and worker run different distmocap versions)")
    op = header.get("op")
    if type(op) is not str or op not in _WORKER_SCHEMA:
        raise _Bad(f"unknown worker op {_show(op)}, expected one of {', '.join(WORKER_OPS)}")
    required, optional, blobs = _WORKER_SCHEMA[op]
    missing = [k for k in required if k not in header]
    if missing:
        raise _Bad(f"worker {op} lacks {', '.join(missing)}")
    for key, value in header.items():
        if key in ("v", "op"):
            continue
        want = required.get(key) or optional.get(key) if type(key) is str else None
        if want is None:
            raise _Bad(f"unknown field {_show(key)} in a worker {op} message")
        _check_worker_field(op, key, value, want, limits)
    if n_blobs != blobs:
        raise _Bad(f"a worker {op} message carries {blobs} blobs, got {n_blobs}")


def _check_worker_field(op, key, value, want, limits):
    kind, bounds = (want[0], want[1:]) if type(want) is tuple else (want, ())
    ok = type(value) is kind or (kind is float and type(value) is int)
    if kind is int and type(value) is int:
        lo, hi = bounds or (-_INT64_MAX - 1, _INT64_MAX)
        ok = lo <= value <= hi
        if not ok:
            raise _Bad(f"worker {op}: {key} must be an integer in [{lo}, {hi}], got "
                       f"{_show(value)}")
    if not ok:
        raise _Bad(f"worker {op}: {key} must be {kind.__name__}, got {_show(value)}")
    if kind is float:
        if not isfinite(value):
            raise _Bad(f"worker {op}: {key} must be finite, got {_show(value)}")
        if bounds and not bounds[0] < value <= bounds[1]:
            raise _Bad(f"worker {op}: {key} must be > {bounds[0]:g} and <= {bounds[1]:g}, "
                       f"got {_show(value)}")
    if kind is str:
        most = min(bounds[0], limits.max_text) if bounds else limits.max_text
        if len(value) > most:
            raise _Bad(f"worker {op}: {key} has {len(value)} characters, limit {most}")
