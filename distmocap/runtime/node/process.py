"""The node process: its loop (`NodeProcess`); its sockets are `sockets.NodeSockets`."""

from __future__ import annotations

import logging
import os
import resource
import socket
import time
import traceback

import numpy as np
import zmq

from ...reconstruct.frame import Centroids, Hypotheses
from .. import wire
from ..topology import SOURCE
from ..zmqio import recv_parts, send_parts
from .heartbeat import _Heartbeat, memory_kb
from .joiner import JoinEvent, Joiner, _Input
from .programs import NodeProgram
from .sockets import BindError, NodeSockets
from .spec import (
    EXIT_COORDINATOR_GONE,
    EXIT_FAILED,
    EXIT_PARENT_GONE,
    EXIT_STOPPED,
    RECORD_COLUMNS,
    NodeSpec,
    _empty_pair,
    child_input,
    limits_of,
)

__all__ = ["BindError", "NodeProcess"]

logger = logging.getLogger("distmocap.runtime.node")


class _Stop(Exception):
    """Internal: leave the node loop with an exit status."""

    def __init__(self, code: int):
        self.code = code


class NodeProcess:
    """The loop of one tree node (see the module docstring). `run` returns the exit status.

    Parameters
    ----------
    spec : NodeSpec
    program : NodeProgram (built from a ProgramRef, usually in the fork server)
    alive_fd : int or None, read end of the parent-alive pipe (readable = parent gone)
    """

    def __init__(self, spec: NodeSpec, program: NodeProgram, alive_fd: int | None = None):
        self.spec = spec
        self.program = program
        self.alive_fd = alive_fd
        self.config = spec.config
        self.node = spec.node
        self.place = spec.place
        self.limits = limits_of(spec.config)
        self.senders = spec.place.senders
        self.joiner = Joiner(self.senders, spec.config.reorder_frames)
        self.records: list = []
        self.counters = {"batches": 0, "frames": 0, "lost_batches": 0, "bad_messages": 0,
                         "step_errors": 0, "send_blocked": 0, "send_dropped": 0,
                         "forwarded_lost": 0, "started": 0}
        self.bad_from: dict = {}
        self.program_stats: dict = {}
        self.started = False
        self.last_coordinator = time.monotonic()
        self.next_stats = 0.0
        self.progress = 0
        self.poll_ms = int(max(spec.config.heartbeat_interval_s, 0.5) * 1000)
        self.net = NodeSockets(spec, alive_fd)
        self.ctrl = self.din = self.dout = self.poller = None
        self.heartbeat: _Heartbeat | None = None

    def _open(self):
        try:
            self.net.open()
        finally:  # a bind that failed: the control socket is there for the last words
            self.ctrl, self.din, self.dout = self.net.ctrl, self.net.din, self.net.dout
            self.poller = self.net.poller

    def _close(self):
        if self.heartbeat is not None:
            self.heartbeat.stop.set()
            self.heartbeat.join(2.0)
        self.net.close()

    # -- control -----------------------------------------------------------------------------

    def _control(self, kind, **fields):
        """Send a control message to the coordinator (dropped if its queue is full)."""
        if self.ctrl is None:  # failed before it could connect: the exit status says it
            return
        try:
            send_parts(self.ctrl, wire.encode_control(kind, self.node, **fields))
        except zmq.Again:
            logger.warning("node %d: control queue full, %s message dropped", self.node, kind)

    def _last_words(self, exc: BaseException, frames=()):
        limit = self.limits.max_text
        self._control("error", frames=tuple(frames), exc_type=type(exc).__name__,
                      reason=str(exc)[:limit] or type(exc).__name__,
                      traceback="".join(traceback.format_exception(exc))[-limit:])

    def _tick(self, now):
        """Progress, stats and coordinator watchdog."""
        self.progress += 1
        if self.records and now >= self.next_stats:
            self._send_stats(final=False)
        # before START the coordinator may be busy starting hundreds of other nodes (its spawn
        # requests wait on the fork server): allow it the time it gives them to become ready
        limit = self.config.coordinator_timeout_s + \
            (0.0 if self.started else self.config.ready_timeout_s)
        if now - self.last_coordinator > limit:
            self._handle_control()  # what waited while this node computed counts as heard
        if now - self.last_coordinator > limit:
            logger.error("node %d: no message from the coordinator for %.1f s, exiting",
                         self.node, now - self.last_coordinator)
            raise _Stop(EXIT_COORDINATOR_GONE)

    def _send_stats(self, final: bool):
        self.next_stats = time.monotonic() + self.config.stats_interval_s
        stats = dict(self.counters)
        if self.heartbeat is not None:
            stats["heartbeats"] = self.heartbeat.sent
        stats.update(duplicates=self.joiner.duplicates, stale=self.joiner.stale,
                     gaps=self.joiner.gaps, mismatched=self.joiner.mismatched,
                     max_pending=self.joiner.max_pending, pending=len(self.joiner),
                     attempt=self.spec.attempt, final=int(final))
        for sender, n in self.bad_from.items():
            stats["bad_from." + ("source" if sender == SOURCE else str(sender))] = n
        for k, v in self.program_stats.items():
            stats["program." + k] = v
        if final:
            ru = resource.getrusage(resource.RUSAGE_SELF)
            stats.update(cpu_user_s=float(ru.ru_utime), cpu_sys_s=float(ru.ru_stime))
            stats.update(memory_kb())
        table = None
        if self.records:
            rec = np.asarray(self.records, dtype=np.int64)
            table = {name: rec[:, i] for i, name in enumerate(RECORD_COLUMNS)}
            self.records = []
        # stats maps are bounded by the schema: keep the counters first
        while len(stats) > self.limits.max_stats:
            stats.popitem()
        self._control("stats", stats=stats, table=table)

    def _handle_control(self):
        while True:
            try:
                parts = recv_parts(self.ctrl)
            except zmq.Again:
                return
            try:
                msg = wire.decode(parts, self.limits)
            except wire.WireError as exc:
                self._bad(SOURCE, exc)
                continue
            if msg.node != SOURCE:
                self._bad(msg.node, f"control message ({msg.kind}) not from the coordinator")
                continue
            self.last_coordinator = time.monotonic()
            handler = self._control_handlers.get(msg.kind)
            if handler is None:
                self._bad(SOURCE, f"unexpected control message {msg.kind!r}")
            else:
                handler(msg)

    def _on_start(self, msg):
        self.started = True
        self.counters["started"] += 1

    def _on_stop(self, msg):
        raise _Stop(EXIT_STOPPED)

    def _on_lost(self, msg):
        # the coordinator gave up these frames (a node failed): forget them everywhere
        self.joiner.purge(max(msg.frames))

    def _on_heartbeat(self, msg):
        pass

    @property
    def _control_handlers(self):
        return {"start": self._on_start, "stop": self._on_stop, "lost": self._on_lost,
                "heartbeat": self._on_heartbeat}

    def _bad(self, sender, reason):
        self.counters["bad_messages"] += 1
        key = sender if sender is not None else "unknown"
        self.bad_from[key] = self.bad_from.get(key, 0) + 1
        n = self.counters["bad_messages"]
        if n <= 5 or n % 100 == 0:
            logger.warning("node %d: bad message #%d from %s: %s", self.node, n,
                           "unknown sender" if sender is None else
                           ("the coordinator" if sender == SOURCE else f"node {sender}"), reason)

    # -- data --------------------------------------------------------------------------------

    def _handle_data(self, budget=64):
        """Take what has arrived (at most `budget` messages, or half a heartbeat interval when
        steps are slow, so that heartbeats and control are never starved)."""
        until = time.monotonic() + self.config.heartbeat_interval_s / 2
        for _ in range(budget):
            if time.monotonic() > until:
                return
            try:
                parts = recv_parts(self.din)
            except zmq.Again:
                return
            t_recv = wire.clock_ns()
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            try:
                msg = wire.decode(parts, self.limits)
                item = self._input(msg, t_recv)
            except wire.WireError as exc:
                self._bad(getattr(exc, "node", None), exc)
                continue
            item.decode_ns = time.perf_counter_ns() - t0
            item.decode_cpu_ns = time.thread_time_ns() - c0
            for event in self.joiner.add(msg.node, msg.frames[0], item):
                self._process(event)

    def _input(self, msg, t_recv) -> _Input:
        """Check a data message against this node's senders and turn it into a join input."""
        sender = msg.node
        if sender not in self.senders:
            raise wire.RejectedMessage(f"node {self.node} has no child {sender}", sender,
                                       msg.kind)
        item = _Input(msg.frames, nbytes=msg.nbytes, transport_ns=t_recv - msg.t_send_ns,
                      t_recv_ns=t_recv)
        if msg.kind == "lost":
            item.lost = msg.fields.get("reason", "lost")
            item.lost_node = msg.fields.get("lost_node", sender)
            return item
        n = self.spec.n_cameras
        if sender == SOURCE:
            if msg.kind != "centroids":
                raise wire.RejectedMessage(f"the source sends centroids, not {msg.kind}",
                                           sender, msg.kind)
            item.payload = (wire.message_centroids(msg, n), None)
        else:
            if msg.kind != "node_output":
                raise wire.RejectedMessage(f"a child node sends node_output, not {msg.kind}",
                                           sender, msg.kind)
            item.payload = child_input(msg, n)
        return item

    def _sides(self, inputs) -> list:
        """The (Centroids, Hypotheses) of each child, in plan order."""
        sides = []
        source = inputs.get(SOURCE)
        for kind, ref in self.place.children:
            if kind == "camera":
                cent = source.payload[0]
                sides.append((cent.take(cent.cam == ref), Hypotheses.empty()))
            else:
                sides.append(inputs[ref].payload)
        if len(sides) == 1:
            sides.append(_empty_pair())
        return sides

    def _process(self, event: JoinEvent):
        if event.kind != "ready":
            reason = event.reason
            lost_node = event.lost_node if event.lost_node is not None else self.node
            if event.kind == "gap":
                reason = f"node {self.node}: {reason} (reorder buffer of " \
                         f"{self.joiner.capacity} batches full)"
            self.counters["lost_batches"] += 1
            self.counters["forwarded_lost"] += 1
            self._forward_lost(event.frames, reason, lost_node)
            self._record(event, 0, 0, 0, 0, 0, lost=1)
            return
        left, right = self._sides(event.inputs)
        t_start = wire.clock_ns()
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        cpu = [0, 0]  # compute, encode: CPU ns of this thread
        try:
            (cent, hyp), stats = self.program.step(self.state, left, right)
            _check_output(cent, hyp)
        except Exception as exc:  # the program's bug or bad input: last words, frames lost
            self.counters["step_errors"] += 1
            self.counters["lost_batches"] += 1
            logger.error("node %d: step failed on frames %s: %s: %s", self.node,
                         list(event.frames), type(exc).__name__, exc)
            self._last_words(exc, event.frames)
            self._forward_lost(event.frames, f"node {self.node}: {type(exc).__name__}: {exc}",
                               self.node)
            cpu[0] = time.thread_time_ns() - c0
            self._record(event, t_start, time.perf_counter_ns() - t0, 0, 0, 0, lost=1, cpu=cpu)
            if self.config.on_step_error == "fail":
                raise _Stop(EXIT_FAILED) from None
            return
        compute_ns = time.perf_counter_ns() - t0
        cpu[0] = time.thread_time_ns() - c0
        for k, v in (stats or {}).items():
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                self.program_stats[k] = self.program_stats.get(k, 0) + v
        t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
        parts = wire.encode_node_output(cent, hyp, event.frames, self.node)
        encode_ns = time.perf_counter_ns() - t1
        cpu[1] = time.thread_time_ns() - c1
        size = wire.parts_nbytes(parts)
        if size > self.config.max_message_bytes:  # the parent would drop it: say so instead
            self.counters["lost_batches"] += 1
            self._forward_lost(event.frames, f"node {self.node}: output of {size} bytes exceeds "
                               f"runtime.max_message_bytes ({self.config.max_message_bytes})",
                               self.node)
            self._record(event, t_start, compute_ns, encode_ns, 0, 0, lost=1, cpu=cpu)
            return
        sent, send_ns = self._send(parts, event.frames)
        self.counters["batches"] += 1
        self.counters["frames"] += len(event.frames)
        self._record(event, t_start, compute_ns, encode_ns, send_ns,
                     wire.parts_nbytes(parts) if sent else 0, lost=0 if sent else 1, cpu=cpu)

    def _record(self, event, t_start, compute_ns, encode_ns, send_ns, out_bytes, lost,
                cpu=(0, 0)):
        self.progress += 1
        ins = [event.inputs.get(s) for s in self.senders] + [None]
        got = [i for i in ins if i is not None]
        t_first = min(i.t_recv_ns for i in got) if got else 0
        t_ready = max(i.t_recv_ns for i in got) if got else 0
        decode_ns = sum(i.decode_ns for i in got)
        row = [event.key, len(event.frames), t_first, t_ready, t_start, compute_ns, encode_ns,
               send_ns, decode_ns, out_bytes]
        for i in ins[:2]:
            row += [i.nbytes, i.transport_ns] if i is not None else [-1, -1]
        row += [lost, cpu[0], cpu[1], sum(i.decode_cpu_ns for i in got)]
        self.records.append(row)

    def _forward_lost(self, frames, reason, lost_node):
        parts = wire.encode_control("lost", self.node, frames=frames,
                                    reason=str(reason)[:self.limits.max_text],
                                    lost_node=lost_node)
        self._send(parts, frames)

    def _send(self, parts, frames):
        """Push to the parent without blocking the loop: while the parent applies back-pressure
        the node keeps serving control and heartbeats. Returns (sent, ns spent)."""
        t0 = time.perf_counter_ns()
        try:
            send_parts(self.dout, parts, copy=False)
            return True, time.perf_counter_ns() - t0
        except zmq.Again:
            pass
        self.counters["send_blocked"] += 1
        deadline = time.monotonic() + self.config.send_timeout_s
        warned = False
        poller = zmq.Poller()
        poller.register(self.dout, zmq.POLLOUT)
        poller.register(self.ctrl, zmq.POLLIN)
        if self.alive_fd is not None:
            poller.register(self.alive_fd, zmq.POLLIN)
        while True:
            now = time.monotonic()
            if now > deadline:
                if self.config.policy == "latency":
                    self.counters["send_dropped"] += 1
                    return False, time.perf_counter_ns() - t0
                if not warned:
                    logger.warning("node %d: parent has not taken frames %s for %.1f s "
                                   "(back-pressure)", self.node, list(frames),
                                   self.config.send_timeout_s)
                warned = True
            events = dict(poller.poll(self.poll_ms))
            self._check_alive(events)
            if self.ctrl in events:
                self._handle_control()
            self._tick(time.monotonic())
            try:
                send_parts(self.dout, parts, copy=False)
                return True, time.perf_counter_ns() - t0
            except zmq.Again:
                pass

    def _check_alive(self, events):
        if self.alive_fd is not None and self.alive_fd in events:
            logger.error("node %d: the fork server is gone, exiting", self.node)
            raise _Stop(EXIT_PARENT_GONE)

    # -- main --------------------------------------------------------------------------------

    def run(self) -> int:
        """Run the node until STOP (0), a failure (1) or a lost coordinator (2, 3)."""
        try:
            return self._run()
        finally:
            self._close()

    def _run(self) -> int:
        wire.set_clock_offset(self.spec.clock_offset_ns)
        try:
            self._open()
        except (BindError, zmq.ZMQError) as exc:
            logger.error("node %d: %s", self.node, exc)
            self._last_words(exc)
            return EXIT_FAILED
        try:
            self.state = self.program.setup(self.spec)
        except Exception as exc:
            logger.error("node %d: setup failed: %s: %s", self.node, type(exc).__name__, exc)
            self._last_words(exc)
            return EXIT_FAILED
        self._control("ready", pid=os.getpid(), host=socket.gethostname())
        self.last_coordinator = time.monotonic()
        self.heartbeat = _Heartbeat(self)
        self.heartbeat.start()
        try:
            # before START only control is read: nothing is processed before every node is ready
            while not self.started:
                events = dict(self.poller.poll(self.poll_ms))
                self._check_alive(events)
                if self.ctrl in events:
                    self._handle_control()
                self._tick(time.monotonic())
            self.poller.register(self.din, zmq.POLLIN)
            while True:
                events = dict(self.poller.poll(self.poll_ms))
                self._check_alive(events)
                if self.ctrl in events:
                    self._handle_control()
                if self.din in events:
                    self._handle_data()
                self._tick(time.monotonic())
        except _Stop as stop:
            if stop.code in (EXIT_STOPPED, EXIT_FAILED):
                self._send_stats(final=True)
            return stop.code


def _check_output(cent, hyp):
    """What the wire refuses to carry, caught where it was made (names the node's program)."""
    if not isinstance(cent, Centroids) or not isinstance(hyp, Hypotheses):
        raise TypeError(f"a program step must return ((Centroids, Hypotheses), stats), got "
                        f"({type(cent).__name__}, {type(hyp).__name__})")
    for name, a in (("centroid uv", cent.uv), ("hypothesis X", hyp.X),
                    ("hypothesis rms_px", hyp.rms_px), ("ray uv", hyp.ray_uv)):
        if a.size and not np.isfinite(a).all():
            raise ValueError(f"program output holds non-finite {name}")
