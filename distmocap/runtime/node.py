"""One tree node as a process: join the two children's messages, run the program, push up.

The node's computation is a pluggable *program* (`NodeProgram`): ``setup(spec) -> state`` runs
once in the node process after the fork, ``step(state, left, right) -> (output, stats)`` once per
batch of frames, where `left`, `right` and `output` are ``(Centroids, Hypotheses)`` pairs (a camera
child gives its centroids and no hypotheses; a node with one child gets an empty `right`). A
program is named by its exact name in a registry (`PROGRAMS`) and JSON parameters (`ProgramRef`),
so that a fork-server child builds it without pickling or importing code anyone names.

The node loop (`NodeProcess.run`)::

    bind / connect (own zmq.Context, made after the fork) -> program.setup -> READY
    wait for START (heartbeats go on)
    loop: poll data PULL, control DEALER, parent-alive pipe
          data: decode (a bad message is counted with its sender, never fatal)
                -> Joiner (by batch: first frame number; any arrival order, duplicates
                   dropped, bounded; a full buffer loses its oldest batch as a gap)
                -> program.step -> encode -> PUSH to the parent (non-blocking, polled, so that
                   heartbeats and STOP are served while the parent applies back-pressure)
          control: STOP (send stats, exit 0), lost (forget batches up to those frames),
                   heartbeat (the coordinator is alive)
          periodically: timing records as a stats message
    meanwhile a heartbeat thread (own DEALER) reports "alive" and the loop's progress

A ``lost`` message travels up the data edges like a result: a node that gets one (or whose step
raised, or whose buffer overflowed) forwards ``lost`` for those frames, so the coordinator hears
about every frame. An exception in step sends the node's last words (``error``: type, message,
traceback, frames) to the coordinator; then the node goes on (``on_step_error = "lose_frames"``)
or exits with status 1 (``"fail"``).

Per batch the node records (`RECORD_COLUMNS`, nanoseconds on the host's monotonic clock):
arrival of the first and the last input (their difference is the wait for the slower child),
compute, encode and decode time (wall, and CPU of the node's thread), time blocked in send,
bytes and transport latency (sender's ``t_send_ns`` to receipt) of each input edge, bytes out.
"""

from __future__ import annotations

import inspect
import logging
import math
import os
import resource
import signal
import socket
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import zmq
from pydantic import ValidationError

from ..reconstruct.frame import (
    Centroids,
    Hypotheses,
    concat_centroids,
    concat_hypotheses,
)
from . import wire
from .topology import LOCAL, SOURCE, NodePlace, RuntimeConfig
from .zmqio import recv_parts, send_parts

__all__ = [
    "EXIT_COORDINATOR_GONE",
    "EXIT_FAILED",
    "EXIT_PARENT_GONE",
    "EXIT_STOPPED",
    "RECORD_COLUMNS",
    "child_input",
    "ConcatProgram",
    "EmptyProgram",
    "FaultProgram",
    "JoinEvent",
    "Joiner",
    "NodeProcess",
    "NodeProgram",
    "NodeSpec",
    "DEFAULT_WORKER_PROGRAMS",
    "PROGRAMS",
    "PROGRAM_ALIASES",
    "ProgramRef",
    "check_params",
    "ReconstructProgram",
    "identity_of",
    "limits_of",
    "memory_kb",
    "node_of_identity",
]

logger = logging.getLogger(__name__)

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
                       max_elements=max(size // 8, 1), max_frames=max(config.batch_frames,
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


# ------------------------------------------------------------------------------------------------
# programs

@runtime_checkable
class NodeProgram(Protocol):
    """What a tree node computes.

    ``setup(spec)`` runs in the node process after the fork and returns the node's state;
    ``step(state, left, right)`` combines two children's ``(Centroids, Hypotheses)`` into the
    node's output pair and returns ``(output, stats)``, stats a dict of name -> number (summed
    over the run and reported per node).

    Optionally ``prepare(rig, plan)`` runs once in the fork server before any node is forked:
    what it computes (per-plan tables for every node) is then shared by all nodes for free.
    """

    def setup(self, spec: NodeSpec) -> Any: ...

    def step(self, state: Any, left: tuple, right: tuple) -> tuple: ...


PROGRAM_PARAMS_MAX_ITEMS = 256
"""Most values (map entries, list items, scalars) in a program's params."""
PROGRAM_PARAMS_MAX_DEPTH = 6
"""Deepest nesting of maps and lists in a program's params."""
PROGRAM_PARAMS_MAX_TEXT = 1024
"""Longest string in a program's params."""


def check_params(params, what: str = "program params") -> dict:
    """`params` if it is a map of JSON values within the bounds above (str keys; str, finite
    number, bool, None, lists and maps of them); ValueError with a one-line reason otherwise."""
    if type(params) is not dict:
        raise ValueError(f"{what} must be a map, got {type(params).__name__}")
    count = 0
    todo = [(params, 1)]
    while todo:
        value, depth = todo.pop()
        count += 1
        if count > PROGRAM_PARAMS_MAX_ITEMS:
            raise ValueError(f"{what} hold more than {PROGRAM_PARAMS_MAX_ITEMS} values")
        if depth > PROGRAM_PARAMS_MAX_DEPTH:
            raise ValueError(f"{what} nest deeper than {PROGRAM_PARAMS_MAX_DEPTH} levels")
        kind = type(value)
        if kind is dict:
            for k, v in value.items():
                if type(k) is not str or len(k) > PROGRAM_PARAMS_MAX_TEXT:
                    raise ValueError(f"{what}: keys must be strings of at most "
                                     f"{PROGRAM_PARAMS_MAX_TEXT} characters")
                todo.append((v, depth + 1))
        elif kind in (list, tuple):
            todo.extend((v, depth + 1) for v in value)
        elif kind is str:
            if len(value) > PROGRAM_PARAMS_MAX_TEXT:
                raise ValueError(f"{what}: a string has {len(value)} characters, limit "
                                 f"{PROGRAM_PARAMS_MAX_TEXT}")
        elif kind is float:
            if not math.isfinite(value):
                raise ValueError(f"{what}: numbers must be finite, got {value}")
        elif kind is int:
            if abs(value) > 2 ** 63:
                raise ValueError(f"{what}: integer {value} out of range")
        elif value is not None and kind is not bool:
            raise ValueError(f"{what}: {kind.__name__} is not a JSON value")
    return params


@dataclass(frozen=True)
class ProgramRef:
    """A node program by its registry name (`PROGRAMS`: ``"reconstruct"``, ``"concat"``,
    ``"empty"``, ``"fault"``) and JSON parameters, the keyword arguments of its class.

    Nothing is imported or called to check a name: only the names of `PROGRAMS` exist. The
    import paths of distmocap's own programs (``"distmocap.runtime.node:ConcatProgram"``) are
    accepted as exact aliases of their names (`PROGRAM_ALIASES`).
    """

    name: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        name = PROGRAM_ALIASES.get(self.name, self.name) if isinstance(self.name, str) \
            else self.name
        if not isinstance(name, str) or name not in PROGRAMS:
            raise ValueError(f"unknown program {self.name!r}: a program is one of "
                             f"{', '.join(sorted(PROGRAMS))}")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "params", dict(check_params(self.params)))
        factory = PROGRAMS[name]
        accepted = inspect.signature(factory).parameters
        unknown = sorted(set(self.params) - set(accepted))
        if unknown:
            raise ValueError(f"program {name!r} takes no parameter {unknown[0]!r} (it takes "
                             f"{', '.join(accepted) or 'none'})")

    @classmethod
    def coerce(cls, program) -> ProgramRef:
        """A ProgramRef from a ProgramRef, a name or a (name, params) pair."""
        if isinstance(program, ProgramRef):
            return program
        if isinstance(program, str):
            return cls(program)
        if isinstance(program, (tuple, list)) and len(program) == 2:
            return cls(program[0], program[1])
        raise ValueError(f"a program is a ProgramRef, a name ({', '.join(sorted(PROGRAMS))}) "
                         f"or (name, params), got {program!r}")

    @classmethod
    def from_dict(cls, d) -> ProgramRef:
        """The ProgramRef of `to_dict` (ValueError, one line, for anything else)."""
        if type(d) is not dict or set(d) - {"name", "params"} or "name" not in d:
            raise ValueError("a program is a map {name, params}")
        return cls(d["name"], d.get("params", {}))

    def build(self) -> NodeProgram:
        """Call the registered class with the params."""
        try:
            return PROGRAMS[self.name](**self.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"program {self.name!r}: {exc}") from None

    def to_dict(self) -> dict:
        return {"name": self.name, "params": self.params}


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
    from .keys import valid_key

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


class ConcatProgram:
    """A real, checkable program that reconstructs nothing: concatenate the children's centroids
    and hypotheses and add one tag hypothesis per frame.

    The tag of node n for frame f is a hypothesis without rays at ``X = (n, k, f)``, k the number
    of centroids that reached the node for that frame. At the root, a frame's output holds
    every centroid of the frame and one tag of every node: a test can check that each node
    joined the right inputs exactly once.
    """

    def __init__(self, work_s: float = 0.0):
        self.work_s = float(work_s)

    def setup(self, spec: NodeSpec):
        return spec.node

    def step(self, state, left, right):
        if self.work_s:
            time.sleep(self.work_s)
        cent = concat_centroids([left[0], right[0]])
        frames = np.unique(np.concatenate([left[0].frame, right[0].frame, left[1].frame,
                                           right[1].frame]))
        counts = np.zeros(len(frames))
        if len(cent):
            np.add.at(counts, np.searchsorted(frames, cent.frame), 1.0)
        tags = Hypotheses(frames, np.column_stack([np.full(len(frames), float(state)), counts,
                                                   frames.astype(float)]),
                          np.zeros(len(frames)), np.zeros(len(frames) + 1, np.int64),
                          np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 2)))
        hyp = concat_hypotheses([left[1], right[1], tags])
        return (cent, hyp), {"centroids": len(cent), "tags": len(tags)}


class EmptyProgram:
    """A program that computes nothing: every step outputs no centroids and no hypotheses.

    A run with it costs only what the runtime itself costs per batch (joining, decoding the
    children's messages, encoding and sending the empty output, heartbeats, stats): the floor
    under any reconstruction program on the same tree (``scripts/bench.py --sections floor``).
    Level-1 nodes still decode the source's centroid messages in full.
    """

    def setup(self, spec: NodeSpec):
        return None

    def step(self, state, left, right):
        return _empty_pair(), {"centroids_in": len(left[0]) + len(right[0])}


class ReconstructProgram:
    """The tree reconstruction (`distmocap.reconstruct.node`) as a node program: every node runs
    `node_step` on its children's outputs exactly as `TreeReconstructor` does in one process.

    ``prepare`` (in the fork server) builds the visibility grid and every node's `NodeSetup`
    (camera pairs, fundamental matrices) once; each node takes its own in ``setup``.

    Parameters
    ----------
    params : dict, `ReconstructionParams` fields (validated)
    """

    def __init__(self, params: dict | None = None):
        from ..reconstruct.params import ReconstructionParams

        self.params = ReconstructionParams.model_validate(params or {})
        self.rig = None
        self.grid = None
        self.setups = None

    def prepare(self, rig, plan):
        from ..plan.volume import CaptureVolume, visibility_grid
        from ..reconstruct.node import node_setups

        p = self.params
        volume = CaptureVolume(tuple(p.volume[:3]), tuple(p.volume[3:])) if p.volume else None
        self.rig = rig
        self.grid = visibility_grid(rig, volume, p.voxel_m)
        self.setups = node_setups(plan, rig, self.grid)

    def setup(self, spec: NodeSpec):
        if self.setups is None:
            self.prepare(spec.rig, spec.plan)
        return self.setups[spec.node]

    def step(self, state, left, right):
        from ..reconstruct.node import NodeOutput

        out, stats = state.step(NodeOutput(*left), NodeOutput(*right), self.rig, self.params,
                                self.grid)
        numbers = {k: v for k, v in stats.to_dict().items() if k not in ("node", "level")}
        return (out.cent, out.hyp), numbers


FAULT_ACTIONS = ("raise", "sigkill", "sigstop", "exit", "sleep", "nan", "misframe")


class FaultProgram:
    """Fault injection around another program (tests): faults on one node, or on every node.

    Parameters
    ----------
    inner : str, registry name of the wrapped program (default ``"concat"``; not ``"fault"``)
    inner_params : dict, its params
    node : int or None, the node the faults apply to (None: every node)
    at_frame : int or None, the frame whose step triggers `action`
    action : one of "raise" (RuntimeError), "sigkill", "sigstop" (the node signals itself),
        "exit" (``os._exit(exit_code)``), "sleep" (`sleep_s` once), "nan" (the output's
        hypotheses get NaN coordinates), "misframe" (the output's hypotheses name a frame
        outside the batch: the parent rejects the message)
    sleep_s : float, duration of the "sleep" action
    slow_s : float, extra time of every step (a slow node)
    setup_delay_s : float, extra time of setup (a slow joiner)
    setup_error : str or None, setup raises RuntimeError(setup_error)
    protocol : str or None, the node speaks this protocol id (e.g. "DMC/2"): a version mismatch
    exit_code : int, for the "exit" action
    """

    def __init__(self, inner: str = "concat",
                 inner_params: dict | None = None, node: int | None = None,
                 at_frame: int | None = None, action: str = "raise", sleep_s: float = 0.0,
                 slow_s: float = 0.0, setup_delay_s: float = 0.0, setup_error: str | None = None,
                 protocol: str | None = None, exit_code: int = 7):
        if action not in FAULT_ACTIONS:
            raise ValueError(f"action must be one of {', '.join(FAULT_ACTIONS)}, got {action!r}")
        ref = ProgramRef(inner, inner_params or {})
        if ref.name == "fault":
            raise ValueError("a fault program cannot wrap another fault program")
        self.inner = ref.build()
        self.node = node
        self.at_frame = at_frame
        self.action = action
        self.sleep_s = float(sleep_s)
        self.slow_s = float(slow_s)
        self.setup_delay_s = float(setup_delay_s)
        self.setup_error = setup_error
        self.protocol = protocol
        self.exit_code = int(exit_code)

    def prepare(self, rig, plan):
        prepare = getattr(self.inner, "prepare", None)
        if prepare is not None:
            prepare(rig, plan)

    def _mine(self, node) -> bool:
        return self.node is None or node == self.node

    def setup(self, spec: NodeSpec):
        if self._mine(spec.node):
            if self.setup_delay_s:
                time.sleep(self.setup_delay_s)
            if self.setup_error is not None:
                raise RuntimeError(self.setup_error)
            if self.protocol is not None:
                wire.PROTOCOL = self.protocol.encode("ascii")  # this process only (forked)
        return spec.node, self.inner.setup(spec)

    def step(self, state, left, right):
        node, inner = state
        if self._mine(node):
            if self.slow_s:
                time.sleep(self.slow_s)
            frames = np.concatenate([left[0].frame, right[0].frame, left[1].frame,
                                     right[1].frame])
            if self.at_frame is not None and np.any(frames == self.at_frame):
                if self.action in ("nan", "misframe"):
                    (cent, hyp), stats = self.inner.step(inner, left, right)
                    bad = Hypotheses(hyp.frame + (10**6 if self.action == "misframe" else 0),
                                     np.full_like(hyp.X, np.nan) if self.action == "nan"
                                     else hyp.X, hyp.rms_px, hyp.ray_ptr, hyp.ray_gid,
                                     hyp.ray_cam, hyp.ray_uv)
                    return (cent, bad), stats
                self._fire()
        return self.inner.step(inner, left, right)

    def _fire(self):
        if self.action == "raise":
            raise RuntimeError(f"injected fault at frame {self.at_frame}")
        if self.action == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        elif self.action == "sigstop":
            os.kill(os.getpid(), signal.SIGSTOP)
        elif self.action == "exit":
            os._exit(self.exit_code)
        elif self.action == "sleep":
            time.sleep(self.sleep_s)


PROGRAMS = {"reconstruct": ReconstructProgram, "concat": ConcatProgram, "empty": EmptyProgram,
            "fault": FaultProgram}
"""The node programs there are, by exact name (`ProgramRef`). ``"fault"`` injects faults
(tests); a worker runs it only when started with ``--allow-program fault``."""
PROGRAM_ALIASES = {f"distmocap.runtime.node:{cls.__name__}": name
                   for name, cls in PROGRAMS.items()}
"""The import paths of the registered programs, accepted as their names."""
DEFAULT_WORKER_PROGRAMS = ("reconstruct", "concat", "empty")
"""What a worker runs unless ``--allow-program`` names others."""


# ------------------------------------------------------------------------------------------------
# joining children's messages by batch

@dataclass
class _Input:
    """One child's message for a batch (decoded payload or a lost notice)."""

    frames: tuple
    payload: Any = None
    lost: str | None = None
    lost_node: int | None = None
    nbytes: int = 0
    transport_ns: int = -1
    t_recv_ns: int = 0
    decode_ns: int = 0
    decode_cpu_ns: int = 0


@dataclass(frozen=True)
class JoinEvent:
    """What the joiner hands on: ``kind`` "ready" (every sender's input is in), "lost" (a
    sender's input was a lost notice) or "gap" (dropped: the buffer was full and some sender
    never delivered); ``inputs`` sender -> _Input of what arrived."""

    kind: str
    key: int
    frames: tuple
    inputs: dict
    reason: str = ""
    lost_node: int | None = None


class Joiner:
    """Join the messages of a node's senders by batch key (the batch's first frame).

    Inputs may arrive in any order. A batch is complete when every sender delivered it. An input
    for a batch already complete (or lost, or forgotten by `purge`) is a duplicate or stale and
    is dropped and counted. At most `capacity` batches wait; when one more arrives the oldest is
    dropped as a gap (reported with the senders that never delivered).

    Parameters
    ----------
    senders : tuple of sender ids (the join slots)
    capacity : int >= 1, batches held at most
    """

    def __init__(self, senders, capacity: int):
        if not senders:
            raise ValueError("a joiner needs at least one sender")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.senders = tuple(senders)
        self.capacity = int(capacity)
        self.pending: dict = {}
        self._done: set = set()
        self._done_order: deque = deque()
        self.floor: int | None = None
        self.duplicates = 0
        self.stale = 0
        self.gaps = 0
        self.mismatched = 0
        self.max_pending = 0

    def __len__(self):
        return len(self.pending)

    def _finish(self, key):
        self.pending.pop(key, None)
        self._done.add(key)
        self._done_order.append(key)
        while len(self._done_order) > 4 * self.capacity:
            old = self._done_order.popleft()
            self._done.discard(old)
            self.floor = old if self.floor is None else max(self.floor, old)

    def add(self, sender, key: int, item: _Input) -> list:
        """Add one sender's input for batch `key`; returns the JoinEvents it completes."""
        if sender not in self.senders:
            raise ValueError(f"{sender!r} is not a sender of this joiner ({self.senders})")
        slot = self.pending.get(key)
        if slot is None:
            if key in self._done:
                self.duplicates += 1
                return []
            if self.floor is not None and key <= self.floor:
                self.stale += 1
                return []
        elif sender in slot:
            self.duplicates += 1
            return []
        if item.lost is not None:
            got = dict(slot or {})
            got[sender] = item
            self._finish(key)
            return [JoinEvent("lost", key, item.frames, got, item.lost, item.lost_node)]
        if slot is None:
            slot = self.pending[key] = {}
        slot[sender] = item
        first = next(iter(slot.values()))
        if item.frames != first.frames:
            self.mismatched += 1
            self._finish(key)
            return [JoinEvent("lost", key, first.frames, slot,
                              f"children sent different frames for batch {key}: "
                              f"{list(first.frames)} and {list(item.frames)}")]
        events = []
        if len(slot) == len(self.senders):
            self._finish(key)
            events.append(JoinEvent("ready", key, item.frames, slot))
        while len(self.pending) > self.capacity:
            events.append(self._gap(min(self.pending)))
        self.max_pending = max(self.max_pending, len(self.pending))
        return events

    def _gap(self, key) -> JoinEvent:
        slot = self.pending[key]
        missing = [s for s in self.senders if s not in slot]
        self.gaps += 1
        self._finish(key)
        frames = next(iter(slot.values())).frames
        names = ", ".join("the source" if s == SOURCE else f"node {s}" for s in missing)
        return JoinEvent("gap", key, frames, slot, f"no input from {names}")

    def purge(self, upto: int) -> list:
        """Forget every batch with key <= `upto` (their frames are lost); later inputs for them
        are stale. Returns the keys dropped from the buffer."""
        dropped = sorted(k for k in self.pending if k <= upto)
        for k in dropped:
            self.pending.pop(k)
        self.floor = upto if self.floor is None else max(self.floor, upto)
        return dropped

    def drain(self) -> list:
        """Gap events for everything still waiting (end of a run)."""
        return [self._gap(k) for k in sorted(self.pending)]


# ------------------------------------------------------------------------------------------------
# the node process

def memory_kb() -> dict:
    """Memory of this process in KiB: peak RSS, and (Linux) current RSS, PSS and USS."""
    out = {"maxrss_kb": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)}
    try:
        with open("/proc/self/smaps_rollup") as fh:
            vals = {}
            for line in fh:
                parts = line.split()
                if len(parts) >= 2 and parts[0].endswith(":") and parts[1].isdigit():
                    vals[parts[0][:-1]] = int(parts[1])
        out["rss_kb"] = vals.get("Rss", 0)
        out["pss_kb"] = vals.get("Pss", 0)
        out["uss_kb"] = vals.get("Private_Clean", 0) + vals.get("Private_Dirty", 0)
    except OSError:
        pass
    return out


class _Heartbeat(threading.Thread):
    """The node's heartbeat: a thread with its own DEALER that says "alive" every interval and
    how far the node loop got (``seq`` = loop iterations), so that the coordinator tells a
    stopped or dead process (no heartbeat: `heartbeat_timeout_s`) from a long step (heartbeats,
    ``seq`` still: `step_timeout_s`), even on saturated cores where a step's wall time grows."""

    def __init__(self, node: NodeProcess):
        super().__init__(name=f"heartbeat-{node.node}", daemon=True)
        self.proc = node
        self.stop = threading.Event()
        self.sent = 0

    def run(self):
        p = self.proc
        sock = p.ctx.socket(zmq.DEALER)
        sock.linger = 0
        sock.setsockopt(zmq.ROUTING_ID, identity_of(p.node, heartbeat=True))
        sock.sndhwm = 16
        p._connect(sock, p.spec.control_endpoint)
        try:
            interval = p.config.heartbeat_interval_s
            while True:
                try:
                    send_parts(sock, wire.encode_control("heartbeat", p.node, seq=p.progress))
                    self.sent += 1
                except zmq.Again:
                    pass
                if self.stop.wait(interval):
                    return
        finally:
            sock.close(linger=0)


class _Stop(Exception):
    """Internal: leave the node loop with an exit status."""

    def __init__(self, code: int):
        self.code = code


class NodeProcess:
    """The loop of one tree node (see the module docstring). `run` returns the exit status.

    Parameters
    ----------
    spec : NodeSpec
    program : NodeProgram (built from a ProgramRef, usually in the fork server)
    alive_fd : int or None, read end of the parent-alive pipe (readable = parent gone)
    """

    def __init__(self, spec: NodeSpec, program: NodeProgram, alive_fd: int | None = None):
        self.spec = spec
        self.program = program
        self.alive_fd = alive_fd
        self.config = spec.config
        self.node = spec.node
        self.place = spec.place
        self.limits = limits_of(spec.config)
        self.senders = spec.place.senders
        self.joiner = Joiner(self.senders, spec.config.reorder_frames)
        self.records: list = []
        self.counters = {"batches": 0, "frames": 0, "lost_batches": 0, "bad_messages": 0,
                         "step_errors": 0, "send_blocked": 0, "send_dropped": 0,
                         "forwarded_lost": 0, "started": 0}
        self.bad_from: dict = {}
        self.program_stats: dict = {}
        self.started = False
        self.last_coordinator = time.monotonic()
        self.next_stats = 0.0
        self.progress = 0
        self.poll_ms = int(max(spec.config.heartbeat_interval_s, 0.5) * 1000)
        self.socks: list = []
        self.ctx = None
        self.ctrl = None
        self.auth = None
        self.heartbeat: _Heartbeat | None = None

    # -- sockets -----------------------------------------------------------------------------

    def _socket(self, kind, hwm=None):
        s = self.ctx.socket(kind)
        s.linger = self.config.linger_ms
        if hwm is not None:
            s.sndhwm = hwm
            s.rcvhwm = hwm
        self.socks.append(s)
        return s

    def _bind(self, sock, endpoint):
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            raise BindError(f"cannot bind {endpoint}: {zmq.strerror(exc.errno)}") \
                from None

    def _connect(self, sock, endpoint):
        """Connect `sock`, a CURVE client of the endpoint's host when the run has keys."""
        curve = self.spec.curve
        if curve is not None:
            server = curve["servers"].get(endpoint)
            if server is None:
                raise BindError(f"no public key for {endpoint} in the spec (spec.curve.servers)")
            self.spec.keys.client(sock, server)
        sock.connect(endpoint)

    def _open(self):
        c = self.config
        self.ctx = zmq.Context(io_threads=1)
        self.ctx.linger = c.linger_ms
        if self.spec.curve is not None:
            if self.spec.keys is None:
                raise BindError("the run has CURVE keys but this host has no key pair")
            from .keys import Authenticator

            # before any socket binds: without a ZAP handler a CURVE server admits any key
            self.auth = Authenticator(self.ctx, self.spec.curve["allowed"])
        self.ctrl = self._socket(zmq.DEALER)
        self.ctrl.setsockopt(zmq.ROUTING_ID, identity_of(self.node))
        self.ctrl.rcvhwm = 0
        self.ctrl.sndhwm = 10000
        self._connect(self.ctrl, self.spec.control_endpoint)
        self.din = self._socket(zmq.PULL, c.hwm)
        self.din.setsockopt(zmq.MAXMSGSIZE, c.max_message_bytes)
        self.dout = self._socket(zmq.PUSH, c.hwm)
        bound, connecting = (self.din, self.dout) if c.bind == "receiver" else \
            (self.dout, self.din)
        if self.spec.curve is not None:
            self.spec.keys.server(bound)
        self._bind(bound, self.place.binds)
        for ep in self.spec.connect_endpoints:
            self._connect(connecting, ep)
        self.poller = zmq.Poller()
        self.poller.register(self.ctrl, zmq.POLLIN)
        if self.alive_fd is not None:
            self.poller.register(self.alive_fd, zmq.POLLIN)

    def _close(self):
        if self.heartbeat is not None:
            self.heartbeat.stop.set()
            self.heartbeat.join(2.0)
        for s in self.socks:
            try:
                s.close(linger=self.config.linger_ms)
            except zmq.ZMQError:
                pass
        if self.auth is not None:
            self.auth.stop()
        if self.ctx is not None:
            self.ctx.term()

    # -- control -----------------------------------------------------------------------------

    def _control(self, kind, **fields):
        """Send a control message to the coordinator (dropped if its queue is full)."""
        if self.ctrl is None:  # failed before it could connect: the exit status says it
            return
        try:
            send_parts(self.ctrl, wire.encode_control(kind, self.node, **fields))
        except zmq.Again:
            logger.warning("node %d: control queue full, %s message dropped", self.node, kind)

    def _last_words(self, exc: BaseException, frames=()):
        limit = self.limits.max_text
        self._control("error", frames=tuple(frames), exc_type=type(exc).__name__,
                      reason=str(exc)[:limit] or type(exc).__name__,
                      traceback="".join(traceback.format_exception(exc))[-limit:])

    def _tick(self, now):
        """Progress, stats and coordinator watchdog."""
        self.progress += 1
        if self.records and now >= self.next_stats:
            self._send_stats(final=False)
        # before START the coordinator may be busy starting hundreds of other nodes (its spawn
        # requests wait on the fork server): allow it the time it gives them to become ready
        limit = self.config.coordinator_timeout_s + \
            (0.0 if self.started else self.config.ready_timeout_s)
        if now - self.last_coordinator > limit:
            self._handle_control()  # what waited while this node computed counts as heard
        if now - self.last_coordinator > limit:
            logger.error("node %d: no message from the coordinator for %.1f s, exiting",
                         self.node, now - self.last_coordinator)
            raise _Stop(EXIT_COORDINATOR_GONE)

    def _send_stats(self, final: bool):
        self.next_stats = time.monotonic() + self.config.stats_interval_s
        stats = dict(self.counters)
        if self.heartbeat is not None:
            stats["heartbeats"] = self.heartbeat.sent
        stats.update(duplicates=self.joiner.duplicates, stale=self.joiner.stale,
                     gaps=self.joiner.gaps, mismatched=self.joiner.mismatched,
                     max_pending=self.joiner.max_pending, pending=len(self.joiner),
                     attempt=self.spec.attempt, final=int(final))
        for sender, n in self.bad_from.items():
            stats["bad_from." + ("source" if sender == SOURCE else str(sender))] = n
        for k, v in self.program_stats.items():
            stats["program." + k] = v
        if final:
            ru = resource.getrusage(resource.RUSAGE_SELF)
            stats.update(cpu_user_s=float(ru.ru_utime), cpu_sys_s=float(ru.ru_stime))
            stats.update(memory_kb())
        table = None
        if self.records:
            rec = np.asarray(self.records, dtype=np.int64)
            table = {name: rec[:, i] for i, name in enumerate(RECORD_COLUMNS)}
            self.records = []
        # stats maps are bounded by the schema: keep the counters first
        while len(stats) > self.limits.max_stats:
            stats.popitem()
        self._control("stats", stats=stats, table=table)

    def _handle_control(self):
        while True:
            try:
                parts = recv_parts(self.ctrl)
            except zmq.Again:
                return
            try:
                msg = wire.decode(parts, self.limits)
            except wire.WireError as exc:
                self._bad(SOURCE, exc)
                continue
            if msg.node != SOURCE:
                self._bad(msg.node, f"control message ({msg.kind}) not from the coordinator")
                continue
            self.last_coordinator = time.monotonic()
            handler = self._control_handlers.get(msg.kind)
            if handler is None:
                self._bad(SOURCE, f"unexpected control message {msg.kind!r}")
            else:
                handler(msg)

    def _on_start(self, msg):
        self.started = True
        self.counters["started"] += 1

    def _on_stop(self, msg):
        raise _Stop(EXIT_STOPPED)

    def _on_lost(self, msg):
        # the coordinator gave up these frames (a node failed): forget them everywhere
        self.joiner.purge(max(msg.frames))

    def _on_heartbeat(self, msg):
        pass

    @property
    def _control_handlers(self):
        return {"start": self._on_start, "stop": self._on_stop, "lost": self._on_lost,
                "heartbeat": self._on_heartbeat}

    def _bad(self, sender, reason):
        self.counters["bad_messages"] += 1
        key = sender if sender is not None else "unknown"
        self.bad_from[key] = self.bad_from.get(key, 0) + 1
        n = self.counters["bad_messages"]
        if n <= 5 or n % 100 == 0:
            logger.warning("node %d: bad message #%d from %s: %s", self.node, n,
                           "unknown sender" if sender is None else
                           ("the coordinator" if sender == SOURCE else f"node {sender}"), reason)

    # -- data --------------------------------------------------------------------------------

    def _handle_data(self, budget=64):
        """Take what has arrived (at most `budget` messages, or half a heartbeat interval when
        steps are slow, so that heartbeats and control are never starved)."""
        until = time.monotonic() + self.config.heartbeat_interval_s / 2
        for _ in range(budget):
            if time.monotonic() > until:
                return
            try:
                parts = recv_parts(self.din)
            except zmq.Again:
                return
            t_recv = wire.clock_ns()
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            try:
                msg = wire.decode(parts, self.limits)
                item = self._input(msg, t_recv)
            except wire.WireError as exc:
                self._bad(getattr(exc, "node", None), exc)
                continue
            item.decode_ns = time.perf_counter_ns() - t0
            item.decode_cpu_ns = time.thread_time_ns() - c0
            for event in self.joiner.add(msg.node, msg.frames[0], item):
                self._process(event)

    def _input(self, msg, t_recv) -> _Input:
        """Check a data message against this node's senders and turn it into a join input."""
        sender = msg.node
        if sender not in self.senders:
            raise wire.RejectedMessage(f"node {self.node} has no child {sender}", sender,
                                       msg.kind)
        item = _Input(msg.frames, nbytes=msg.nbytes, transport_ns=t_recv - msg.t_send_ns,
                      t_recv_ns=t_recv)
        if msg.kind == "lost":
            item.lost = msg.fields.get("reason", "lost")
            item.lost_node = msg.fields.get("lost_node", sender)
            return item
        n = self.spec.n_cameras
        if sender == SOURCE:
            if msg.kind != "centroids":
                raise wire.RejectedMessage(f"the source sends centroids, not {msg.kind}",
                                           sender, msg.kind)
            item.payload = (wire.message_centroids(msg, n), None)
        else:
            if msg.kind != "node_output":
                raise wire.RejectedMessage(f"a child node sends node_output, not {msg.kind}",
                                           sender, msg.kind)
            item.payload = child_input(msg, n)
        return item

    def _sides(self, inputs) -> list:
        """The (Centroids, Hypotheses) of each child, in plan order."""
        sides = []
        source = inputs.get(SOURCE)
        for kind, ref in self.place.children:
            if kind == "camera":
                cent = source.payload[0]
                sides.append((cent.take(cent.cam == ref), Hypotheses.empty()))
            else:
                sides.append(inputs[ref].payload)
        if len(sides) == 1:
            sides.append(_empty_pair())
        return sides

    def _process(self, event: JoinEvent):
        if event.kind != "ready":
            reason = event.reason
            lost_node = event.lost_node if event.lost_node is not None else self.node
            if event.kind == "gap":
                reason = f"node {self.node}: {reason} (reorder buffer of " \
                         f"{self.joiner.capacity} batches full)"
            self.counters["lost_batches"] += 1
            self.counters["forwarded_lost"] += 1
            self._forward_lost(event.frames, reason, lost_node)
            self._record(event, 0, 0, 0, 0, 0, lost=1)
            return
        left, right = self._sides(event.inputs)
        t_start = wire.clock_ns()
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        cpu = [0, 0]  # compute, encode: CPU ns of this thread
        try:
            (cent, hyp), stats = self.program.step(self.state, left, right)
            _check_output(cent, hyp)
        except Exception as exc:  # the program's bug or bad input: last words, frames lost
            self.counters["step_errors"] += 1
            self.counters["lost_batches"] += 1
            logger.error("node %d: step failed on frames %s: %s: %s", self.node,
                         list(event.frames), type(exc).__name__, exc)
            self._last_words(exc, event.frames)
            self._forward_lost(event.frames, f"node {self.node}: {type(exc).__name__}: {exc}",
                               self.node)
            cpu[0] = time.thread_time_ns() - c0
            self._record(event, t_start, time.perf_counter_ns() - t0, 0, 0, 0, lost=1, cpu=cpu)
            if self.config.on_step_error == "fail":
                raise _Stop(EXIT_FAILED) from None
            return
        compute_ns = time.perf_counter_ns() - t0
        cpu[0] = time.thread_time_ns() - c0
        for k, v in (stats or {}).items():
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                self.program_stats[k] = self.program_stats.get(k, 0) + v
        t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
        parts = wire.encode_node_output(cent, hyp, event.frames, self.node)
        encode_ns = time.perf_counter_ns() - t1
        cpu[1] = time.thread_time_ns() - c1
        size = wire.parts_nbytes(parts)
        if size > self.config.max_message_bytes:  # the parent would drop it: say so instead
            self.counters["lost_batches"] += 1
            self._forward_lost(event.frames, f"node {self.node}: output of {size} bytes exceeds "
                               f"runtime.max_message_bytes ({self.config.max_message_bytes})",
                               self.node)
            self._record(event, t_start, compute_ns, encode_ns, 0, 0, lost=1, cpu=cpu)
            return
        sent, send_ns = self._send(parts, event.frames)
        self.counters["batches"] += 1
        self.counters["frames"] += len(event.frames)
        self._record(event, t_start, compute_ns, encode_ns, send_ns,
                     wire.parts_nbytes(parts) if sent else 0, lost=0 if sent else 1, cpu=cpu)

    def _record(self, event, t_start, compute_ns, encode_ns, send_ns, out_bytes, lost,
                cpu=(0, 0)):
        self.progress += 1
        ins = [event.inputs.get(s) for s in self.senders] + [None]
        got = [i for i in ins if i is not None]
        t_first = min(i.t_recv_ns for i in got) if got else 0
        t_ready = max(i.t_recv_ns for i in got) if got else 0
        decode_ns = sum(i.decode_ns for i in got)
        row = [event.key, len(event.frames), t_first, t_ready, t_start, compute_ns, encode_ns,
               send_ns, decode_ns, out_bytes]
        for i in ins[:2]:
            row += [i.nbytes, i.transport_ns] if i is not None else [-1, -1]
        row += [lost, cpu[0], cpu[1], sum(i.decode_cpu_ns for i in got)]
        self.records.append(row)

    def _forward_lost(self, frames, reason, lost_node):
        parts = wire.encode_control("lost", self.node, frames=frames,
                                    reason=str(reason)[:self.limits.max_text],
                                    lost_node=lost_node)
        self._send(parts, frames)

    def _send(self, parts, frames):
        """Push to the parent without blocking the loop: while the parent applies back-pressure
        the node keeps serving control and heartbeats. Returns (sent, ns spent)."""
        t0 = time.perf_counter_ns()
        try:
            send_parts(self.dout, parts, copy=False)
            return True, time.perf_counter_ns() - t0
        except zmq.Again:
            pass
        self.counters["send_blocked"] += 1
        deadline = time.monotonic() + self.config.send_timeout_s
        warned = False
        poller = zmq.Poller()
        poller.register(self.dout, zmq.POLLOUT)
        poller.register(self.ctrl, zmq.POLLIN)
        if self.alive_fd is not None:
            poller.register(self.alive_fd, zmq.POLLIN)
        while True:
            now = time.monotonic()
            if now > deadline:
                if self.config.policy == "latency":
                    self.counters["send_dropped"] += 1
                    return False, time.perf_counter_ns() - t0
                if not warned:
                    logger.warning("node %d: parent has not taken frames %s for %.1f s "
                                   "(back-pressure)", self.node, list(frames),
                                   self.config.send_timeout_s)
                warned = True
            events = dict(poller.poll(self.poll_ms))
            self._check_alive(events)
            if self.ctrl in events:
                self._handle_control()
            self._tick(time.monotonic())
            try:
                send_parts(self.dout, parts, copy=False)
                return True, time.perf_counter_ns() - t0
            except zmq.Again:
                pass

    def _check_alive(self, events):
        if self.alive_fd is not None and self.alive_fd in events:
            logger.error("node %d: the fork server is gone, exiting", self.node)
            raise _Stop(EXIT_PARENT_GONE)

    # -- main --------------------------------------------------------------------------------

    def run(self) -> int:
        """Run the node until STOP (0), a failure (1) or a lost coordinator (2, 3)."""
        try:
            return self._run()
        finally:
            self._close()

    def _run(self) -> int:
        wire.set_clock_offset(self.spec.clock_offset_ns)
        try:
            self._open()
        except (BindError, zmq.ZMQError) as exc:
            logger.error("node %d: %s", self.node, exc)
            self._last_words(exc)
            return EXIT_FAILED
        try:
            self.state = self.program.setup(self.spec)
        except Exception as exc:
            logger.error("node %d: setup failed: %s: %s", self.node, type(exc).__name__, exc)
            self._last_words(exc)
            return EXIT_FAILED
        self._control("ready", pid=os.getpid(), host=socket.gethostname())
        self.last_coordinator = time.monotonic()
        self.heartbeat = _Heartbeat(self)
        self.heartbeat.start()
        try:
            # before START only control is read: nothing is processed before every node is ready
            while not self.started:
                events = dict(self.poller.poll(self.poll_ms))
                self._check_alive(events)
                if self.ctrl in events:
                    self._handle_control()
                self._tick(time.monotonic())
            self.poller.register(self.din, zmq.POLLIN)
            while True:
                events = dict(self.poller.poll(self.poll_ms))
                self._check_alive(events)
                if self.ctrl in events:
                    self._handle_control()
                if self.din in events:
                    self._handle_data()
                self._tick(time.monotonic())
        except _Stop as stop:
            if stop.code in (EXIT_STOPPED, EXIT_FAILED):
                self._send_stats(final=True)
            return stop.code


def _check_output(cent, hyp):
    """What the wire refuses to carry, caught where it was made (names the node's program)."""
    if not isinstance(cent, Centroids) or not isinstance(hyp, Hypotheses):
        raise TypeError(f"a program step must return ((Centroids, Hypotheses), stats), got "
                        f"({type(cent).__name__}, {type(hyp).__name__})")
    for name, a in (("centroid uv", cent.uv), ("hypothesis X", hyp.X),
                    ("hypothesis rms_px", hyp.rms_px), ("ray uv", hyp.ray_uv)):
        if a.size and not np.isfinite(a).all():
            raise ValueError(f"program output holds non-finite {name}")


class BindError(Exception):
    """A node could not bind its endpoint (its last words name it)."""
