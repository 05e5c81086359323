"""What the coordinator does when nodes start, end, fail or fall silent, and how it reports it.

`Supervisor` executes what the `Lifecycle` decides about nodes: it asks the hosts for spawns and
kills, reads their typed notices (`Spawned`, `Exited`, `Bye`), judges silent nodes with their
host (`Spawner.node_verdict`), and builds the failure reports: one `NodeFailure` per failed node
in the run's metrics, one logged line (one for many nodes judged hung at once, one for the
failures after the first), the frames in flight reported lost with the reason, every other node
told to forget them, and the error that ends the run (`fatal`, a `NodeFailed`) when no restart
is left. The coordinator's pump calls it; it holds no socket of its own.
"""

from __future__ import annotations

import logging
import time

from ..errors import NodeFailed
from . import wire
from .lifecycle import LIVE, NOT_STARTED, Exit, Phase, Ready
from .metrics import NodeFailure
from .spawner import Bye, Exited, Spawned, exit_text
from .topology import LOCAL, SOURCE

__all__ = ["Supervisor", "node_list"]

logger = logging.getLogger("distmocap.runtime.coordinator")


def node_list(ids, most: int = 8) -> str:
    """``"1, 2, 3"``, or the first `most` ids and ``"and N more"``."""
    ids = list(ids)
    more = f" and {len(ids) - most} more" if len(ids) > most else ""
    return ", ".join(map(str, ids[:most])) + more


class Supervisor:
    """The nodes' failures and restarts of one run (see the module docstring).

    Parameters
    ----------
    config : RuntimeConfig
    nodes : Lifecycle
    ledger : FrameLedger (which frames are in flight when a node fails)
    metrics : RunMetrics
    spawners : dict host name -> Spawner
    control : ControlChannel
    net : sockets.RunSockets (each node's spec)
    lose : callable(frames, reason), the coordinator reports frames lost

    Attributes
    ----------
    fatal : NodeFailed or None, the failure that ends the run (the first without a restart)
    later_failures : int, failures after `fatal` (nodes that exit because the run ends)
    """

    def __init__(self, config, nodes, ledger, metrics, spawners, control, net, lose):
        self.config = config
        self.nodes = nodes
        self.ledger = ledger
        self.metrics = metrics
        self.spawners = spawners
        self.control = control
        self.net = net
        self.lose = lose
        self.max_text = control.limits.max_text
        self.fatal: NodeFailed | None = None
        self.later_failures = 0
        self.purge_floor = -1  # every frame up to it was lost: restarted nodes forget them

    # -- requests to the hosts ---------------------------------------------------------------

    def spawn(self, state) -> None:
        self.nodes.spawn(state, time.monotonic())
        spawner = self.spawners[state.place.host]
        spawner.spawn(self.net.node_spec(state.place, state.attempt, spawner.clock_offset_ns))

    def kill(self, state) -> None:
        if self.nodes.kill(state, time.monotonic()) and state.pid:
            self.spawners[state.place.host].kill_node(state.pid)

    # -- failures ----------------------------------------------------------------------------

    def die(self, state, message: str) -> None:
        """A node that cannot take part: at start-up the start fails, later the run ends."""
        failure = NodeFailure(state.id, state.pid, state.place.level, message,
                              state.returncode, state.last_words, t_ns=wire.clock_ns(),
                              host=state.place.host)
        self.metrics.failures.append(failure)
        self.kill(state)
        if self.fatal is None:  # raised by the start-up wait at start-up, by run later
            self.fatal = NodeFailed(failure.describe())

    def host_lost(self, host: str, spawner) -> None:
        """A host whose nodes are all gone (its fork server died, a worker went silent): every
        node there is named like a dead node, the frames in flight are lost, the run ends."""
        text = spawner.death_text()
        lost = sorted(self.ledger.inflight)
        gone = [s for s in self.nodes if s.place.host == host and s.phase is not Phase.EXITED]
        for state in gone:
            self.nodes.gone(state)
            self.metrics.failures.append(NodeFailure(
                state.id, state.pid, state.place.level, f"is gone with its host: {text}",
                None, None, len(lost), t_ns=wire.clock_ns(), host=host))
        nodes = node_list(s.id for s in gone)
        logger.error("%s (nodes %s); %d frames in flight lost", text, nodes, len(lost))
        if lost:
            self.lose(lost, text)
            self.broadcast_lost(lost, text)
        self.fatal = NodeFailed(f"{text} (nodes {nodes}); {len(lost)} frames in flight lost"
                                if gone else text)

    def failed(self, state, what: str, returncode, quiet: bool = False) -> None:
        """A running node died or hung: name it, lose the frames in flight, restart or end.

        Logged one line each, except `quiet` ones (judged with others in one line by
        `fail_hung`) and failures after the one that ends the run (nodes that exit because it
        ends), which are counted and said in one line when the run ends."""
        p = state.place
        if not self.nodes.all_started:
            state.returncode = returncode
            self.die(state, what)
            return
        lost = sorted(self.ledger.inflight)
        failure = NodeFailure(p.id, state.pid, p.level, what, returncode, state.last_words,
                              len(lost), t_ns=wire.clock_ns(), host=p.host)
        self.metrics.failures.append(failure)
        text = failure.describe()
        later = self.fatal is not None  # the run is ending already
        if later:
            self.later_failures += 1
        if quiet or later:
            logger.debug("%s; %d frames in flight lost", text, len(lost))
        else:
            logger.error("%s; %d frames in flight lost", text, len(lost))
        if lost:
            self.lose(lost, text)
            self.broadcast_lost(lost, text, lost_node=p.id)
        if not self.nodes.failed(state, failure) and self.fatal is None:
            # the first failure ends the run (later ones are recorded)
            self.fatal = NodeFailed(f"{text}; {len(lost)} frames in flight lost"
                                    f"{self.nodes.restarts.describe()}")
        if state.phase is Phase.EXITED:
            self.after_death(state)
        else:
            self.kill(state)

    def fail_hung(self, hung) -> None:
        """Nodes judged hung in one look, ``[(state, why)]``: one line for all of them (with
        what to change when they were only slow), then each is failed like a dead node."""
        if len(hung) > 1:
            ids = [s.id for s, _ in hung]
            logger.error("%d nodes judged hung at once (nodes %s; node %d %s): every node "
                         "stopped or starved together points at the machine, not the nodes; "
                         "if they were only slow, raise runtime.heartbeat_timeout_s and "
                         "runtime.step_timeout_s", len(hung), node_list(ids), ids[0],
                         hung[0][1])
        for state, why in hung:
            self.failed(state, why, None, quiet=len(hung) > 1)

    def broadcast_lost(self, frames, reason: str, lost_node: int | None = None) -> None:
        """Every running node forgets these frames (and everything before them)."""
        fields = {} if lost_node is None else {"lost_node": lost_node}
        purge = wire.encode_control("lost", SOURCE, frames=frames,
                                    reason=reason[:self.max_text], **fields)
        self.control.broadcast(self.nodes.in_phase(*LIVE), purge, but=lost_node)
        self.purge_floor = max(self.purge_floor, max(frames))

    # -- what the nodes say about themselves (control messages) ------------------------------

    def bad_control(self, state, exc) -> None:
        """A control message of `state` that cannot be used (`ControlChannel.on_bad`)."""
        self.metrics.bad_messages += 1
        reason = getattr(exc, "reason", str(exc))
        if state.phase in NOT_STARTED:
            # before START: a node we cannot understand (another protocol version...) is
            # refused before any data flows
            self.die(state, f"refused before any data flowed: {reason}")
            return
        logger.warning("bad control message from node %d: %s", state.id, reason)

    def on_ready(self, state, msg) -> None:
        verdict = self.nodes.ready(state, msg.fields.get("pid"))
        if verdict is Ready.STOP_AGAIN:
            self.control.send_control(state.id, "stop", reason="end of run")
        elif verdict is Ready.UNEXPECTED:
            logger.warning("node %d: READY while %s", state.id, state.phase.value)
        else:
            self.metrics.nodes[state.id].ready_ns.append(wire.clock_ns())

    def on_heartbeat(self, state, msg) -> None:
        pass

    def on_error(self, state, msg) -> None:
        """A node's last words: recorded, its frames lost; before START the start fails."""
        f = msg.fields
        words = f"{f['exc_type']}: {f['reason']}"
        state.last_words = words
        self.metrics.errors.append({"node": state.id, "pid": state.pid,
                                    "exc_type": f["exc_type"], "reason": f["reason"],
                                    "frames": list(msg.frames),
                                    "traceback": f.get("traceback")})
        logger.error("node %d (pid %s): %s", state.id, state.pid, words)
        if msg.frames:
            self.lose(msg.frames, f"node {state.id}: {words}")
        if state.phase in NOT_STARTED:
            self.die(state, f"failed before it was ready: {words}")

    # -- restarts ----------------------------------------------------------------------------

    def after_death(self, state) -> None:
        if self.nodes.restart_due(state, self.fatal is not None):
            logger.info("restarting node %d (attempt %d)", state.id, state.attempt)
            self.spawn(state)

    def resume_restarted(self) -> bool:
        """START restarted nodes that are back; True while one is not back yet (no new frames
        are sent meanwhile)."""
        back, waiting = self.nodes.resume()
        for state in back:
            if self.purge_floor >= 0:  # forget what was lost before it came back
                self.control.send_control(state.id, "lost", frames=[self.purge_floor],
                                          reason="lost before the restart",
                                          lost_node=state.id)
            self.control.send_control(state.id, "start")
            self.nodes.started(state, time.monotonic())
        return waiting

    # -- what the hosts report ---------------------------------------------------------------

    def drain_notices(self, closing: bool) -> None:
        """The hosts' notices (spawned, exited, bye): one handler, while running and while
        closing."""
        notes = [(h, note) for h, spawner in self.spawners.items() for note in spawner.notices()]
        if not closing and any(isinstance(note, Exited) and note.returncode > 0
                               for _, note in notes):
            # the last words of a node that exited with an error may still be on their way:
            # wait for them once (not once per node: when the run ends, hundreds exit at once)
            self.control.drain_for(0.2)
        for host, note in notes:
            if isinstance(note, Spawned):
                state = self.nodes.get(note.node)
                if state is not None and self.nodes.forked(state, note.pid):
                    self.metrics.nodes[state.id].pids.append(note.pid)
            elif isinstance(note, Exited):
                self.on_exit(note)
            elif isinstance(note, Bye) and host == LOCAL:
                self.metrics.forkserver.update(self.spawners[host].bye)

    def on_exit(self, note: Exited) -> None:
        state = self.nodes.get(note.node)
        if state is None:
            return
        rc = note.returncode
        self.metrics.nodes[state.id].exit_codes.append(rc)
        verdict = self.nodes.exited(state, note.pid, rc)
        if verdict is Exit.STOPPED:
            if rc != 0:
                logger.warning("node %d (pid %s) %s after STOP", state.id, state.pid,
                               exit_text(rc))
        elif verdict is Exit.KILLED:
            self.after_death(state)
        elif verdict is Exit.NOT_STARTED:
            error = note.error if not note.pid else None
            self.die(state, f"could not be started: {error}" if error  # refused, never forked
                     else f"{exit_text(rc)} before it was ready")
        elif verdict is Exit.FAILED:
            self.failed(state, exit_text(rc), rc)

    # -- liveness ----------------------------------------------------------------------------

    def check_liveness(self, now: float) -> None:
        """Lost hosts, stalled frames, hung nodes, nodes that never came back or never
        exited: each failed with its reason."""
        c = self.config
        for host, spawner in self.spawners.items():
            if self.fatal is None and not spawner.alive():
                self.host_lost(host, spawner)
                if not self.nodes.all_started:
                    raise self.fatal
                return
        stalled, silent_s = self.ledger.stalled(now, c.stall_timeout_s)
        if stalled:
            reason = (f"no result for {silent_s:.0f} s while every node is alive (lost inside "
                      "the tree)")
            logger.error("%d frames in flight: %s", len(stalled), reason)
            self.lose(stalled, reason)
            self.broadcast_lost(stalled, reason)
        hung = []
        for state in self.nodes.in_phase(*LIVE):
            live = state.live
            if not live.overdue(now):
                why = live.verdict(now)
            else:  # silent too long: its host judges (the OS, or a worker that is heard)
                why = self.spawners[state.place.host].node_verdict(live, state.pid, now)
            if why is not None:
                hung.append((state, why))
        if hung:
            self.fail_hung(hung)
        never_ready, no_exit = self.nodes.overdue(now, c.ready_timeout_s)
        for state in never_ready:
            self.die(state, f"never became ready again within {c.ready_timeout_s:g} s after "
                     "its restart")
        for state in no_exit:  # its exit notice never came: give up on it
            self.nodes.gone(state)
            self.after_death(state)
