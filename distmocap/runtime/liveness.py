"""Is a node process hung, or only slow? A pure judge, fed what is heard and what the OS says.

A fixed heartbeat timeout cannot tell a hung node from one that is starved of CPU (other
programs on the cores, hundreds of nodes at a lower priority) or inside a long step: on a loaded
2-core machine a node at nice +10 can wait seconds for a core, and every node of a run judged
"hung" after 1 s ended the main job. So a node is judged on *progress*, not on punctuality:

- **heard**: any message of the node, a heartbeat of its heartbeat thread (which runs beside the
  compiled kernels: they release the GIL), or its loop's progress counter (``seq``);
- **the OS's view** (`ProcSample`, nodes on this host): the process state and the CPU time of
  all its threads (``/proc/PID/stat`` and ``/proc/PID/schedstat``, nanoseconds).

Verdicts (`NodeLiveness.verdict`):

- silent for ``heartbeat_timeout_s`` and *stopped* (state ``T``/``t``: SIGSTOP, a debugger):
  hung at once;
- silent for ``heartbeat_timeout_s`` and neither runnable nor gaining CPU time for that long
  (asleep and mute: a deadlock, a dead heartbeat thread): hung;
- silent but runnable or gaining CPU time: starved or busy, not hung, until it has been silent
  for ``step_timeout_s`` (a loop that holds the GIL forever);
- heard, but its loop's progress counter still for ``step_timeout_s``: stuck in one step;
- no OS view (a node on another host, a platform without /proc): silent for
  ``heartbeat_timeout_s`` times the load factor is hung (the remote host itself is judged by the
  coordinator's host liveness).

No clock, socket or process is touched here: the coordinator passes ``now`` and the samples, and
the tests drive the judge with made-up events.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["NodeLiveness", "ProcSample", "read_proc_sample"]

STOPPED_STATES = frozenset("Tt")
"""/proc states of a stopped process (SIGSTOP, job control, a tracer)."""
GONE_STATES = frozenset("ZXx")
"""/proc states of a process that has ended (its exit notice is on its way)."""


@dataclass(frozen=True)
class ProcSample:
    """The OS's view of one process.

    Attributes
    ----------
    state : str, the one-letter state of /proc/PID/stat (R running or runnable, S sleeping,
        D in uninterruptible I/O, T stopped, Z zombie, ...)
    cpu_ns : int, time on a CPU of all its threads, nanoseconds
    """

    state: str
    cpu_ns: int

    @property
    def stopped(self) -> bool:
        return self.state in STOPPED_STATES

    @property
    def runnable(self) -> bool:
        return self.state == "R"

    @property
    def gone(self) -> bool:
        return self.state in GONE_STATES


def read_proc_sample(pid: int) -> ProcSample | None:
    """The state and CPU time of process `pid` from /proc, or None where that cannot be read
    (no /proc, the process is gone).

    /proc/PID/stat shows the state of the main thread only: a node whose main thread waits in
    poll while its heartbeat thread waits for a core reads "S". So every thread is read
    (/proc/PID/task/TID): the process is runnable when any thread is, stopped when its main
    thread is, and its CPU time is the sum over its threads."""
    base = f"/proc/{pid}"
    try:
        tids = os.listdir(f"{base}/task")
        main_state = _stat_state(f"{base}/stat")
    except (OSError, ValueError, IndexError):
        return None
    runnable = False
    cpu_ns = 0
    for tid in tids:
        try:
            runnable = runnable or _stat_state(f"{base}/task/{tid}/stat") == "R"
            with open(f"{base}/task/{tid}/schedstat", "rb") as fh:
                cpu_ns += int(fh.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
    return ProcSample("R" if runnable and main_state not in STOPPED_STATES else main_state,
                      cpu_ns)


def _stat_state(path: str) -> str:
    with open(path, "rb") as fh:
        stat = fh.read()
    # the command name (field 2) may hold spaces and parentheses: the state follows the last ')'
    i = stat.rindex(b")") + 2
    return stat[i:i + 1].decode("ascii")


class NodeLiveness:
    """The liveness of one node process (see the module docstring).

    Parameters
    ----------
    heartbeat_timeout_s : float, silence after which a node that neither runs nor gains CPU
        time is hung
    step_timeout_s : float, how long a node may be silent while it runs, or heard while its
        loop does not move, before it is hung (stuck)
    now : float, the time the node started (or restarted), seconds
    """

    def __init__(self, heartbeat_timeout_s: float, step_timeout_s: float, now: float):
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.step_timeout_s = max(float(step_timeout_s), self.heartbeat_timeout_s)
        self.reset(now)

    def reset(self, now: float) -> None:
        """Start afresh (the node was (re)started or became ready at `now`)."""
        self.last_seen = now
        self.last_progress = now
        self.progress = None
        self._cpu_ns = None  # CPU time at the last sample of this silence (None: none yet)
        self._cpu_seen = now  # the last time the OS showed it running or gaining CPU time

    # -- events ------------------------------------------------------------------------------

    def heard(self, now: float, seq: int | None = None, loop: bool = False) -> None:
        """A message of the node arrived: a heartbeat with its loop counter `seq`, or a message
        of the loop itself (`loop`: the loop moved)."""
        self.last_seen = now
        self._cpu_ns = None  # a later silence is judged on samples of its own
        if loop:
            self.last_progress = now
        elif seq is not None and seq != self.progress:
            self.progress = seq
            self.last_progress = now

    def sampled(self, now: float, sample: ProcSample | None) -> None:
        """What the OS says of the process at `now` (None: no view)."""
        if sample is None:
            return
        # the first sample of a silence is the baseline (the benefit of the doubt: one look
        # cannot tell "asleep for good" from "between two wake-ups")
        if self._cpu_ns is None or sample.runnable or sample.cpu_ns > self._cpu_ns:
            self._cpu_seen = now
        self._cpu_ns = sample.cpu_ns

    # -- judgement ---------------------------------------------------------------------------

    def overdue(self, now: float) -> bool:
        """Silent for longer than the heartbeat timeout (worth asking the OS about)."""
        return now - self.last_seen > self.heartbeat_timeout_s

    def verdict(self, now: float, sample: ProcSample | None = None,
                load: float = 1.0) -> str | None:
        """Why the node is hung (a phrase after the node's name), or None while it is not.

        Parameters
        ----------
        now : float, seconds
        sample : ProcSample or None, the OS's view now (None: no view of this process)
        load : float >= 1, how many times oversubscribed the cores are (runnable processes per
            core); stretches the timeout of a node the OS cannot be asked about
        """
        silent = now - self.last_seen
        if silent <= self.heartbeat_timeout_s:
            if now - self.last_progress > self.step_timeout_s:
                return (f"is stuck: its loop has not moved for {now - self.last_progress:.1f} s "
                        "(killed)")
            return None
        if sample is None:
            if silent > self.heartbeat_timeout_s * max(1.0, load):
                return f"is hung: no heartbeat for {silent:.1f} s (killed)"
            return None
        if sample.gone:
            return None  # its exit status is on its way
        self.sampled(now, sample)
        if sample.stopped:
            return (f"is hung: stopped (state {sample.state}), no heartbeat for {silent:.1f} s "
                    "(killed)")
        if now - self._cpu_seen > self.heartbeat_timeout_s:
            return (f"is hung: no heartbeat and no CPU time for "
                    f"{min(silent, now - self._cpu_seen):.1f} s (killed)")
        if silent > self.step_timeout_s:
            return (f"is hung: runs but sent no heartbeat for {silent:.1f} s (its loop holds "
                    "the interpreter; killed)")
        return None


def load_factor() -> float:
    """Runnable processes per core over the last minute (>= 1): how much longer than on a quiet
    machine a process may wait for a core."""
    from .config import usable_cores

    try:
        return max(1.0, os.getloadavg()[0] / usable_cores())
    except OSError:
        return 1.0
