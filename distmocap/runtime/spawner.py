"""What the coordinator asks of every host that runs nodes, and what a host tells it.

A host is the local `forkserver.ForkServer` or a `remote.RemoteHost` (a `distmocap worker` on
another machine); both implement `Spawner`, so the coordinator never asks which one it holds.
A host reports what happened to its nodes as typed notices (`Spawned`, `Exited`, `Bye`): the
messages of the worker protocol (`wire.workers`), which a fork server writes on its pipe
(`forkserver.notices`) and a worker forwards as they are.
"""

from __future__ import annotations

import signal
from typing import Protocol, runtime_checkable

from .wire.workers import Bye, Exited, Spawned

__all__ = ["Bye", "Exited", "Notice", "Spawned", "Spawner", "exit_text"]

Notice = Spawned | Exited | Bye


def exit_text(returncode) -> str:
    """How a process ended, from its exit status (negative: killed by signal -status)."""
    if returncode is None:
        return "is gone"
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"was killed by {name}"
    return f"exited with status {returncode}"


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
