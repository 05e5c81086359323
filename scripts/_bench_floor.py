"""scripts/bench.py, section floor: the distributed runtime with a program that computes
nothing."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

import numpy as np

from distmocap.plan.affinity import make_plan
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import TreeReconstructor

from _bench_base import RUNTIME_TIMEOUTS, SIGMA_PX, _num
from _bench_centralized import _prepare
from _bench_modes import _cpu_self, _grid, _stream_wall_and_latencies


# --------------------------------------------------------------------------------------------
# floor: the distributed runtime with a program that computes nothing
# --------------------------------------------------------------------------------------------

FLOOR_BATCHES, QUICK_FLOOR_BATCHES = (1, 2, 4, 8, 16, 32), (8,)
FLOOR_FRAMES, QUICK_FLOOR_FRAMES = 400, 64
FLOOR_DISTINCT_FRAMES = 8
"""The floor streams this many generated thesis-256 frames over and over (renumbered): the
program ignores their content, the wire carries their real sizes."""


def time_floor(batch: int, n_frames: int, tables, rig, plan, batches_in_flight: int) -> dict:
    """Stream `n_frames` frames (the centroid `tables`, renumbered) through the runtime with
    `EmptyProgram`, `batch` frames per message; returns a record (dict)."""
    from distmocap.runtime.coordinator import Coordinator
    from distmocap.runtime.topology import RuntimeConfig

    config = RuntimeConfig(batch_frames=batch, credit_window=batch * batches_in_flight,
                           **RUNTIME_TIMEOUTS)

    def source():
        for f in range(n_frames):
            yield f, _frame_table(tables, f)

    t0 = time.perf_counter()
    lost = 0
    with Coordinator(rig, plan, "empty", config) as coord:
        startup_s = time.perf_counter() - t0
        pids = list(coord.pids.values())
        nodes0, self0 = common.proc_cpu_s(pids), _cpu_self()
        for outcome in coord.run(source()):
            lost += not outcome.ok
        nodes1, self1 = common.proc_cpu_s(pids), _cpu_self()
    m = coord.metrics
    wall, lat = _stream_wall_and_latencies(m)
    lat = np.asarray(lat) * 1e3
    cpu = m.cpu_s()
    stream_nodes = nodes1 - nodes0 if nodes0 is not None else cpu["nodes"]
    per = 1e3 / n_frames
    return {"batch_frames": batch, "credit_window": config.credit_window, "frames": n_frames,
            "lost": int(lost), "nodes": len(pids), "startup_s": startup_s, "wall_s": wall,
            "fps": n_frames / wall if wall > 0 else float("nan"),
            "latency_ms": {"mean": float(lat.mean()) if len(lat) else None,
                           "p50": float(np.median(lat)) if len(lat) else None,
                           "p95": float(np.percentile(lat, 95)) if len(lat) else None},
            "cpu_ms_per_frame": {
                "nodes_stream": stream_nodes * per,
                "nodes_step": cpu["nodes_step"] * per,
                "nodes_wire": cpu["nodes_wire"] * per,
                "coordinator_stream": (self1 - self0) * per},
            "stream_cpu_from_proc": nodes0 is not None}


def _frame_table(tables, f: int):
    """Frame `f` of a stream that repeats `tables`: table f mod len(tables), renumbered f."""
    from distmocap.reconstruct.frame import Centroids

    c = tables[f % len(tables)]
    return Centroids.unchecked(np.full(len(c), f, np.int64), c.cam, c.uv, c.gid)


def _batched(tables, start: int, batch: int):
    """Frames start .. start+batch-1 of that stream as one centroid table, batched as the
    coordinator batches them (`stack_frames`: each frame's gids past the previous frame's)."""
    from distmocap.reconstruct.frame import stack_frames

    return stack_frames([_frame_table(tables, f) for f in range(start, start + batch)])[0]


def time_tree_compute(tree, tables, batch: int, n_frames: int) -> dict:
    """CPU per frame of the tree reconstruction alone: every node of `tree` (a
    TreeReconstructor) one after the other in this process, on batches of `batch` frames (one
    warm-up batch first, not counted). What the distributed program computes, without any
    runtime: the least CPU the reconstruction needs per frame, whatever carries it."""
    tree.run_nodes(_batched(tables, 0, batch))
    batches = [_batched(tables, i, batch) for i in range(0, n_frames, batch)]
    c0, t0 = _cpu_self(), time.perf_counter()
    for cent in batches:
        tree.run_nodes(cent)
    cpu, wall = _cpu_self() - c0, time.perf_counter() - t0
    frames = len(batches) * batch
    return {"batch_frames": batch, "frames": frames, "cpu_ms_per_frame": 1e3 * cpu / frames,
            "wall_ms_per_frame": 1e3 * wall / frames}


def relay_payloads(tables, topology):
    """Per leaf node of `topology`, the bytes (all parts joined) of its real centroid message
    for each of `tables`, and the bytes of an empty node output: what `_relay.time_relay`
    carries so that its messages have the runtime floor's sizes."""
    from distmocap.reconstruct.frame import Centroids, Hypotheses
    from distmocap.runtime import wire
    from distmocap.runtime.topology import SOURCE

    payloads = {}
    for leaf in topology.leaves:
        cams = list(leaf.camera_children)
        payloads[leaf.id] = [
            b"".join(bytes(part) for part in wire.encode_centroids(
                t.take(np.flatnonzero(np.isin(t.cam, cams))), (0,), SOURCE, cams=cams))
            for t in tables]
    up = wire.parts_nbytes(wire.encode_node_output(Centroids.empty(), Hypotheses.empty(), (0,), 0))
    return payloads, up


NODE_OUTPUT_PARTS = 13
"""ZeroMQ parts of a `node_output` message: protocol, header and its 11 arrays."""
TARGET_FPS, TARGET_LATENCY_MS = 60.0, 100.0
"""Issue 5's target for thesis-256 streaming on 2 cores."""
COMPUTE_BATCHES, COMPUTE_FRAMES = (1, 4, 8, 32), 64


def bench_floor(args):
    """Section ``runtime-floor``: returns (markdown body, JSON payload)."""
    import _relay

    from distmocap.runtime.topology import RuntimeConfig, Topology

    batches = args.floor_batches or (QUICK_FLOOR_BATCHES if args.quick else FLOOR_BATCHES)
    n_frames = args.floor_frames or (QUICK_FLOOR_FRAMES if args.quick else FLOOR_FRAMES)
    t_start = time.perf_counter()
    prep = _prepare("thesis-256", FLOOR_DISTINCT_FRAMES, SIGMA_PX)
    rig = prep["scene"].rig
    params = ReconstructionParams(camera_error_px=SIGMA_PX)
    grid = _grid(rig, params)
    plan = make_plan(rig, "affinity", seed=0, grid=grid)
    tables = [centroids_from_frame(fr.frame, fr.cam, fr.uv, rig) for fr in prep["frames"]]
    per_frame = float(np.mean([len(t) for t in tables]))
    for b in [b for b in batches if b > n_frames // 2]:
        common.log(f"floor: batch {b} skipped (more than half of {n_frames} frames)")
    batches = [b for b in batches if b <= n_frames // 2]
    records, relays, computes = [], [], []
    for b in batches:
        rec = time_floor(b, n_frames, tables, rig, plan, args.batches_in_flight)
        records.append(rec)
        c = rec["cpu_ms_per_frame"]
        common.log(f"[floor] batch {b}: {rec['fps']:.1f} frames/s, latency "
                   f"{_num(rec['latency_ms']['mean'], 0)} ms, node CPU "
                   f"{c['nodes_stream']:.1f} ms/frame, coordinator {c['coordinator_stream']:.1f}")
    topology = Topology.from_plan(plan, RuntimeConfig())
    try:
        payloads, up_bytes = relay_payloads(tables, topology)
        for n_parts in (1, NODE_OUTPUT_PARTS):
            for b in batches:
                rec = _relay.time_relay(topology, payloads, up_bytes, n_frames, b,
                                        args.batches_in_flight, parts=n_parts)
                relays.append(rec)
                common.log(f"[floor] bare relay, {n_parts} part(s), batch {b}: "
                           f"{rec['fps']:.1f} frames/s, latency "
                           f"{rec['latency_ms']['mean']:.1f} ms, node CPU "
                           f"{rec['cpu_ms_per_frame']['nodes']:.1f} ms/frame")
    finally:
        topology.remove()
    tree = TreeReconstructor(rig, plan, params, grid)
    compute_batches = sorted(set(COMPUTE_BATCHES if not args.quick else (8,)) | set(batches))
    compute_frames = max(COMPUTE_FRAMES if not args.quick else 16, max(compute_batches))
    for b in compute_batches:
        rec = time_tree_compute(tree, tables, b, -(-compute_frames // b) * b)
        computes.append(rec)
        common.log(f"[floor] tree compute in one process, batch {b}: "
                   f"{rec['cpu_ms_per_frame']:.1f} ms CPU per frame")
    rows = []
    for r in records:
        c, lat = r["cpu_ms_per_frame"], r["latency_ms"]
        rest = c["nodes_stream"] - c["nodes_step"] - c["nodes_wire"]
        rows.append((r["batch_frames"], r["credit_window"], f"{r['frames'] - r['lost']} / "
                     f"{r['frames']}", _num(r["fps"], 1), _num(lat["mean"], 0), _num(lat["p95"], 0),
                     _num(c["nodes_stream"], 1), _num(c["nodes_wire"], 1), _num(c["nodes_step"], 1),
                     _num(rest, 1), _num(c["coordinator_stream"], 1),
                     _num(c["nodes_stream"] + c["coordinator_stream"], 1),
                     _num(2000.0 / (c["nodes_stream"] + c["coordinator_stream"]), 0)))
    relay_rows = []
    for r in relays:
        c = r["cpu_ms_per_frame"]
        all_cpu = (c["nodes"] or 0.0) + c["source_sink"]
        relay_rows.append((r["parts"], r["batch_frames"], r["frames"], _num(r["fps"], 1),
                           _num(r["latency_ms"]["mean"], 1), _num(r["latency_ms"]["p95"], 1),
                           _num(c["nodes"], 2), _num(c["source_sink"], 2), _num(all_cpu, 2),
                           _num(2000.0 / all_cpu, 0) if all_cpu > 0 else "-"))
    budget = 2000.0 / TARGET_FPS
    floor_of = {r["batch_frames"]: r["cpu_ms_per_frame"] for r in records}
    relay_of = {r["batch_frames"]: r["cpu_ms_per_frame"] for r in relays if r["parts"] == 1}
    budget_rows = []
    for r in computes:
        b, comp = r["batch_frames"], r["cpu_ms_per_frame"]
        relay = relay_of.get(b)
        relay_cpu = (relay["nodes"] or 0.0) + relay["source_sink"] if relay else None
        floor = floor_of.get(b)
        floor_cpu = floor["nodes_stream"] + floor["coordinator_stream"] if floor else None
        best = comp + relay_cpu if relay_cpu is not None else comp
        ours = comp + floor_cpu if floor_cpu is not None else None
        budget_rows.append((
            b, _num(comp, 1), _num(relay_cpu, 2) if relay_cpu is not None else "-",
            _num(floor_cpu, 1) if floor_cpu is not None else "-", _num(best, 1),
            _num(2000.0 / best, 1), _num(b * best / 2.0, 0),
            _num(2000.0 / ours, 1) if ours else "-", _num(b * ours / 2.0, 0) if ours else "-",
            "yes" if 2000.0 / best >= TARGET_FPS and b * best / 2.0 < TARGET_LATENCY_MS
            else "no"))
    body = "\n".join([
        "## Distributed runtime floor: thesis-256 with a program that computes nothing", "",
        common.provenance(), "",
        f"The plan of thesis-256 (affinity, {records[0]['nodes'] if records else 255} node "
        f"processes) streams {n_frames} frames through `EmptyProgram` (`distmocap.runtime.node`):"
        " every node joins its children's messages, decodes them, steps (nothing), encodes and "
        "sends an empty output; heartbeats and stats run as in any run. The source sends real "
        f"centroids ({FLOOR_DISTINCT_FRAMES} generated frames at sigma {SIGMA_PX} px, "
        f"{per_frame:.0f} centroids per frame, undistorted once before the stream and renumbered"
        "), so the 128 level-1 nodes decode full centroid messages. What a run costs here is "
        "what the runtime costs before any reconstruction: a ceiling for every program on this "
        "tree and machine. credit_window = batch x --batches-in-flight "
        f"({args.batches_in_flight}). CPU per frame over the stream only (start-up excluded): "
        "node processes from /proc (all threads: loop, heartbeat thread, ZeroMQ I/O), of it the "
        "wire (encode + decode) and the step on the node's thread; coordinator = this process "
        "(source, sink, watchdog). ceiling = 2 cores / all CPU per frame.", "",
        common.md_table(("batch frames", "credit window", "frames ok", "frames/s", "latency ms",
                         "p95 ms", "node CPU ms / frame", "of it wire", "of it step",
                         "of it rest", "coordinator CPU ms / frame", "all CPU ms / frame",
                         "2-core ceiling frames/s"), rows),
        "", "### The cheapest runtime possible: a bare relay of the same tree", "",
        "`scripts/_relay.py`: the same 255 processes (forked from this one), the same tree, "
        "the same ipc PUSH/PULL sockets, the same bytes into the level-1 nodes (each leaf's "
        f"real centroid messages, all parts joined into one) and {relays[0]['up_bytes'] if relays else '-'} "
        "bytes up from every node (an empty node output's size), and nothing else: one part per "
        "message, no schema, no decoding, no validation, no timing records, no heartbeats, no "
        "control socket, no step. A node blocks in `recv` until each of its senders sent the "
        "batch's key, then pushes it up. What any one-Python-process-per-node runtime costs on "
        "this machine before it does anything of its own. Then the same bytes cut into "
        f"{NODE_OUTPUT_PARTS} parts per message, as many as the runtime's `node_output` messages "
        "have (protocol, header, 11 arrays): what the multipart framing alone costs.", "",
        common.md_table(("parts per message", "batch frames", "frames", "frames/s",
                         "latency ms", "p95 ms",
                         "node CPU ms / frame", "source + sink CPU ms / frame",
                         "all CPU ms / frame", "2-core ceiling frames/s"), relay_rows),
        "", "### The reconstruction alone, and what the target needs", "",
        "Reconstruction = `TreeReconstructor.run_nodes`: every node step of the plan, one after "
        "the other in this process, on batches of frames as the distributed runtime's nodes get "
        "them (the same frames, renumbered; one warm-up batch not counted): the CPU the "
        "distributed program needs per frame with no runtime at all, warm caches and no "
        "process switches (the node processes measured it about 1.6x higher). Issue 5's target "
        f"is {TARGET_FPS:.0f} frames/s at under {TARGET_LATENCY_MS:.0f} ms on 2 cores: at most "
        f"{budget:.1f} ms of CPU per frame, all processes together. A batch of B frames needs "
        "B x (CPU per frame) of work; on 2 cores its last frame cannot come out sooner than "
        "half of that after its first went in (*latency bound*). Best case = reconstruction + "
        "bare relay; ours = reconstruction + this runtime's floor (first table).", "",
        common.md_table(("batch frames", "reconstruction CPU ms / frame",
                         "bare relay CPU ms / frame", "runtime floor CPU ms / frame",
                         "best case CPU ms / frame", "best case 2-core ceiling frames/s",
                         "best case latency bound ms", "ours 2-core ceiling frames/s",
                         "ours latency bound ms", "target reachable in the best case"),
                        budget_rows),
        "", f"_{time.perf_counter() - t_start:.0f} s in all._"])
    return body, {"machine": common.machine(), "scenario": "thesis-256",
                  "centroids_per_frame": per_frame, "runtime_timeouts": RUNTIME_TIMEOUTS,
                  "records": records, "relay": relays, "compute": computes,
                  "target": {"fps": TARGET_FPS, "latency_ms": TARGET_LATENCY_MS,
                             "cpu_budget_ms_per_frame": budget}}
