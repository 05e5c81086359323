"""The coordinator <-> worker protocol (see the section comment): typed ops, each field checked."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from math import isfinite

import msgpack

from . import protocol
from .codec import _as_view, _protocol_error, _unpack
from .protocol import _INT64_MAX, _UNLIMITED, DEFAULT_LIMITS, Limits, RejectedMessage
from .schema import _Bad, _show

log = logging.getLogger("distmocap.runtime.wire")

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
    return [protocol.PROTOCOL, WORKER_TAG, msgpack.packb(header, use_bin_type=True), *blobs]


def decode_worker(parts, limits: Limits = DEFAULT_LIMITS) -> WorkerMessage:
    """Decode and validate a worker message; raises `RejectedMessage` (one line) on any input."""
    try:
        if not isinstance(parts, (list, tuple)) or len(parts) < 3:
            raise _Bad("a worker message has at least 3 parts (protocol, tag, header)")
        if len(parts) > limits.max_parts:
            raise _Bad(f"message has {len(parts)} parts, limit {limits.max_parts}")
        views = [_as_view(p, i) for i, p in enumerate(parts)]
        if views[0] != protocol.PROTOCOL:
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
