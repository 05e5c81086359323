"""Several hosts: a worker daemon that runs a share of a tree's nodes, and its coordinator-side
handle.

``distmocap worker --listen tcp://0.0.0.0:7100`` (`Worker`) waits for a coordinator on a ZeroMQ
ROUTER. A coordinator whose ``[runtime]`` names the worker in ``[[runtime.workers]]`` connects a
DEALER to it (`RemoteHost`) and, per run::

    coordinator                                 worker
    hello(run)                       ->         welcome(pid, host, cpus, protocol) | busy(reason)
    clock(t0) x 16                   ->         clock(t0, t_host)        (the offset estimate)
    setup(program, rig, plan)        ->         starts its own fork server, hands it the run
                                     <-         ready(ok, error?)
    spawn(spec) per node             ->         forks the node there
                                     <-         spawned(node, pid) / exited(node, pid, rc)
                                     <-         server_died(error), when its fork server dies
    beat  (every heartbeat interval) <->        beat
    kill(pid)                        ->         SIGKILL one of its nodes
    close                            ->         kills what is left, bye(cpu, memory)
    (a message it refuses)           <-         refused(reason), and that run ends

The nodes on a worker talk to each other, to nodes on other hosts and to the coordinator over
tcp:// directly; the worker only forks them and reports their exits. Messages are the typed
ones of `wire.workers` (one versioned schema, keyed by ``kind`` like the node messages).

Clock offset: the coordinator sends its clock ``t0``, the worker answers with its own clock
``t_host``, the coordinator reads ``t1`` on receipt; offset = ``t_host - (t0 + t1) / 2``, taken
from the sample with the shortest round trip (its error is at most half that round trip, which
is recorded). Every node on the worker subtracts the offset (`wire.set_clock_offset`), so all
timestamps of a run are on the coordinator's clock and send -> receive times across hosts stay
meaningful.

Failures: a worker that goes silent (cut off, killed, its machine down) for
``heartbeat_timeout_s`` is *lost*: the coordinator names it and its nodes like a dead node, the
frames in flight are reported lost and the run ends with `NodeFailed`. A coordinator that goes
silent for ``coordinator_timeout_s`` makes the worker end that run (kill its nodes; they also
exit by themselves) and wait for the next one. One run at a time: a second coordinator is told
``busy`` while the first one is heard from.

Security (issue 14; docs/runtime.md, "Several hosts"): with ``--secret-key`` and
``--authorized`` the ROUTER is a CURVE server whose ZAP handler admits only the listed
coordinators' keys (a peer without them gets no answer), and the worker's nodes use CURVE on
every socket with the run's keys (`distmocap.runtime.keys`); without keys it listens on loopback
only unless ``--insecure``. Programs come from the registry by exact name (`node.PROGRAMS`,
limited to ``programs``), every message is checked against the schema and every node spec by
`NodeSpec.from_dict` and this worker's limits (`admission.NodePolicy`: ports, private ipc
folder, node count) before use; a refused message is one rate-limited log line
(`admission.Refusals`) and never ends the daemon. Each coordinator's run is a
`worker_session.Session` (its private folder, its fork server and the steps of its setup).
"""

from __future__ import annotations

import logging
import os
import socket
import time

import zmq

from ..errors import ConfigError, NodeFailed
from . import wire
from .admission import RUN_ID, NodePolicy, Refusals
from .keys import Authenticator, is_loopback, load_authorized, load_secret
from .node import DEFAULT_WORKER_PROGRAMS, PROGRAMS, NodeSpec, ProgramRef
from .remote import CLOCK_SAMPLES, RemoteHost  # noqa: F401 (the handle, with its worker)
from .worker_session import Session
from .wire.workers import (
    Beat,
    Busy,
    Bye,
    Clock,
    Close,
    Exited,
    Hello,
    Kill,
    Ready,
    Refused,
    ServerDied,
    Setup,
    Spawn,
    Spawned,
    Welcome,
    decode_worker,
)
from .zmqio import recv_parts, try_send

__all__ = ["CLOCK_SAMPLES", "RemoteHost", "Worker"]  # RemoteHost lives in runtime.remote

logger = logging.getLogger(__name__)

SETUP_TIMEOUT_S = 60.0
"""How long a worker waits for a coordinator that said hello but has not set the run up yet
(the coordinator may be busy starting other hosts)."""
FORKSERVER_START_S = 120.0
"""Time for a run's fork server to start (a cold kernel compile included) and to set up."""
MAX_NODES = 4096
"""Default most nodes of a run alive at once on one worker (``--max-nodes``)."""
DEFAULT_PORTS = (1024, 65535)
"""Default tcp ports a worker's nodes may bind (``--ports``): any unprivileged port."""
_MAX_TEXT = wire.DEFAULT_LIMITS.max_text


class Worker:
    """The ``distmocap worker`` daemon (see the module docstring).

    Parameters
    ----------
    listen : str, the ROUTER endpoint, e.g. ``tcp://0.0.0.0:7100``
    bind_host : str, the address nodes bind their data sockets to (``*``: every interface)
    once : bool, exit after one run
    programs : tuple of str, names of the node programs (`node.PROGRAMS`) this worker runs
    secret_key : path or None, this worker's key file (``NAME.key_secret`` of ``distmocap
        keys``): its ROUTER and its nodes' sockets are CURVE servers, and only the
        coordinators of `authorized` complete a handshake
    authorized : path or None, a folder of the public keys (``*.key``) of the coordinators
        this worker serves (with `secret_key`)
    insecure : bool, listen beyond loopback without keys (a trusted network only)
    max_nodes : int, most nodes of one run alive at once on this worker
    ports : (lo, hi), the tcp ports its nodes may bind (inclusive)
    setup_timeout_s : float, how long after its hello a coordinator may take to set its run
        up (beats do not extend it); then the run's ``coordinator_timeout_s`` applies

    Every message is checked against the worker protocol's schema and the spec of each node
    against `NodeSpec.from_dict` and this worker's limits before it is used; a message that
    fails is refused with one logged line (rate-limited) and, from the run's coordinator, a
    ``refused`` reply that ends its run. Nothing a peer sends stops the daemon.
    """

    def __init__(self, listen: str, bind_host: str = "*", once: bool = False,
                 programs: tuple = DEFAULT_WORKER_PROGRAMS, secret_key=None, authorized=None,
                 insecure: bool = False, max_nodes: int = MAX_NODES,
                 ports: tuple = DEFAULT_PORTS, setup_timeout_s: float = SETUP_TIMEOUT_S):
        unknown = [p for p in programs if p not in PROGRAMS]
        if unknown:
            raise ConfigError(f"worker --allow-program: no program {unknown[0]!r} (there are "
                              f"{', '.join(sorted(PROGRAMS))})")
        if (secret_key is None) != (authorized is None):
            raise ConfigError("worker: --secret-key and --authorized go together (this "
                              "worker's key file and the folder of the coordinators' public "
                              "keys)")
        lo, hi = ports
        if not 1 <= lo <= hi <= 65535:
            raise ConfigError(f"worker --ports: {lo}-{hi} is not a range of tcp ports")
        if max_nodes < 1:
            raise ConfigError(f"worker --max-nodes must be >= 1, got {max_nodes}")
        self.keys = self.authorized = None
        if secret_key is not None:
            self.keys = load_secret(secret_key, "worker --secret-key")
            self.authorized = load_authorized(authorized, "worker --authorized")
        elif not is_loopback(listen) and not insecure:
            raise ConfigError(
                f"worker --listen {listen}: other hosts can reach it and it has no keys; make "
                "them with `distmocap keys --name worker --out keys` (and `distmocap keys "
                "--name coordinator --out keys`), then start it with --secret-key "
                "keys/worker.key_secret --authorized DIR (holding coordinator.key), or give "
                "--insecure on a network you trust")
        self.secret_key = None if secret_key is None else os.path.abspath(secret_key)
        self.insecure = insecure and self.keys is None and not is_loopback(listen)
        self.listen = listen
        self.bind_host = bind_host
        self.once = once
        self.programs = tuple(programs)
        self.max_nodes = int(max_nodes)
        self.ports = (int(lo), int(hi))
        self.setup_timeout_s = float(setup_timeout_s)
        self.session: Session | None = None
        self.runs = 0
        self.refuse = Refusals()
        self.policy = NodePolicy(self.ports, bind_host, self.keys is not None)
        self._stop = False
        self.endpoint: str | None = None

    @property
    def bad_messages(self) -> int:
        """Messages refused so far."""
        return self.refuse.total

    def request_stop(self, *_):
        self._stop = True

    def serve(self, ready=None) -> int:
        """Serve until SIGTERM/SIGINT (or one run with `once`); returns the exit status.

        `ready`, if given, is called with the bound endpoint once the worker listens.
        """
        ctx = zmq.Context(io_threads=1)
        auth = None
        if self.keys is not None:  # the ZAP handler before the socket binds
            auth = Authenticator(ctx, self.authorized)
        sock = ctx.socket(zmq.ROUTER)
        sock.linger = 100
        sock.setsockopt(zmq.ROUTER_HANDOVER, 1)
        sock.setsockopt(zmq.MAXMSGSIZE, wire.DEFAULT_LIMITS.max_message_bytes)
        if self.keys is not None:
            self.keys.server(sock)
        try:
            sock.bind(self.listen)
        except zmq.ZMQError as exc:
            sock.close(0)
            if auth is not None:
                auth.stop()
            ctx.term()
            raise ConfigError(f"worker --listen: cannot bind {self.listen}: "
                              f"{zmq.strerror(exc.errno)}") from None
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.sock = sock
        if self.insecure:
            logger.warning("worker: --insecure: listening on %s without keys; anyone who "
                           "reaches it can run distmocap's node programs here", self.endpoint)
        logger.debug("worker %s (pid %d) listening on %s", socket.gethostname(), os.getpid(),
                     self.endpoint)
        if ready is not None:
            ready(self.endpoint)
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stop:
                server = self.session.server if self.session is not None else None
                fd = server.pollable if server is not None else None
                if fd is not None:
                    poller.register(fd, zmq.POLLIN)
                events = dict(poller.poll(100))
                if sock in events:
                    self._drain()
                if server is not None:
                    if self.session is not None and self.session.setting_up is not None:
                        self._advance_setup(self.session)
                    else:
                        self._forward(server)
                    poller.unregister(fd)
                self._tick()
                self.refuse.flush(time.monotonic())
                if self.once and self.runs and self.session is None:
                    break
        finally:
            self._end_session("the worker stops")
            sock.close(100)
            if auth is not None:
                auth.stop()
            ctx.term()
        return 0

    # -- messages ----------------------------------------------------------------------------

    def _drain(self, budget=1000):
        for _ in range(budget):
            try:
                parts = recv_parts(self.sock)
            except zmq.Again:
                return
            try:
                self._message(parts[0], parts[1:])
            except Exception as exc:  # noqa: BLE001 - even refusing failed: one line, go on
                logger.error("worker: internal error on a message: %s: %s", type(exc).__name__,
                             str(exc).splitlines()[0] if str(exc) else "")

    def _message(self, ident, parts):
        try:
            msg = decode_worker(parts)
        except wire.WireError as exc:
            # a peer of another version is told so (in this version's words) even before its
            # hello: its log then names both versions
            self._refused(ident, None, str(exc), tell="worker protocol v" in str(exc))
            return
        try:
            self._handle(ident, msg)
        except Exception as exc:  # noqa: BLE001 - a bug must not end the daemon either
            self._refused(ident, msg.kind, f"internal error {type(exc).__name__}: {exc}")

    def _refused(self, ident, kind, reason, tell=False):
        """Refuse a message: one line (rate-limited); the run's own coordinator is told and its
        run ends (a coordinator of this protocol sends nothing the schema refuses); another
        peer is told only when `tell`."""
        s = self.session
        mine = s is not None and s.ident == ident
        self.refuse(f"{kind or 'a message'} from {'the run' if mine else 'a peer'}"
                    f"{f' {s.run}' if mine else ''}: {reason}")
        if mine or tell:
            self._reply(ident, Refused(reason[:_MAX_TEXT]))
        if mine:
            self._end_session(f"refused: {reason}")

    def _reply(self, ident, msg):
        try_send(self.sock, msg.to_wire(), ident)

    def _handle(self, ident, msg):
        s = self.session
        if isinstance(msg, Hello):
            self._on_hello(ident, msg)
            return
        if s is None or s.ident != ident:
            if isinstance(msg, Close):  # a run that ended here already: nothing is left
                self._reply(ident, Bye())
            elif not isinstance(msg, Beat):
                self.refuse(f"{msg.kind} from a peer that did not say hello")
            return
        s.last_heard = time.monotonic()
        handler = self._handlers.get(type(msg))
        if handler is None:
            self._refused(ident, msg.kind, "not a message a coordinator sends")
        else:
            handler(s, msg)

    @property
    def _handlers(self):
        """What a coordinator sends, once it said hello (`Hello` is `_on_hello`)."""
        return {Clock: self._on_clock, Setup: self._setup, Spawn: self._spawn,
                Kill: self._on_kill, Close: self._on_close, Beat: self._on_beat}

    def _on_hello(self, ident, msg: Hello):
        s = self.session
        if RUN_ID.fullmatch(msg.run) is None:
            self._refused(ident, "hello", f"run id {msg.run!r} is not 1 to 64 letters, digits, "
                          "'_', '.' or '-'", tell=True)
            return
        if s is not None and s.ident != ident:
            if time.monotonic() - s.last_heard < s.coordinator_timeout_s:
                self._reply(ident, Busy(f"busy with run {s.run}"))
                return
            self._end_session("a new coordinator took over")
        if self.session is None:
            self.session = Session(ident, msg.run, self.setup_timeout_s)
            logger.info("run %s: coordinator connected", msg.run)
        self._reply(ident, Welcome(os.getpid(), socket.gethostname()[:64], os.cpu_count() or 1,
                                   wire.PROTOCOL.decode("ascii")))

    def _on_clock(self, s, msg: Clock):
        self._reply(s.ident, Clock(msg.t0_ns, wire.host_clock_ns()))

    def _on_kill(self, s, msg: Kill):
        if msg.pid in s.pids and s.server is not None:
            s.server.kill_node(msg.pid)

    def _on_close(self, s, msg: Close):
        bye = self._end_session(msg.reason or "end of run")
        self._reply(s.ident, Bye(**bye))

    def _on_beat(self, s, msg: Beat):
        pass

    def _setup(self, s, msg: Setup):
        if s.server is not None:
            self._refused(s.ident, "setup", "this run was set up already")
            return
        try:
            ref = ProgramRef.from_dict(msg.program)
        except ValueError as exc:
            self._refused(s.ident, "setup", str(exc))
            return
        if ref.name not in self.programs:
            self._refused(s.ident, "setup", f"program {ref.name!r} is not allowed on this "
                          f"worker (it runs {', '.join(self.programs)}; see distmocap worker "
                          "--allow-program)")
            return
        try:
            # the fork server starts (and compiles, maybe for many seconds) while this loop
            # goes on serving: `_advance_setup` takes it through hello and setup
            s.set_up(msg, ref.to_dict(), FORKSERVER_START_S)
        except (NodeFailed, OSError) as exc:
            self._setup_failed(s, exc)

    def _advance_setup(self, s):
        """One step of a run's setup, when its fork server has answered (`Session.advance`):
        at the end, ``ready`` to the coordinator."""
        try:
            ready = s.advance(self.secret_key)
        except (NodeFailed, OSError) as exc:
            self._setup_failed(s, exc)
            return
        if ready is not None:
            self._reply(s.ident, ready)

    def _setup_failed(self, s, exc):
        logger.error("run %s: setup failed: %s", s.run, exc)
        self._reply(s.ident, Ready(False, str(exc)[:_MAX_TEXT]))
        self._end_session("its setup failed")

    def _spawn(self, s, msg: Spawn):
        spec = msg.spec
        place = spec.get("place")
        node = place.get("id") if isinstance(place, dict) else None
        node = node if type(node) is int and 0 <= node < 2 ** 31 else -1
        try:
            if s.server is None or s.setting_up is not None:
                raise ValueError("spawn before setup")
            if s.live >= self.max_nodes:
                raise ValueError(f"this worker runs at most {self.max_nodes} nodes at once "
                                 "(distmocap worker --max-nodes)")
            parsed = NodeSpec.from_dict(spec)
            self.policy.check(parsed, s.ipc_folder, self.endpoint)
        except ValueError as exc:
            self.refuse(f"spawn of node {node} in run {s.run}: {exc}")
            self._reply(s.ident, Exited(node, 0, 1, str(exc)[:_MAX_TEXT]))
            return
        self.policy.bound_here(spec, parsed.place.binds)
        s.live += 1
        try:
            s.server.spawn_dict(spec)
        except NodeFailed as exc:
            s.live -= 1
            self._reply(s.ident, Exited(node, 0, 1, str(exc)[:_MAX_TEXT]))

    def _forward(self, server):
        s = self.session
        if s is None or s.server is not server:
            return
        for note in server.notices():  # forwarded as they are (the bye: at close)
            if isinstance(note, (Spawned, Exited)):
                s.took(note)
                self._reply(s.ident, note)
        if not server.alive():
            self._reply(s.ident, ServerDied(server.death_text()[:_MAX_TEXT],
                                            server.proc.returncode))
            self._end_session("its fork server died")

    def _tick(self):
        s = self.session
        if s is None:
            return
        now = time.monotonic()
        if s.setting_up is not None:  # its coordinator waits for `ready`: bounded by the start
            s.last_heard = now
        if now - s.last_heard > s.coordinator_timeout_s:
            logger.warning("run %s: nothing heard from the coordinator for %.1f s: ending the "
                           "run", s.run, now - s.last_heard)
            self._end_session("coordinator silent")
            return
        if s.server is None and now > s.setup_by:
            logger.warning("run %s: not set up within %.1f s of its hello: ending the run",
                           s.run, self.setup_timeout_s)
            self._end_session("no setup")
            return
        if now >= s.next_beat:
            self._reply(s.ident, Beat())
            s.next_beat = now + s.heartbeat_interval_s

    def _end_session(self, why) -> dict:
        s, self.session = self.session, None
        if s is None:
            return {}
        bye = s.end()
        self.runs += 1
        logger.info("run %s ended (%s)", s.run, why)
        return bye
