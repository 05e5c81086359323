"""The fork server's pipe protocol: typed commands and notices, one JSON line each.

The command pipe is the server's stdin, the notices come on its stdout; every line is a JSON
map ``{"v": 1, "kind": ..., ...fields}`` of the schema `FORKSERVER_SCHEMA`:

========================  =====================================================================
``setup`` (`SetupFiles`)  coordinator -> server: the run's rig (npz path), plan (JSON path),
                          program (`ProgramRef.to_dict`) and this host's key file
``spawn`` (`Spawn`)       coordinator -> server: fork one node (`NodeSpec.to_dict`)
``warming``               server: it loads or compiles the kernels (`cold`: no cache yet)
``hello`` (`ServerHello`) server: it is up (pid, preload and warm-up seconds, node protocol)
``setup_answer``          server: the setup worked (`ok`) or why not (`error`)
``spawned``, ``exited``   server: a node was forked / ended (`wire.workers.Spawned`, `Exited`)
``command_error``         server: a command it could not read
``bye``                   server: it ended, with its resource use (`wire.workers.Bye`)
========================  =====================================================================

`Spawned`, `Exited` and `Bye` are the classes of the worker protocol: a worker forwards its fork
server's notices to its coordinator as they are.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import ClassVar

from ..wire.messages import Schema, SchemaError, TypedMessage, optional, required
from ..wire.workers import Bye, Exited, Spawn, Spawned

__all__ = ["FORKSERVER_SCHEMA", "Bye", "CommandError", "Exited", "ServerHello", "SetupAnswer",
           "SetupFiles", "Spawn", "Spawned", "Warming", "bye_record", "line_of",
           "message_of_line"]

FORKSERVER_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class SetupFiles(TypedMessage):
    """The run, from files: a rig saved by `rig_to_npz`, a plan JSON (either may be None), the
    program reference, this host's CURVE key file (None without keys)."""

    kind: ClassVar[str] = "setup"
    program: dict = required(dict)
    rig: str | None = optional(str)
    plan: str | None = optional(str)
    secret_key: str | None = optional(str)


@dataclass(frozen=True)
class Warming(TypedMessage):
    """The server loads (or, `cold`, compiles) the reconstruction kernels."""

    kind: ClassVar[str] = "warming"
    pid: int = required(int)
    cold: bool | None = optional(bool)


@dataclass(frozen=True)
class ServerHello(TypedMessage):
    """The server is up: its pid, the seconds its imports and kernel warm-up took, the node
    protocol it speaks."""

    kind: ClassVar[str] = "hello"
    pid: int = required(int)
    preload_s: float = required(float)
    warm_s: float = required(float)
    protocol: str = required(str)

    def record(self) -> dict:
        """The run metrics' record of it (``metrics.forkserver``)."""
        return {"hello": self.pid, "preload_s": self.preload_s, "warm_s": self.warm_s,
                "protocol": self.protocol}


@dataclass(frozen=True)
class SetupAnswer(TypedMessage):
    """The answer to `SetupFiles`."""

    kind: ClassVar[str] = "setup_answer"
    ok: bool = required(bool)
    error: str | None = optional(str)


@dataclass(frozen=True)
class CommandError(TypedMessage):
    """A command line the server could not read."""

    kind: ClassVar[str] = "command_error"
    error: str = required(str)


FORKSERVER_SCHEMA = Schema("fork server", FORKSERVER_SCHEMA_VERSION, (
    SetupFiles, Spawn, Warming, ServerHello, SetupAnswer, Spawned, Exited, CommandError, Bye))


def line_of(msg: TypedMessage) -> bytes:
    """The JSON line of a command or notice (ValueError if a field breaks the schema)."""
    return (json.dumps(FORKSERVER_SCHEMA.header(msg)) + "\n").encode()


def message_of_line(line: bytes) -> TypedMessage:
    """The typed command or notice of one line; ValueError (one line) if it is none."""
    try:
        header = json.loads(line)
    except ValueError as exc:
        raise SchemaError(f"not a JSON line ({exc})") from None
    FORKSERVER_SCHEMA.check_version(header)
    return FORKSERVER_SCHEMA.parse(header)


def bye_record(bye: Bye) -> dict:
    """The run metrics' record of a fork server's `Bye` (``metrics.forkserver``)."""
    return {"bye": bye.pid, **bye.usage()}
