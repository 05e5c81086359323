"""The coordinator's sockets and keys, and the endpoints each node is told to connect to.

`RunSockets.open` binds the coordinator's own sockets before any node starts: the control
ROUTER, the sink PULL (or, with ``bind = "sender"``, the PUSH sockets of the source), so that
ephemeral tcp ports are known and handed to the nodes (`node_spec`). With ``runtime.secret_key``
every socket is CURVE-authenticated (`distmocap.runtime.keys`) and a ZAP handler admits the run's
hosts only.
"""

from __future__ import annotations

import logging

import numpy as np
import zmq

from ..errors import ConfigError
from .node import NodeSpec
from .topology import LOCAL, SINK

__all__ = ["RunSockets"]

logger = logging.getLogger(__name__)


class RunSockets:
    """The sockets of one run (see the module docstring).

    Attributes (after `open`)
    -------------------------
    ctx : zmq.Context
    ctrl : ROUTER, every node's control messages (identity: `node.identity_of`)
    sink : PULL, the root's results
    sources : dict leaf id -> PUSH, the centroids of each leaf
    leaves : list of the leaf places, in the order of `leaf_of_camera`
    leaf_of_camera : (C,) int64, index into `leaves` of each camera's leaf
    poller : zmq.Poller over ctrl and sink
    keys : CurveKeys or None (tcp with runtime.secret_key); host_keys: host -> public key
    """

    def __init__(self, config, topology):
        self.config = config
        self.topology = topology
        self.ctx = None
        self.keys = None
        self.host_keys: dict = {}
        self._auth = None
        self._socks: list = []
        self.sources: dict = {}
        self.source_endpoints: dict = {}

    def load_keys(self) -> None:
        """The run's CURVE keys: this coordinator's pair and every worker's public key;
        one-line ConfigError naming a missing or malformed file."""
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

    def socket(self, kind, server=False, peer=None):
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

    def open(self) -> None:
        c = self.config
        top = self.topology
        self.ctx = zmq.Context(io_threads=1)
        self.ctx.linger = c.linger_ms
        if self.keys is not None:  # the ZAP handler first: it admits the run's hosts only
            from .keys import Authenticator

            self._auth = Authenticator(self.ctx, sorted(set(self.host_keys.values())))
        self.ctrl = self.socket(zmq.ROUTER, server=True)
        self.ctrl.setsockopt(zmq.ROUTER_HANDOVER, 1)
        self.ctrl.rcvhwm = 0
        self.ctrl.sndhwm = 100000
        self.control_endpoint = self._bind(self.ctrl, top.control_endpoint, "control")
        self.sink = self.socket(zmq.PULL, server=top.bind == "receiver", peer=top.root.host)
        self.sink.rcvhwm = c.hwm
        self.sink.setsockopt(zmq.MAXMSGSIZE, c.max_message_bytes)
        if top.bind == "receiver":
            self.sink_endpoint = self._bind(self.sink, top.sink_endpoint, "sink")
        else:
            self.sink_endpoint = None
            self.sink.connect(top.root.endpoint)
        for leaf in top.leaves:
            s = self.socket(zmq.PUSH, server=top.bind == "sender", peer=leaf.host)
            s.sndhwm = c.hwm
            if top.bind == "receiver":
                s.connect(leaf.endpoint)
            else:
                self.source_endpoints[leaf.id] = self._bind(s, leaf.source_endpoint,
                                                            f"source of node {leaf.id}")
            self.sources[leaf.id] = s
        self.leaves = top.leaves
        leaf_index = np.full(top.n_cameras, -1, np.int64)
        for i, leaf in enumerate(self.leaves):
            leaf_index[list(leaf.camera_children)] = i
        self.leaf_of_camera = leaf_index
        self.poller = zmq.Poller()
        self.poller.register(self.ctrl, zmq.POLLIN)
        self.poller.register(self.sink, zmq.POLLIN)

    def node_spec(self, place, attempt: int, clock_offset_ns: int) -> NodeSpec:
        """What node `place` is told: where to connect (and, with keys, whom it trusts)."""
        top = self.topology
        p = place
        if top.bind == "receiver":
            connect = (top.node(p.parent).endpoint if p.parent != SINK
                       else self.sink_endpoint,)
        else:
            connect = ((self.source_endpoints[p.id],) if p.id in self.source_endpoints else ()) \
                + tuple(top.node(c).endpoint for c in p.node_children)
        curve = None
        if self.keys is not None:  # who binds each endpoint it connects to
            if top.bind == "receiver":
                binders = (top.node(p.parent).host if p.parent != SINK else LOCAL,)
            else:
                binders = ((LOCAL,) if p.id in self.source_endpoints else ()) + \
                    tuple(top.node(c).host for c in p.node_children)
            servers = {self.control_endpoint: self.keys.public}
            servers.update((ep, self.host_keys[h]) for ep, h in zip(connect, binders))
            curve = {"allowed": sorted(set(self.host_keys.values())), "servers": servers}
        return NodeSpec(p, self.config, self.control_endpoint, connect, top.n_cameras,
                        attempt, clock_offset_ns, curve)

    def close(self) -> None:
        """Close every socket (bounded linger), the ZAP handler and the context."""
        for s in self._socks:
            s.close(linger=self.config.linger_ms)
        if self._auth is not None:
            self._auth.stop()
        if self.ctx is not None:
            self.ctx.term()
