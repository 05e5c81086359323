"""The coordinator: starts the process tree, streams frames through it, and never hangs.

::

    with Coordinator(rig, plan, "concat", RuntimeConfig()) as coord:
        for result in coord.run(frames):       # FrameOutcome per frame, in frame order
            ...
    print(coord.metrics.summary_table())

Start (`start`, done by ``with``): place the plan (`Topology`), bind the coordinator's own
sockets first (control ROUTER; sink PULL or, with ``bind = "sender"``, the source PUSH sockets:
ephemeral tcp ports are bound before any node starts and handed to the nodes), start the fork
server with the rig, plan and program, fork one process per node, wait until every node reported
READY ("node X never became ready" after ``ready_timeout_s``; a node that speaks another
protocol version is refused here, before any data flows), then send START to all.

Run (`run`): frames come from an iterator (a `Centroids` per frame, or ``(frame, Centroids)``),
are grouped in batches of ``batch_frames`` and split by leaf (each leaf node gets the centroids of
its camera children), under a credit window: at most ``credit_window`` frames are in flight
(sent, result not back). With ``policy = "every_frame"`` the source waits for credit; with
``"latency"`` a frame that finds the window full is dropped and reported lost. Root results
come back on the sink and are yielded in frame order, one `FrameOutcome` per frame: ``ok``, or
``lost`` with the reason (dropped, a node's step raised, a node died...) — never silently
missing.

Failures: a node's death is noticed at once (the fork server reports its exit status), a hung
node after ``heartbeat_timeout_s`` without a heartbeat (it is then killed). The node is named
(id, pid, exit status or signal, its last words if it sent any), the frames in flight are
reported lost, every other node forgets them, and the node is restarted (up to
``max_restarts`` per run, the stream goes on) or the run ends with `NodeFailed`.

Several hosts: with ``[[runtime.workers]]`` the nodes are placed on the workers
(`topology.place_nodes`); each worker is a `worker.RemoteHost` that answers the same calls as
the local fork server (spawn, notices, kill, close), and a worker that goes silent is a lost
host: its nodes are named like dead ones and the run ends (docs/runtime.md, "Several hosts").

End (`close`, done by ``with`` on a normal end, an exception, Ctrl-C): STOP to every node (each
sends its stats and exits 0), wait ``stop_timeout_s``, then kill what is left, close the fork
server (which kills anything it still has) and kill its process group; every socket closes with
a bounded linger. Nothing is left running.
"""

from __future__ import annotations

import logging
import os
import resource
import time
from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np
import zmq

from .. import interrupt
from ..errors import ConfigError, NodeFailed
from ..reconstruct.frame import Centroids, Hypotheses, stack_frames
from ..reconstruct.stream import FrameOutcome
from . import wire
from .forkserver import ForkServer
from .forkserver import exit_text as _exit_text
from .liveness import NodeLiveness, read_proc_sample
from .metrics import NodeFailure, RunMetrics
from .node import NodeSpec, ProgramRef, identity_of, limits_of, node_of_identity
from .topology import (
    LOCAL,
    SCALED_TIMINGS,
    SINK,
    SOURCE,
    RuntimeConfig,
    Topology,
    scaled_for,
    usable_cores,
)
from .worker import RemoteHost
from .zmqio import recv_parts, send_parts

__all__ = ["Coordinator", "FrameOutcome"]

PUMP_INTERVAL_S = 0.02
"""Longest time the coordinator's own work (reading and encoding frames) keeps its sockets
unserved."""

logger = logging.getLogger(__name__)


@dataclass
class _Node:
    """The coordinator's view of one node process."""

    place: object
    phase: str = "new"  # new, spawning, ready, running, dying, stopping, exited
    pid: int | None = None
    attempt: int = 0
    live: NodeLiveness | None = None  # heard / progress / the OS's view (set at start)
    last_words: str | None = None
    returncode: int | None = None
    failure: NodeFailure | None = None
    t_spawn: float = 0.0
    t_dying: float = 0.0


@dataclass
class _Frame:
    frame: int
    t_in_ns: int
    key: int | None = None
    gid_offset: int = 0


class Coordinator:
    """Run a plan's tree as processes (see the module docstring).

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
        self.ctx = None
        self.keys = None  # the coordinator's CurveKeys with runtime.secret_key (tcp)
        self.host_keys: dict = {}  # host name -> its public key (with keys)
        self._auth = None
        self._socks: list = []
        self._nodes: dict = {}
        self._started = False
        self._closed = False
        self._running = False
        self._fatal: NodeFailed | None = None
        self._restarts = 0
        self._inflight: OrderedDict = OrderedDict()
        self._order: deque = deque()
        self._resolved: dict = {}
        self._last_frame = -1
        self._next_heartbeat = 0.0
        self._next_liveness = 0.0
        self._last_sink = 0.0
        self._ru0 = None
        self._all_started = False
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
        return {n: s.pid for n, s in self._nodes.items()}

    @property
    def exit_codes(self) -> dict:
        """Exit status of every node process that ended (None while it runs)."""
        return {n: s.returncode for n, s in self._nodes.items()}

    @property
    def forkserver_pid(self) -> int | None:
        return self.forkserver.pid if self.forkserver is not None else None

    def start(self) -> None:
        """Start the fork server and every node; return when all are READY and STARTed."""
        if self._started:
            raise RuntimeError("this coordinator was started already")
        self._started = True
        t0 = time.monotonic()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        self._ru0 = ru.ru_utime + ru.ru_stime
        try:
            self.topology = Topology.from_plan(self.plan, self.config, self.hosts)
            self.metrics = RunMetrics(self.topology)
            self._nodes = {p.id: _Node(p, live=NodeLiveness(
                self.config.heartbeat_timeout_s, self.config.step_timeout_s, t0))
                for p in self.topology.nodes}
            self._load_keys()
            self._open_sockets()
            remote = [h for h in self.topology.hosts if h != LOCAL]
            workers = dict(zip(self.config.worker_names, self.config.workers))
            for h in remote:  # say hello to every worker first: they answer in parallel
                self.spawners[h] = RemoteHost(self.ctx, h, workers[h], self.config, self.keys,
                                              self.host_keys.get(h))
                self.spawners[h].connect()
            siblings = tuple(self.spawners.values())
            for host in siblings:
                host.siblings = siblings
            if LOCAL in self.topology.hosts:
                self.forkserver = ForkServer(self.config.preload_kernels,
                                             max(self.config.ready_timeout_s, 10.0)).start()
                self.metrics.forkserver.update(self.forkserver.hello)
                self.forkserver.on_wait = self._keep_alive
                self.spawners[LOCAL] = self.forkserver
            for h in remote:
                host = self.spawners[h]
                host.wait_welcome()
                host.measure_clock()
                host.send_setup(self.rig, self.plan, self.program)
            for spawner in self.spawners.values():
                self.poller.register(spawner.pollable, zmq.POLLIN)
            t1 = time.monotonic()
            if self.forkserver is not None:
                self.forkserver.setup(self.rig, self.plan, self.program,
                                      self.config.secret_key if self.keys else None)
            for h in remote:
                self.spawners[h].wait_setup()
                self.metrics.hosts[h] = self._host_record(self.spawners[h])
            t2 = time.monotonic()
            for state in self._nodes.values():
                self._spawn(state)
            t3 = time.monotonic()
            self._wait_ready(list(self._nodes), self.config.ready_timeout_s)
            self.metrics.startup_phases = {"sockets_forkserver_s": t1 - t0, "setup_s": t2 - t1,
                                           "spawn_requests_s": t3 - t2,
                                           "ready_s": time.monotonic() - t3}
            logger.debug("start-up phases: %s", self.metrics.startup_phases)
            start = wire.encode_control("start", SOURCE)
            for n, state in self._nodes.items():
                self._to_node(n, start)
                state.phase = "running"
            self._all_started = True
        except BaseException:
            self.close()
            raise
        self.metrics.startup_s = time.monotonic() - t0
        logger.info("%d nodes ready and started in %.2f s", len(self._nodes),
                    self.metrics.startup_s)

    # -- sockets -----------------------------------------------------------------------------

    @staticmethod
    def _host_record(host) -> dict:
        return {"address": host.address, "pid": host.pid, "host": host.hello.get("host"),
                "cpus": host.hello.get("cpus"), "clock_offset_ns": host.clock_offset_ns,
                "clock_rtt_ns": host.clock_rtt_ns, "preload_s": host.hello.get("preload_s"),
                "warm_s": host.hello.get("warm_s")}

    def _load_keys(self):
        """The run's CURVE keys (`distmocap.runtime.keys`): this coordinator's pair and every
        worker's public key; one-line ConfigError naming a missing or malformed file."""
        from .keys import is_loopback, load_public, load_secret

        c = self.config
        if c.transport != "tcp":
            return
        if c.secret_key is None:
            if c.workers or not is_loopback(f"tcp://{c.host}:0"):
                logger.warning("runtime: tcp sockets %s without runtime.secret_key: anyone "
                               "who reaches them can read and inject the run's messages "
                               "(distmocap keys; docs/runtime.md, \"Several hosts\")",
                               "on other hosts (runtime.workers)" if c.workers else
                               f"on {c.host}")
            return
        self.keys = load_secret(c.secret_key, "runtime.secret_key")
        self.host_keys = {LOCAL: self.keys.public}
        for name, w in zip(c.worker_names, c.workers):
            self.host_keys[name] = load_public(w.public_key,
                                               f"runtime.workers ({name}): public_key")

    def _socket(self, kind, server=False, peer=None):
        """A socket of the run; with keys a CURVE server (it binds) or a client of host
        `peer` (it connects there)."""
        s = self.ctx.socket(kind)
        s.linger = self.config.linger_ms
        self._socks.append(s)
        if self.keys is not None:
            if server:
                self.keys.server(s)
            elif peer is not None:
                self.keys.client(s, self.host_keys[peer])
        return s

    def _bind(self, sock, endpoint, what) -> str:
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            key = "runtime.coordinator_port" if endpoint.startswith("tcp") else "runtime.ipc_dir"
            raise ConfigError(f"{key}: cannot bind {endpoint} (coordinator {what}): "
                              f"{zmq.strerror(exc.errno)}") from None
        bound = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        if bound.startswith("tcp://"):  # what the nodes connect to: the advertised address
            bound = f"tcp://{self.config.connect_host}:{bound.rsplit(':', 1)[1]}"
        return bound

    def _open_sockets(self):
        c = self.config
        top = self.topology
        self.ctx = zmq.Context(io_threads=1)
        self.ctx.linger = c.linger_ms
        if self.keys is not None:  # the ZAP handler first: it admits the run's hosts only
            from .keys import Authenticator

            self._auth = Authenticator(self.ctx, sorted(set(self.host_keys.values())))
        self.ctrl = self._socket(zmq.ROUTER, server=True)
        self.ctrl.setsockopt(zmq.ROUTER_HANDOVER, 1)
        self.ctrl.rcvhwm = 0
        self.ctrl.sndhwm = 100000
        self.control_endpoint = self._bind(self.ctrl, top.control_endpoint, "control")
        self.sink = self._socket(zmq.PULL, server=top.bind == "receiver", peer=top.root.host)
        self.sink.rcvhwm = c.hwm
        self.sink.setsockopt(zmq.MAXMSGSIZE, c.max_message_bytes)
        if top.bind == "receiver":
            self.sink_endpoint = self._bind(self.sink, top.sink_endpoint, "sink")
        else:
            self.sink_endpoint = None
            self.sink.connect(top.root.endpoint)
        self.sources = {}
        self.source_endpoints = {}
        for leaf in top.leaves:
            s = self._socket(zmq.PUSH, server=top.bind == "sender", peer=leaf.host)
            s.sndhwm = c.hwm
            if top.bind == "receiver":
                s.connect(leaf.endpoint)
            else:
                self.source_endpoints[leaf.id] = self._bind(s, leaf.source_endpoint,
                                                            f"source of node {leaf.id}")
            self.sources[leaf.id] = s
        self._leaves = top.leaves
        leaf_index = np.full(top.n_cameras, -1, np.int64)
        for i, leaf in enumerate(self._leaves):
            leaf_index[list(leaf.camera_children)] = i
        self._leaf_of_camera = leaf_index
        self.poller = zmq.Poller()
        self.poller.register(self.ctrl, zmq.POLLIN)
        self.poller.register(self.sink, zmq.POLLIN)

    def _spec(self, state: _Node) -> NodeSpec:
        p = state.place
        if self.topology.bind == "receiver":
            connect = (self.topology.node(p.parent).endpoint if p.parent != SINK
                       else self.sink_endpoint,)
        else:
            connect = ((self.source_endpoints[p.id],) if p.id in self.source_endpoints else ()) \
                + tuple(self.topology.node(c).endpoint for c in p.node_children)
        curve = None
        if self.keys is not None:  # who binds each endpoint it connects to
            if self.topology.bind == "receiver":
                binders = (self.topology.node(p.parent).host if p.parent != SINK else LOCAL,)
            else:
                binders = ((LOCAL,) if p.id in self.source_endpoints else ()) + \
                    tuple(self.topology.node(c).host for c in p.node_children)
            servers = {self.control_endpoint: self.keys.public}
            servers.update((ep, self.host_keys[h]) for ep, h in zip(connect, binders))
            curve = {"allowed": sorted(set(self.host_keys.values())), "servers": servers}
        return NodeSpec(p, self.config, self.control_endpoint, connect, self.topology.n_cameras,
                        state.attempt, self.spawners[p.host].clock_offset_ns, curve)

    def _spawn(self, state: _Node):
        state.phase = "spawning"
        state.pid = None
        state.returncode = None
        state.last_words = None
        state.t_spawn = time.monotonic()
        state.live.reset(state.t_spawn)
        self.spawners[state.place.host].spawn(self._spec(state))

    def _to_node(self, node_id, parts):
        try:
            send_parts(self.ctrl, [identity_of(node_id), *parts])
        except zmq.Again:
            logger.warning("control queue to node %d full; message dropped", node_id)

    # -- the event pump ----------------------------------------------------------------------

    def _pump(self, timeout_s: float) -> None:
        """Serve every socket once (waiting up to `timeout_s`), then heartbeats and liveness."""
        interrupt.check()
        events = dict(self.poller.poll(max(0, int(timeout_s * 1000))))
        self._last_pump = time.monotonic()
        if self.ctrl in events:
            self._drain_control()
        if self.sink in events:
            self._drain_sink()
        if any(spawner.pollable in events for spawner in self.spawners.values()):
            self._drain_notices()
        now = time.monotonic()
        if now < self._next_liveness:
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
        for n, state in self._nodes.items():
            if state.phase in ("ready", "running"):
                self._to_node(n, hb)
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
                frames = recv_parts(self.ctrl)
            except zmq.Again:
                return
            node, beat = node_of_identity(frames[0])
            state = self._nodes.get(node)
            if state is None:
                self.metrics.bad_messages += 1
                logger.warning("control message from an unknown peer %r", frames[0][:16])
                continue
            try:
                msg = wire.decode(frames[1:], self.limits)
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

    def _die(self, state, message):
        """A node that cannot take part: at start-up the start fails, later the run ends."""
        failure = NodeFailure(state.place.id, state.pid, state.place.level, message,
                              state.returncode, state.last_words, t_ns=wire.clock_ns(),
                              host=state.place.host)
        self.metrics.failures.append(failure)
        if state.phase != "exited":
            state.phase = "dying"
            self._kill(state)
        if self._fatal is None:  # raised by _wait_ready at start-up, by run later
            self._fatal = NodeFailed(failure.describe())

    def _bad_control(self, state, exc):
        self.metrics.bad_messages += 1
        reason = getattr(exc, "reason", str(exc))
        if state.phase in ("spawning", "new"):
            # before START: a node we cannot understand (another protocol version...) is
            # refused before any data flows
            self._die(state, f"refused before any data flowed: {reason}")
            return
        logger.warning("bad control message from node %d: %s", state.place.id, reason)

    @property
    def _control_handlers(self):
        return {"ready": self._on_ready, "heartbeat": self._on_heartbeat,
                "stats": self._on_stats, "error": self._on_error, "lost": self._on_node_lost}

    def _on_ready(self, state, msg):
        if state.phase == "stopping":  # STOP went out before it was connected: again
            self._to_node(state.place.id, wire.encode_control("stop", SOURCE,
                                                              reason="end of run"))
            return
        if state.phase != "spawning":
            logger.warning("node %d: READY while %s", state.place.id, state.phase)
            return
        pid = msg.fields.get("pid")
        if state.pid is None:
            state.pid = pid
        state.phase = "ready"
        self.metrics.nodes[state.place.id].ready_ns.append(wire.clock_ns())

    def _on_heartbeat(self, state, msg):
        pass

    def _on_stats(self, state, msg):
        self.metrics.nodes[state.place.id].add(msg.fields.get("stats", {}), msg.arrays)

    def _on_error(self, state, msg):
        f = msg.fields
        words = f"{f['exc_type']}: {f['reason']}"
        state.last_words = words
        self.metrics.errors.append({"node": state.place.id, "pid": state.pid,
                                    "exc_type": f["exc_type"], "reason": f["reason"],
                                    "frames": list(msg.frames),
                                    "traceback": f.get("traceback")})
        logger.error("node %d (pid %s): %s", state.place.id, state.pid, words)
        if msg.frames:
            self._lose(msg.frames, f"node {state.place.id}: {words}")
        if state.phase in ("spawning", "new"):
            self._die(state, f"failed before it was ready: {words}")

    def _on_node_lost(self, state, msg):
        self._lose(msg.frames, msg.fields.get("reason", f"lost at node {state.place.id}"))

    def _notices(self):
        """Notices of every host (spawned, exit, bye), in arrival order per host."""
        return [(h, note) for h, spawner in self.spawners.items() for note in spawner.notices()]

    def _drain_notices(self):
        notes = self._notices()
        if any("exit" in note and note.get("returncode", 0) > 0 for _, note in notes):
            # the last words of a node that exited with an error may still be on their way:
            # wait for them once (not once per node: when the run ends, hundreds exit at once)
            self._drain_control_for(0.2)
        for host, note in notes:
            if "spawned" in note:
                state = self._nodes.get(note["spawned"])
                if state is not None and state.phase == "spawning":
                    state.pid = note["pid"]
                    self.metrics.nodes[state.place.id].pids.append(note["pid"])
            elif "exit" in note:
                self._on_exit(note)
            elif "bye" in note and host == LOCAL:
                self.metrics.forkserver.update(note)

    def _on_exit(self, note):
        state = self._nodes.get(note["exit"])
        if state is None:
            return
        rc = note["returncode"]
        self.metrics.nodes[state.place.id].exit_codes.append(rc)
        if note["pid"] != state.pid and state.pid is not None:
            return  # an earlier process of a restarted node
        state.returncode = rc
        phase = state.phase
        if phase == "stopping":
            state.phase = "exited"
            if rc != 0:
                logger.warning("node %d (pid %s) %s after STOP", state.place.id, state.pid,
                               _exit_text(rc))
            return
        if phase == "dying":
            state.phase = "exited"
            if state.failure is not None:
                state.failure.returncode = rc
            self._after_death(state)
            return
        if phase in ("spawning", "new"):
            state.phase = "exited"
            error = note.get("error") if not note.get("pid") else None
            self._die(state, f"could not be started: {error}" if error  # refused, never forked
                      else f"{_exit_text(rc)} before it was ready")
            return
        state.phase = "exited"
        self._failed(state, _exit_text(rc), rc)

    def _drain_control_for(self, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.ctrl.poll(int((deadline - time.monotonic()) * 1000) + 1):
                self._drain_control()
                return

    def _check_liveness(self, now):
        for host, spawner in self.spawners.items():
            if self._fatal is None and not spawner.alive():
                self._host_lost(host, spawner)
                if not self._all_started:
                    raise self._fatal
                return
        if self._inflight and now - self._last_sink > self.config.stall_timeout_s:
            lost = sorted(self._inflight)
            reason = (f"no result for {now - self._last_sink:.0f} s while every node is alive "
                      "(lost inside the tree)")
            logger.error("%d frames in flight: %s", len(lost), reason)
            self._lose(lost, reason)
            self._broadcast_lost(lost, reason)
            self._last_sink = now
        load = None
        hung = []
        for state in self._nodes.values():
            if state.phase not in ("ready", "running"):
                continue
            live = state.live
            host = self.spawners.get(state.place.host)
            if not live.overdue(now):
                why = live.verdict(now)
            elif isinstance(host, RemoteHost):
                if host.silent_s() > 1.5 * self.config.heartbeat_interval_s \
                        or host.last_heard - live.last_seen < self.config.heartbeat_timeout_s:
                    # its host has gone quiet too, or has not yet been heard from for a whole
                    # timeout after the node fell silent (their last messages may be read far
                    # apart on a loaded machine): a cut cable, not a hung node until the host
                    # proves alive. The host is judged (lost after heartbeat_timeout_s of
                    # silence) rather than the node
                    continue
                if load is None:
                    load = _load_factor()
                why = live.verdict(now, None, load)
            else:  # a node of this host: ask the OS whether it runs
                sample = read_proc_sample(state.pid) if state.pid else None
                if sample is None and state.pid:
                    continue  # gone: its exit notice is on its way
                why = live.verdict(now, sample)
            if why is not None:
                hung.append((state, why))
        if hung:
            self._fail_hung(hung)
        for state in self._nodes.values():
            if state.phase == "spawning" and self._all_started and \
                    now - state.t_spawn > self.config.ready_timeout_s:
                self._die(state, f"never became ready again within "
                          f"{self.config.ready_timeout_s:g} s after its restart")
            elif state.phase == "dying" and now - state.t_dying > 5.0:
                # its exit notice never came: give up on it
                state.phase = "exited"
                self._after_death(state)

    def _fail_hung(self, hung):
        """Nodes judged hung in one look: one line for all of them (with what to change when
        they were only slow), then each is failed like a dead node."""
        if len(hung) > 1:
            ids = [s.place.id for s, _ in hung]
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
            waiting = [n for n in ids if self._nodes[n].phase == "spawning"]
            if not waiting:
                now = time.monotonic()
                for n in ids:
                    self._nodes[n].live.reset(now)
                return
            left = deadline - time.monotonic()
            if left <= 0:
                more = f" (and {len(waiting) - 1} more)" if len(waiting) > 1 else ""
                state = self._nodes[waiting[0]]
                raise NodeFailed(f"node {waiting[0]} (pid {state.pid}) never became ready "
                                 f"within {timeout_s:g} s{more}")
            self._pump(min(left, self.config.heartbeat_interval_s))

    # -- failures ----------------------------------------------------------------------------

    def _kill(self, state):
        state.t_dying = time.monotonic()
        if state.pid:
            self.spawners[state.place.host].kill_node(state.pid)

    def _host_lost(self, host, spawner):
        """A host whose nodes are all gone (its fork server died, a worker went silent): every
        node there is named like a dead node, the frames in flight are lost, the run ends."""
        text = spawner.death_text()
        lost = sorted(self._inflight)
        gone = [s for s in self._nodes.values()
                if s.place.host == host and s.phase not in ("exited",)]
        for state in gone:
            state.phase = "exited"
            self.metrics.failures.append(NodeFailure(
                state.place.id, state.pid, state.place.level, f"is gone with its host: {text}",
                None, None, len(lost), t_ns=wire.clock_ns(), host=host))
        nodes = ", ".join(str(s.place.id) for s in gone[:8]) + \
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
        if not self._all_started:
            state.returncode = returncode
            self._die(state, what)
            return
        lost = sorted(self._inflight)
        failure = NodeFailure(p.id, state.pid, p.level, what, returncode, state.last_words,
                              len(lost), t_ns=wire.clock_ns(), host=p.host)
        state.failure = failure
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
        if self._restarts < self.config.max_restarts:
            self._restarts += 1
            failure.restarted = True
        elif self._fatal is None:  # the first failure ends the run (later ones are recorded)
            limit = f" (restarts used: {self._restarts} of {self.config.max_restarts})" \
                if self.config.max_restarts else ""
            self._fatal = NodeFailed(f"{text}; {len(lost)} frames in flight lost{limit}")
        if state.phase == "exited":
            self._after_death(state)
        else:
            state.phase = "dying"
            self._kill(state)

    def _broadcast_lost(self, frames, reason, lost_node=None):
        """Every running node forgets these frames (and everything before them)."""
        fields = {} if lost_node is None else {"lost_node": lost_node}
        purge = wire.encode_control("lost", SOURCE, frames=frames,
                                    reason=reason[:self.limits.max_text], **fields)
        for n, state in self._nodes.items():
            if n != lost_node and state.phase in ("ready", "running"):
                self._to_node(n, purge)
        self._purge_floor = max(self._purge_floor, max(frames))

    def _after_death(self, state):
        if state.failure is not None and state.failure.restarted and self._fatal is None \
                and not self._closed:
            state.attempt += 1
            state.failure = None
            logger.info("restarting node %d (attempt %d)", state.place.id, state.attempt)
            self._spawn(state)

    def _resume_restarted(self) -> bool:
        """START restarted nodes that are back; True while one is not back yet (no new frames
        are sent meanwhile)."""
        waiting = False
        for n, state in self._nodes.items():
            if state.phase == "ready" and state.attempt > 0:
                if self._purge_floor >= 0:  # forget what was lost before it came back
                    self._to_node(n, wire.encode_control(
                        "lost", SOURCE, frames=[self._purge_floor],
                        reason="lost before the restart", lost_node=n))
                self._to_node(n, wire.encode_control("start", SOURCE))
                state.phase = "running"
                state.live.reset(time.monotonic())
            elif state.phase in ("spawning", "dying"):
                waiting = True
        return waiting

    # -- frames ------------------------------------------------------------------------------

    def _lose(self, frames, reason):
        now = wire.clock_ns()
        for f in frames:
            fr = self._inflight.pop(f, None)
            if fr is None:
                continue
            self._resolved[f] = FrameOutcome(f, "lost", reason)
            self.metrics.frame_done(f, False, fr.t_in_ns, now, reason)

    def _frame_of(self, item):
        if isinstance(item, Centroids):
            cent = item
            frames = np.unique(cent.frame)
            if len(frames) > 1:
                raise ValueError(f"a source item holds several frames ({frames[:3].tolist()}...); "
                                 "give one frame per item")
            frame = int(frames[0]) if len(frames) else self._last_frame + 1
        else:
            try:
                frame, cent = item
                frame = int(frame)
            except (TypeError, ValueError):
                raise TypeError("a source item is a Centroids or a (frame, Centroids) pair, got "
                                f"{type(item).__name__}") from None
            if not isinstance(cent, Centroids):
                raise TypeError(f"a source item is a Centroids or a (frame, Centroids) pair, "
                                f"got ({frame}, {type(cent).__name__})")
            if len(cent) and np.any(cent.frame != frame):
                raise ValueError(f"frame {frame}: its centroids are marked with other frame "
                                 "numbers")
        if frame <= self._last_frame:
            raise ValueError(f"frames must come in increasing order: frame {frame} after "
                             f"{self._last_frame}")
        if len(cent) and (cent.cam.min() < 0 or cent.cam.max() >= self.topology.n_cameras):
            raise ValueError(f"frame {frame}: camera index out of range 0.."
                             f"{self.topology.n_cameras - 1}")
        self._last_frame = frame
        return frame, cent

    def _send_batch(self, batch):
        """Split a batch of (frame, Centroids, t_in_ns) by leaf and push it (gids made unique
        within the batch: each frame's gids shifted past the previous frame's)."""
        frames = tuple(f for f, _, _ in batch)
        key = frames[0]
        if not self._inflight:
            self._last_sink = time.monotonic()  # the stall clock starts with the first frame
        cent, offsets = stack_frames([c for _, c, _ in batch])
        for (f, _, t_in), offset in zip(batch, offsets):
            self._inflight[f] = _Frame(f, t_in, key, offset)
        self.metrics.max_in_flight = max(self.metrics.max_in_flight, len(self._inflight))
        leaf = self._leaf_of_camera[cent.cam] if len(cent) else np.zeros(0, np.int64)
        order = np.argsort(leaf, kind="stable")
        bounds = np.searchsorted(leaf[order], np.arange(len(self._leaves) + 1))
        for i, place in enumerate(self._leaves):
            if i:
                self._serve_meanwhile()
                if key not in self._inflight or self._fatal is not None:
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
            if not self._push(self.sources[place.id], msg, frames):
                return

    def _push(self, sock, parts, frames) -> bool:
        """Send without blocking the pump; False when the frames got lost meanwhile."""
        while True:
            if frames[0] not in self._inflight or self._fatal is not None:
                return False
            try:
                send_parts(sock, parts, copy=False)
                return True
            except zmq.Again:
                self._pump(0.005)

    def _drain_sink(self, budget=256):
        for _ in range(budget):
            try:
                parts = recv_parts(self.sink)
            except zmq.Again:
                return
            t_out = wire.clock_ns()
            self._last_sink = time.monotonic()
            try:
                msg = wire.decode(parts, self.limits)
                if msg.node != self.topology.root.id:
                    raise wire.RejectedMessage("the sink takes results from the root only",
                                               msg.node, msg.kind)
                self._overtaken(msg.frames[0])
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
            self._resolve(msg.frames, cent, hyp, t_out)

    def _overtaken(self, key):
        """Results reach the sink in batch order (every edge is a FIFO and a node finishes its
        batches in the order its slower child delivers them), so a batch still in flight when a
        later one comes back was lost inside the tree (e.g. a message a node rejected)."""
        stuck = []
        for f, fr in self._inflight.items():
            if fr.key is None or fr.key >= key:
                break
            stuck.append(f)
        if stuck:
            self._lose(stuck, f"no result: overtaken by frame {key} (lost inside the tree)")

    def _resolve(self, frames, cent, hyp, t_out):
        live = [f for f in frames if f in self._inflight]
        self.metrics.late_results += len(frames) - len(live)
        if not live:
            return
        if len(frames) > 1:
            edges = np.array([frames[0]] + [f + 1 for f in frames])
            c_order = np.argsort(cent.frame, kind="stable")
            c_bounds = np.searchsorted(cent.frame[c_order], edges)
            h_order = np.argsort(hyp.frame, kind="stable")
            h_bounds = np.searchsorted(hyp.frame[h_order], edges)
        for i, f in enumerate(frames):
            fr = self._inflight.pop(f, None)
            if fr is None:
                continue
            if len(frames) == 1:
                c, h = cent, hyp
            else:
                c = cent.take(c_order[c_bounds[i]:c_bounds[i + 1]])
                h = hyp.take(h_order[h_bounds[i]:h_bounds[i + 1]])
            if fr.gid_offset:
                c = Centroids(c.frame, c.cam, c.uv, c.gid - fr.gid_offset)
                h = Hypotheses(h.frame, h.X, h.rms_px, h.ray_ptr, h.ray_gid - fr.gid_offset,
                               h.ray_cam, h.ray_uv)
            self._resolved[f] = FrameOutcome(f, "ok", None, c, h, (t_out - fr.t_in_ns) * 1e-9)
            self.metrics.frame_done(f, True, fr.t_in_ns, t_out)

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
        if not self._started or self._closed or not self._all_started:
            raise RuntimeError("start the coordinator first: `with Coordinator(...) as coord:`")
        if self._running:
            raise RuntimeError("this coordinator is running a stream already")
        self._running = True
        self._restarts = 0
        c = self.config
        window = c.credit_window
        src = iter(frames)
        exhausted = False
        batch: list = []  # (frame, Centroids, t_in_ns) taken from the source, not sent yet
        try:
            while True:
                if self._fatal is not None:
                    reason = str(self._fatal)
                    self._lose(sorted(self._inflight), reason)
                    now = wire.clock_ns()
                    for f, _, t_in in batch:
                        self._resolved[f] = FrameOutcome(f, "lost", reason)
                        self.metrics.frame_done(f, False, t_in, now, reason)
                    batch = []
                    while self._order:
                        yield self._resolved.pop(self._order.popleft())
                    raise self._fatal
                paused = self._resume_restarted()
                if not paused:
                    while not exhausted:
                        room = window - len(self._inflight) - len(batch)
                        if room <= 0 and c.policy == "every_frame":
                            break
                        self._serve_meanwhile()
                        if self._order and self._order[0] in self._resolved:
                            break  # results came back meanwhile: hand them out first
                        try:
                            item = next(src)
                        except StopIteration:
                            exhausted = True
                            break
                        frame, cent = self._frame_of(item)
                        self._order.append(frame)
                        now = wire.clock_ns()
                        if room <= 0:  # latency policy: no credit, the frame is dropped
                            reason = (f"dropped: {window} frames in flight fill the credit "
                                      "window (policy latency)")
                            self._resolved[frame] = FrameOutcome(frame, "lost", reason)
                            self.metrics.frame_done(frame, False, now, now, reason)
                            break
                        batch.append((frame, cent, now))
                        if len(batch) == c.batch_frames:
                            self._send_batch(batch)
                            batch = []
                        if c.policy == "latency":
                            break  # serve the sockets between the frames of a live source
                    if batch and (exhausted or len(self._inflight) + len(batch) >= window):
                        self._send_batch(batch)
                        batch = []
                while self._order and self._order[0] in self._resolved:
                    yield self._resolved.pop(self._order.popleft())
                if exhausted and not batch and not self._inflight and not self._order:
                    return
                busy = not paused and not exhausted and \
                    len(self._inflight) + len(batch) < window
                self._pump(0.0 if busy else c.heartbeat_interval_s / 2)
        finally:
            self._running = False
            now = wire.clock_ns()
            reason = "abandoned: the stream was closed before its result came back"
            for fr in self._inflight.values():
                self.metrics.frame_done(fr.frame, False, fr.t_in_ns, now, reason)
            for f, _, t_in in batch:
                self.metrics.frame_done(f, False, t_in, now, reason)
            if self._inflight and self._fatal is None and not self._closed:
                # the consumer stopped early (or an exception): every node forgets these frames
                self._broadcast_lost(sorted(self._inflight), "abandoned by the coordinator")
            self._inflight.clear()
            self._order.clear()
            self._resolved.clear()

    # -- end ---------------------------------------------------------------------------------

    def close(self) -> None:
        """STOP every node, wait, kill what is left, close the fork server and the sockets."""
        if self._closed:
            return
        self._closed = True
        if self._later_failures:
            logger.error("%d more node failures after the first (every one is in the run's "
                         "metrics, failures)", self._later_failures)
        try:
            if self.spawners and self.ctx is not None:
                self._stop_nodes()
        except BaseException as exc:  # a second Ctrl-C, a dead fork server: kill below
            logger.warning("orderly stop interrupted (%s): killing the nodes",
                           type(exc).__name__)
        finally:
            try:
                # nodes still there: killed here while their parent still holds them (their
                # pids cannot be reused), else by the fork server and its process group below
                alive = {h: s.alive() for h, s in self.spawners.items()}
                for state in self._nodes.values():
                    if alive.get(state.place.host) and state.pid and \
                            state.phase not in ("exited",):
                        self.spawners[state.place.host].kill_node(state.pid)
                for host, spawner in self.spawners.items():
                    try:
                        spawner.close(timeout_s=5.0)
                    finally:
                        if host == LOCAL:
                            self.metrics.forkserver.update(spawner.bye)
                        elif self.metrics is not None:
                            self.metrics.hosts.setdefault(host, {})["bye"] = dict(spawner.bye)
            finally:
                for s in self._socks:
                    s.close(linger=self.config.linger_ms)
                if self._auth is not None:
                    self._auth.stop()
                if self.ctx is not None:
                    self.ctx.term()
                if self.topology is not None:
                    self.topology.remove()
                if self.metrics is not None and self._ru0 is not None:
                    ru = resource.getrusage(resource.RUSAGE_SELF)
                    self.metrics.coordinator.update(
                        cpu_s=ru.ru_utime + ru.ru_stime - self._ru0, maxrss_kb=ru.ru_maxrss)

    def _stop_nodes(self):
        stop = wire.encode_control("stop", SOURCE, reason="end of run")
        for n, state in self._nodes.items():
            if state.phase in ("ready", "running", "spawning"):
                self._to_node(n, stop)
                state.phase = "stopping"
        deadline = time.monotonic() + self.config.stop_timeout_s
        self._wait_exits(deadline)
        left = [n for n, s in self._nodes.items() if s.phase == "stopping"]
        if left:
            logger.warning("%d nodes did not exit within %.1f s of STOP (first: node %d): "
                           "killing them", len(left), self.config.stop_timeout_s, left[0])
            for n in left:
                self._nodes[n].phase = "dying"
                self._kill(self._nodes[n])
        self._wait_exits(time.monotonic() + 1.0)

    def _wait_exits(self, deadline):
        while time.monotonic() < deadline and any(
                s.phase in ("stopping", "dying") and s.pid and self.spawners[s.place.host].alive()
                for s in self._nodes.values()):
            self._pump_stopping(min(0.05, max(deadline - time.monotonic(), 0.0)))

    def _pump_stopping(self, timeout_s):
        events = dict(self.poller.poll(max(0, int(timeout_s * 1000))))
        if self.ctrl in events:
            self._drain_control()
        if self.sink in events:
            while True:  # results after the end: dropped
                try:
                    recv_parts(self.sink)
                except zmq.Again:
                    break
        if self.spawners:
            for host, note in self._notices():
                if "exit" in note:
                    state = self._nodes.get(note["exit"])
                    if state is None:
                        continue
                    self.metrics.nodes[state.place.id].exit_codes.append(note["returncode"])
                    if note["pid"] == state.pid:
                        state.returncode = note["returncode"]
                        state.phase = "exited"
                        if state.failure is not None and state.failure.returncode is None:
                            state.failure.returncode = note["returncode"]
                elif "bye" in note and host == LOCAL:
                    self.metrics.forkserver.update(note)


def _load_factor() -> float:
    """Runnable processes per core over the last minute (>= 1): how much longer than on a quiet
    machine a process may wait for a core."""
    try:
        return max(1.0, os.getloadavg()[0] / usable_cores())
    except OSError:
        return 1.0
