"""Decode and encode the node messages (`decode`, `encode_message`): the only place that parses
msgpack (one-shot ``unpackb``, extension types and repeated keys refused)."""

from __future__ import annotations

import logging
import operator
import re

import msgpack
import numpy as np

from ..clock import clock_ns
from . import protocol
from .protocol import (
    _NODE_MAX,
    _UNLIMITED,
    CONTROL_KINDS,
    COORDINATOR,
    DATA_KINDS,
    DEFAULT_LIMITS,
    SCHEMA_VERSION,
    Limits,
    Message,
    RejectedMessage,
)
from .schema import (
    _KIND_ARRAYS,
    _TABLE_DTYPES,
    _Bad,
    _check_content,
    _check_header,
    _check_specs,
    _show,
)

log = logging.getLogger("distmocap.runtime.wire")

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
        want = protocol.PROTOCOL.decode("ascii")
        reason = f"speaks {got.decode('ascii')}, expected {want}"
    else:
        reason = f"unknown protocol id {_show(got)}, expected {protocol.PROTOCOL!r}"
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
    if views[0] != protocol.PROTOCOL:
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
    return [protocol.PROTOCOL, msgpack.packb(header, use_bin_type=True), *bufs]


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
