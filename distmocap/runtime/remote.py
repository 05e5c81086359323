"""The coordinator's handle on a `distmocap worker` (`RemoteHost`): the same calls as the local
fork server (`spawner.Spawner`), over a DEALER to the worker's ROUTER. The protocol, the clock
offset estimate and the failures are described in `distmocap.runtime.worker`.
"""

from __future__ import annotations

import io
import json
import logging
import time
import uuid

import zmq

from ..errors import ConfigError, NodeFailed
from . import wire
from .forkserver import STARTUP_LIMIT_S
from .liveness import load_factor
from .preload import rig_to_npz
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

__all__ = ["CLOCK_SAMPLES", "RemoteHost"]

logger = logging.getLogger("distmocap.runtime.worker")

CLOCK_SAMPLES = 16
"""Round trips of the clock offset estimate."""


class RemoteHost:
    """A worker seen from the coordinator: the same calls as a local `ForkServer`.

    Parameters
    ----------
    ctx : zmq.Context of the coordinator
    name : str, the worker's name in the config
    worker : WorkerConfig
    config : RuntimeConfig
    keys : CurveKeys or None, the coordinator's key pair (with ``runtime.secret_key``)
    public_key : str or None, the worker's public key (with `keys`)
    """

    def __init__(self, ctx, name, worker, config, keys=None, public_key=None):
        self.ctx = ctx
        self.keys = keys
        self.public_key = public_key
        self.name = name
        self.address = worker.address
        self.config = config
        self.sock = None
        self.hello: dict = {}
        self.bye: dict = {}
        self.pid = None
        self.clock_offset_ns = 0
        self.clock_rtt_ns = None
        self.last_heard = time.monotonic()
        self._queue: list = []
        self._replies: list = []
        self._lost_why: str | None = None
        self.run_id = uuid.uuid4().hex[:12]
        self.siblings: tuple = (self,)  # every worker of the run: all hear beats while one waits
        self._next_beat = 0.0

    def __repr__(self):
        return f"worker {self.name} ({self.address})"

    # -- start -------------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect and say hello (the answer is awaited by `wait_welcome`)."""
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.linger = self.config.linger_ms
        self.sock.setsockopt(zmq.MAXMSGSIZE, self.config.max_message_bytes)
        if self.keys is not None:
            self.keys.client(self.sock, self.public_key)
        try:
            self.sock.connect(self.address)
        except zmq.ZMQError as exc:
            raise ConfigError(f"runtime.workers: cannot connect to {self.name} at "
                              f"{self.address}: {zmq.strerror(exc.errno)}") from None
        self._send(Hello(self.run_id))

    def wait_welcome(self) -> None:
        try:
            reply = self._wait_for((Welcome, Busy), self.config.worker_timeout_s, "hello")
        except NodeFailed as exc:
            if self.keys is None:
                raise
            raise NodeFailed(f"{exc} (with keys: is it started with --secret-key the pair of "
                             "this worker's public_key, and does its --authorized folder hold "
                             "this coordinator's public key?)") from None
        if isinstance(reply, Busy):
            raise NodeFailed(f"{self} refused this run: {reply.reason}")
        if reply.protocol != wire.PROTOCOL.decode("ascii"):
            raise NodeFailed(f"{self} speaks {reply.protocol}, expected "
                             f"{wire.PROTOCOL.decode('ascii')}")
        self.hello = reply.fields()
        self.pid = reply.pid

    def measure_clock(self, samples: int = CLOCK_SAMPLES) -> None:
        """Estimate this worker's clock offset (module docstring)."""
        best = None
        for _ in range(samples):
            t0 = time.monotonic_ns()
            self._send(Clock(t0))
            while True:
                reply = self._wait_for((Clock,), self.config.worker_timeout_s, "clock")
                if reply.t0_ns == t0 and reply.t_host_ns is not None:
                    break
            t1 = time.monotonic_ns()
            rtt = t1 - t0
            offset = reply.t_host_ns - (t0 + t1) // 2
            if best is None or rtt < best[0]:
                best = (rtt, offset)
        self.clock_rtt_ns, self.clock_offset_ns = best
        logger.info("%s: clock offset %.3f ms (round trip %.3f ms)", self,
                    self.clock_offset_ns / 1e6, self.clock_rtt_ns / 1e6)

    def send_setup(self, rig, plan, program) -> None:
        """Hand the run's rig, plan and program to the worker (answer: `wait_setup`)."""
        rig_blob = plan_blob = b""
        if rig is not None:
            buf = io.BytesIO()
            rig_to_npz(rig, buf)
            rig_blob = buf.getvalue()
        if plan is not None:
            plan_blob = json.dumps(plan.to_dict()).encode("utf-8")
        self._send(Setup(program.to_dict(), self.config.preload_kernels,
                         float(self.config.heartbeat_interval_s),
                         float(self.config.coordinator_timeout_s), rig_blob, plan_blob))

    def wait_setup(self) -> None:
        # the worker beats while its fork server starts (a cold compile on a busy host takes
        # minutes): it fails when it falls silent, not after a fixed time
        reply = self._wait_for((Ready,), STARTUP_LIMIT_S, "setup",
                               silence_s=max(self.config.worker_timeout_s, 60.0))
        if not reply.ok:
            raise NodeFailed(f"{self} cannot set up the run: {reply.error}")
        self.hello.update(preload_s=reply.preload_s if reply.preload_s is not None else 0.0,
                          warm_s=reply.warm_s if reply.warm_s is not None else 0.0)
        self.last_heard = time.monotonic()

    # -- what the coordinator asks of every host -------------------------------------------

    @property
    def pollable(self):
        return self.sock

    def spawn(self, spec) -> None:
        self._send(Spawn(spec.to_dict()))

    def kill_node(self, pid: int) -> None:
        self._send(Kill(int(pid)))

    def beat(self) -> None:
        self._send(Beat())

    def notices(self) -> list:
        """Notices received so far (`Spawned`, `Exited`), oldest first; clears the queue."""
        self._read()
        out, self._queue = self._queue, []
        return out

    def node_verdict(self, live, pid, now) -> str | None:
        """A node of this worker that fell silent. When the worker has gone quiet too, or has
        not yet been heard from for a whole timeout after the node fell silent (their last
        messages may be read far apart on a loaded machine), it is a cut cable, not a hung node
        until the host proves alive: the host is judged (lost after heartbeat_timeout_s of
        silence) rather than the node (None). Else the node's silence, with this machine's
        load (the worker's processes are not visible from here)."""
        c = self.config
        if self.silent_s() > 1.5 * c.heartbeat_interval_s \
                or self.last_heard - live.last_seen < c.heartbeat_timeout_s:
            return None
        return live.verdict(now, None, load_factor())

    def alive(self) -> bool:
        if self._lost_why is not None:
            return False
        if self.silent_s() > self.config.heartbeat_timeout_s:
            self.mark_lost()
            return False
        return True

    def silent_s(self) -> float:
        """Seconds since the worker was last heard from."""
        self._read()
        return time.monotonic() - self.last_heard

    def mark_lost(self) -> None:
        """Declare the worker lost (its nodes went silent with it)."""
        if self._lost_why is None:
            self._lost_why = f"is cut off: nothing heard for {self.silent_s():.1f} s"

    def death_text(self) -> str:
        return f"{self} {self._lost_why or 'is gone'}: its nodes are lost"

    def close(self, timeout_s: float = 5.0) -> None:
        """End the run on the worker (it kills what is left) and wait for its bye."""
        if self.sock is None:
            return
        try:
            if self._lost_why is None:
                self._send(Close("end of run"))
                try:
                    self._wait_for((Bye,), timeout_s, "close")
                except NodeFailed as exc:
                    logger.warning("%s", exc)
        finally:
            self.sock.close(linger=self.config.linger_ms)
            self.sock = None

    def kill(self) -> None:
        if self.sock is not None:
            self._send(Close("killed by the coordinator"))

    # -- plumbing ----------------------------------------------------------------------------

    def _send(self, msg):
        if self.sock is not None and not try_send(self.sock, msg.to_wire()):
            logger.warning("%s: %s not sent (queue full)", self, msg.kind)

    def _read(self):
        while self.sock is not None:
            try:
                parts = recv_parts(self.sock)
            except zmq.Again:
                return
            try:
                msg = decode_worker(parts, peer=str(self))
            except wire.WireError as exc:
                logger.warning("%s", exc)
                continue
            self.last_heard = time.monotonic()
            if isinstance(msg, (Spawned, Exited)):
                self._queue.append(msg)
            elif isinstance(msg, ServerDied):
                self._lost_why = msg.error
            elif not isinstance(msg, Beat):
                if isinstance(msg, Bye):
                    self.bye = msg.usage()
                if isinstance(msg, Refused) and self._lost_why is None:  # it ended the run
                    self._lost_why = f"refused a message and ended the run ({msg.reason})"
                self._replies.append(msg)

    def _wait_for(self, kinds, timeout_s, what, silence_s=None):
        """The first reply of one of the message classes `kinds`; NodeFailed after
        `timeout_s`, or when nothing at all was heard from the worker for `silence_s` (when
        given)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._read()
            for i, item in enumerate(self._replies):
                if isinstance(item, kinds):
                    return self._replies.pop(i)
                if isinstance(item, Refused):
                    self._replies.pop(i)
                    raise NodeFailed(f"{self} refused {what}: {item.reason}")
            now = time.monotonic()
            left = deadline - now
            if left <= 0:
                raise NodeFailed(f"{self} did not answer {what} within {timeout_s:g} s")
            if silence_s is not None and now - self.last_heard > silence_s:
                raise NodeFailed(f"{self} did not answer {what}: nothing heard for "
                                 f"{now - self.last_heard:.0f} s")
            if now >= self._next_beat:  # the run's other workers must not think it is gone
                for host in self.siblings:
                    if host is not self and host.sock is not None:
                        host.beat()
                self._next_beat = now + self.config.heartbeat_interval_s
            self.sock.poll(int(min(left, 0.1) * 1000) + 1)

