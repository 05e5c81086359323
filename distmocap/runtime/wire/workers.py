"""The coordinator <-> worker protocol: typed messages, one versioned schema, each field checked.

Between a coordinator and a `distmocap worker` (a host that runs a share of the tree's nodes):
``[PROTOCOL, b"W", header, *blobs]``, the header a msgpack map ``{"v", "kind", ...fields}``
keyed by ``kind`` like the node messages. Every kind is a frozen dataclass below (`Hello`,
`Welcome`, ...): ``msg.to_wire()`` encodes it (ValueError when a field breaks the schema: the
sender's bug), `decode_worker` validates what arrived and returns the typed message, or raises
`RejectedMessage`, one line naming the peer, the kind and the field. Nested maps (a node spec, a
program reference) are bounded by the header size limit and checked by their own parsers
(`NodeSpec.from_dict`, `ProgramRef.from_dict`); blobs (the rig, the plan) by
`Limits.max_array_bytes` each. docs/wire.md lists the kinds.

`Spawned`, `Exited` and `Bye` are also the notices of a fork server (its JSON lines,
`runtime.forkserver.notices`) and the typed notices every host reports to the coordinator
(`runtime.spawner`): a worker forwards its fork server's notices as they are.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import ClassVar

import msgpack

from . import protocol
from .codec import _as_view, _protocol_error, _unpack
from .messages import Schema, SchemaError, TypedMessage, optional, required
from .protocol import DEFAULT_LIMITS, Limits, RejectedMessage
from .schema import _Bad

__all__ = ["MAX_TIMEOUT_S", "WORKER_KINDS", "WORKER_SCHEMA", "WORKER_SCHEMA_VERSION",
           "WORKER_TAG", "Beat", "Busy", "Bye", "Clock", "Close", "Exited", "Hello", "Kill",
           "Ready", "Refused", "RejectedWorkerMessage", "ServerDied", "Setup", "Spawn",
           "Spawned", "Welcome", "WorkerMessage", "decode_worker"]

log = logging.getLogger("distmocap.runtime.wire")

WORKER_TAG = b"W"
WORKER_SCHEMA_VERSION = 3
"""Version of the worker messages (``v`` of their header), apart from the node messages' own:
2 named programs by registry name and bounded every field; 3 keys the header by ``kind`` (like
the node messages) and reports nodes as ``spawned``/``exited``/``server_died`` messages. A
message of another version is refused naming both."""
MAX_TIMEOUT_S = 3600.0
"""Longest heartbeat interval or coordinator timeout a worker accepts, seconds."""
_SECONDS = (float, 0.0, MAX_TIMEOUT_S)  # > 0 and <= MAX_TIMEOUT_S
_PID = (int, 1, 2 ** 31 - 1)
_PID_OR_NONE = (int, 0, 2 ** 31 - 1)  # 0: nothing was forked
_NODE = (int, -1, 2 ** 31 - 1)  # -1: a spec that named no node
_STATUS = (int, -2 ** 31, 2 ** 31 - 1)
_NAME = (str, 64)


class WorkerMessage(TypedMessage):
    """Base of the worker messages."""

    def to_wire(self) -> list:
        """``[PROTOCOL, WORKER_TAG, header, *blobs]``; ValueError if the schema forbids it."""
        header = WORKER_SCHEMA.header(self)
        return [protocol.PROTOCOL, WORKER_TAG, msgpack.packb(header, use_bin_type=True),
                *self.blobs()]


# -- coordinator -> worker ----------------------------------------------------------------------

@dataclass(frozen=True)
class Hello(WorkerMessage):
    """A coordinator asks for a run (`run`: its id, letters, digits, ``_.-``)."""

    kind: ClassVar[str] = "hello"
    run: str = required(_NAME)


@dataclass(frozen=True)
class Setup(WorkerMessage):
    """The run: its program (`ProgramRef.to_dict`), timings, and the rig (npz) and plan (JSON)
    as blobs (empty when the run has none)."""

    kind: ClassVar[str] = "setup"
    program: dict = required(dict)
    preload_kernels: bool = required(bool)
    heartbeat_interval_s: float = required(_SECONDS)
    coordinator_timeout_s: float = required(_SECONDS)
    rig: bytes = required(bytes, blob=True)
    plan: bytes = required(bytes, blob=True)


@dataclass(frozen=True)
class Spawn(WorkerMessage):
    """Fork one node (`spec`: `NodeSpec.to_dict`)."""

    kind: ClassVar[str] = "spawn"
    spec: dict = required(dict)


@dataclass(frozen=True)
class Kill(WorkerMessage):
    """SIGKILL one of the run's nodes."""

    kind: ClassVar[str] = "kill"
    pid: int = required(_PID)


@dataclass(frozen=True)
class Close(WorkerMessage):
    """End the run: the worker kills what is left and answers `Bye`."""

    kind: ClassVar[str] = "close"
    reason: str | None = optional(str)


# -- worker -> coordinator ----------------------------------------------------------------------

@dataclass(frozen=True)
class Welcome(WorkerMessage):
    """The answer to `Hello`: the worker's pid, host name, cores and node protocol."""

    kind: ClassVar[str] = "welcome"
    pid: int = required(_PID)
    host: str = required(str)
    cpus: int = required((int, 1, 2 ** 20))
    protocol: str = required(_NAME)


@dataclass(frozen=True)
class Busy(WorkerMessage):
    """The answer to `Hello` while another coordinator's run lasts."""

    kind: ClassVar[str] = "busy"
    reason: str = required(str)


@dataclass(frozen=True)
class Refused(WorkerMessage):
    """A message was refused; from the run's own coordinator that ends the run."""

    kind: ClassVar[str] = "refused"
    reason: str = required(str)


@dataclass(frozen=True)
class Ready(WorkerMessage):
    """The answer to `Setup`: its fork server is up (`ok`) or why not (`error`)."""

    kind: ClassVar[str] = "ready"
    ok: bool = required(bool)
    error: str | None = optional(str)
    preload_s: float | None = optional(float)
    warm_s: float | None = optional(float)


@dataclass(frozen=True)
class Spawned(WorkerMessage):
    """A node process was forked (its pid is known before its READY)."""

    kind: ClassVar[str] = "spawned"
    node: int = required(_NODE)
    pid: int = required(_PID)
    attempt: int = optional((int, 0, 2 ** 31 - 1), 0)


@dataclass(frozen=True)
class Exited(WorkerMessage):
    """A node process ended: `returncode` negative when killed by signal -returncode; `pid` 0
    with `error` when the host refused to start it (nothing was forked)."""

    kind: ClassVar[str] = "exited"
    node: int = required(_NODE)
    pid: int = required(_PID_OR_NONE)
    returncode: int = required(_STATUS)
    error: str | None = optional(str)


@dataclass(frozen=True)
class ServerDied(WorkerMessage):
    """The worker's fork server died: every node of the run there is gone."""

    kind: ClassVar[str] = "server_died"
    error: str = required(str)
    returncode: int | None = optional(_STATUS)


@dataclass(frozen=True)
class Bye(WorkerMessage):
    """A fork server (or a worker's run) ended: its pid and resource use."""

    kind: ClassVar[str] = "bye"
    pid: int | None = optional(_PID)
    cpu_user_s: float | None = optional(float)
    cpu_sys_s: float | None = optional(float)
    maxrss_kb: int | None = optional(int)

    def usage(self) -> dict:
        """The resource use that was reported (cpu_user_s, cpu_sys_s, maxrss_kb)."""
        return {k: v for k, v in self.fields().items() if k != "pid"}


# -- both ways ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Clock(WorkerMessage):
    """Clock offset sample: the coordinator's `t0_ns`, echoed with the worker's `t_host_ns`."""

    kind: ClassVar[str] = "clock"
    t0_ns: int = required(int)
    t_host_ns: int | None = optional(int)


@dataclass(frozen=True)
class Beat(WorkerMessage):
    """The sender lives."""

    kind: ClassVar[str] = "beat"


WORKER_SCHEMA = Schema("worker", WORKER_SCHEMA_VERSION, (
    Hello, Welcome, Busy, Refused, Clock, Setup, Ready, Spawn, Spawned, Exited, ServerDied, Kill,
    Beat, Close, Bye))
WORKER_KINDS = WORKER_SCHEMA.kinds


class RejectedWorkerMessage(RejectedMessage):
    """A worker message `decode_worker` refused: one line naming the peer (when the caller
    told it) and the kind (when the header told it)."""

    def __init__(self, reason: str, peer: str | None = None, kind: str | None = None):
        super().__init__(reason, None, kind)
        self.peer = peer
        who = "worker message" + (f" from {peer}" if peer else "") + \
            (f" ({kind})" if kind else "")
        self.args = (f"{who} rejected: {reason}",)


def decode_worker(parts, limits: Limits = DEFAULT_LIMITS, peer: str | None = None):
    """The typed message of `parts` (one of the classes above), validated; raises
    `RejectedWorkerMessage` (one line naming `peer`, the kind and the field) on any input."""
    kind = None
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
        WORKER_SCHEMA.check_version(header)
        kind = WORKER_SCHEMA.kind_of(header)
        return WORKER_SCHEMA.parse(header, tuple(bytes(v) for v in views[3:]), limits.max_text)
    except (_Bad, SchemaError) as e:
        raise RejectedWorkerMessage(str(e), peer, kind) from None
    except Exception as e:  # never let a malformed message crash a worker
        log.exception("decoder fault on a worker message")
        raise RejectedWorkerMessage(f"decoder fault ({type(e).__name__})", peer, kind) from e
