"""What the coordinator asks of every host that runs nodes, and what a host tells it.

A host is the local `forkserver.ForkServer` or a `worker.RemoteHost` (a `distmocap worker` on
another machine); both implement `Spawner`, so the coordinator never asks which one it holds.
A host reports what happened to its nodes as typed notices (`Spawned`, `Exited`, `Bye`), read
from the JSON lines of the fork server's pipe or the ``notice`` messages of a worker by
`notice_of`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

__all__ = ["Bye", "Exited", "Notice", "Spawned", "Spawner", "notice_of"]


@dataclass(frozen=True)
class Spawned:
    """A node process was forked (its pid is known before its READY)."""

    node: int
    pid: int
    attempt: int = 0


@dataclass(frozen=True)
class Exited:
    """A node process ended: `returncode` negative when killed by signal -returncode; `pid` 0
    with `error` when the host refused to start it (nothing was forked)."""

    node: int
    pid: int
    returncode: int
    error: str | None = None


@dataclass(frozen=True)
class Bye:
    """The host's fork server ended: its resource use (cpu_user_s, cpu_sys_s, maxrss_kb...)."""

    fields: dict = field(default_factory=dict)


Notice = Spawned | Exited | Bye


def notice_of(note: dict) -> Notice | None:
    """The typed notice of a fork server's JSON notice (None for one the coordinator does not
    use: ``warming`` and the answers to commands).

    ``{"spawned": node, "pid": pid, "attempt": n}``, ``{"exit": node, "pid": pid,
    "returncode": rc[, "error": text]}``, ``{"bye": pid, ...resource use}``.
    """
    if "spawned" in note:
        return Spawned(note["spawned"], note["pid"], note.get("attempt", 0))
    if "exit" in note:
        return Exited(note["exit"], note["pid"], note["returncode"], note.get("error"))
    if "bye" in note:
        return Bye(dict(note))
    return None


@runtime_checkable
class Spawner(Protocol):
    """A host of node processes, as the coordinator uses it.

    Attributes
    ----------
    name : str, "local" or the worker's name
    pid : int or None, its fork server's (or worker's) process id
    hello, bye : dict, what it said at start (versions, warm-up times) and at its end
    clock_offset_ns : int, its monotonic clock minus the coordinator's (0 for "local")
    pollable : what a zmq.Poller watches for its notices (a file descriptor or a socket)
    """

    name: str
    pid: int | None
    hello: dict
    bye: dict
    clock_offset_ns: int

    @property
    def pollable(self): ...

    def spawn(self, spec) -> None:
        """Ask for one node process (`node.NodeSpec`); its pid comes as `Spawned`."""

    def kill_node(self, pid: int) -> None:
        """SIGKILL one of its nodes (its `Exited` follows)."""

    def beat(self) -> None:
        """The coordinator lives (a worker ends a run whose coordinator falls silent)."""

    def notices(self) -> list:
        """The typed notices received so far, oldest first (clears them)."""

    def alive(self) -> bool:
        """False once its nodes are all gone (its fork server died, the worker is cut off)."""

    def death_text(self) -> str:
        """Why its nodes are gone (when not `alive`), one line."""

    def node_verdict(self, live, pid: int | None, now: float) -> str | None:
        """Judge one of its nodes that has been silent too long (``live.overdue(now)``): why it
        is hung, or None when it is not judged hung now (it is gone and its exit notice is on
        its way; or, on a remote host, the host itself has gone quiet and is judged instead)."""

    def close(self, timeout_s: float = 5.0) -> None:
        """End its part of the run: it kills what is left of its nodes."""
