"""The node lifecycle: the phases of every node process and the restart policy, as pure classes.

::

    NEW ──spawn──> SPAWNING ──READY──> READY ──START──> RUNNING
                      │                  │                 │
                      └──────────────────┴─────────────────┴──> DYING (killed) ──exit──> EXITED
                      └──────────────────┴─────────────────┴──> STOPPING (STOP) ─exit──> EXITED
    EXITED ──restart──> SPAWNING

A node's phase changes only through `NodeState.to`, which refuses a transition not drawn above
(`InvalidTransition`: a bug in the coordinator, never an event from outside). `Lifecycle` takes
the events about nodes (spawned, ready, exited, failed, time passing) and says what they mean
(`Exit`, `Ready`, the nodes to restart, resume, stop or give up on); the coordinator acts on it
(sends, kills, logs). No I/O and no clock here: times come in with the events, so the lifecycle
is tested without processes (tests/test_lifecycle.py).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from .liveness import NodeLiveness
from .metrics import NodeFailure

__all__ = ["Exit", "InvalidTransition", "Lifecycle", "NodeState", "Phase", "Ready",
           "RestartPolicy"]


class Phase(enum.Enum):
    NEW = "new"  # placed, not yet asked for
    SPAWNING = "spawning"  # asked of its host, READY not yet heard
    READY = "ready"  # connected, waiting for START
    RUNNING = "running"  # STARTed: takes part in the stream
    DYING = "dying"  # failed or refused: killed, its exit notice awaited
    STOPPING = "stopping"  # STOP sent at the end of the run, its exit awaited
    EXITED = "exited"  # its process ended (or is given up on)


_LEGAL = {
    Phase.NEW: {Phase.SPAWNING, Phase.DYING, Phase.EXITED},
    Phase.SPAWNING: {Phase.READY, Phase.DYING, Phase.STOPPING, Phase.EXITED},
    Phase.READY: {Phase.RUNNING, Phase.DYING, Phase.STOPPING, Phase.EXITED},
    Phase.RUNNING: {Phase.DYING, Phase.STOPPING, Phase.EXITED},
    Phase.DYING: {Phase.EXITED},
    Phase.STOPPING: {Phase.DYING, Phase.EXITED},
    Phase.EXITED: {Phase.SPAWNING},
}

LIVE = (Phase.READY, Phase.RUNNING)
"""Phases of a node that hears heartbeats and loss notices and is judged for liveness."""

NOT_STARTED = (Phase.NEW, Phase.SPAWNING)
"""Phases before READY: a node that fails here is refused (the start fails)."""


class InvalidTransition(RuntimeError):
    """A phase change the lifecycle does not allow (a coordinator bug)."""


@dataclass
class NodeState:
    """The coordinator's view of one node process.

    Attributes
    ----------
    place : topology.NodePlace (id, level, host, children...)
    live : NodeLiveness, what was last heard of it
    phase : Phase (change it with `to`)
    pid : int or None, its process (None before its host reported the fork)
    attempt : int, 0 for the first process, +1 per restart
    last_words : str or None, its own error report, if it sent one
    returncode : int or None, exit status of its last process
    failure : NodeFailure or None, the failure being handled (until it is restarted)
    t_spawn, t_dying : float, monotonic seconds of the spawn request and of the kill
    """

    place: object
    live: NodeLiveness
    phase: Phase = Phase.NEW
    pid: int | None = None
    attempt: int = 0
    last_words: str | None = None
    returncode: int | None = None
    failure: NodeFailure | None = None
    t_spawn: float = 0.0
    t_dying: float = 0.0

    @property
    def id(self) -> int:
        return self.place.id

    def to(self, phase: Phase) -> None:
        if phase not in _LEGAL[self.phase]:
            raise InvalidTransition(f"node {self.place.id}: {self.phase.value} -> {phase.value}")
        self.phase = phase


class RestartPolicy:
    """At most `max_restarts` restarts per run (`reset` at each run's start)."""

    def __init__(self, max_restarts: int):
        self.max_restarts = int(max_restarts)
        self.used = 0

    def reset(self) -> None:
        self.used = 0

    def take(self) -> bool:
        """One restart if one is left (then True)."""
        if self.used < self.max_restarts:
            self.used += 1
            return True
        return False

    def describe(self) -> str:
        """What a run that ends for lack of restarts says about them ('' with none allowed)."""
        return f" (restarts used: {self.used} of {self.max_restarts})" if self.max_restarts \
            else ""


class Ready(enum.Enum):
    """What a READY means."""

    READY = "ready"  # the node is up: SPAWNING -> READY
    STOP_AGAIN = "stop again"  # STOP went out before it was connected: send it again
    UNEXPECTED = "unexpected"  # not awaited (logged)


class Exit(enum.Enum):
    """What an exit notice means (`Lifecycle.exited`)."""

    UNKNOWN = "unknown"  # not a node of this run
    EARLIER = "earlier"  # an earlier process of a restarted node
    STOPPED = "stopped"  # after STOP (a non-zero status is worth a warning)
    KILLED = "killed"  # the node was being killed: restart it if its failure allows
    NOT_STARTED = "not started"  # before READY: refused or crashed, the start fails
    FAILED = "failed"  # a live node died: a failure to handle


class Lifecycle:
    """The phases of every node of a run and the decisions that follow from events.

    Parameters
    ----------
    places : iterable of node places (topology.NodePlace)
    liveness : callable () -> NodeLiveness, a fresh liveness judge per node
    max_restarts : int, restarts per run (`RestartPolicy`)
    """

    def __init__(self, places, liveness, max_restarts: int):
        self.nodes: dict = {p.id: NodeState(p, liveness()) for p in places}
        self.restarts = RestartPolicy(max_restarts)
        self.all_started = False  # every node was STARTed once: the run has begun
        self.closing = False  # the run is being closed: nothing is restarted any more

    def __getitem__(self, node_id) -> NodeState:
        return self.nodes[node_id]

    def get(self, node_id) -> NodeState | None:
        return self.nodes.get(node_id)

    def __iter__(self):
        return iter(self.nodes.values())

    def in_phase(self, *phases) -> list:
        return [s for s in self.nodes.values() if s.phase in phases]

    # -- events -------------------------------------------------------------------------------

    def spawn(self, state: NodeState, now_s: float) -> None:
        """A spawn request goes out for `state` (its first process or a restart)."""
        state.to(Phase.SPAWNING)
        state.pid = None
        state.returncode = None
        state.last_words = None
        state.t_spawn = now_s
        state.live.reset(now_s)

    def ready(self, state: NodeState, pid) -> Ready:
        if state.phase is Phase.STOPPING:
            return Ready.STOP_AGAIN
        if state.phase is not Phase.SPAWNING:
            return Ready.UNEXPECTED
        if state.pid is None:
            state.pid = pid
        state.to(Phase.READY)
        return Ready.READY

    def forked(self, state: NodeState, pid: int) -> bool:
        """Its host forked it (pid known before its READY); False when no longer awaited."""
        if state.phase is not Phase.SPAWNING:
            return False
        state.pid = pid
        return True

    def started(self, state: NodeState, now_s: float) -> None:
        """START went out to a READY node."""
        state.to(Phase.RUNNING)
        state.live.reset(now_s)

    def exited(self, state: NodeState, pid, returncode: int) -> Exit:
        """Its host reports that process `pid` of this node ended with `returncode`."""
        if pid != state.pid and state.pid is not None:
            return Exit.EARLIER
        state.returncode = returncode
        phase = state.phase
        if phase is Phase.EXITED:  # given up on already (exit overdue, its host lost)
            if state.failure is not None and state.failure.returncode is None:
                state.failure.returncode = returncode
            return Exit.EARLIER
        state.to(Phase.EXITED)
        if self.closing or phase is Phase.STOPPING:
            if state.failure is not None and state.failure.returncode is None:
                state.failure.returncode = returncode
            return Exit.STOPPED if phase is Phase.STOPPING else Exit.KILLED
        if phase is Phase.DYING:
            if state.failure is not None:
                state.failure.returncode = returncode
            return Exit.KILLED
        if phase in NOT_STARTED:
            return Exit.NOT_STARTED
        return Exit.FAILED

    def kill(self, state: NodeState, now_s: float) -> bool:
        """The node is to be killed (refused, failed, hung, not stopping): DYING; False when it
        has exited already (nothing to kill)."""
        if state.phase is Phase.EXITED:
            return False
        if state.phase is not Phase.DYING:
            state.to(Phase.DYING)
        state.t_dying = now_s
        return True

    def gone(self, state: NodeState) -> None:
        """Its process is gone without an exit notice (its host lost, the notice overdue)."""
        if state.phase is not Phase.EXITED:
            state.to(Phase.EXITED)

    def failed(self, state: NodeState, failure: NodeFailure) -> bool:
        """A live node died or hung (`failure`): whether a restart is granted (the restart
        policy; `restart_due` still refuses it once the run is ending). The failure is kept on
        the node until it is restarted."""
        state.failure = failure
        failure.restarted = self.restarts.take()
        return failure.restarted

    def restart_due(self, state: NodeState, run_ending: bool) -> bool:
        """An exited node whose failure granted a restart: True (its next attempt is counted)
        unless the run is ending or closing."""
        if state.failure is None or not state.failure.restarted or run_ending or self.closing:
            return False
        state.attempt += 1
        state.failure = None
        return True

    # -- decisions ----------------------------------------------------------------------------

    def resume(self) -> tuple:
        """Restarted nodes that are READY again (to be STARTed), and whether one is not back yet
        (no new frames are sent meanwhile)."""
        back = [s for s in self.nodes.values() if s.phase is Phase.READY and s.attempt > 0]
        waiting = any(s.phase in (Phase.SPAWNING, Phase.DYING) for s in self.nodes.values())
        return back, waiting

    def overdue(self, now_s: float, ready_timeout_s: float, exit_timeout_s: float = 5.0) -> tuple:
        """Restarted nodes not READY within `ready_timeout_s` (to be refused), and killed nodes
        whose exit notice has not come within `exit_timeout_s` (to be given up on)."""
        never_ready, no_exit = [], []
        for s in self.nodes.values():
            if s.phase is Phase.SPAWNING and self.all_started and \
                    now_s - s.t_spawn > ready_timeout_s:
                never_ready.append(s)
            elif s.phase is Phase.DYING and now_s - s.t_dying > exit_timeout_s:
                no_exit.append(s)
        return never_ready, no_exit

    def stop(self) -> list:
        """The run ends: every node that is up or coming up is STOPPED (-> STOPPING)."""
        out = []
        for s in self.nodes.values():
            if s.phase in (Phase.READY, Phase.RUNNING, Phase.SPAWNING):
                s.to(Phase.STOPPING)
                out.append(s)
        return out

    def awaiting_exit(self) -> list:
        """Nodes told to stop or killed whose exit has not been reported."""
        return [s for s in self.nodes.values()
                if s.phase in (Phase.STOPPING, Phase.DYING) and s.pid]
