"""The schema of every message kind: header fields, array parts (dtype and shape templates) and
the content checks (finite, ray pointers, frames and cameras of rows), used by the codec."""

from __future__ import annotations

import re
import reprlib
from itertools import pairwise
from math import isfinite

import numpy as np

from .protocol import _INT64_MAX, _NODE_MAX, COORDINATOR, DATA_KINDS, KINDS, SCHEMA_VERSION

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


