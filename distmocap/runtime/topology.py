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
- Several hosts (``[[runtime.workers]]``, tcp only): each worker (``distmocap worker``) runs a
  share of the nodes, placed by `place_nodes` (explicit ``nodes`` lists, then whole subtrees per
  worker or each level dealt round-robin). A node on a worker binds ``tcp://*:port`` there (the
  worker may narrow ``*`` to its ``--bind-host``) and its peers connect to
  ``tcp://<worker advertise>:port``; nodes reach the coordinator at ``advertise`` (default
  ``host``), which may differ from the address it binds (``0.0.0.0`` in a container).

Every node endpoint is known before the node starts (deterministic paths and ports), so a node
binds and connects everything at start-up, before it reports READY, and a restarted node binds
the same endpoint again: its peers reconnect by themselves.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

from ..errors import ConfigError
from .config import (  # the config of a topology, importable from here too
    LOCAL,
    NODES_PER_CORE_AT_DEFAULTS,
    SCALED_TIMINGS,
    RuntimeConfig,
    WorkerConfig,
    scaled_for,
    usable_cores,
)

__all__ = ["IPC_PATH_MAX", "LOCAL", "NODES_PER_CORE_AT_DEFAULTS", "SCALED_TIMINGS", "SINK",
           "SOURCE", "NodePlace", "RuntimeConfig", "Topology", "WorkerConfig", "place_nodes",
           "scaled_for", "usable_cores"]

SOURCE = -1
"""Sender id of the coordinator's camera data (the children ``("camera", c)`` of leaf nodes)."""
SINK = -1
"""Parent id of the root: the coordinator's sink."""
IPC_PATH_MAX = 100
"""Longest ipc:// path accepted (the kernel's limit, sun_path, is 107 bytes on Linux)."""


def place_nodes(plan, config: RuntimeConfig) -> dict:
    """Which host runs each node: ``{node id: worker name}`` (every node on "local" without
    workers).

    Explicit ``nodes`` lists first. Then ``placement = "subtrees"``: the tree is cut into at
    least as many whole subtrees as there are workers (splitting the largest subtree until there
    are enough), the subtrees go largest first to the least loaded worker (by node count), and
    each node above the cut goes to the worker of its larger child. ``"round_robin"``: the nodes
    of each level, in id order, are dealt across the workers in turn.
    """
    n_nodes = len(plan.nodes)
    if not config.workers:
        return {i: LOCAL for i in range(n_nodes)}
    names = config.worker_names
    hosts: dict = {}
    for name, w in zip(names, config.workers):
        for n in w.nodes:
            if n >= n_nodes:
                raise ConfigError(f"runtime.workers: worker {name!r} names node {n}; the plan "
                                  f"has {n_nodes} nodes (0..{n_nodes - 1})")
            if n in hosts:
                raise ConfigError(f"runtime.workers: node {n} is placed on both {hosts[n]!r} "
                                  f"and {name!r}")
            hosts[n] = name
    load = {name: sum(1 for h in hosts.values() if h == name) for name in names}
    children = [[ref for kind, ref in n.children if kind == "node"] for n in plan.nodes]
    if config.placement == "round_robin":
        turn = 0
        for level in sorted({n.level for n in plan.nodes}):
            for n in plan.nodes:
                if n.level == level and n.id not in hosts:
                    hosts[n.id] = names[turn % len(names)]
                    turn += 1
        return hosts
    size = [0] * n_nodes
    for n in plan.nodes:  # plan order is topological: children before parents
        size[n.id] = 1 + sum(size[c] for c in children[n.id])
    frontier, upper = [plan.nodes[-1].id], []
    while len(frontier) < len(names):
        splittable = [f for f in frontier if children[f]]
        if not splittable:
            break
        big = max(splittable, key=lambda f: size[f])
        frontier.remove(big)
        upper.append(big)
        frontier.extend(children[big])

    def subtree(root):
        out, todo = [], [root]
        while todo:
            n = todo.pop()
            out.append(n)
            todo.extend(children[n])
        return out

    for root in sorted(frontier, key=lambda f: (-size[f], f)):
        free = [n for n in subtree(root) if n not in hosts]
        if not free:
            continue
        target = min(names, key=lambda name: (load[name], names.index(name)))
        for n in free:
            hosts[n] = target
        load[target] += len(free)
    for n in reversed(upper):  # deepest first: its children are placed
        if n not in hosts:
            hosts[n] = hosts[max(children[n], key=lambda c: size[c])]
    return hosts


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
    host : str, where the process runs ("local": the coordinator's fork server, else a worker's
        name)
    bind_endpoint : str or None, what the node binds when it differs from `endpoint` (a node on
        a worker binds ``tcp://*:port``; its peers connect to `endpoint`)
    """

    id: int
    level: int
    children: tuple
    cameras: tuple
    parent: int
    endpoint: str
    source_endpoint: str | None
    host: str = LOCAL
    bind_endpoint: str | None = None

    @property
    def binds(self) -> str:
        """The endpoint the node's bound data socket binds."""
        return self.bind_endpoint or self.endpoint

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

    @property
    def hosts(self) -> tuple:
        """Host names that run nodes, "local" first if any node runs here."""
        seen = dict.fromkeys(n.host for n in self.nodes)
        return tuple(sorted(seen, key=lambda h: (h != LOCAL, h)))

    @classmethod
    def from_plan(cls, plan, config: RuntimeConfig, hosts=None) -> Topology:
        """Place `plan` on processes.

        Parameters
        ----------
        plan : distmocap.plan.tree.Plan
        config : RuntimeConfig
        hosts : dict node id -> host name ("local" or a worker's name), or None for
            `place_nodes` (the config's workers and placement)

        Returns
        -------
        Topology; for ipc the per-run socket folder is created (`remove` deletes it).
        """
        hosts = place_nodes(plan, config) if hosts is None else dict(hosts)
        workers = dict(zip(config.worker_names, config.workers))
        unknown = sorted(i for i, h in hosts.items() if h != LOCAL and h not in workers)
        if unknown:
            raise ConfigError(f"runtime: node {unknown[0]} is placed on host "
                              f"{hosts[unknown[0]]!r}, which is not one of the workers "
                              f"({', '.join(workers) or 'none configured'})")
        if any(h != LOCAL for h in hosts.values()) and config.transport != "tcp":
            raise ConfigError("runtime: nodes on other hosts need transport = \"tcp\"")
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

        def endpoint(name: str, offset: int, host: str) -> tuple:
            """A node's endpoint (offset from port_base) and what it binds, if different."""
            if config.transport == "ipc":
                return "ipc://" + os.path.join(run_dir, name), None
            port = config.port_base + offset
            if host == LOCAL:
                bound = f"tcp://{config.host}:{port}"
                connect = f"tcp://{config.connect_host}:{port}"
                return connect, (bound if bound != connect else None)
            return f"tcp://{workers[host].connect_host}:{port}", f"tcp://*:{port}"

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
            host = hosts.get(n.id, LOCAL)
            connect, bound = endpoint(str(n.id), n.id, host)
            places.append(NodePlace(
                id=n.id, level=n.level, children=tuple(n.children), cameras=tuple(n.cameras),
                parent=parents[n.id] if parents[n.id] >= 0 else SINK,
                endpoint=connect, source_endpoint=source, host=host, bind_endpoint=bound))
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
