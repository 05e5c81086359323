"""The sockets of one node process (`NodeSockets`), opened after the fork."""

from __future__ import annotations

import zmq

from .spec import identity_of

__all__ = ["BindError", "NodeSockets"]


class BindError(Exception):
    """A node could not bind its endpoint (its last words name it)."""


class NodeSockets:
    """A node's own `zmq.Context` and sockets: the control DEALER to the coordinator, the data
    PULL (`din`) and PUSH (`dout`), one of them bound at the node's endpoint and the other
    connected to its peers (``bind = "receiver"``: `din` binds), all CURVE when the run has
    keys (a ZAP handler admits only the run's keys before anything binds), and a poller over
    the control socket and the parent-alive pipe.

    Parameters
    ----------
    spec : NodeSpec
    alive_fd : int or None, read end of the parent-alive pipe (readable = parent gone)
    """

    def __init__(self, spec, alive_fd: int | None = None):
        self.spec = spec
        self.config = spec.config
        self.alive_fd = alive_fd
        self.socks: list = []
        self.ctx = None
        self.auth = None
        self.ctrl = self.din = self.dout = self.poller = None

    def socket(self, kind, hwm=None):
        s = self.ctx.socket(kind)
        s.linger = self.config.linger_ms
        if hwm is not None:
            s.sndhwm = hwm
            s.rcvhwm = hwm
        self.socks.append(s)
        return s

    def bind(self, sock, endpoint):
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            raise BindError(f"cannot bind {endpoint}: {zmq.strerror(exc.errno)}") from None

    def connect(self, sock, endpoint):
        """Connect `sock`, a CURVE client of the endpoint's host when the run has keys."""
        curve = self.spec.curve
        if curve is not None:
            server = curve["servers"].get(endpoint)
            if server is None:
                raise BindError(f"no public key for {endpoint} in the spec (spec.curve.servers)")
            self.spec.keys.client(sock, server)
        sock.connect(endpoint)

    def open(self):
        """Make the context, bind and connect everything (BindError, zmq.ZMQError)."""
        c = self.config
        self.ctx = zmq.Context(io_threads=1)
        self.ctx.linger = c.linger_ms
        if self.spec.curve is not None:
            if self.spec.keys is None:
                raise BindError("the run has CURVE keys but this host has no key pair")
            from ..keys import Authenticator

            # before any socket binds: without a ZAP handler a CURVE server admits any key
            self.auth = Authenticator(self.ctx, self.spec.curve["allowed"])
        self.ctrl = self.socket(zmq.DEALER)
        self.ctrl.setsockopt(zmq.ROUTING_ID, identity_of(self.spec.node))
        self.ctrl.rcvhwm = 0
        self.ctrl.sndhwm = 10000
        self.connect(self.ctrl, self.spec.control_endpoint)
        self.din = self.socket(zmq.PULL, c.hwm)
        self.din.setsockopt(zmq.MAXMSGSIZE, c.max_message_bytes)
        self.dout = self.socket(zmq.PUSH, c.hwm)
        bound, connecting = (self.din, self.dout) if c.bind == "receiver" else \
            (self.dout, self.din)
        if self.spec.curve is not None:
            self.spec.keys.server(bound)
        self.bind(bound, self.spec.place.binds)
        for ep in self.spec.connect_endpoints:
            self.connect(connecting, ep)
        self.poller = zmq.Poller()
        self.poller.register(self.ctrl, zmq.POLLIN)
        if self.alive_fd is not None:
            self.poller.register(self.alive_fd, zmq.POLLIN)

    def close(self):
        for s in self.socks:
            try:
                s.close(linger=self.config.linger_ms)
            except zmq.ZMQError:
                pass
        if self.auth is not None:
            self.auth.stop()
        if self.ctx is not None:
            self.ctx.term()
