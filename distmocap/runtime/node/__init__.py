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

The modules: `spec` (`NodeSpec`, exit statuses, timing columns, routing ids, limits),
`programs` (`NodeProgram`, `ProgramRef`, the registry `PROGRAMS` and its test hook), `joiner`
(`Joiner`), `heartbeat` (the heartbeat thread), `process` (`NodeProcess`, the loop).
"""

from .heartbeat import memory_kb
from .joiner import JoinEvent, Joiner
from .process import BindError, NodeProcess
from .programs import (
    DEFAULT_WORKER_PROGRAMS,
    PROGRAM_ALIASES,
    PROGRAMS,
    TEST_PROGRAMS_ENV,
    ConcatProgram,
    EmptyProgram,
    NodeProgram,
    ProgramRef,
    ReconstructProgram,
    check_params,
)
from .spec import (
    EXIT_COORDINATOR_GONE,
    EXIT_FAILED,
    EXIT_PARENT_GONE,
    EXIT_STOPPED,
    HEARTBEAT_SUFFIX,
    RECORD_COLUMNS,
    NodeSpec,
    child_input,
    identity_of,
    limits_of,
    node_of_identity,
)

__all__ = [
    "EXIT_COORDINATOR_GONE", "EXIT_FAILED", "EXIT_PARENT_GONE", "EXIT_STOPPED", "RECORD_COLUMNS",
    "HEARTBEAT_SUFFIX", "child_input", "BindError", "ConcatProgram", "EmptyProgram", "JoinEvent",
    "Joiner", "NodeProcess", "NodeProgram", "NodeSpec", "DEFAULT_WORKER_PROGRAMS", "PROGRAMS",
    "PROGRAM_ALIASES", "TEST_PROGRAMS_ENV", "ProgramRef", "check_params", "ReconstructProgram",
    "identity_of", "limits_of", "memory_kb", "node_of_identity",
]
