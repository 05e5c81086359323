"""What a node process is told (`NodeSpec`, checked field by field), its exit statuses, its
timing columns, its routing ids and decoder limits."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from ...reconstruct.frame import Centroids, Hypotheses
from .. import wire
from ..config import LOCAL, RuntimeConfig
from ..topology import NodePlace

logger = logging.getLogger("distmocap.runtime.node")

EXIT_STOPPED = 0
"""STOP received, stats sent."""
EXIT_FAILED = 1
"""Setup, bind or step failed (last words sent)."""
EXIT_COORDINATOR_GONE = 2
"""No message from the coordinator for ``coordinator_timeout_s``."""
EXIT_PARENT_GONE = 3
"""The fork server (the parent process) is gone: the parent-alive pipe closed."""

RECORD_COLUMNS = ("key", "n_frames", "t_first_ns", "t_ready_ns", "t_start_ns", "compute_ns",
                  "encode_ns", "send_ns", "decode_ns", "out_bytes", "in0_bytes",
                  "in0_transport_ns", "in1_bytes", "in1_transport_ns", "lost",
                  "compute_cpu_ns", "encode_cpu_ns", "decode_cpu_ns")
"""Columns of a node's per-batch timing table (int64; ``in1_*`` is -1 for a single input).
``compute_ns``, ``encode_ns`` and ``decode_ns`` are wall time; the ``*_cpu_ns`` columns the CPU
time of the node's thread over the same spans (with hundreds of nodes per core the wall time also
counts the time the node waited for a core)."""

def child_input(msg: "wire.Message", n_cameras: int | None = None) -> tuple:
    """A child's ``node_output`` message as the step takes it: (Centroids, Hypotheses) in
    writable arrays copied out of the message.

    The decoded arrays are read-only views of the received parts; numba compiles every kernel
    anew for read-only arguments, so each node would compile its own versions on a cold cache
    (255 of them at once stalled a run). One copy of the message (a memcpy of its bytes) keeps
    the nodes on the kernels the fork server compiled, the ones every other mode runs.
    """
    return (wire.message_centroids(msg, n_cameras, copy=True),
            wire.message_hypotheses(msg, n_cameras, copy=True))


_EMPTY_INPUT = None  # built lazily: (Centroids.empty(), Hypotheses.empty())


def _empty_pair():
    global _EMPTY_INPUT
    if _EMPTY_INPUT is None:
        _EMPTY_INPUT = (Centroids.empty(), Hypotheses.empty())
    return _EMPTY_INPUT


def limits_of(config: RuntimeConfig) -> wire.Limits:
    """The decoder limits of a run (message and array bytes from ``max_message_bytes``)."""
    size = config.max_message_bytes
    return wire.Limits(max_message_bytes=size, max_array_bytes=size,
                       max_elements=max(size // 8, 1), max_frames=max(config.batch_frames or 1,
                                                                      config.credit_window))


HEARTBEAT_SUFFIX = ".hb"
"""Routing id suffix of a node's heartbeat DEALER (its heartbeat thread's own socket)."""


def identity_of(node_id: int, heartbeat: bool = False) -> bytes:
    """Routing id of a node's control DEALER (or of its heartbeat DEALER)."""
    return (str(int(node_id)) + (HEARTBEAT_SUFFIX if heartbeat else "")).encode("ascii")


def node_of_identity(identity: bytes) -> tuple:
    """(node id, is the heartbeat socket) of a routing id; (None, False) if it is not one."""
    try:
        text = identity.decode("ascii")
    except UnicodeDecodeError:
        return None, False
    heartbeat = text.endswith(HEARTBEAT_SUFFIX)
    if heartbeat:
        text = text[:-len(HEARTBEAT_SUFFIX)]
    if text.isdigit() and len(text) < 10:
        return int(text), heartbeat
    return None, False

SPEC_MAX_TEXT = 256
"""Longest endpoint or host name in a node spec."""
SPEC_MAX_CAMERAS = 4096
SPEC_MAX_KEYS = 1024
"""Most public keys (hosts of a run) a spec lists."""
_PLACE_FIELDS = ("id", "level", "children", "cameras", "parent", "endpoint", "source_endpoint",
                 "host", "bind_endpoint")
_SPEC_FIELDS = ("place", "config", "control_endpoint", "connect_endpoints", "n_cameras",
                "attempt", "clock_offset_ns", "curve")


def _int(d, key, lo, hi, where):
    v = d.get(key)
    if type(v) is not int or not lo <= v <= hi:
        raise ValueError(f"{where}.{key} must be an integer in [{lo}, {hi}], got {_brief(v)}")
    return v


def _text(d, key, where, optional=False):
    v = d.get(key)
    if v is None and optional:
        return None
    if type(v) is not str or not 0 < len(v) <= SPEC_MAX_TEXT:
        raise ValueError(f"{where}.{key} must be a string of 1 to {SPEC_MAX_TEXT} characters, "
                         f"got {_brief(v)}")
    return v


def _brief(v) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _fields(d, allowed, required, where) -> dict:
    if type(d) is not dict:
        raise ValueError(f"{where} must be a map, got {type(d).__name__}")
    unknown = [k for k in d if k not in allowed]
    if unknown:
        raise ValueError(f"{where} has no field {_brief(unknown[0])}")
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{where} lacks {', '.join(missing)}")
    return d


def _curve_of(d):
    """The ``curve`` entry of a spec: ``{"allowed": [public keys], "servers": {endpoint: public
    key}}`` or None."""
    if d is None:
        return None
    from ..keys import valid_key

    _fields(d, ("allowed", "servers"), ("allowed", "servers"), "spec.curve")
    allowed, servers = d["allowed"], d["servers"]
    if type(allowed) is not list or not 0 < len(allowed) <= SPEC_MAX_KEYS or \
            not all(type(k) is str and valid_key(k) for k in allowed):
        raise ValueError(f"spec.curve.allowed must list 1 to {SPEC_MAX_KEYS} CURVE public keys")
    if type(servers) is not dict or len(servers) > SPEC_MAX_KEYS or not all(
            type(e) is str and len(e) <= SPEC_MAX_TEXT and type(k) is str and valid_key(k)
            for e, k in servers.items()):
        raise ValueError("spec.curve.servers must map endpoints to CURVE public keys")
    return {"allowed": list(allowed), "servers": dict(servers)}


@dataclass(frozen=True)
class NodeSpec:
    """Everything a node process is started with.

    Attributes
    ----------
    place : NodePlace (id, level, children, cameras, parent, endpoint)
    config : RuntimeConfig
    control_endpoint : str, the coordinator's control ROUTER (as bound)
    connect_endpoints : tuple of str, where the node's other data socket connects: its parent's
        PULL or the coordinator's sink (``bind = "receiver"``), or the source and children
        PUSH endpoints (``bind = "sender"``)
    n_cameras : int, cameras of the rig
    attempt : int, 0 for the first start, n for the n-th restart
    clock_offset_ns : int, the node's host clock minus the coordinator's (0 on its host): the
        node's timestamps are on the coordinator's clock (`wire.clock_ns`)
    curve : dict or None, with CURVE keys (`distmocap.runtime.keys`): ``allowed``, the public
        keys of the run's hosts (the only clients its bound socket admits), and ``servers``,
        endpoint -> public key of the host that binds it (for every endpoint it connects to)
    keys : CurveKeys or None, the key pair of the node's host (set on that host, never sent)
    rig, plan : the run's Rig and Plan (set in the fork server, not sent per node)
    """

    place: NodePlace
    config: RuntimeConfig
    control_endpoint: str
    connect_endpoints: tuple
    n_cameras: int
    attempt: int = 0
    clock_offset_ns: int = 0
    curve: dict | None = None
    keys: Any = None
    rig: Any = None
    plan: Any = None

    @property
    def node(self) -> int:
        return self.place.id

    def to_dict(self) -> dict:
        """JSON-able form (without keys, rig and plan)."""
        p = self.place
        d = {"place": {"id": p.id, "level": p.level, "children": [list(c) for c in p.children],
                       "cameras": list(p.cameras), "parent": p.parent, "endpoint": p.endpoint,
                       "source_endpoint": p.source_endpoint, "host": p.host,
                       "bind_endpoint": p.bind_endpoint},
             "config": self.config.model_dump(), "control_endpoint": self.control_endpoint,
             "connect_endpoints": list(self.connect_endpoints), "n_cameras": self.n_cameras,
             "attempt": self.attempt, "clock_offset_ns": self.clock_offset_ns}
        if self.curve is not None:
            d["curve"] = self.curve
        return d

    @classmethod
    def from_dict(cls, d: dict, rig=None, plan=None, keys=None) -> NodeSpec:
        """The spec of `to_dict`, every field type- and range-checked first (a spec may come
        from the network): ValueError with a one-line reason for anything else."""
        _fields(d, _SPEC_FIELDS, _SPEC_FIELDS[:5], "spec")
        p = _fields(d["place"], _PLACE_FIELDS, _PLACE_FIELDS[:6], "spec.place")
        children = p["children"]
        if type(children) is not list or not 1 <= len(children) <= 2 or not all(
                type(c) is list and len(c) == 2 and c[0] in ("camera", "node")
                and type(c[1]) is int and 0 <= c[1] < 2 ** 31 for c in children):
            raise ValueError("spec.place.children must list 1 or 2 [\"camera\" or \"node\", "
                             "id] pairs")
        cameras = p["cameras"]
        if type(cameras) is not list or len(cameras) > SPEC_MAX_CAMERAS or not all(
                type(c) is int and 0 <= c < SPEC_MAX_CAMERAS for c in cameras):
            raise ValueError(f"spec.place.cameras must list at most {SPEC_MAX_CAMERAS} camera "
                             "indices")
        place = NodePlace(
            id=_int(p, "id", 0, 2 ** 31 - 1, "spec.place"),
            level=_int(p, "level", 1, 64, "spec.place"),
            children=tuple((str(k), int(r)) for k, r in children), cameras=tuple(cameras),
            parent=_int(p, "parent", -1, 2 ** 31 - 1, "spec.place"),
            endpoint=_text(p, "endpoint", "spec.place"),
            source_endpoint=_text(p, "source_endpoint", "spec.place", optional=True),
            host=_text(p, "host", "spec.place") if "host" in p else LOCAL,
            bind_endpoint=_text(p, "bind_endpoint", "spec.place", optional=True))
        if type(d["config"]) is not dict:
            raise ValueError("spec.config must be a map")
        try:
            config = RuntimeConfig.model_validate(d["config"])
        except ValidationError as exc:
            e = exc.errors()[0]
            where = ".".join(str(k) for k in e["loc"])
            raise ValueError(f"spec.config{'.' + where if where else ''}: {e['msg']}") from None
        connect = d["connect_endpoints"]
        if type(connect) is not list or len(connect) > 3 or not all(
                type(e) is str and 0 < len(e) <= SPEC_MAX_TEXT for e in connect):
            raise ValueError("spec.connect_endpoints must list at most 3 endpoints")
        return cls(place, config, _text(d, "control_endpoint", "spec"), tuple(connect),
                   _int(d, "n_cameras", 1, SPEC_MAX_CAMERAS, "spec"),
                   _int(d, "attempt", 0, 2 ** 31 - 1, "spec") if "attempt" in d else 0,
                   _int(d, "clock_offset_ns", -2 ** 62, 2 ** 62, "spec")
                   if "clock_offset_ns" in d else 0,
                   _curve_of(d.get("curve")), keys, rig, plan)
