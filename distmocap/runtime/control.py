"""The coordinator's control channel: its ROUTER, to which every node connects a DEALER.

`ControlChannel` sends control messages to nodes (start, stop, lost, heartbeat; a full queue
drops one with a line) and reads what the nodes send: each message is checked against the
sender's routing identity (a node cannot speak for another), decoded (`wire.decode`, every
field checked), and then either counted as a heartbeat of the node's heartbeat thread or handed
to the handler of its kind (`ready`, `heartbeat`, `stats`, `error`, `lost`). A message that
fails is handed to `on_bad` with its node: the coordinator refuses a node that cannot be
understood before START and only counts it later.
"""

from __future__ import annotations

import logging
import time

import zmq

from . import wire
from .lifecycle import LIVE
from .node import identity_of, node_of_identity
from .topology import SOURCE
from .zmqio import recv_parts, send_parts

__all__ = ["ControlChannel"]

logger = logging.getLogger("distmocap.runtime.coordinator")


class ControlChannel:
    """Control messages to and from the nodes of a run (see the module docstring).

    Parameters
    ----------
    sock : the coordinator's control ROUTER (`sockets.RunSockets.ctrl`)
    nodes : Lifecycle, the nodes of the run (a message from another peer is refused)
    metrics : RunMetrics (its ``bad_messages`` counts what is refused)
    limits : wire.Limits

    Attributes
    ----------
    handlers : dict kind -> callable(state, Message), what each control kind means (set by
        the coordinator)
    on_bad : callable(state, reason), a node sent something that cannot be used
    """

    def __init__(self, sock, nodes, metrics, limits, handlers=None, on_bad=None):
        self.sock = sock
        self.nodes = nodes
        self.metrics = metrics
        self.limits = limits
        self.handlers = handlers or {}
        self.on_bad = on_bad
        self.next_heartbeat = 0.0

    def send(self, node_id: int, parts) -> None:
        """One control message to one node (dropped with a line if its queue is full)."""
        try:
            send_parts(self.sock, [identity_of(node_id), *parts])
        except zmq.Again:
            logger.warning("control queue to node %d full; message dropped", node_id)

    def send_control(self, node_id: int, kind: str, **fields) -> None:
        """`send` of a control message of `kind` from the coordinator."""
        self.send(node_id, wire.encode_control(kind, SOURCE, **fields))

    def broadcast(self, states, parts, but: int | None = None) -> None:
        """One message to every node of `states` except node `but`."""
        for state in states:
            if state.id != but:
                self.send(state.id, parts)

    def heartbeats(self, now: float, spawners, interval_s: float) -> None:
        """Every `interval_s`: a heartbeat to every live node and a beat to every host."""
        if now < self.next_heartbeat:
            return
        self.broadcast(self.nodes.in_phase(*LIVE), wire.encode_control("heartbeat", SOURCE))
        for spawner in spawners:
            spawner.beat()
        self.next_heartbeat = now + interval_s

    def drain(self, budget: int = 10000) -> None:
        """Take what the nodes sent (at most `budget` messages)."""
        for _ in range(budget):
            try:
                parts = recv_parts(self.sock)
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
                self.on_bad(state, exc)
                continue
            now = time.monotonic()
            if beat:  # the heartbeat thread: alive, and how far the node loop got
                state.live.heard(now, msg.fields.get("seq") if msg.kind == "heartbeat" else None)
                continue
            state.live.heard(now, loop=True)
            handler = self.handlers.get(msg.kind)
            if handler is None:
                self.on_bad(state, f"unexpected control message {msg.kind!r}")
            else:
                handler(state, msg)

    def drain_for(self, timeout_s: float) -> None:
        """Wait up to `timeout_s` for control messages, and take them."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.sock.poll(int((deadline - time.monotonic()) * 1000) + 1):
                self.drain()
                return
