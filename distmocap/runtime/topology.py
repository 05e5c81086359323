"""Where the processes of a reconstruction tree live and how their sockets meet.

A `Topology` is a `Plan` placed on processes: per tree node its level, its children (cameras or
nodes), its parent (or the coordinator's sink for the root), the endpoint of the one data socket
it binds, and the host it runs on. Everything that decides who binds, who connects and on which
endpoints comes from a `RuntimeConfig` (the ``[runtime]`` table of a run config), not from code:

- ``bind = "receiver"`` (default): every node binds its data PULL; its children (and, for camera
  children, the coordinator's source PUSH) connect to it; the coordinator binds the sink PULL the
  root pushes to. ``bind = "sender"``: every node binds its data PUSH and its parent connects a
  PULL to each child (the coordinator binds one source PUSH per leaf node and connects its sink
  PULL to the root).
- ``transport = "ipc"`` (default): ``ipc://`` paths in a fresh directory per run (under
  ``ipc_dir``, or the system temp dir). ``transport = "tcp"``: ``tcp://host:port``; node i binds
  ``port_base + i``. The coordinator's sockets (sink, control, sources) bind ephemeral ports
  (``tcp://host:*``) when ``coordinator_port = 0`` — it binds them *before* it starts any node
  and hands the ports it got to the nodes in their specs, so that no port is picked and then
  bound by someone else — or ``coordinator_port + 0, 1, 2 + i`` otherwise.
- The coordinator always binds its control ROUTER; every node connects a DEALER to it.

Every node endpoint is known before the node starts (deterministic paths and ports), so a node
binds and connects everything at start-up, before it reports READY, and a restarted node binds
the same endpoint again: its peers reconnect by themselves.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from typing import Literal

from pydantic import Field, model_validator

from ..config import StrictModel, invalid
from ..errors import ConfigError

__all__ = ["IPC_PATH_MAX", "SINK", "SOURCE", "NodePlace", "RuntimeConfig", "Topology"]

SOURCE = -1
"""Sender id of the coordinator's camera data (the children ``("camera", c)`` of leaf nodes)."""
SINK = -1
"""Parent id of the root: the coordinator's sink."""
IPC_PATH_MAX = 100
"""Longest ipc:// path accepted (the kernel's limit, sun_path, is 107 bytes on Linux)."""


class RuntimeConfig(StrictModel):
    """``[runtime]``: processes, sockets, flow control and failure handling of the process tree."""

    transport: Literal["ipc", "tcp"] = Field(
        "ipc", description="Data and control sockets: ipc:// paths on one host or tcp:// ports.")
    bind: Literal["receiver", "sender"] = Field(
        "receiver", description="Which end of a data edge binds: the receiver (a node binds its "
        "PULL, its children connect) or the sender (a node binds its PUSH, its parent connects).")
    host: str = Field("127.0.0.1", min_length=1, description="Address tcp sockets bind and "
                      "connect to (transport = \"tcp\").")
    port_base: int = Field(0, ge=0, le=65535, description="tcp port of node 0; node i binds "
                           "port_base + i (required with transport = \"tcp\").")
    coordinator_port: int = Field(0, ge=0, le=65535, description="tcp port of the coordinator's "
                                  "sink (control +1, source of node i +2+i); 0 binds ephemeral "
                                  "ports, handed to the nodes at start.")
    ipc_dir: str | None = Field(None, description="Folder of the per-run ipc socket folder "
                                   "(default: the system temp folder).")
    hwm: int = Field(16, ge=1, description="High-water mark of every data socket, messages.")
    credit_window: int = Field(32, ge=1, description="Most frames in flight between source and "
                               "sink (sent, not yet back).")
    batch_frames: int = Field(1, ge=1, description="Frames per data message.")
    reorder_frames: int = Field(64, ge=1, description="Most batches a node holds while waiting "
                                "for its other child; beyond it the oldest is lost (a gap).")
    policy: Literal["every_frame", "latency"] = Field(
        "every_frame", description="every_frame: back-pressure, the source waits for credit, no "
        "frame is dropped. latency: a frame that finds the credit window full is dropped "
        "(reported lost), so latency stays bounded for a live source.")
    on_step_error: Literal["fail", "lose_frames"] = Field(
        "fail", description="A node whose step raises: fail (its last words end the run or "
        "restart it) or lose_frames (the batch is reported lost and the node goes on).")
    max_restarts: int = Field(0, ge=0, description="Node restarts allowed per run before a "
                              "failure ends it with NodeFailed.")
    heartbeat_interval_s: float = Field(0.25, gt=0, description="Heartbeat period of nodes and "
                                        "coordinator, seconds.")
    heartbeat_timeout_s: float = Field(1.0, gt=0, description="A node process without a "
                                       "heartbeat this long is hung (treated as dead), seconds.")
    step_timeout_s: float = Field(60.0, gt=0, description="A node whose loop has not moved "
                                  "this long (one step that never ends) is treated as hung, "
                                  "seconds.")
    stall_timeout_s: float = Field(30.0, gt=0, description="Frames in flight with no result "
                                   "or lost notice at the sink for this long are reported lost "
                                   "(a last resort: the run never hangs), seconds.")
    coordinator_timeout_s: float = Field(10.0, gt=0, description="A node that hears nothing "
                                         "from its coordinator this long exits, seconds.")
    ready_timeout_s: float = Field(30.0, gt=0, description="Time for every node to report "
                                   "READY, seconds.")
    send_timeout_s: float = Field(1.0, gt=0, description="A send blocked this long is logged "
                                  "(every_frame) or its frames lost (latency), seconds.")
    stop_timeout_s: float = Field(3.0, gt=0, description="Time for nodes to exit after STOP "
                                  "before they are killed, seconds.")
    linger_ms: int = Field(100, ge=0, description="Linger of every socket on close, ms.")
    max_message_bytes: int = Field(16 * 2**20, ge=1024, description="Largest message a socket "
                                   "accepts (ZMQ_MAXMSGSIZE) and the decoder's size limit, "
                                   "bytes.")
    stats_interval_s: float = Field(1.0, gt=0, description="How often nodes send their timing "
                                    "records to the coordinator, seconds.")

    node_nice: int = Field(10, ge=0, le=19, description="Niceness added to every node process, "
                           "so that the coordinator (source, sink, watchdog) keeps its share "
                           "of the cores when hundreds of nodes saturate them.")
    preload_kernels: bool = Field(True, description="Import and warm (compile) the "
                                  "reconstruction kernels in the fork server before it forks "
                                  "nodes.")

    @model_validator(mode="after")
    def _consistent(self):
        if self.transport == "tcp" and self.port_base == 0:
            raise invalid("port_base must be set (> 0) with transport = \"tcp\": node i binds "
                          "port_base + i")
        if self.batch_frames > self.credit_window:
            raise invalid(f"batch_frames ({self.batch_frames}) must be <= credit_window "
                          f"({self.credit_window})")
        if self.heartbeat_timeout_s <= self.heartbeat_interval_s:
            raise invalid(f"heartbeat_timeout_s ({self.heartbeat_timeout_s}) must be > "
                          f"heartbeat_interval_s ({self.heartbeat_interval_s})")
        return self


@dataclass(frozen=True)
class NodePlace:
    """One tree node placed on a process.

    Attributes
    ----------
    id : int, plan node id
    level : int, 1 for nodes with only camera children
    children : tuple of ``("camera", c)`` or ``("node", id)``, 1 or 2, in plan order
    cameras : tuple of int, every camera under the node
    parent : int, parent node id, `SINK` (-1) for the root
    endpoint : str, what its bound data socket binds (its PULL with ``bind = "receiver"``, its
        PUSH with ``bind = "sender"``)
    source_endpoint : str or None, the coordinator's source socket of this node (bound by the
        coordinator when ``bind = "sender"`` and the node has camera children; may be
        ``tcp://host:*``, the port the coordinator got is what the node is told)
    host : str, where the process runs ("local": the coordinator's fork server)
    """

    id: int
    level: int
    children: tuple
    cameras: tuple
    parent: int
    endpoint: str
    source_endpoint: str | None
    host: str = "local"

    @property
    def camera_children(self) -> tuple:
        """Camera indices among the children, in plan order."""
        return tuple(ref for kind, ref in self.children if kind == "camera")

    @property
    def node_children(self) -> tuple:
        """Node ids among the children, in plan order."""
        return tuple(ref for kind, ref in self.children if kind == "node")

    @property
    def senders(self) -> tuple:
        """Who sends to this node: `SOURCE` once if it has camera children, then its node
        children (the join slots of its data)."""
        return ((SOURCE,) if self.camera_children else ()) + self.node_children


@dataclass(frozen=True)
class Topology:
    """A plan placed on processes and sockets (see the module docstring).

    Attributes
    ----------
    nodes : tuple of NodePlace, plan order (topological; the last is the root)
    n_cameras : int
    camera_node : tuple of C int, the node each camera's centroids go to
    bind : "receiver" or "sender"
    transport : "ipc" or "tcp"
    run_dir : str or None, the per-run folder of the ipc sockets (None for tcp)
    sink_endpoint : str or None, the sink PULL the coordinator binds (bind = "receiver")
    control_endpoint : str, the control ROUTER the coordinator binds
    """

    nodes: tuple
    n_cameras: int
    camera_node: tuple
    bind: str
    transport: str
    run_dir: str | None
    sink_endpoint: str | None
    control_endpoint: str

    @property
    def root(self) -> NodePlace:
        return self.nodes[-1]

    @property
    def leaves(self) -> tuple:
        """Nodes that receive camera data from the coordinator."""
        return tuple(n for n in self.nodes if n.camera_children)

    @property
    def n_levels(self) -> int:
        return self.root.level

    def node(self, node_id: int) -> NodePlace:
        return self.nodes[node_id]

    @classmethod
    def from_plan(cls, plan, config: RuntimeConfig, hosts=None) -> Topology:
        """Place `plan` on processes.

        Parameters
        ----------
        plan : distmocap.plan.tree.Plan
        config : RuntimeConfig
        hosts : dict node id -> host name, or None for every node on this host ("local").
            Only "local" runs in this version (remote hosts come with `distmocap worker`).

        Returns
        -------
        Topology; for ipc the per-run socket folder is created (`remove` deletes it).
        """
        hosts = dict(hosts or {})
        remote = sorted(i for i, h in hosts.items() if h != "local")
        if remote:
            raise ConfigError(f"runtime: node {remote[0]} is placed on host "
                              f"{hosts[remote[0]]!r}; this version runs every node on the "
                              "local host")
        n_nodes = len(plan.nodes)
        parents = plan.parents
        run_dir = None
        if config.transport == "ipc":
            base = config.ipc_dir if config.ipc_dir is not None else tempfile.gettempdir()
            try:
                run_dir = tempfile.mkdtemp(prefix="dmc-", dir=base)
            except OSError as exc:
                raise ConfigError(f"runtime.ipc_dir: cannot create a socket folder in "
                                  f"{base!r}: {exc.strerror}") from None
            longest = os.path.join(run_dir, f"src{n_nodes - 1}")
            if len(longest) > IPC_PATH_MAX:
                os.rmdir(run_dir)
                raise ConfigError(f"runtime.ipc_dir: socket paths such as {longest!r} are longer "
                                  f"than {IPC_PATH_MAX} characters; choose a shorter folder")

        def endpoint(name: str, offset: int) -> str:
            """A node's endpoint (offset from port_base)."""
            if config.transport == "ipc":
                return "ipc://" + os.path.join(run_dir, name)
            return f"tcp://{config.host}:{config.port_base + offset}"

        def own(name: str, offset: int) -> str:
            """One of the coordinator's endpoints (offset from coordinator_port)."""
            if config.transport == "ipc":
                return "ipc://" + os.path.join(run_dir, name)
            port = "*" if config.coordinator_port == 0 else str(config.coordinator_port + offset)
            return f"tcp://{config.host}:{port}"

        if config.transport == "tcp":
            if config.port_base + n_nodes - 1 > 65535:
                raise ConfigError(f"runtime.port_base: {config.port_base} leaves no room for "
                                  f"{n_nodes} nodes (ports up to "
                                  f"{config.port_base + n_nodes - 1} needed)")
            if config.coordinator_port and config.coordinator_port + 1 + n_nodes > 65535:
                raise ConfigError(f"runtime.coordinator_port: {config.coordinator_port} leaves "
                                  f"no room for the source sockets of {n_nodes} nodes")
        places = []
        for n in plan.nodes:
            has_cameras = any(kind == "camera" for kind, _ in n.children)
            source = own(f"src{n.id}", 2 + n.id) \
                if has_cameras and config.bind == "sender" else None
            places.append(NodePlace(
                id=n.id, level=n.level, children=tuple(n.children), cameras=tuple(n.cameras),
                parent=parents[n.id] if parents[n.id] >= 0 else SINK,
                endpoint=endpoint(str(n.id), n.id), source_endpoint=source,
                host=hosts.get(n.id, "local")))
        return cls(
            nodes=tuple(places), n_cameras=plan.n_cameras, camera_node=tuple(plan.camera_nodes),
            bind=config.bind, transport=config.transport, run_dir=run_dir,
            sink_endpoint=own("sink", 0) if config.bind == "receiver" else None,
            control_endpoint=own("ctrl", 1))

    def remove(self) -> None:
        """Delete the per-run ipc folder and whatever sockets are left in it."""
        if self.run_dir is None or not os.path.isdir(self.run_dir):
            return
        for name in os.listdir(self.run_dir):
            try:
                os.unlink(os.path.join(self.run_dir, name))
            except OSError:
                pass
        try:
            os.rmdir(self.run_dir)
        except OSError:
            pass
