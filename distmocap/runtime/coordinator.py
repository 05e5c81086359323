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
from .control import ControlChannel
from .forkserver import ForkServer
from .hosts import close_hosts, start_hosts
from .batching import AdaptiveBatching, FixedBatching
from .ledger import FrameDone, FrameLedger
from .lifecycle import Lifecycle, Phase
from .liveness import NodeLiveness
from .metrics import RunMetrics
from .node import ProgramRef, limits_of
from .sockets import RunSockets
from .supervisor import Supervisor
from .config import SCALED_TIMINGS, RuntimeConfig, scaled_for
from .topology import SOURCE, Topology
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
    the `Lifecycle` (node phases, restarts). What is left here is the pump: the data sockets
    (source and sink), the control channel (`ControlChannel`) and what the nodes send on it,
    and the `Supervisor`, which acts on the nodes' failures and restarts and reports them.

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
        self.batching: AdaptiveBatching | FixedBatching | None = None
        self.nodes: Lifecycle | None = None
        self.control: ControlChannel | None = None
        self.supervisor: Supervisor | None = None
        self._started = False
        self._closed = False
        self._running = False
        self._next_liveness = 0.0
        self._ru0 = None
        self._keeping_alive = False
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
            self.ledger = FrameLedger(c.credit_window, c.batch_frames or 1, c.policy,
                                      self.topology.n_cameras)
            self.batching = AdaptiveBatching(c.budget_ms * 1e-3, c.credit_window) \
                if c.adaptive else FixedBatching(c.batch_frames, c.credit_window)
            self._apply(self.batching.decide())
            self.metrics.batching_mode(c.adaptive, c.budget_ms, c.credit_window)
            self.nodes = Lifecycle(self.topology.nodes, lambda: NodeLiveness(
                c.heartbeat_timeout_s, c.step_timeout_s, t0), c.max_restarts)
            self.net = RunSockets(c, self.topology)
            self.net.load_keys()
            self.net.open()
            self.control = ControlChannel(self.net.ctrl, self.nodes, self.metrics, self.limits)
            self.supervisor = Supervisor(c, self.nodes, self.ledger, self.metrics,
                                         self.spawners, self.control, self.net, self._lose)
            self.control.handlers = self._control_handlers
            self.control.on_bad = self.supervisor.bad_control
            self.forkserver, t1 = start_hosts(self.spawners, self.net, self.topology, c,
                                              self.rig, self.plan, self.program, self.metrics,
                                              self._keep_alive)
            t2 = time.monotonic()
            for state in self.nodes:
                self.supervisor.spawn(state)
            t3 = time.monotonic()
            self._wait_ready(list(self.nodes.nodes), c.ready_timeout_s)
            self.metrics.startup_phases = {"sockets_forkserver_s": t1 - t0, "setup_s": t2 - t1,
                                           "spawn_requests_s": t3 - t2,
                                           "ready_s": time.monotonic() - t3}
            logger.debug("start-up phases: %s", self.metrics.startup_phases)
            start = wire.encode_control("start", SOURCE)
            for state in self.nodes:
                self.control.send(state.id, start)
                state.to(Phase.RUNNING)
            self.nodes.all_started = True
        except BaseException:
            self.close()
            raise
        self.metrics.startup_s = time.monotonic() - t0
        logger.info("%d nodes ready and started in %.2f s", len(self.nodes.nodes),
                    self.metrics.startup_s)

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
            self.control.drain()
        if net.sink in events:
            self._drain_sink(closing)
        if closing or any(spawner.pollable in events for spawner in self.spawners.values()):
            self.supervisor.drain_notices(self._closed)
        now = time.monotonic()
        if closing or now < self._next_liveness:
            return
        self._next_liveness = now + min(0.05, self.config.heartbeat_timeout_s / 10)
        self._heartbeats(now)
        self.supervisor.check_liveness(now)

    def _serve_meanwhile(self):
        """Between the frames that the source reads and the messages `_send_batch` encodes:
        serve the sockets (heartbeats to the nodes, their messages, exit notices) whenever the
        last pump is a few ms old. Filling a credit window of a big rig from a file, or on a
        loaded machine, takes seconds; the nodes must go on hearing from their coordinator."""
        if time.monotonic() - self._last_pump > PUMP_INTERVAL_S:
            self._pump(0.0)

    def _heartbeats(self, now):
        # nodes only need to know that their coordinator lives (coordinator_timeout_s)
        c = self.config
        self.control.heartbeats(now, self.spawners.values(),
                                max(c.heartbeat_interval_s, c.coordinator_timeout_s / 4))

    def _keep_alive(self):
        """While a spawn request waits for the fork server (busy forking hundreds of nodes):
        take the READYs and heartbeats that arrive and keep the ready nodes' heartbeats going;
        no failure is judged here (`_pump` does that)."""
        if self._keeping_alive:
            return
        self._keeping_alive = True
        try:
            self.control.drain()
            self._heartbeats(time.monotonic())
        finally:
            self._keeping_alive = False

    @property
    def _fatal(self):
        """The failure that ends the run (`Supervisor.fatal`), or None."""
        return self.supervisor.fatal if self.supervisor is not None else None

    # -- what the nodes send on the control channel ------------------------------------------

    @property
    def _control_handlers(self):
        sup = self.supervisor
        return {"ready": sup.on_ready, "heartbeat": sup.on_heartbeat, "stats": self._on_stats,
                "error": sup.on_error, "lost": self._on_node_lost}

    def _on_stats(self, state, msg):
        self.metrics.nodes[state.id].add(msg.fields.get("stats", {}), msg.arrays)

    def _on_node_lost(self, state, msg):
        self._lose(msg.frames, msg.fields.get("reason", f"lost at node {state.id}"))

    # -- start -------------------------------------------------------------------------------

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

    # -- frames ------------------------------------------------------------------------------

    def _lose(self, frames, reason):
        self._done(self.ledger.lose(frames, reason, wire.clock_ns()))

    def _apply(self, choice):
        """The batching's choice into the ledger (fixed: the config's batch and window)."""
        if self.batching.adaptive:
            self.ledger.set_batching(choice.batch_frames, choice.window, choice.max_wait_s,
                                   fill=True)

    def _send_batch(self, batch):
        """Split a batch by leaf and push it, one message per leaf."""
        net = self.net
        frames, key, cent = batch.frames, batch.key, batch.cent
        self.batching.sent(key, len(frames), time.monotonic(), batch.first_s)
        self.metrics.batch_sent(len(frames), self.ledger.window)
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
                self.supervisor.broadcast_lost(list(frames), reason)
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
                    self.batching.lost(msg.frames[0])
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
            self.batching.result(msg.frames[0], time.monotonic())
            self._apply(self.batching.decide())

    def run(self, frames):
        """Stream `frames` through the tree; yield one `FrameOutcome` per frame, in order.

        Parameters
        ----------
        frames : iterable of Centroids (one frame each, ideal pixels, gids unique in the frame)
            or of ``(frame, Centroids)``; frame numbers >= 0 and increasing (across runs too);
            None where a live source has no frame yet (the sockets are served meanwhile)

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
        asked_s = None  # when the coordinator began to wait for the next frame
        try:
            while True:
                if self._fatal is not None:
                    self._done(ledger.fail(str(self._fatal), wire.clock_ns()))
                    yield from ledger.ready(every=True)
                    raise self._fatal
                paused = self.supervisor.resume_restarted()
                if not paused:
                    while not exhausted and not ledger.blocked:
                        self._serve_meanwhile()
                        if ledger.head_ready:
                            break  # results came back meanwhile: hand them out first
                        if asked_s is None:
                            asked_s = time.monotonic()
                        try:
                            item = next(src)
                        except StopIteration:
                            exhausted = True
                            break
                        if item is None:
                            break  # a live source has no frame yet: serve the sockets
                        frame, cent = ledger.check(item)
                        now_s = time.monotonic()
                        self.batching.arrival(now_s, asked_s)
                        asked_s = None
                        out = ledger.take(frame, cent, wire.clock_ns(), now_s)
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
            self.batching.reset()
            self._done(done)
            if forgotten and self._fatal is None and not self._closed:
                # the consumer stopped early (or an exception): every node forgets these frames
                self.supervisor.broadcast_lost(forgotten, "abandoned by the coordinator")

    # -- end ---------------------------------------------------------------------------------

    def close(self) -> None:
        """STOP every node, wait, kill what is left, close the fork server and the sockets."""
        if self._closed:
            return
        self._closed = True
        if self.nodes is not None:
            self.nodes.closing = True
        later = self.supervisor.later_failures if self.supervisor is not None else 0
        if later:
            logger.error("%d more node failures after the first (every one is in the run's "
                         "metrics, failures)", later)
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
            self.control.send(state.id, stop)
        deadline = time.monotonic() + self.config.stop_timeout_s
        self._wait_exits(deadline)
        left = self.nodes.in_phase(Phase.STOPPING)
        if left:
            logger.warning("%d nodes did not exit within %.1f s of STOP (first: node %d): "
                           "killing them", len(left), self.config.stop_timeout_s, left[0].id)
            for state in left:
                self.supervisor.kill(state)
        self._wait_exits(time.monotonic() + 1.0)

    def _wait_exits(self, deadline):
        while time.monotonic() < deadline and any(
                self.spawners[s.place.host].alive() for s in self.nodes.awaiting_exit()):
            self._pump(min(0.05, max(deadline - time.monotonic(), 0.0)), closing=True)
