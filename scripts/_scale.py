"""A scaling model of the pipelined tree: how fast the distributed mode would stream on P cores
spread over H hosts, fed by what this machine measures.

The model (a discrete-event simulation, `simulate`):

- **Work.** Node n's step on a batch of B frames costs ``a_n + b_n B`` ms of CPU: `a_n` and
  `b_n` are fitted to the node's thread CPU time measured in this process at two batch sizes
  (`TreeReconstructor.run_nodes` with ``clock=time.thread_time``: the very steps the node
  processes run). Around each step the runtime costs ``msg_ms`` per message plus
  ``wire_ns_per_byte`` per byte in and out (decode and encode): both fitted to this machine's
  runtime floor (`EmptyProgram` on the same plan, every node's process CPU per message, at two
  batch sizes). The coordinator encodes every leaf's centroid message and decodes the root's
  result at the same per-message and per-byte costs, in one process.
- **Messages.** Each edge's message holds the encoded bytes of the child's output (measured: the
  runtime's wire encoding of every node's output in the same run). A message between two hosts
  takes ``latency + bytes / bandwidth`` of the hop (`HOPS`); on one host the ipc hop.
- **Cores.** Each host has its cores; a ready job (a node's step on one batch, once both
  children's messages have arrived) waits for a free core of its host, first come first
  served; a node is one process, so it runs its batches one after the other.
- **Flow.** The source releases a batch when the credit window has room for its frames (as the
  coordinator does); a frame's latency is its batch's release to the sink's decode of its
  result; throughput = frames / (first release to last result).

`validate` compares the model with a real run of the process tree on this machine; `predict`
runs it for larger rigs and machines.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Hop:
    """A message's way between two processes: fixed latency (s) and bandwidth (bytes/s)."""

    name: str
    latency_s: float
    bytes_per_s: float

    def time_s(self, nbytes: float) -> float:
        return self.latency_s + nbytes / self.bytes_per_s


@dataclass
class TreeCosts:
    """What the simulation needs of one rig's tree (all measured, see the module docstring).

    Attributes
    ----------
    name : scenario name
    children : list over nodes of lists of node ids (the node children; topological order,
        the last node is the root)
    leaf_bytes : (N,) bytes per frame of the centroids the source sends node n (0 for a node
        without camera children)
    out_bytes : (N,) bytes per frame of node n's output message
    step_a_ms, step_b_ms : (N,) node n's step CPU per batch = a + b * B, ms
    msg_ms, wire_ns_per_byte : the runtime around a step: per message, per byte in and out
    coord_a_ms, coord_b_ms : the coordinator's CPU per batch and per leaf node = a + b * B
        (source: frames batched and encoded for every leaf; sink: the root's results decoded
        and split), scaled by the number of leaves
    central_ms : the centralized reconstructor's CPU per frame on the same frames, ms
    cpu_factor, coord_factor : what a real stream's node processes and coordinator spend per
        frame over what the parts above add up to (`calibrate`: one real stream fits them; 1.0
        before)
    """

    name: str
    children: list
    leaf_bytes: np.ndarray
    out_bytes: np.ndarray
    step_a_ms: np.ndarray
    step_b_ms: np.ndarray
    msg_ms: float
    wire_ns_per_byte: float
    coord_a_ms: float
    coord_b_ms: float
    central_ms: float
    levels: list = field(default_factory=list)
    cpu_factor: float = 1.0
    coord_factor: float = 1.0

    @property
    def n_nodes(self) -> int:
        return len(self.children)

    def step_ms(self, node: int, batch: int) -> float:
        return max(0.0, self.step_a_ms[node] + self.step_b_ms[node] * batch)

    def job_ms(self, node: int, batch: int) -> float:
        """A node's whole CPU for one message of `batch` frames: step, runtime, wire."""
        nbytes = batch * (self.leaf_bytes[node] + self.out_bytes[node]
                          + sum(self.out_bytes[c] for c in self.children[node]))
        return self.cpu_factor * (self.step_ms(node, batch) + self.msg_ms
                                  + nbytes * self.wire_ns_per_byte * 1e-6)

    def coordinator_ms(self, batch: int) -> float:
        """The coordinator's CPU for one batch: the floor's cost per leaf message, and the
        decoding of the root's result."""
        leaves = int(np.count_nonzero(self.leaf_bytes))
        return self.coord_factor * (leaves * (self.coord_a_ms + self.coord_b_ms * batch)
                                    + batch * self.out_bytes[-1] * self.wire_ns_per_byte * 1e-6)

    def work_ms_per_frame(self, batch: int) -> float:
        return sum(self.job_ms(n, batch) for n in range(self.n_nodes)) / batch


@dataclass(frozen=True)
class Machine:
    """Hosts, their cores, the hops between processes.

    Attributes
    ----------
    cores : tuple, cores of each host (of each core pool, with `pool_of_host`)
    local, remote : Hop within a host, between hosts
    hosts : tuple or None, the host of each node (None: `subtree_hosts`); the coordinator is
        on host 0
    pool_of_host : tuple or None, the core pool each host draws from (None: its own): network
        namespaces on one machine are hosts to the network and one pool of cores
    """

    cores: tuple
    local: Hop
    remote: Hop
    hosts: tuple | None = None
    pool_of_host: tuple | None = None

    @property
    def n_hosts(self) -> int:
        return len(self.cores) if self.pool_of_host is None else len(self.pool_of_host)

    def pool(self, host: int) -> int:
        return host if self.pool_of_host is None else self.pool_of_host[host]


def subtree_hosts(costs: TreeCosts, n_hosts: int) -> list:
    """Node -> host: whole subtrees per host, as the runtime's ``placement = "subtrees"``
    (`distmocap.runtime.topology.place_nodes`): the largest subtree is split until there are
    as many as hosts, subtrees go largest first to the host with fewest nodes, a node above
    the cut goes with its larger child; the coordinator is on host 0."""
    n = costs.n_nodes
    size = [0] * n
    for i in range(n):
        size[i] = 1 + sum(size[c] for c in costs.children[i])
    frontier, upper = [n - 1], []
    while len(frontier) < n_hosts:
        splittable = [f for f in frontier if costs.children[f]]
        if not splittable:
            break
        big = max(splittable, key=lambda f: size[f])
        frontier.remove(big)
        upper.append(big)
        frontier.extend(costs.children[big])
    host = [None] * n
    load = [0] * n_hosts
    for root in sorted(frontier, key=lambda f: (-size[f], f)):
        target = min(range(n_hosts), key=lambda h: (load[h], h))
        todo = [root]
        while todo:
            k = todo.pop()
            host[k] = target
            load[target] += 1
            todo.extend(costs.children[k])
    for k in reversed(upper):
        host[k] = host[max(costs.children[k], key=lambda c: size[c])]
    return host


@dataclass
class SimResult:
    frames: int
    batch: int
    credit_window: int
    fps: float
    latency_ms: dict
    busy: list  # per host, the fraction of its cores' time spent computing
    cross_host_bytes_per_frame: float


def simulate(costs: TreeCosts, machine: Machine, batch: int, credit_window: int,
             n_frames: int = 400) -> SimResult:
    """Stream `n_frames` frames through the tree on `machine` (see the module docstring)."""
    n = costs.n_nodes
    host = list(machine.hosts) if machine.hosts is not None else \
        subtree_hosts(costs, machine.n_hosts)
    parent = [-1] * n
    for p, kids in enumerate(costs.children):
        for c in kids:
            parent[c] = p
    need = [len(k) + (costs.leaf_bytes[i] > 0) for i, k in enumerate(costs.children)]
    leaves = [i for i in range(n) if costs.leaf_bytes[i] > 0]
    root = n - 1
    n_batches = -(-n_frames // batch)
    sizes = [min(batch, n_frames - k * batch) for k in range(n_batches)]

    free = list(machine.cores)  # idle cores per pool
    ready = [[] for _ in machine.cores]  # per pool, (time ready, seq, job) heaps
    busy = [0.0] * len(machine.cores)
    node_free_at = [0.0] * (n + 1)  # per process (index n: the coordinator)
    arrived = {}
    events = []  # (time, seq, kind, payload)
    seq = 0
    release, done_at = [None] * n_batches, [None] * n_batches
    in_flight = 0
    next_batch = 0
    cross = 0.0

    def push(t, kind, payload):
        nonlocal seq
        seq += 1
        heapq.heappush(events, (t, seq, kind, payload))

    def hop(a, b):
        return machine.local if a == b else machine.remote

    def enqueue(t, proc, k, what):
        nonlocal seq
        h = machine.pool(0 if proc == n else host[proc])
        seq += 1
        heapq.heappush(ready[h], (t, seq, proc, k, what))
        dispatch(t, h)

    def dispatch(t, h):
        while free[h] and ready[h]:
            t_ready, _, proc, k, what = heapq.heappop(ready[h])
            start = max(t, t_ready, node_free_at[proc])
            if start > t:  # its process is still busy with an earlier batch: retry then
                seq_push = (start, proc, k, what)
                push(start, "retry", seq_push)
                continue
            B = sizes[k]
            if what == "source":  # the coordinator's whole CPU for the batch
                dur = costs.coordinator_ms(B) / 1e3
            elif what == "sink":  # counted in the source's share
                dur = 0.0
            else:
                dur = costs.job_ms(proc, B) / 1e3
            free[h] -= 1
            busy[h] += dur
            node_free_at[proc] = t + dur
            push(t + dur, "finish", (h, proc, k, what))

    def try_release(t):
        nonlocal next_batch, in_flight
        while next_batch < n_batches and in_flight + sizes[next_batch] <= max(
                credit_window, sizes[next_batch]):
            k = next_batch
            next_batch += 1
            in_flight += sizes[k]
            release[k] = t
            enqueue(t, n, k, "source")

    def deliver(t, node, k):
        arrived[(node, k)] = arrived.get((node, k), 0) + 1
        if arrived[(node, k)] == need[node]:
            del arrived[(node, k)]
            enqueue(t, node, k, "step")

    try_release(0.0)
    while events:
        t, _, kind, payload = heapq.heappop(events)
        if kind == "retry":
            _, proc, k, what = payload
            enqueue(t, proc, k, what)
        elif kind == "arrive":
            node, k = payload
            if node < 0:
                enqueue(t, n, k, "sink")
            else:
                deliver(t, node, k)
        else:  # finish
            h, proc, k, what = payload
            free[h] += 1
            B = sizes[k]
            if what == "source":
                for leaf in leaves:
                    hp = hop(0, host[leaf])
                    nbytes = B * costs.leaf_bytes[leaf]
                    cross += nbytes if hp is machine.remote else 0.0
                    push(t + hp.time_s(nbytes), "arrive", (leaf, k))
            elif what == "step":
                to = parent[proc]
                hp = hop(host[proc], 0 if to < 0 else host[to])
                nbytes = B * costs.out_bytes[proc]
                cross += nbytes if hp is machine.remote else 0.0
                push(t + hp.time_s(nbytes), "arrive", (to, k))
            else:  # sink
                done_at[k] = t
                in_flight -= B
                try_release(t)
            dispatch(t, h)
    lat = np.array([(done_at[k] - release[k]) * 1e3 for k in range(n_batches)
                    for _ in range(sizes[k])])
    span = max(done_at) - min(release)
    cores_total = [c for c in machine.cores]
    return SimResult(n_frames, batch, credit_window, n_frames / span if span > 0 else np.nan,
                     {"mean": float(lat.mean()), "p50": float(np.median(lat)),
                      "p95": float(np.percentile(lat, 95))},
                     [b / (span * c) for b, c in zip(busy, cores_total)],
                     cross / n_frames)


# --------------------------------------------------------------------------------------------
# Measurement: what the model is fed, on this machine
# --------------------------------------------------------------------------------------------

RUNTIME_TIMEOUTS = {"coordinator_timeout_s": 60.0, "ready_timeout_s": 300.0,
                    "heartbeat_timeout_s": 10.0, "stall_timeout_s": 300.0,
                    "stop_timeout_s": 20.0}
"""Watchdog limits of the measuring runs (hundreds of node processes on 2 cores)."""


def scenario_frames(scenario: str, n_frames: int, sigma_px: float):
    """(rig, centroid tables of `n_frames` generated frames) of a configs/ scenario."""
    import _common as common

    from distmocap.reconstruct.frame import centroids_from_frame
    from distmocap.scene.scenarios import generate_scene, load_scene_config

    path = common.scenario_path(scenario)
    base = load_scene_config(path)
    cfg = load_scene_config(path, {"detection": {"noise_px": sigma_px},
                                   "frames": max(base.frames, n_frames)})
    scene = generate_scene(cfg)
    rig = scene.rig
    tables = []
    for f in range(n_frames):
        fr = scene.frame(f)
        tables.append(centroids_from_frame(fr.frame, fr.cam, fr.uv, rig))
    return rig, tables


def _proc_cpu_each(pids) -> dict:
    """pid -> CPU seconds so far (all threads), from /proc schedstat."""
    import _common as common
    return {pid: common.proc_cpu_s([pid]) or 0.0 for pid in pids}


def measure_tree(scenario: str, sigma_px: float = 0.25, n_frames: int = 16,
                 batches=(1, 8), reps: int = 2) -> dict:
    """The node steps' CPU per batch (fitted a + b B), every edge's bytes per frame, the
    centralized reconstructor's CPU per frame: all in this process, thread CPU time."""
    import time

    from distmocap.plan.affinity import make_plan
    from distmocap.geometry.volume import visibility_grid
    from distmocap.reconstruct.centralized import CentralizedReconstructor
    from distmocap.reconstruct.frame import Centroids, Hypotheses, stack_frames
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.reconstruct.tree import TreeReconstructor
    from distmocap.runtime import wire
    from distmocap.runtime.topology import SOURCE

    rig, tables = scenario_frames(scenario, n_frames, sigma_px)
    params = ReconstructionParams(camera_error_px=sigma_px)
    grid = visibility_grid(rig, None, params.voxel_m)
    plan = make_plan(rig, "affinity", seed=0, grid=grid)
    tree = TreeReconstructor(rig, plan, params, grid)
    central = CentralizedReconstructor(rig, params, grid=grid)
    clock = time.thread_time
    central.reconstruct(tables[0])
    tree.run_nodes(tables[0])
    c0 = clock()
    for t in tables:
        central.reconstruct(t)
    central_ms = (clock() - c0) * 1e3 / len(tables)
    N = len(plan.nodes)
    per_batch = {}
    out_bytes = np.zeros(N)
    for B in batches:
        stacks = [stack_frames(tables[i:i + B])[0] for i in range(0, n_frames - B + 1, B)]
        tree.run_nodes(stacks[0])
        sums = np.zeros(N)
        count = 0
        for _ in range(reps):
            for cent in stacks:
                outputs, stats = tree.run_nodes(cent, clock=clock)
                sums += [s.compute_s for s in stats]
                count += 1
                if B == max(batches):
                    out_bytes += [wire.parts_nbytes(wire.encode_node_output(
                        o.cent, o.hyp, tuple(range(B)), i)) / B for i, o in enumerate(outputs)]
        per_batch[B] = sums / count * 1e3
        if B == max(batches):
            out_bytes /= count
    b1, b2 = min(batches), max(batches)
    slope = (per_batch[b2] - per_batch[b1]) / (b2 - b1)
    intercept = per_batch[b1] - slope * b1
    leaf_bytes = np.zeros(N)
    for node in plan.nodes:
        cams = [ref for kind, ref in node.children if kind == "camera"]
        if cams:
            leaf_bytes[node.id] = np.mean([wire.parts_nbytes(wire.encode_centroids(
                t.take(np.flatnonzero(np.isin(t.cam, cams))), (0,), SOURCE, cams=cams))
                for t in tables])
    children = [[ref for kind, ref in node.children if kind == "node"] for node in plan.nodes]
    empty = wire.parts_nbytes(wire.encode_node_output(Centroids.empty(), Hypotheses.empty(),
                                                      (0,), 0))
    return {"scenario": scenario, "sigma_px": sigma_px, "frames": n_frames, "batches": batches,
            "children": children, "levels": [list(ids) for ids in plan.levels],
            "step_ms": {B: v.tolist() for B, v in per_batch.items()},
            "step_a_ms": intercept.tolist(), "step_b_ms": slope.tolist(),
            "out_bytes": out_bytes.tolist(), "leaf_bytes": leaf_bytes.tolist(),
            "empty_message_bytes": empty, "central_ms": central_ms,
            "plan": plan, "rig": rig, "tables": tables, "params": params}


def measure_runtime(tree_rec: dict, batches=(1, 8), n_frames: int = 160) -> dict:
    """The runtime around a step, from this machine's floor (`EmptyProgram` on the same plan):
    every node's process CPU per message over the stream, regressed on the bytes it decodes
    and encodes per message: ``msg_ms`` + ``wire_ns_per_byte`` x bytes."""
    from distmocap.reconstruct.frame import Centroids, stack_frames
    from distmocap.runtime.coordinator import Coordinator
    from distmocap.runtime.topology import RuntimeConfig

    rig, plan, tables = tree_rec["rig"], tree_rec["plan"], tree_rec["tables"]
    leaf_bytes = np.asarray(tree_rec["leaf_bytes"])
    empty = tree_rec["empty_message_bytes"]
    import time

    rows_x, rows_y, runs, coord_rows = [], [], [], []
    for B in batches:
        config = RuntimeConfig(batch_frames=B, credit_window=2 * B, **RUNTIME_TIMEOUTS)

        def source():
            for f in range(n_frames):
                c = tables[f % len(tables)]
                yield f, Centroids.unchecked(np.full(len(c), f, np.int64), c.cam, c.uv, c.gid)

        with Coordinator(rig, plan, "empty", config) as coord:
            pids = dict(coord.pids)
            before = _proc_cpu_each(pids.values())
            me0 = time.process_time()
            for _ in coord.run(source()):
                pass
            me1 = time.process_time()
            after = _proc_cpu_each(pids.values())
        messages = -(-n_frames // B)
        coord_rows.append((B, (me1 - me0) * 1e3 / messages))
        for node_id, pid in pids.items():
            n_in = len(tree_rec["children"][node_id])
            nbytes = B * leaf_bytes[node_id] + (n_in + 1) * empty
            rows_x.append([1.0, nbytes])
            rows_y.append((after[pid] - before[pid]) * 1e3 / messages)
        runs.append({"batch_frames": B, "nodes_cpu_ms_per_frame":
                     sum(after[p] - before[p] for p in pids.values()) * 1e3 / n_frames})
    (msg_ms, ms_per_byte), *_ = np.linalg.lstsq(np.asarray(rows_x), np.asarray(rows_y),
                                                rcond=None)
    leaves = int(np.count_nonzero(leaf_bytes))
    (b1, c1), (b2, c2) = ((b, c / leaves) for b, c in (coord_rows[0], coord_rows[-1]))
    coord_b = (c2 - c1) / (b2 - b1)
    return {"msg_ms": float(msg_ms), "wire_ns_per_byte": float(ms_per_byte) * 1e6,
            "coord_a_ms": float(c1 - coord_b * b1), "coord_b_ms": float(coord_b),
            "floor_runs": runs}


def tree_costs(tree_rec: dict, runtime_rec: dict) -> TreeCosts:
    return TreeCosts(tree_rec["scenario"], tree_rec["children"],
                     np.asarray(tree_rec["leaf_bytes"]), np.asarray(tree_rec["out_bytes"]),
                     np.asarray(tree_rec["step_a_ms"]), np.asarray(tree_rec["step_b_ms"]),
                     runtime_rec["msg_ms"], runtime_rec["wire_ns_per_byte"],
                     runtime_rec["coord_a_ms"], runtime_rec["coord_b_ms"],
                     tree_rec["central_ms"], tree_rec["levels"])


def calibrate(costs: TreeCosts, run: dict) -> TreeCosts:
    """The costs with `cpu_factor` and `coord_factor` fitted to a real stream (`run`, of
    `measure_distributed`): what its node processes and its coordinator spent per frame over
    what the model's parts add up to at its batching (the parts are measured apart, in this
    process and on the floor; a real node also copies the wire's read-only arrays, warms its
    caches on other data, records its timings...)."""
    import dataclasses
    B = run["batch_frames"]
    nodes = costs.work_ms_per_frame(B) / costs.cpu_factor
    coord = costs.coordinator_ms(B) / B / costs.coord_factor
    return dataclasses.replace(costs, cpu_factor=run["nodes_cpu_ms_per_frame"] / nodes,
                               coord_factor=run["coordinator_cpu_ms_per_frame"] / coord)


def measure_distributed(tree_rec: dict, batch: int, credit_window: int,
                        n_frames: int = 160) -> dict:
    """A real stream through the process tree (the reconstruct program) on this machine:
    throughput and latency, to hold the model against."""
    from distmocap.reconstruct.frame import Centroids
    from distmocap.runtime.coordinator import Coordinator
    from distmocap.runtime.topology import RuntimeConfig

    rig, plan, tables, params = (tree_rec[k] for k in ("rig", "plan", "tables", "params"))
    config = RuntimeConfig(batch_frames=batch, credit_window=credit_window, **RUNTIME_TIMEOUTS)
    program = ("reconstruct", {"params": params.model_dump(mode="json")})

    def source():
        for f in range(n_frames):
            c = tables[f % len(tables)]
            yield f, Centroids.unchecked(np.full(len(c), f, np.int64), c.cam, c.uv, c.gid)

    import time

    with Coordinator(rig, plan, program, config) as coord:
        pids = list(coord.pids.values())
        before = _proc_cpu_each(pids)
        me0 = time.process_time()
        lost = sum(not o.ok for o in coord.run(source()))
        me1 = time.process_time()
        after = _proc_cpu_each(pids)
    m = coord.metrics
    wall = (m.t_last_ns - m.t_first_ns) * 1e-9
    lat = np.array([x for x, ok in zip(m.frames["latency_s"], m.frames["ok"]) if ok]) * 1e3
    return {"batch_frames": batch, "credit_window": credit_window, "frames": n_frames,
            "lost": int(lost), "fps": n_frames / wall,
            "latency_ms": {"mean": float(lat.mean()), "p50": float(np.median(lat)),
                           "p95": float(np.percentile(lat, 95))},
            "nodes_cpu_ms_per_frame": sum(after[p] - before[p] for p in pids) * 1e3 / n_frames,
            "coordinator_cpu_ms_per_frame": (me1 - me0) * 1e3 / n_frames}


# --------------------------------------------------------------------------------------------
# Predictions
# --------------------------------------------------------------------------------------------

BATCHES = (1, 2, 4, 8, 16, 32)
IN_FLIGHT = (1, 2)
CORES = (2, 4, 8, 16, 32, 64, 128, 256)
CORES_PER_HOST = 16


def machine_for(cores: int, hops: dict, cores_per_host: int = CORES_PER_HOST) -> Machine:
    """`cores` cores on hosts of `cores_per_host` (one host when fewer)."""
    n_hosts = max(1, -(-cores // cores_per_host))
    per = [cores // n_hosts + (h < cores % n_hosts) for h in range(n_hosts)]
    return Machine(tuple(per), hops["ipc"], hops["remote"])


SIM_BATCHES = 32
"""Batches each prediction streams: enough for the pipeline's steady state."""


def best_run(costs: TreeCosts, machine: Machine, n_frames: int | None = None,
             latency_budget_ms: float | None = None) -> SimResult | None:
    """The highest-throughput batching (frames per message, batches in flight) whose p95
    latency is within the budget (any, without one); each tried over `n_frames` frames
    (default `SIM_BATCHES` batches)."""
    best = None
    for B in BATCHES:
        for k in IN_FLIGHT:
            r = simulate(costs, machine, B, k * B, n_frames or SIM_BATCHES * B)
            if latency_budget_ms is not None and r.latency_ms["p95"] > latency_budget_ms:
                continue
            if best is None or r.fps > best.fps * 1.001 or (
                    abs(r.fps - best.fps) <= best.fps * 1e-3
                    and r.latency_ms["p95"] < best.latency_ms["p95"]):
                best = r
    return best


def best_replicated(costs: TreeCosts, cores: int, hops: dict, n_frames: int | None = None,
                    latency_budget_ms: float | None = None) -> tuple:
    """A design the runtime does not have yet: R copies of the tree, each on cores / R cores
    (whole hosts when there are several), the source dealing batches to them in turn. A tree
    is a pipeline whose throughput is bounded by its slowest process (the root: one process,
    a step per batch), so beyond some cores only more trees add throughput. Returns (R,
    SimResult of one copy, throughput of all R)."""
    best = (1, None, 0.0)
    R = 1
    while cores // R >= 2:
        r = best_run(costs, machine_for(cores // R, hops), n_frames, latency_budget_ms)
        if r is not None and R * r.fps > best[2] * 1.001:
            best = (R, r, R * r.fps)
        R *= 2
    return best


def bottleneck_ms(costs: TreeCosts, batch: int) -> tuple:
    """(node, its CPU per frame in batches of `batch`, ms): the slowest process of the tree,
    whose rate bounds one tree's throughput."""
    per = [costs.job_ms(n, batch) / batch for n in range(costs.n_nodes)]
    n = int(np.argmax(per))
    return n, per[n]


# --------------------------------------------------------------------------------------------
# Hops: a message's time between two processes, measured
# --------------------------------------------------------------------------------------------

HOP_SIZES = (64, 16_384, 262_144, 1_048_576)
HOP_ROUNDS = 200


def _echo_server(endpoint: str, rounds: int) -> None:
    """PULL a message, PUSH it back on the next port, `rounds` x len(HOP_SIZES) times."""
    import zmq
    ctx = zmq.Context()
    pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
    pull.bind(endpoint)
    push.bind(_next_endpoint(endpoint))
    for _ in range(rounds * len(HOP_SIZES) + 1):
        push.send(pull.recv(copy=False), copy=False)
    pull.close(linger=1000)
    push.close(linger=1000)
    ctx.term()


def _next_endpoint(endpoint: str) -> str:
    if endpoint.startswith("ipc://"):
        return endpoint + ".back"
    head, port = endpoint.rsplit(":", 1)
    return f"{head}:{int(port) + 1}"


def _echo_client(endpoint: str, rounds: int) -> dict:
    """One-way time per message size (half the median round trip), seconds."""
    import time

    import zmq
    ctx = zmq.Context()
    push, pull = ctx.socket(zmq.PUSH), ctx.socket(zmq.PULL)
    push.connect(endpoint)
    pull.connect(_next_endpoint(endpoint))
    push.send(b"x")
    pull.recv()  # both ways connected
    out = {}
    for size in HOP_SIZES:
        body = b"\0" * size
        rtt = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            push.send(body, copy=size < 65536)
            pull.recv(copy=False)
            rtt.append(time.perf_counter() - t0)
        out[size] = float(np.median(rtt)) / 2
    push.close(linger=0)
    pull.close(linger=0)
    ctx.term()
    return out


def _fit_hop(name: str, times: dict) -> Hop:
    """Latency: the smallest message's time; bandwidth: from the two largest messages."""
    sizes = sorted(times)
    (s1, t1), (s2, t2) = (sizes[-2], times[sizes[-2]]), (sizes[-1], times[sizes[-1]])
    return Hop(name, times[sizes[0]], (s2 - s1) / max(t2 - t1, 1e-12))


def measure_hop_local(endpoint: str, rounds: int = HOP_ROUNDS) -> Hop:
    """ipc or tcp loopback: an echo process forked here."""
    import multiprocessing as mp
    proc = mp.get_context("fork").Process(target=_echo_server, args=(endpoint, rounds))
    proc.start()
    try:
        times = _echo_client(endpoint, rounds)
    finally:
        proc.join(30)
        if proc.is_alive():
            proc.kill()
    return _fit_hop(endpoint.split(":", 1)[0], times)


def measure_hop_veth(rounds: int = HOP_ROUNDS) -> Hop | None:
    """tcp between two network namespaces joined by veth cables on a bridge (as the
    multi-host tests build them); None where namespaces are not allowed. Cleans up after
    itself."""
    import json
    import os
    import shutil
    import subprocess
    import sys
    if shutil.which("ip") is None:
        return None

    def ip(*args, check=True):
        return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)

    tag = f"{os.getpid() % 100000}"
    sw, hosts = f"dmcsw{tag}", [f"dmch{i}x{tag}" for i in range(2)]
    addr = [f"10.251.{os.getpid() % 250}.{i + 1}" for i in range(2)]
    made = []
    try:
        if ip("netns", "add", sw, check=False).returncode != 0:
            return None
        made.append(sw)
        ip("-n", sw, "link", "add", "br0", "type", "bridge")
        ip("-n", sw, "link", "set", "br0", "up")
        for i, (ns, a) in enumerate(zip(hosts, addr)):
            cable = f"dmc{i}x{tag}"
            ip("netns", "add", ns)
            made.append(ns)
            ip("link", "add", cable, "type", "veth", "peer", "name", cable + "p")
            ip("link", "set", cable, "netns", sw)
            ip("link", "set", cable + "p", "netns", ns)
            ip("-n", sw, "link", "set", cable, "master", "br0")
            ip("-n", sw, "link", "set", cable, "up")
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "addr", "add", f"{a}/24", "dev", cable + "p")
            ip("-n", ns, "link", "set", cable + "p", "up")
        here = os.path.dirname(os.path.abspath(__file__))
        endpoint = f"tcp://{addr[0]}:7811"
        code = (f"import sys; sys.path.insert(0, {here!r}); import _scale, json; ")
        server = subprocess.Popen(["ip", "netns", "exec", hosts[0], sys.executable, "-c",
                                   code + f"_scale._echo_server({endpoint!r}, {rounds})"])
        try:
            client = subprocess.run(
                ["ip", "netns", "exec", hosts[1], sys.executable, "-c", code +
                 f"print(json.dumps(_scale._echo_client({endpoint!r}, {rounds})))"],
                capture_output=True, text=True, timeout=120, check=True)
        finally:
            server.wait(30)
        times = {int(k): v for k, v in json.loads(client.stdout).items()}
        return _fit_hop("veth", times)
    finally:
        for ns in reversed(made):
            for pid in ip("netns", "pids", ns, check=False).stdout.split():
                try:
                    os.kill(int(pid), 9)
                except ProcessLookupError:
                    pass
            ip("netns", "del", ns, check=False)


class _Lab:
    """Three hosts as network namespaces on one bridge (the coordinator's and two workers'),
    at 10.252.X.1-3; removed, with every process in them, on `remove`."""

    def __init__(self, n_hosts: int = 3):
        import os
        tag = f"{os.getpid() % 100000}"
        self.switch = f"dmcsw{tag}"
        self.hosts = [f"dmch{i}x{tag}" for i in range(n_hosts)]
        self.addr = [f"10.252.{os.getpid() % 250}.{i + 1}" for i in range(n_hosts)]
        self.made = []
        try:
            self._ip("netns", "add", self.switch)
            self.made.append(self.switch)
            self._ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            self._ip("-n", self.switch, "link", "set", "br0", "up")
            for i, (ns, a) in enumerate(zip(self.hosts, self.addr)):
                cable = f"dmc{i}x{tag}"
                self._ip("netns", "add", ns)
                self.made.append(ns)
                self._ip("link", "add", cable, "type", "veth", "peer", "name", cable + "p")
                self._ip("link", "set", cable, "netns", self.switch)
                self._ip("link", "set", cable + "p", "netns", ns)
                self._ip("-n", self.switch, "link", "set", cable, "master", "br0")
                self._ip("-n", self.switch, "link", "set", cable, "up")
                self._ip("-n", ns, "link", "set", "lo", "up")
                self._ip("-n", ns, "addr", "add", f"{a}/24", "dev", cable + "p")
                self._ip("-n", ns, "link", "set", cable + "p", "up")
        except BaseException:
            self.remove()
            raise

    @staticmethod
    def _ip(*args, check=True):
        import subprocess
        return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)

    def remove(self):
        import os
        for ns in reversed(self.made):
            for pid in self._ip("netns", "pids", ns, check=False).stdout.split():
                try:
                    os.kill(int(pid), 9)
                except ProcessLookupError:
                    pass
            self._ip("netns", "del", ns, check=False)
        self.made = []


def measure_netns_run(scenario: str, sigma_px: float, n_frames: int, batch: int,
                      credit_window: int, workdir) -> dict | None:
    """The process tree over two workers in network namespaces (each its own network stack,
    veth cables), the coordinator in a third, as a user runs it (`distmocap worker`,
    `distmocap reconstruct --mode distributed --metrics`); None where namespaces are not
    allowed. Returns throughput, latency, each node's host and the bytes between hosts."""
    import json
    import subprocess
    import sys
    import time
    from pathlib import Path

    import _common as common
    work = Path(workdir)
    cli = [sys.executable, "-m", "distmocap.cli"]
    cap = work / "capture"
    subprocess.run(cli + ["generate", "--config", str(common.scenario_path(scenario)), "--out",
                          str(cap), "--frames", str(n_frames), "--noise-px", str(sigma_px),
                          "--quiet"], check=True, capture_output=True)
    try:
        lab = _Lab(3)
    except Exception:  # noqa: BLE001 - no namespaces here: no such run
        return None
    workers = []
    try:
        for i in (1, 2):
            log = open(work / f"worker{i}.log", "w")
            workers.append(subprocess.Popen(
                ["ip", "netns", "exec", lab.hosts[i], *cli, "worker", "--listen",
                 f"tcp://{lab.addr[i]}:7100", "--insecure"], stdout=log, stderr=log))
        time.sleep(3.0)
        cfg = work / "hosts.toml"
        lines = ["[runtime]", 'transport = "tcp"', 'host = "0.0.0.0"',
                 f'advertise = "{lab.addr[0]}"', "port_base = 6100",
                 f"batch_frames = {batch}", f"credit_window = {credit_window}"]
        lines += [f"{k} = {v}" for k, v in RUNTIME_TIMEOUTS.items()]
        for i in (1, 2):
            lines += ["[[runtime.workers]]", f'name = "host{i}"',
                      f'address = "tcp://{lab.addr[i]}:7100"']
        lines += ["[reconstruction]", f"camera_error_px = {sigma_px}"]
        cfg.write_text("\n".join(lines) + "\n")
        r = subprocess.run(["ip", "netns", "exec", lab.hosts[0], *cli, "reconstruct",
                            "--calibration", str(cap / "calibration.toml"), "--centroids",
                            str(next(cap.glob("centroids.*"))), "--out", str(work / "r.csv"),
                            "--mode", "distributed", "--config", str(cfg), "--metrics",
                            str(work / "m.json"), "--quiet"], capture_output=True, text=True,
                           timeout=1800)
        if r.returncode != 0:
            raise RuntimeError(f"the namespaced run failed: {r.stderr.strip()[-500:]}")
    finally:
        for w in workers:
            w.terminate()
        for w in workers:
            try:
                w.wait(20)
            except subprocess.TimeoutExpired:
                w.kill()
        lab.remove()
    m = json.loads((work / "m.json").read_text())
    hosts = {n["node"]: n["host"] for n in m["nodes"]}
    return {"fps": m["throughput_fps"], "latency_ms": m["latency_ms"], "hosts": hosts,
            "batch_frames": batch, "credit_window": credit_window, "frames": n_frames,
            "lost": m["frames"]["lost"]}


# --------------------------------------------------------------------------------------------
# The bench section: measure, validate, predict, report
# --------------------------------------------------------------------------------------------

VALIDATE = {"scenario": "thesis-256", "batch": 4, "credit_window": 8, "frames": 160}
CALIBRATE = {"batch": 8, "credit_window": 16}
"""The real stream the model's CPU factors are fitted to (`calibrate`); the validation runs
at another batching on one host, and at this one over two namespaced workers."""
PREDICT = ("thesis-256", "thesis-512", "thesis-1024")
RATES_HZ = (100.0, 200.0)
LATENCY_BUDGET_MS = 100.0
TOLERANCE = 0.25  # the issue's: predicted within +-25 % of measured


def _costs_for(tree_rec, runtime):
    return tree_costs(tree_rec, runtime)


def run_scale(sigma_px: float = 0.25, quick: bool = False, netns: bool = True,
              workdir=None, log=print) -> dict:
    """Everything of the section: hops, the validation runs and the predictions (a record)."""
    import tempfile
    from pathlib import Path

    workdir = Path(workdir or tempfile.mkdtemp(prefix="dmc-scale-"))
    log("scale: hops")
    hops = {"ipc": measure_hop_local(f"ipc://{workdir}/hop"),
            "tcp": measure_hop_local("tcp://127.0.0.1:7815")}
    veth = measure_hop_veth()
    hops["veth"] = veth
    hops["remote"] = veth or hops["tcp"]
    v = dict(VALIDATE)
    if quick:
        v["frames"] = 48
    log(f"scale: {v['scenario']}: node steps in this process")
    tree_rec = measure_tree(v["scenario"], sigma_px, n_frames=16)
    log(f"scale: {v['scenario']}: the runtime floor")
    runtime = measure_runtime(tree_rec, n_frames=v["frames"])
    costs = _costs_for(tree_rec, runtime)
    log(f"scale: {v['scenario']}: a real stream on this machine, to calibrate")
    cal_run = measure_distributed(tree_rec, CALIBRATE["batch"], CALIBRATE["credit_window"],
                                  v["frames"])
    costs = calibrate(costs, cal_run)
    log(f"scale: {v['scenario']}: another real stream, to validate")
    measured = measure_distributed(tree_rec, v["batch"], v["credit_window"], v["frames"])
    import os
    cores = len(os.sched_getaffinity(0))
    model = simulate(costs, Machine((cores,), hops["ipc"], hops["remote"]), v["batch"],
                     v["credit_window"], v["frames"])
    validation = [{"run": f"one host, {cores} cores", "measured": measured,
                   "model": model.__dict__}]
    v_net = dict(v, batch=CALIBRATE["batch"], credit_window=CALIBRATE["credit_window"])
    if netns:
        log(f"scale: {v['scenario']}: two workers in network namespaces")
        nets = measure_netns_run(v["scenario"], sigma_px, v["frames"], v_net["batch"],
                                 v_net["credit_window"], workdir / "netns")
        if nets is not None:
            names = {"host1": 1, "host2": 2, "local": 0}
            hosts = tuple(names[nets["hosts"][i]] for i in range(costs.n_nodes))
            m = Machine((cores,), hops["ipc"], hops["remote"], hosts=hosts,
                        pool_of_host=(0, 0, 0))
            model_n = simulate(costs, m, v_net["batch"], v_net["credit_window"], v["frames"])
            validation.append({"run": f"two workers in network namespaces, {cores} cores",
                               "measured": nets, "model": model_n.__dict__})
    predictions = {}
    for name in PREDICT[:1] if quick else PREDICT:
        log(f"scale: {name}: node steps in this process")
        rec = tree_rec if name == v["scenario"] else measure_tree(name, sigma_px,
                                                                  n_frames=8 if quick else 16)
        c = _costs_for(rec, runtime)
        c.cpu_factor, c.coord_factor = costs.cpu_factor, costs.coord_factor
        rows = []
        for P in CORES:
            mach = machine_for(P, hops)
            free = best_run(c, mach)
            budget = best_run(c, mach, latency_budget_ms=LATENCY_BUDGET_MS)
            R, rep, rep_fps = best_replicated(c, P, hops, latency_budget_ms=LATENCY_BUDGET_MS)
            rows.append({"cores": P, "hosts": mach.n_hosts,
                         "distributed": free.__dict__ if free else None,
                         "distributed_budget": budget.__dict__ if budget else None,
                         "replicated": {"trees": R, "fps": rep_fps,
                                        "run": rep.__dict__ if rep else None},
                         "centralized_fps": 1e3 / c.central_ms,
                         "parallel_fps": P * 1e3 / c.central_ms,
                         "centralized_latency_ms": c.central_ms})
        studio = {}
        for rate in RATES_HZ:  # the fewest cores of the rows that stream the rate in budget
            plain = next((r for r in rows if r["distributed_budget"]
                          and r["distributed_budget"]["fps"] >= rate), None)
            rep = next((r for r in rows if r["replicated"]["run"]
                        and r["replicated"]["fps"] >= rate), None)
            studio[rate] = {"cores": plain["cores"] if plain else None,
                            "hosts": plain["hosts"] if plain else None,
                            "run": plain["distributed_budget"] if plain else None,
                            "replicated": {"cores": rep["cores"] if rep else None,
                                           "trees": rep["replicated"]["trees"] if rep else None,
                                           "fps": rep["replicated"]["fps"] if rep else None,
                                           "run": rep["replicated"]["run"] if rep else None},
                            "parallel_cores": int(np.ceil(rate * c.central_ms / 1e3)),
                            "parallel_latency_ms": c.central_ms}
        node, per_frame = bottleneck_ms(c, 8)
        predictions[name] = {"central_ms": c.central_ms, "work_ms_per_frame_b8":
                             c.work_ms_per_frame(8), "nodes": c.n_nodes, "rows": rows,
                             "studio": studio, "bottleneck": {"node": node, "is_root":
                                                              node == c.n_nodes - 1,
                                                              "ms_per_frame_b8": per_frame}}
    return {"sigma_px": sigma_px, "hops": {k: (h.__dict__ if h else None)
                                           for k, h in hops.items()},
            "runtime": {k: v2 for k, v2 in runtime.items()}, "validate": v,
            "calibration": {"run": cal_run, "cpu_factor": costs.cpu_factor,
                            "coord_factor": costs.coord_factor},
            "validation": validation, "predictions": predictions,
            "cores_per_host": CORES_PER_HOST}


def _within(measured, model) -> str:
    r = model / measured if measured else float("nan")
    return f"{r:.2f} ({'within' if abs(r - 1) <= TOLERANCE else 'outside'} +-25 %)"


def report_scale(rec: dict) -> str:
    """The docs/results.md section body (markdown)."""
    import _common as common
    lines = ["## The scaling model: the pipelined tree on many cores and hosts (issue 17)", "",
             common.provenance(), "",
             "A discrete-event simulation (`scripts/_scale.py`, its model in the module's "
             "docstring) fed by what this machine measured in the same run; it predicts "
             "frames/s and latency for P cores on hosts of "
             f"{rec['cores_per_host']}, with whole subtrees per host. It is only as good as "
             "its validation below: read the predictions as the shape of the curves, not as "
             "figures, while the validation is outside +-25 %.", ""]
    h = rec["hops"]
    lines.append("Hops measured here (one-way time of a 64-byte message; bandwidth from 256 KiB "
                 "and 1 MiB messages): " + "; ".join(
                     f"{k} {v['latency_s'] * 1e6:.0f} us, {v['bytes_per_s'] / 1e9:.2f} GB/s"
                     for k, v in h.items() if v and k != "remote") + ". Between hosts the "
                 "model uses the veth hop (a real network is slower: scale its latency and "
                 "bandwidth for yours).")
    rt = rec["runtime"]
    lines += ["", f"Runtime around a step, fitted to this machine's floor (`EmptyProgram`): "
              f"{rt['msg_ms']:.3f} ms per message per node, {rt['wire_ns_per_byte']:.2f} ns "
              f"per byte decoded or encoded; the coordinator {rt['coord_a_ms']:.3f} + "
              f"{rt['coord_b_ms']:.3f} x B ms per batch and leaf.", ""]
    cal = rec["calibration"]
    lines += [f"Calibration: a real stream of thesis-256 at {cal['run']['batch_frames']} frames "
              f"per message ({cal['run']['fps']:.1f} frames/s) spent "
              f"{cal['run']['nodes_cpu_ms_per_frame']:.1f} ms of node CPU and "
              f"{cal['run']['coordinator_cpu_ms_per_frame']:.1f} ms of coordinator CPU per "
              f"frame: {cal['cpu_factor']:.2f}x and {cal['coord_factor']:.2f}x what the parts "
              "above add up to (a real node copies the wire's read-only arrays, runs on colder "
              "caches, records its timings); every prediction below carries both factors.", "",
              "**Validation** (predicted against measured: on one host at another batching than "
              "the calibration's, over two namespaced workers at the calibration's):", ""]
    rows = []
    for v in rec["validation"]:
        me, mo = v["measured"], v["model"]
        rows.append([v["run"], f"{me['batch_frames']} / {me['credit_window']}",
                     f"{me['fps']:.2f}", f"{mo['fps']:.2f}", _within(me["fps"], mo["fps"]),
                     f"{me['latency_ms']['p95']:.0f}", f"{mo['latency_ms']['p95']:.0f}",
                     _within(me["latency_ms"]["p95"], mo["latency_ms"]["p95"])])
    lines.append(common.md_table(["run", "batch / window (frames)", "measured frames/s",
                                  "model frames/s", "model / measured", "measured p95 ms",
                                  "model p95 ms", "model / measured"], rows))
    for name, p in rec["predictions"].items():
        bn = p["bottleneck"]
        lines += ["", f"**{name}** ({p['nodes']} nodes; centralized {p['central_ms']:.1f} ms "
                  f"per frame on one core; the tree's work in batches of 8 "
                  f"{p['work_ms_per_frame_b8']:.1f} ms per frame with its runtime; its slowest "
                  f"process, {'the root' if bn['is_root'] else 'node ' + str(bn['node'])}, "
                  f"{bn['ms_per_frame_b8']:.1f} ms per frame, bounds one tree to "
                  f"{1e3 / bn['ms_per_frame_b8']:.0f} frames/s), hosts of "
                  f"{rec['cores_per_host']} cores:", ""]
        rows = []
        for r in p["rows"]:
            d, b = r["distributed"], r["distributed_budget"]
            rows.append([str(r["cores"]), str(r["hosts"]),
                         f"{d['fps']:.0f} (B {d['batch']}, p95 {d['latency_ms']['p95']:.0f} ms)",
                         f"{b['fps']:.0f} (B {b['batch']}, p95 {b['latency_ms']['p95']:.0f} ms)"
                         if b else "none",
                         f"{r['replicated']['fps']:.0f} ({r['replicated']['trees']} trees)"
                         if r["replicated"]["run"] else "none",
                         f"{r['centralized_fps']:.1f}", f"{r['parallel_fps']:.0f}"])
        lines.append(common.md_table(["cores", "hosts", "distributed frames/s (best)",
                                      f"distributed, p95 <= {LATENCY_BUDGET_MS:.0f} ms",
                                      f"R trees, p95 <= {LATENCY_BUDGET_MS:.0f} ms (not built)",
                                      "centralized", "frame-parallel centralized"], rows))
        for rate, s in p["studio"].items():
            if s["cores"]:
                run = s["run"]
                lines.append(f"- {rate:.0f} Hz: distributed on {s['cores']} cores ({s['hosts']} "
                             f"host(s)), {run['batch']} frames per message, p95 "
                             f"{run['latency_ms']['p95']:.0f} ms; frame-parallel centralized "
                             f"on {s['parallel_cores']} cores at {s['parallel_latency_ms']:.0f}"
                             " ms a frame.")
            else:
                lines.append(f"- {rate:.0f} Hz: not within {LATENCY_BUDGET_MS:.0f} ms p95 on "
                             f"up to {CORES[-1]} cores in the distributed mode; frame-parallel "
                             f"centralized on {s['parallel_cores']} cores at "
                             f"{s['parallel_latency_ms']:.0f} ms a frame.")
            rep = s["replicated"]
            if rep["cores"]:
                lines.append(f"  With copies of the tree (not built): {rep['trees']} trees on "
                             f"{rep['cores']} cores, p95 {rep['run']['latency_ms']['p95']:.0f} "
                             "ms.")
    return "\n".join(lines)


def main(argv=None):
    import argparse
    import json
    ap = argparse.ArgumentParser(description="The scaling model (bench section 'scale').")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-netns", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rec = run_scale(quick=args.quick, netns=not args.no_netns)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rec, fh, default=str)
    print(report_scale(rec))


if __name__ == "__main__":
    main()


def plot_scale(rec: dict, path) -> None:
    """Frames/s against cores for each predicted rig: distributed (best, and within the latency
    budget), copies of the tree, centralized and frame-parallel centralized."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    preds = rec["predictions"]
    fig, axes = plt.subplots(1, len(preds), figsize=(4.6 * len(preds), 4.2), squeeze=False)
    for ax, (name, p) in zip(axes[0], preds.items()):
        P = [r["cores"] for r in p["rows"]]
        ax.plot(P, [r["distributed"]["fps"] for r in p["rows"]], "o-", label="distributed")
        ax.plot(P, [r["distributed_budget"]["fps"] if r["distributed_budget"] else np.nan
                    for r in p["rows"]], "s--",
                label=f"distributed, p95 <= {LATENCY_BUDGET_MS:.0f} ms")
        ax.plot(P, [r["replicated"]["fps"] for r in p["rows"]], "^:",
                label="copies of the tree (not built)")
        ax.plot(P, [r["centralized_fps"] for r in p["rows"]], "k-", label="centralized")
        ax.plot(P, [r["parallel_fps"] for r in p["rows"]], "k:", label="frame-parallel")
        for rate in RATES_HZ:
            ax.axhline(rate, color="grey", lw=0.6)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(P, [str(x) for x in P])
        ax.set_xlabel(f"cores (hosts of {rec['cores_per_host']})")
        ax.set_ylabel("frames per second")
        ax.set_title(f"{name} (model)", fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("The scaling model, fed by this machine's measurements (grey: 100 and 200 Hz)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench_scale(args):
    """The bench section ``scale`` (scripts/bench.py --sections scale): (markdown, record)."""
    rec = run_scale(quick=args.quick, log=common_log)
    body = report_scale(rec)
    if getattr(args, "bench_dir", None) is not None:
        args.bench_dir.mkdir(parents=True, exist_ok=True)
        plot_scale(rec, args.bench_dir / "scale.png")
        body += "\n\n![The scaling model: frames/s against cores](bench/scale.png)"
    return body, rec


def common_log(msg: str) -> None:
    import _common as common
    common.log(msg)
