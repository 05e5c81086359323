"""The coordinator: starts the process tree, streams frames through it, and never hangs.

::

    with Coordinator(rig, plan, "concat", RuntimeConfig()) as coord:
        for result in coord.run(frames):       # FrameOutcome per frame, in frame order
            ...
    print(coord.metrics.summary_table())

Start (`start`, done by ``with``): bind the coordinator's own sockets first (`sockets`), start
the hosts (`hosts`: the local fork server, the workers) with the rig, plan and program, fork
one process per node, wait until every node reported READY (a node that speaks another protocol
version is refused here, before any data flows), then send START to all.

Run (`run`): the `FrameLedger` takes each source frame (credit window, batches), the batch is
split by leaf and pushed; root results come back on the sink and leave the ledger as one
`FrameOutcome` per frame, in frame order: ``ok``, or ``lost`` with the reason (dropped, a node's
step raised, a node died...), never silently missing.

Failures: a node's death is noticed at once (its host's exit notice), a hung node after
``heartbeat_timeout_s`` without a heartbeat (it is then killed). The node is named, the frames
in flight are reported lost, every other node forgets them, and the node is restarted (the
`Lifecycle`'s restart policy: up to ``max_restarts`` per run) or the run ends with `NodeFailed`.
A worker that goes silent is a lost host: its nodes are named like dead ones and the run ends.

End (`close`, done by ``with`` on a normal end, an exception, Ctrl-C): STOP to every node, wait
``stop_timeout_s``, kill what is left, close the hosts (each kills anything it still has);
every socket closes with a bounded linger. Nothing is left running. docs/runtime.md has the
details, docs/architecture.md the path of a frame.
"""

from __future__ import annotations

import logging
import resource
import time

import numpy as np
import zmq

from .. import interrupt
from ..errors import NodeFailed
from ..reconstruct.frame import Centroids
from ..reconstruct.stream import FrameOutcome
from . import wire
from .forkserver import ForkServer, exit_text
from .ledger import FrameDone, FrameLedger
from .lifecycle import LIVE, NOT_STARTED, Exit, Lifecycle, Phase, Ready
from .liveness import NodeLiveness
from .metrics import NodeFailure, RunMetrics
from .node import ProgramRef, identity_of, limits_of, node_of_identity
from .hosts import close_hosts, start_hosts
from .sockets import RunSockets
from .spawner import Bye, Exited, Spawned
from .topology import LOCAL, SCALED_TIMINGS, SOURCE, RuntimeConfig, Topology, scaled_for
from .zmqio import recv_parts, send_parts

__all__ = ["Coordinator", "FrameOutcome"]

PUMP_INTERVAL_S = 0.02
"""Longest time the coordinator's own work (reading and encoding frames) keeps its sockets
unserved."""

logger = logging.getLogger(__name__)


class Coordinator:
    """Run a plan's tree as processes (see the module docstring).

    The decisions are made by two pure state machines that this class feeds with what its
    sockets and hosts report: the `FrameLedger` (credit, batching, in flight, order, losses) and
    the `Lifecycle` (node phases, restarts). What is left here is I/O: sockets, spawn and kill
    requests, logging and metrics.

    Parameters
    ----------
    rig : Rig (checked against the plan; every node gets it)
    plan : Plan
    program : ProgramRef, a program name or (name, params): what every node computes
        (`node.PROGRAMS`)
    config : RuntimeConfig or None for the defaults
    hosts : dict node id -> host, or None (every node local)
    """

    def __init__(self, rig, plan, program, config: RuntimeConfig | None = None, hosts=None):
        if rig is not None:
            plan.check_against(rig)
        self.rig = rig
        self.plan = plan
        self.program = ProgramRef.coerce(program)
        given = config if config is not None else RuntimeConfig()
        self.config = scaled_for(given, len(plan.nodes))  # watchdogs for hundreds of nodes
        if self.config is not given:
            logger.info("%d nodes: watchdog timings scaled to %s", len(plan.nodes),
                        {k: round(getattr(self.config, k), 3) for k in SCALED_TIMINGS})
        self.hosts = hosts
        self.limits = limits_of(self.config)
        self.topology: Topology | None = None
        self.metrics: RunMetrics | None = None
        self.forkserver: ForkServer | None = None
        self.spawners: dict = {}  # host name -> ForkServer ("local") or RemoteHost
        self.net: RunSockets | None = None
        self.ledger: FrameLedger | None = None
        self.nodes: Lifecycle | None = None
        self._started = False
        self._closed = False
        self._running = False
        self._fatal: NodeFailed | None = None
        self._next_heartbeat = 0.0
        self._next_liveness = 0.0
        self._ru0 = None
        self._purge_floor = -1
        self._keeping_alive = False
        self._later_failures = 0  # failures after the one that ended the run (one line)
        self._last_pump = 0.0

    # -- public ------------------------------------------------------------------------------

    def __enter__(self) -> Coordinator:
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    @property
    def pids(self) -> dict:
        """Current pid of every node (None before it was forked)."""
        return {s.id: s.pid for s in self.nodes} if self.nodes is not None else {}

    @property
    def exit_codes(self) -> dict:
        """Exit status of every node process that ended (None while it runs)."""
        return {s.id: s.returncode for s in self.nodes} if self.nodes is not None else {}

    @property
    def forkserver_pid(self) -> int | None:
        return self.forkserver.pid if self.forkserver is not None else None

    @property
    def keys(self):
        """The coordinator's CurveKeys (tcp with runtime.secret_key), else None."""
        return self.net.keys if self.net is not None else None

    @property
    def control_endpoint(self) -> str:
        return self.net.control_endpoint

    @property
    def sink_endpoint(self) -> str | None:
        return self.net.sink_endpoint

    def start(self) -> None:
        """Start the fork server and every node; return when all are READY and STARTed."""
        if self._started:
            raise RuntimeError("this coordinator was started already")
        self._started = True
        t0 = time.monotonic()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        self._ru0 = ru.ru_utime + ru.ru_stime
        try:
            c = self.config
            self.topology = Topology.from_plan(self.plan, c, self.hosts)
            self.metrics = RunMetrics(self.topology)
            self.ledger = FrameLedger(c.credit_window, c.batch_frames, c.policy,
                                      self.topology.n_cameras)
            self.nodes = Lifecycle(self.topology.nodes, lambda: NodeLiveness(
                c.heartbeat_timeout_s, c.step_timeout_s, t0), c.max_restarts)
            self.net = RunSockets(c, self.topology)
            self.net.load_keys()
            self.net.open()
            self.forkserver, t1 = start_hosts(self.spawners, self.net, self.topology, c,
                                              self.rig, self.plan, self.program, self.metrics,
                                              self._keep_alive)
            t2 = time.monotonic()
            for state in self.nodes:
                self._spawn(state)
            t3 = time.monotonic()
            self._wait_ready(list(self.nodes.nodes), c.ready_timeout_s)
            self.metrics.startup_phases = {"sockets_forkserver_s": t1 - t0, "setup_s": t2 - t1,
                                           "spawn_requests_s": t3 - t2,
                                           "ready_s": time.monotonic() - t3}
            logger.debug("start-up phases: %s", self.metrics.startup_phases)
            start = wire.encode_control("start", SOURCE)
            for state in self.nodes:
                self._to_node(state.id, start)
                state.to(Phase.RUNNING)
            self.nodes.all_started = True
        except BaseException:
            self.close()
            raise
        self.metrics.startup_s = time.monotonic() - t0
        logger.info("%d nodes ready and started in %.2f s", len(self.nodes.nodes),
                    self.metrics.startup_s)

    def _spawn(self, state):
        self.nodes.spawn(state, time.monotonic())
        spawner = self.spawners[state.place.host]
        spawner.spawn(self.net.node_spec(state.place, state.attempt, spawner.clock_offset_ns))

    def _to_node(self, node_id, parts):
        try:
            send_parts(self.net.ctrl, [identity_of(node_id), *parts])
        except zmq.Again:
            logger.warning("control queue to node %d full; message dropped", node_id)

    def _done(self, records) -> None:
        """Frames that left the ledger, into the run's metrics."""
        for r in records:
            self.metrics.frame_done(r.frame, r.ok, r.t_in_ns, r.t_out_ns, r.reason)
        self.metrics.max_in_flight = self.ledger.max_in_flight
        self.metrics.late_results = self.ledger.late_results

    # -- the event pump ----------------------------------------------------------------------

    def _pump(self, timeout_s: float, closing: bool = False) -> None:
        """Serve every socket once (waiting up to `timeout_s`), then heartbeats and liveness
        (while `closing`: only the control messages and exit notices; results are dropped)."""
        if not closing:
            interrupt.check()
        net = self.net
        events = dict(net.poller.poll(max(0, int(timeout_s * 1000))))
        self._last_pump = time.monotonic()
        if net.ctrl in events:
            self._drain_control()
        if net.sink in events:
            self._drain_sink(closing)
        if closing or any(spawner.pollable in events for spawner in self.spawners.values()):
            self._drain_notices()
        now = time.monotonic()
        if closing or now < self._next_liveness:
            return
        self._next_liveness = now + min(0.05, self.config.heartbeat_timeout_s / 10)
        self._heartbeats(now)
        self._check_liveness(now)

    def _serve_meanwhile(self):
        """Between the frames that the source reads and the messages `_send_batch` encodes:
        serve the sockets (heartbeats to the nodes, their messages, exit notices) whenever the
        last pump is a few ms old. Filling a credit window of a big rig from a file, or on a
        loaded machine, takes seconds; the nodes must go on hearing from their coordinator."""
        if time.monotonic() - self._last_pump > PUMP_INTERVAL_S:
            self._pump(0.0)

    def _heartbeats(self, now):
        if now < self._next_heartbeat:
            return
        hb = wire.encode_control("heartbeat", SOURCE)
        for state in self.nodes.in_phase(*LIVE):
            self._to_node(state.id, hb)
        for spawner in self.spawners.values():
            spawner.beat()
        # nodes only need to know that their coordinator lives (coordinator_timeout_s)
        self._next_heartbeat = now + max(self.config.heartbeat_interval_s,
                                         self.config.coordinator_timeout_s / 4)

    def _keep_alive(self):
        """While a spawn request waits for the fork server (busy forking hundreds of nodes):
        take the READYs and heartbeats that arrive and keep the ready nodes' heartbeats going;
        no failure is judged here (`_pump` does that)."""
        if self._keeping_alive:
            return
        self._keeping_alive = True
        try:
            self._drain_control()
            self._heartbeats(time.monotonic())
        finally:
            self._keeping_alive = False

    def _drain_control(self, budget=10000):
        for _ in range(budget):
            try:
                parts = recv_parts(self.net.ctrl)
            except zmq.Again:
                return
            node, beat = node_of_identity(parts[0])
            state = self.nodes.get(node)
            if state is None:
                self.metrics.bad_messages += 1
                logger.warning("control message from an unknown peer %r", parts[0][:16])
                continue
            try:
                msg = wire.decode(parts[1:], self.limits)
                if msg.node != node:
                    raise wire.RejectedMessage(f"node {node} claims to be node {msg.node}",
                                               node, msg.kind)
            except wire.WireError as exc:
                self._bad_control(state, exc)
                continue
            now = time.monotonic()
            if beat:  # the heartbeat thread: alive, and how far the node loop got
                state.live.heard(now, msg.fields.get("seq") if msg.kind == "heartbeat" else None)
                continue
            state.live.heard(now, loop=True)
            handler = self._control_handlers.get(msg.kind)
            if handler is None:
                self._bad_control(state, f"unexpected control message {msg.kind!r}")
            else:
                handler(state, msg)

    def _drain_control_for(self, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.net.ctrl.poll(int((deadline - time.monotonic()) * 1000) + 1):
                self._drain_control()
                return

    @property
    def _control_handlers(self):
        return {"ready": self._on_ready, "heartbeat": self._on_heartbeat,
                "stats": self._on_stats, "error": self._on_error, "lost": self._on_node_lost}

    def _bad_control(self, state, exc):
        self.metrics.bad_messages += 1
        reason = getattr(exc, "reason", str(exc))
        if state.phase in NOT_STARTED:
            # before START: a node we cannot understand (another protocol version...) is
            # refused before any data flows
            self._die(state, f"refused before any data flowed: {reason}")
            return
        logger.warning("bad control message from node %d: %s", state.id, reason)

    def _on_ready(self, state, msg):
        verdict = self.nodes.ready(state, msg.fields.get("pid"))
        if verdict is Ready.STOP_AGAIN:
            self._to_node(state.id, wire.encode_control("stop", SOURCE, reason="end of run"))
        elif verdict is Ready.UNEXPECTED:
            logger.warning("node %d: READY while %s", state.id, state.phase.value)
        else:
            self.metrics.nodes[state.id].ready_ns.append(wire.clock_ns())

    def _on_heartbeat(self, state, msg):
        pass

    def _on_stats(self, state, msg):
        self.metrics.nodes[state.id].add(msg.fields.get("stats", {}), msg.arrays)

    def _on_error(self, state, msg):
        f = msg.fields
        words = f"{f['exc_type']}: {f['reason']}"
        state.last_words = words
        self.metrics.errors.append({"node": state.id, "pid": state.pid,
                                    "exc_type": f["exc_type"], "reason": f["reason"],
                                    "frames": list(msg.frames),
                                    "traceback": f.get("traceback")})
        logger.error("node %d (pid %s): %s", state.id, state.pid, words)
        if msg.frames:
            self._lose(msg.frames, f"node {state.id}: {words}")
        if state.phase in NOT_STARTED:
            self._die(state, f"failed before it was ready: {words}")

    def _on_node_lost(self, state, msg):
        self._lose(msg.frames, msg.fields.get("reason", f"lost at node {state.id}"))

    # -- host notices (spawned, exit, bye): one handler, while running and while closing -------

    def _drain_notices(self):
        notes = [(h, note) for h, spawner in self.spawners.items() for note in spawner.notices()]
        if not self._closed and any(isinstance(note, Exited) and note.returncode > 0
                                    for _, note in notes):
            # the last words of a node that exited with an error may still be on their way:
            # wait for them once (not once per node: when the run ends, hundreds exit at once)
            self._drain_control_for(0.2)
        for host, note in notes:
            if isinstance(note, Spawned):
                state = self.nodes.get(note.node)
                if state is not None and self.nodes.forked(state, note.pid):
                    self.metrics.nodes[state.id].pids.append(note.pid)
            elif isinstance(note, Exited):
                self._on_exit(note)
            elif isinstance(note, Bye) and host == LOCAL:
                self.metrics.forkserver.update(note.fields)

    def _on_exit(self, note: Exited):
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
            self._after_death(state)
        elif verdict is Exit.NOT_STARTED:
            error = note.error if not note.pid else None
            self._die(state, f"could not be started: {error}" if error  # refused, never forked
                      else f"{exit_text(rc)} before it was ready")
        elif verdict is Exit.FAILED:
            self._failed(state, exit_text(rc), rc)

    # -- liveness ----------------------------------------------------------------------------

    def _check_liveness(self, now):
        for host, spawner in self.spawners.items():
            if self._fatal is None and not spawner.alive():
                self._host_lost(host, spawner)
                if not self.nodes.all_started:
                    raise self._fatal
                return
        stalled, silent_s = self.ledger.stalled(now, self.config.stall_timeout_s)
        if stalled:
            reason = (f"no result for {silent_s:.0f} s while every node is alive (lost inside "
                      "the tree)")
            logger.error("%d frames in flight: %s", len(stalled), reason)
            self._lose(stalled, reason)
            self._broadcast_lost(stalled, reason)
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
            self._fail_hung(hung)
        never_ready, no_exit = self.nodes.overdue(now, self.config.ready_timeout_s)
        for state in never_ready:
            self._die(state, f"never became ready again within "
                      f"{self.config.ready_timeout_s:g} s after its restart")
        for state in no_exit:  # its exit notice never came: give up on it
            self.nodes.gone(state)
            self._after_death(state)

    def _fail_hung(self, hung):
        """Nodes judged hung in one look: one line for all of them (with what to change when
        they were only slow), then each is failed like a dead node."""
        if len(hung) > 1:
            ids = [s.id for s, _ in hung]
            nodes = ", ".join(map(str, ids[:8])) + (f" and {len(ids) - 8} more" if len(ids) > 8
                                                    else "")
            logger.error("%d nodes judged hung at once (nodes %s; node %d %s): every node "
                         "stopped or starved together points at the machine, not the nodes; "
                         "if they were only slow, raise runtime.heartbeat_timeout_s and "
                         "runtime.step_timeout_s", len(hung), nodes, ids[0], hung[0][1])
        for state, why in hung:
            self._failed(state, why, None, quiet=len(hung) > 1)

    def _wait_ready(self, ids, timeout_s):
        deadline = time.monotonic() + timeout_s
        while True:
            if self._fatal is not None:
                raise self._fatal
            waiting = [n for n in ids if self.nodes[n].phase is Phase.SPAWNING]
            if not waiting:
                now = time.monotonic()
                for n in ids:
                    self.nodes[n].live.reset(now)
                return
            left = deadline - time.monotonic()
            if left <= 0:
                more = f" (and {len(waiting) - 1} more)" if len(waiting) > 1 else ""
                state = self.nodes[waiting[0]]
                raise NodeFailed(f"node {waiting[0]} (pid {state.pid}) never became ready "
                                 f"within {timeout_s:g} s{more}")
            self._pump(min(left, self.config.heartbeat_interval_s))

    # -- failures ----------------------------------------------------------------------------

    def _kill(self, state):
        if self.nodes.kill(state, time.monotonic()) and state.pid:
            self.spawners[state.place.host].kill_node(state.pid)

    def _die(self, state, message):
        """A node that cannot take part: at start-up the start fails, later the run ends."""
        failure = NodeFailure(state.id, state.pid, state.place.level, message,
                              state.returncode, state.last_words, t_ns=wire.clock_ns(),
                              host=state.place.host)
        self.metrics.failures.append(failure)
        self._kill(state)
        if self._fatal is None:  # raised by _wait_ready at start-up, by run later
            self._fatal = NodeFailed(failure.describe())

    def _host_lost(self, host, spawner):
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
        nodes = ", ".join(str(s.id) for s in gone[:8]) + \
            (f" and {len(gone) - 8} more" if len(gone) > 8 else "")
        logger.error("%s (nodes %s); %d frames in flight lost", text, nodes, len(lost))
        if lost:
            self._lose(lost, text)
            self._broadcast_lost(lost, text)
        self._fatal = NodeFailed(f"{text} (nodes {nodes}); {len(lost)} frames in flight lost"
                                 if gone else text)

    def _failed(self, state, what, returncode, quiet=False):
        """A running node died or hung: name it, lose the frames in flight, restart or end.

        Logged one line each, except `quiet` ones (judged with others in one line by
        `_fail_hung`) and failures after the one that ends the run (nodes that exit because it
        ends), which are counted and said in one line when the run ends."""
        p = state.place
        if not self.nodes.all_started:
            state.returncode = returncode
            self._die(state, what)
            return
        lost = sorted(self.ledger.inflight)
        failure = NodeFailure(p.id, state.pid, p.level, what, returncode, state.last_words,
                              len(lost), t_ns=wire.clock_ns(), host=p.host)
        self.metrics.failures.append(failure)
        text = failure.describe()
        later = self._fatal is not None  # the run is ending already
        if later:
            self._later_failures += 1
        if quiet or later:
            logger.debug("%s; %d frames in flight lost", text, len(lost))
        else:
            logger.error("%s; %d frames in flight lost", text, len(lost))
        if lost:
            self._lose(lost, text)
            self._broadcast_lost(lost, text, lost_node=p.id)
        if not self.nodes.failed(state, failure) and self._fatal is None:
            # the first failure ends the run (later ones are recorded)
            self._fatal = NodeFailed(f"{text}; {len(lost)} frames in flight lost"
                                     f"{self.nodes.restarts.describe()}")
        if state.phase is Phase.EXITED:
            self._after_death(state)
        else:
            self._kill(state)

    def _broadcast_lost(self, frames, reason, lost_node=None):
        """Every running node forgets these frames (and everything before them)."""
        fields = {} if lost_node is None else {"lost_node": lost_node}
        purge = wire.encode_control("lost", SOURCE, frames=frames,
                                    reason=reason[:self.limits.max_text], **fields)
        for state in self.nodes.in_phase(*LIVE):
            if state.id != lost_node:
                self._to_node(state.id, purge)
        self._purge_floor = max(self._purge_floor, max(frames))

    def _after_death(self, state):
        if self.nodes.restart_due(state, self._fatal is not None):
            logger.info("restarting node %d (attempt %d)", state.id, state.attempt)
            self._spawn(state)

    def _resume_restarted(self) -> bool:
        """START restarted nodes that are back; True while one is not back yet (no new frames
        are sent meanwhile)."""
        back, waiting = self.nodes.resume()
        for state in back:
            if self._purge_floor >= 0:  # forget what was lost before it came back
                self._to_node(state.id, wire.encode_control(
                    "lost", SOURCE, frames=[self._purge_floor],
                    reason="lost before the restart", lost_node=state.id))
            self._to_node(state.id, wire.encode_control("start", SOURCE))
            self.nodes.started(state, time.monotonic())
        return waiting

    # -- frames ------------------------------------------------------------------------------

    def _lose(self, frames, reason):
        self._done(self.ledger.lose(frames, reason, wire.clock_ns()))

    def _send_batch(self, batch):
        """Split a batch by leaf and push it, one message per leaf."""
        net = self.net
        frames, key, cent = batch.frames, batch.key, batch.cent
        self._done(())  # max_in_flight
        leaf = net.leaf_of_camera[cent.cam] if len(cent) else np.zeros(0, np.int64)
        order = np.argsort(leaf, kind="stable")
        bounds = np.searchsorted(leaf[order], np.arange(len(net.leaves) + 1))
        for i, place in enumerate(net.leaves):
            if i:
                self._serve_meanwhile()
                if not self.ledger.in_flight(key) or self._fatal is not None:
                    return  # lost meanwhile
            rows = order[bounds[i]:bounds[i + 1]]
            msg = wire.encode_centroids(cent.take(rows), frames, SOURCE,
                                        cams=place.camera_children)
            size = wire.parts_nbytes(msg)
            if size > self.config.max_message_bytes:
                reason = (f"the centroids of node {place.id} make a message of {size} bytes, "
                          f"more than runtime.max_message_bytes ({self.config.max_message_bytes})")
                logger.error("frames %d..%d: %s", frames[0], frames[-1], reason)
                self._lose(frames, reason)
                self._broadcast_lost(list(frames), reason)
                return
            if not self._push(net.sources[place.id], msg, key):
                return

    def _push(self, sock, parts, key) -> bool:
        """Send without blocking the pump; False when the frames got lost meanwhile."""
        while True:
            if not self.ledger.in_flight(key) or self._fatal is not None:
                return False
            try:
                send_parts(sock, parts, copy=False)
                return True
            except zmq.Again:
                self._pump(0.005)

    def _drain_sink(self, closing=False, budget=256):
        for _ in range(budget):
            try:
                parts = recv_parts(self.net.sink)
            except zmq.Again:
                return
            if closing:
                continue  # results after the end: dropped
            t_out = wire.clock_ns()
            self.ledger.heard(time.monotonic())
            try:
                msg = wire.decode(parts, self.limits)
                if msg.node != self.topology.root.id:
                    raise wire.RejectedMessage("the sink takes results from the root only",
                                               msg.node, msg.kind)
                self._done(self.ledger.overtaken(msg.frames[0], t_out))
                if msg.kind == "lost":
                    self._lose(msg.frames, msg.fields.get("reason", "lost"))
                    continue
                if msg.kind not in ("node_output", "points"):
                    raise wire.RejectedMessage(f"unexpected {msg.kind} at the sink", msg.node,
                                               msg.kind)
                n = self.topology.n_cameras
                cent = wire.message_centroids(msg, n) if msg.kind == "node_output" \
                    else Centroids.empty()
                hyp = wire.message_hypotheses(msg, n)
            except wire.WireError as exc:
                self.metrics.bad_messages += 1
                logger.warning("bad result at the sink: %s", exc)
                continue
            self._done(self.ledger.resolve(msg.frames, cent, hyp, t_out))

    def run(self, frames):
        """Stream `frames` through the tree; yield one `FrameOutcome` per frame, in order.

        Parameters
        ----------
        frames : iterable of Centroids (one frame each, ideal pixels, gids unique in the frame)
            or of ``(frame, Centroids)``; frame numbers >= 0 and increasing (across runs too)

        Raises
        ------
        NodeFailed when a node failed and no restart is left (after the frames before it and
        the frames lost with it were yielded).
        """
        if not self._started or self._closed or self.nodes is None or \
                not self.nodes.all_started:
            raise RuntimeError("start the coordinator first: `with Coordinator(...) as coord:`")
        if self._running:
            raise RuntimeError("this coordinator is running a stream already")
        self._running = True
        self.nodes.restarts.reset()
        ledger = self.ledger
        latency = self.config.policy == "latency"
        src = iter(frames)
        exhausted = False
        try:
            while True:
                if self._fatal is not None:
                    self._done(ledger.fail(str(self._fatal), wire.clock_ns()))
                    yield from ledger.ready(every=True)
                    raise self._fatal
                paused = self._resume_restarted()
                if not paused:
                    while not exhausted and not ledger.blocked:
                        self._serve_meanwhile()
                        if ledger.head_ready:
                            break  # results came back meanwhile: hand them out first
                        try:
                            item = next(src)
                        except StopIteration:
                            exhausted = True
                            break
                        frame, cent = ledger.check(item)
                        out = ledger.take(frame, cent, wire.clock_ns(), time.monotonic())
                        if isinstance(out, FrameDone):
                            self._done((out,))  # dropped: no credit (policy latency)
                            break
                        if out is not None:  # a full batch
                            self._send_batch(out)
                        if latency:
                            break  # serve the sockets between the frames of a live source
                    batch = ledger.flush(exhausted, time.monotonic())
                    if batch is not None:
                        self._send_batch(batch)
                yield from ledger.ready()
                if exhausted and ledger.idle:
                    return
                busy = not paused and not exhausted and ledger.room > 0
                self._pump(0.0 if busy else self.config.heartbeat_interval_s / 2)
        finally:
            self._running = False
            done, forgotten = ledger.abandon(wire.clock_ns())
            self._done(done)
            if forgotten and self._fatal is None and not self._closed:
                # the consumer stopped early (or an exception): every node forgets these frames
                self._broadcast_lost(forgotten, "abandoned by the coordinator")

    # -- end ---------------------------------------------------------------------------------

    def close(self) -> None:
        """STOP every node, wait, kill what is left, close the fork server and the sockets."""
        if self._closed:
            return
        self._closed = True
        if self.nodes is not None:
            self.nodes.closing = True
        if self._later_failures:
            logger.error("%d more node failures after the first (every one is in the run's "
                         "metrics, failures)", self._later_failures)
        try:
            if self.spawners and self.net is not None and self.net.ctx is not None:
                self._stop_nodes()
        except BaseException as exc:  # a second Ctrl-C, a dead fork server: kill below
            logger.warning("orderly stop interrupted (%s): killing the nodes",
                           type(exc).__name__)
        finally:
            try:
                close_hosts(self.spawners, self.nodes, self.metrics)
            finally:
                if self.net is not None:
                    self.net.close()
                if self.topology is not None:
                    self.topology.remove()
                if self.metrics is not None and self._ru0 is not None:
                    ru = resource.getrusage(resource.RUSAGE_SELF)
                    self.metrics.coordinator.update(
                        cpu_s=ru.ru_utime + ru.ru_stime - self._ru0, maxrss_kb=ru.ru_maxrss)

    def _stop_nodes(self):
        stop = wire.encode_control("stop", SOURCE, reason="end of run")
        for state in self.nodes.stop():
            self._to_node(state.id, stop)
        deadline = time.monotonic() + self.config.stop_timeout_s
        self._wait_exits(deadline)
        left = self.nodes.in_phase(Phase.STOPPING)
        if left:
            logger.warning("%d nodes did not exit within %.1f s of STOP (first: node %d): "
                           "killing them", len(left), self.config.stop_timeout_s, left[0].id)
            for state in left:
                self._kill(state)
        self._wait_exits(time.monotonic() + 1.0)

    def _wait_exits(self, deadline):
        while time.monotonic() < deadline and any(
                self.spawners[s.place.host].alive() for s in self.nodes.awaiting_exit()):
            self._pump(min(0.05, max(deadline - time.monotonic(), 0.0)), closing=True)
