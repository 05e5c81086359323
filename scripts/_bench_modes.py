"""scripts/bench.py, section modes: four ways to reconstruct the same frames, each (scenario,
mode) in a fresh process; the measurement of one job."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import resource
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

import numpy as np

from distmocap.evaluate import score_frame
from distmocap.plan.affinity import make_plan
from distmocap.geometry.volume import CaptureVolume, visibility_grid
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import TreeReconstructor
from distmocap.scene.scenarios import generate_scene, load_scene_config

from _bench_base import (
    BUSY_PAUSE_S,
    GROUPS,
    JOB_TIMEOUT_S,
    MAX_BUSY_RETRIES,
    MODES,
    QUICK_STREAM_FRAMES,
    RING,
    RUNTIME_TIMEOUTS,
    SIGMA_PX,
    STREAM_FRAMES,
    _num,
)
from _bench_centralized import _one_frame
from _bench_modes_plots import plot_modes
from _bench_modes_report import report_modes, summarize_modes


# modes: centralized, frame-parallel centralized, in-process tree, distributed runtime
# --------------------------------------------------------------------------------------------

@dataclass
class Variant:
    """One scenario of the modes section: a config, overrides, a noise level and a plan."""

    name: str
    scenario: str
    frames: int
    groups: tuple
    overrides: dict = field(default_factory=dict)
    sigma: float = SIGMA_PX
    strategy: str = "affinity"
    plan_seed: int | None = None
    note: str = ""


def _ring(n: int) -> dict:
    return {"cameras": {"d_max": RING["d_max"]},
            "rigs": [{"kind": "wall_ring", "count": n, "height": RING["height"],
                      "radius": RING["radius"], "aim": [0.0, 0.0, 1.0]}]}


def modes_variants(quick: bool, stream_frames: int) -> list:
    """The scenarios of the modes section, each with its frame count (before --frame-scale)."""
    base = "thesis-256"
    if quick:
        return [Variant("thesis-128", "thesis-128", 8, ("cameras",)),
                Variant(base, base, stream_frames, ("stream", "cameras", "markers")),
                Variant("thesis-256-m141", "thesis-256-m141", 8, ("markers",))]
    ring_note = (f"thesis-256 room and people, a wall ring of {{n}} cameras (radius "
                 f"{RING['radius']:g} m, {RING['height']:g} m high, aimed at (0, 0, 1), d_max "
                 f"{RING['d_max']:g} m)")
    out = [Variant(f"ring-{n}", base, f, ("cameras",), _ring(n), note=ring_note.format(n=n))
           for n, f in ((8, 32), (16, 32), (32, 16), (64, 8))]
    out += [Variant("thesis-128", "thesis-128", 32, ("cameras",)),
            Variant(base, base, stream_frames, ("stream", "cameras", "markers", "noise", "plans")),
            Variant("thesis-512", "thesis-512", 16, ("cameras",)),
            Variant("thesis-1024", "thesis-1024", 8, ("cameras",))]
    out += [Variant(f"thesis-256-m{m}", f"thesis-256-m{m}", f, ("markers",))
            for m, f in ((141, 32), (212, 32), (282, 32), (424, 32), (1692, 16))]
    out += [Variant(f"thesis-256@{s:g}px", base, 16, ("noise",), sigma=s)
            for s in (0.125, 0.5, 1.0, 2.0)]
    out.append(Variant("thesis-256/random-1", base, 32, ("plans",), strategy="random",
                       plan_seed=1, note="thesis-256, a random plan (seed 1)"))
    return out


def _batch_and_frames(frames: int, batch_frames: int) -> tuple:
    """Frames per batch of the distributed runtime (at most `batch_frames`, at most half the
    frames: two batches or more) and the frame count rounded up to whole batches."""
    b = max(1, min(batch_frames, frames // 2))
    return b, int(math.ceil(frames / b) * b)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# -- measuring, in a fresh process per (scenario, mode) --------------------------------------


def _memory_kb() -> dict:
    """Peak RSS and (Linux) current PSS / USS of this process, KiB."""
    out = {"maxrss_kb": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)}
    try:
        vals = {}
        with open("/proc/self/smaps_rollup") as fh:
            for line in fh:
                parts = line.split()
                if len(parts) >= 2 and parts[0].endswith(":") and parts[1].isdigit():
                    vals[parts[0][:-1]] = int(parts[1])
        out["pss_kb"] = vals.get("Pss", 0)
        out["uss_kb"] = vals.get("Private_Clean", 0) + vals.get("Private_Dirty", 0)
    except OSError:
        pass
    return out


def _machine_busy_s():
    """CPU seconds the whole machine has been busy (user, nice, system, irq, softirq) and
    stolen by the hypervisor since boot, from /proc/stat; None where it cannot be read."""
    try:
        with open("/proc/stat") as fh:
            f = fh.readline().split()
        hz = os.sysconf("SC_CLK_TCK")
        user, nice, system, _idle, _iowait, irq, softirq = map(int, f[1:8])
        steal = int(f[8]) if len(f) > 8 else 0
        return (user + nice + system + irq + softirq) / hz, steal / hz
    except (OSError, ValueError, IndexError):
        return None


def _cpu_tree() -> float:
    """CPU seconds of this process and of every descendant it (or they) waited for."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        ru = resource.getrusage(who)
        total += ru.ru_utime + ru.ru_stime
    return total


def _cpu_self() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _grid(rig, params):
    p = params
    volume = CaptureVolume(tuple(p.volume[:3]), tuple(p.volume[3:])) if p.volume else None
    return visibility_grid(rig, volume, p.voxel_m)


def _points_X(points, params):
    """Positions of the output points (n_rays >= rays_out), (N, 3)."""
    return points.X[points.n_rays >= params.rays_out]


def _run_centralized(job, scene, params, make_frames):
    rig = scene.rig
    t0 = time.perf_counter()
    rec = CentralizedReconstructor(rig, params)
    setup_s = time.perf_counter() - t0
    frames = make_frames()
    t0 = time.perf_counter()
    _one_frame(rec, rig, frames[0])
    warm_s = time.perf_counter() - t0
    lat, X = [], []
    cpu0, t_start = _cpu_self(), time.perf_counter()
    for fr in frames:
        t0 = time.perf_counter()
        res = _one_frame(rec, rig, fr)
        lat.append(time.perf_counter() - t0)
        X.append(_points_X(res.points, params))
    wall = time.perf_counter() - t_start
    return {"setup_s": setup_s, "warm_s": warm_s, "wall_s": wall, "latency_s": lat,
            "compute_s": lat, "cpu_s": _cpu_self() - cpu0, "X": X, "frames_data": frames,
            "memory": {"peak_rss_mb": _memory_kb()["maxrss_kb"] / 1024.0}}


def _run_tree(job, scene, params, make_frames):
    rig = scene.rig
    t0 = time.perf_counter()
    grid = _grid(rig, params)
    plan = make_plan(rig, job["strategy"], seed=job["plan_seed"], grid=grid)
    plan_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    tree = TreeReconstructor(rig, plan, params, grid=grid)
    setup_s = time.perf_counter() - t0
    frames = make_frames()
    t0 = time.perf_counter()
    _one_frame(tree, rig, frames[0])
    warm_s = time.perf_counter() - t0
    lat, X, eq31 = [], [], []
    cpu0, t_start = _cpu_self(), time.perf_counter()
    for fr in frames:
        t0 = time.perf_counter()
        res = _one_frame(tree, rig, fr)
        lat.append(time.perf_counter() - t0)
        eq31.append(res.stats["eq31_s"])
        X.append(_points_X(res.points, params))
    wall = time.perf_counter() - t_start
    return {"plan_s": plan_s, "setup_s": setup_s, "warm_s": warm_s, "wall_s": wall,
            "latency_s": lat, "compute_s": lat, "eq31_s": float(np.mean(eq31)),
            "cpu_s": _cpu_self() - cpu0, "X": X, "frames_data": frames,
            "nodes": len(plan.nodes) if hasattr(plan, "nodes") else None,
            "memory": {"peak_rss_mb": _memory_kb()["maxrss_kb"] / 1024.0}}


def _parallel_worker(conn, rig, params):
    """A frame-parallel worker: its own CentralizedReconstructor; frames in, points out."""
    t0 = time.perf_counter()
    rec = CentralizedReconstructor(rig, params)
    conn.send(("ready", time.perf_counter() - t0))
    while True:
        msg = conn.recv()
        if msg is None:
            conn.send(("bye", _memory_kb()))
            conn.close()
            return
        frame, cam, uv = msg
        t0, c0 = time.perf_counter(), time.process_time()
        cent = centroids_from_frame(frame, cam, uv, rig)
        res = rec.reconstruct(cent)
        X = _points_X(res.points, params)
        conn.send(("done", frame, X, time.perf_counter() - t0, time.process_time() - c0))


def _run_parallel(job, scene, params, make_frames):
    """Frames handed one at a time to whichever of the workers is free (forked processes,
    each with its own reconstructor; a frame's arrays go over a pipe, its points come back)."""
    from multiprocessing.connection import wait

    rig = scene.rig
    ctx = mp.get_context("fork")
    n = job["workers"]
    t0 = time.perf_counter()
    conns, procs = [], []
    for _ in range(n):
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_parallel_worker, args=(child, rig, params), daemon=True)
        p.start()
        child.close()
        conns.append(parent)
        procs.append(p)
    worker_setup = [c.recv()[1] for c in conns]
    setup_s = time.perf_counter() - t0
    try:
        frames = make_frames()
        t0 = time.perf_counter()
        for c in conns:  # warm-up: every worker reconstructs frame 0 once, not timed
            c.send((frames[0].frame, frames[0].cam, frames[0].uv))
        for c in conns:
            c.recv()
        warm_s = time.perf_counter() - t0
        todo = list(range(len(frames)))[::-1]
        sent, lat, comp, wcpu, X = {}, {}, {}, 0.0, {}
        cpu0, t_start = _cpu_self(), time.perf_counter()
        for c in conns:
            if todo:
                i = todo.pop()
                sent[frames[i].frame] = time.perf_counter()
                c.send((frames[i].frame, frames[i].cam, frames[i].uv))
        busy = set(conns[:len(sent)])
        while busy:
            for c in wait(list(busy)):
                _, frame, x, compute_s, cpu_s = c.recv()
                lat[frame] = time.perf_counter() - sent[frame]
                comp[frame], X[frame] = compute_s, x
                wcpu += cpu_s
                if todo:
                    i = todo.pop()
                    sent[frames[i].frame] = time.perf_counter()
                    c.send((frames[i].frame, frames[i].cam, frames[i].uv))
                else:
                    busy.discard(c)
        wall = time.perf_counter() - t_start
        parent_cpu = _cpu_self() - cpu0
        mems = []
        for c in conns:
            c.send(None)
            mems.append(c.recv()[1])
    finally:
        for c in conns:
            c.close()
        for p in procs:
            p.join(5.0)
            if p.is_alive():
                p.kill()
    order = [fr.frame for fr in frames]
    me = _memory_kb()
    footprint = (me.get("pss_kb", me["maxrss_kb"])
                 + sum(m.get("pss_kb", m["maxrss_kb"]) for m in mems)) / 1024.0
    return {"setup_s": setup_s, "worker_setup_s": worker_setup, "warm_s": warm_s, "wall_s": wall,
            "latency_s": [lat[f] for f in order], "compute_s": [comp[f] for f in order],
            "cpu_s": wcpu + parent_cpu, "cpu_parent_s": parent_cpu, "X": [X[f] for f in order],
            "frames_data": frames,
            "memory": {"peak_rss_mb": me["maxrss_kb"] / 1024.0,
                       "worker_peak_rss_mb": [m["maxrss_kb"] / 1024.0 for m in mems],
                       "worker_uss_mb": [m.get("uss_kb", 0) / 1024.0 for m in mems],
                       "footprint_mb": footprint}}


def _stream_wall_and_latencies(m):
    """(wall seconds from the first frame in to the last one out, or NaN without frames;
    end-to-end latencies in seconds of the frames that came back ok) of a run's RunMetrics."""
    wall = (m.t_last_ns - m.t_first_ns) * 1e-9 if m.t_first_ns is not None else float("nan")
    lat = [float(x) for x, ok in zip(m.frames["latency_s"], m.frames["ok"]) if ok]
    return wall, lat


def _run_distributed(job, scene, params, make_frames):
    from distmocap.runtime.coordinator import Coordinator
    from distmocap.runtime.topology import RuntimeConfig

    rig = scene.rig
    t0 = time.perf_counter()
    grid = _grid(rig, params)
    plan = make_plan(rig, job["strategy"], seed=job["plan_seed"], grid=grid)
    plan_s = time.perf_counter() - t0
    frames = make_frames()
    B = job["batch_frames"]
    config = RuntimeConfig(batch_frames=B, credit_window=B * job["batches_in_flight"],
                           **RUNTIME_TIMEOUTS)
    program = ("reconstruct",
               {"params": params.model_dump(mode="json")})

    def source():
        for fr in frames:  # undistortion in the coordinator, inside the timed stream
            yield fr.frame, centroids_from_frame(fr.frame, fr.cam, fr.uv, rig)

    X, lost = {}, []
    t0 = time.perf_counter()
    coord = Coordinator(rig, plan, program, config)
    with coord:
        setup_s = time.perf_counter() - t0
        cpu0 = _cpu_self()
        for outcome in coord.run(source()):
            if outcome.ok:
                X[outcome.frame] = _points_X(outcome.hypotheses, params)
            else:
                lost.append((outcome.frame, outcome.reason))
        coord_cpu = _cpu_self() - cpu0
        t_close = time.perf_counter()
    close_s = time.perf_counter() - t_close
    m = coord.metrics
    wall, lat = _stream_wall_and_latencies(m)
    cpu = m.cpu_s()
    mem = m.memory_mb()
    me = _memory_kb()
    fs_rss = m.forkserver.get("maxrss_kb", 0) / 1024.0
    levels = m.level_summary()
    return {"plan_s": plan_s, "setup_s": setup_s, "startup_s": m.startup_s,
            "startup_phases": dict(m.startup_phases), "close_s": close_s, "warm_s": 0.0,
            "wall_s": wall, "latency_s": lat, "eq31_s": m.eq31_compute_s(),
            "cpu_s": cpu["nodes"] + coord_cpu, "cpu_detail_s": {**cpu, "coordinator_run": coord_cpu},
            "X": [X.get(fr.frame) for fr in frames], "frames_data": frames, "lost": lost,
            "nodes": len(m.nodes), "levels": levels, "batch_frames": B,
            "credit_window": config.credit_window,
            "memory": {"peak_rss_mb": me["maxrss_kb"] / 1024.0, **mem,
                       "forkserver_peak_rss_mb": fs_rss,
                       "footprint_mb": mem.get("nodes_pss_sum", 0.0) + fs_rss
                       + me.get("pss_kb", me["maxrss_kb"]) / 1024.0}}


_RUNNERS = {"centralized": _run_centralized, "parallel": _run_parallel, "tree": _run_tree,
            "distributed": _run_distributed}


def _stats_ms(values_s) -> dict:
    v = np.asarray(values_s, dtype=float) * 1000.0
    v = v[np.isfinite(v)]
    if not len(v):
        return {"mean": None, "p50": None, "p95": None, "max": None}
    return {"mean": float(v.mean()), "p50": float(np.median(v)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def measure_mode(job: dict) -> dict:
    """Measure one (scenario, mode) in this process; returns a JSON-able record.

    `job`: scenario, overrides, frames, sigma, strategy, plan_seed, mode, workers,
    batch_frames, batches_in_flight, variant (name).
    """
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    busy0, cpu0 = _machine_busy_s(), _cpu_tree()
    t_job = time.perf_counter()
    path = common.scenario_path(job["scenario"])
    overrides = _merge(job["overrides"], {"frames": job["frames"],
                                          "detection": {"noise_px": job["sigma"]}})
    scene = generate_scene(load_scene_config(path, overrides))
    params = ReconstructionParams(camera_error_px=job["sigma"])
    gen = {}

    def make_frames():
        t0 = time.perf_counter()
        frames = [scene.frame(f) for f in range(job["frames"])]
        gen["s"] = time.perf_counter() - t0
        return frames

    out = _RUNNERS[job["mode"]](job, scene, params, make_frames)
    frames = out.pop("frames_data")
    missed = ghosts = points = 0
    n_scored = 0
    for fr, x in zip(frames, out.pop("X")):
        if x is None:
            continue
        finite = np.all(np.isfinite(x), axis=1)
        s = score_frame(fr.X, fr.n_views, x[finite])
        missed += s.missed
        ghosts += s.ghosts + int((~finite).sum())
        points += len(x)
        n_scored += 1
    F = len(frames)
    lat = out.pop("latency_s")
    comp = out.pop("compute_s", None)
    n_ok = len(lat)
    rec = {k: job[k] for k in ("variant", "scenario", "mode", "sigma", "strategy", "plan_seed")}
    rec.update(cameras=len(scene.rig), frames=F, frames_ok=n_ok,
               markers=float(np.mean([len(fr.X) for fr in frames])),
               reconstructable=float(np.mean([int((fr.n_views >= 3).sum()) for fr in frames])),
               centroids=float(np.mean([len(fr.cam) for fr in frames])),
               scene_s=gen.get("s"), latency_ms=_stats_ms(lat),
               fps=n_ok / out["wall_s"] if out["wall_s"] and out["wall_s"] > 0 else None,
               compute_ms=float(np.mean(comp)) * 1000.0 if comp else None,
               cpu_ms=out.pop("cpu_s") / max(n_ok, 1) * 1000.0,
               points=points / max(n_scored, 1), missed=missed / max(n_scored, 1),
               ghosts=ghosts / max(n_scored, 1))
    if job["mode"] == "parallel":
        rec["workers"] = job["workers"]
        rec["comm_ms"] = float(np.mean(np.asarray(lat) - np.asarray(comp))) * 1000.0
    eq31 = out.pop("eq31_s", None)
    rec["eq31_ms"] = eq31 * 1000.0 if eq31 is not None else None
    if job["mode"] == "distributed":
        _distributed_fields(rec, out)
    rec.update(out)
    rec["load"] = [load0[0] if load0 else None,
                   os.getloadavg()[0] if hasattr(os, "getloadavg") else None]
    rec["job_s"] = time.perf_counter() - t_job
    busy1, cpu1 = _machine_busy_s(), _cpu_tree()
    if busy0 is not None and busy1 is not None:
        # what other programs used meanwhile: the machine's busy time minus this measurement's
        rec["others_cores"] = max(0.0, (busy1[0] - busy0[0]) - (cpu1 - cpu0)) / rec["job_s"]
        rec["steal_cores"] = (busy1[1] - busy0[1]) / rec["job_s"]
    return rec


def _distributed_fields(rec, out):
    """Per-level communication of the distributed runtime (from `RunMetrics.level_summary`,
    per frame) turned into what one batch spends at each level, and its share of the latency."""
    B = out["batch_frames"]
    lat = rec["latency_ms"]["mean"]
    levels, path_comm, compute_total, compute_cpu, wire_cpu = [], 0.0, 0.0, 0.0, 0.0
    for lv in out.pop("levels"):
        def z(k, lv=lv):
            return lv.get(k) or 0.0
        coding_b = z("coding_ms") * B
        transport = z("transport_ms")
        comm = coding_b + transport
        path_comm += comm
        compute_total += z("compute_ms") * lv["nodes"]
        compute_cpu += z("compute_cpu_ms") * lv["nodes"]
        wire_cpu += z("coding_cpu_ms") * lv["nodes"]
        levels.append({**lv, "batch_compute_ms": z("compute_ms") * B,
                       "batch_compute_cpu_ms": z("compute_cpu_ms") * B,
                       "batch_compute_slowest_ms": z("compute_slowest_ms") * B,
                       "batch_wait_ms": z("wait_ms") * B, "batch_coding_ms": coding_b,
                       "batch_comm_ms": comm,
                       "comm_share": comm / lat if lat else None})
    rec["levels"] = levels
    rec["compute_ms"] = compute_total
    rec["compute_cpu_ms"] = compute_cpu
    rec["wire_cpu_ms"] = wire_cpu
    rec["comm_ms"] = path_comm
    rec["comm_share"] = path_comm / lat if lat else None


def _child_main(job, conn):
    try:
        rec = measure_mode(job)
    except BaseException as exc:  # noqa: BLE001 - reported as a failed row, the run goes on
        text = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        rec = {"error": text, "traceback": traceback.format_exc()[-4000:]}
    try:
        conn.send(rec)
    finally:
        conn.close()


_PRELOAD = ("numpy", "scipy", "numba", "_common", "distmocap.evaluate",
            "distmocap.plan.affinity", "distmocap.reconstruct.centralized",
            "distmocap.reconstruct.tree", "distmocap.scene.scenarios")
"""Imported once by the multiprocessing fork server that starts every measuring process."""


def _job_context():
    """Start method of the measuring processes: ``forkserver`` (a clean server process with
    the imports done, forked per measurement: fresh memory, no second of imports each) where
    the platform has it, else ``spawn``."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(_PRELOAD))
        return ctx
    return mp.get_context("spawn")


def run_job(job: dict, timeout_s: float = JOB_TIMEOUT_S) -> dict:
    """`measure_mode` in a fresh process: returns its record, or a record with ``error`` when
    it failed, died or did not answer within `timeout_s`."""
    ctx = _job_context()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(job, send))
    proc.start()
    send.close()
    try:
        if recv.poll(timeout_s):
            try:
                rec = recv.recv()
            except EOFError:
                proc.join(5.0)
                rec = {"error": f"the measuring process died ({_exit_note(proc.exitcode)})"}
        else:
            rec = {"error": f"no result within {timeout_s:g} s: killed"}
            proc.kill()
    finally:
        recv.close()
        proc.join(30.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
    if "error" in rec:
        rec.update({k: job[k] for k in ("variant", "scenario", "mode", "sigma", "strategy",
                                        "plan_seed", "frames")})
    return rec


def _exit_note(code):
    if code is None:
        return "still running"
    return f"killed by signal {-code}" if code < 0 else f"exit status {code}"


def _jobs(variants, modes, args):
    jobs = []
    for v in variants:
        B, F = _batch_and_frames(v.frames, args.batch_frames)
        for mode in modes:
            jobs.append({"variant": v.name, "scenario": v.scenario, "overrides": v.overrides,
                         "frames": F, "sigma": v.sigma, "strategy": v.strategy,
                         "plan_seed": v.plan_seed, "mode": mode, "workers": args.workers,
                         "batch_frames": B, "batches_in_flight": args.batches_in_flight})
    return jobs


def select_variants(args) -> list:
    """The variants of this run (--quick, --groups, --variants, --frame-scale, --stream-frames)."""
    stream = args.stream_frames or (QUICK_STREAM_FRAMES if args.quick else STREAM_FRAMES)
    variants = modes_variants(args.quick, stream)
    groups = set(args.groups or GROUPS)
    chosen = [v for v in variants if groups & set(v.groups)]
    if args.variants:
        known = {v.name: v for v in variants}
        unknown = [n for n in args.variants if n not in known]
        if unknown:
            raise SystemExit(f"bench.py: unknown --variants {' '.join(unknown)}: choose from "
                             f"{' '.join(known)}")
        chosen = [v for v in chosen if v.name in args.variants]
    for v in chosen:
        if args.frame_scale != 1.0:
            v.frames = max(2, round(v.frames * args.frame_scale))
    return chosen


def bench_modes(args, variants=None):
    """Section ``bench-modes``: returns (markdown body, JSON payload); draws the plots into
    ``args.bench_dir`` when it is set."""
    variants = select_variants(args) if variants is None else variants
    modes = tuple(args.modes or MODES)
    jobs = _jobs(variants, modes, args)
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    t_start = time.perf_counter()
    common.log(f"modes: {len(variants)} scenario(s) x {len(modes)} mode(s), "
               f"{os.cpu_count()} cores, one fresh process per measurement")
    records = []
    for i, job in enumerate(jobs, start=1):
        rec = run_job(job, args.job_timeout)
        retries = sum("disturbed_attempt" in r for r in records)
        if args.busy_retry is not None and rec.get("others_cores", 0.0) > args.busy_retry \
                and retries < MAX_BUSY_RETRIES:
            common.log(f"  other programs used {rec['others_cores']:.2f} cores during "
                       f"{job['variant']} {job['mode']}: measuring it again in "
                       f"{BUSY_PAUSE_S:g} s")
            time.sleep(BUSY_PAUSE_S)
            again = run_job(job, args.job_timeout)
            if "error" not in again and again.get("others_cores", 0.0) < rec["others_cores"]:
                again["disturbed_attempt"] = {k: rec.get(k) for k in ("others_cores", "fps")}
                rec = again
            else:
                rec["disturbed_attempt"] = {k: again.get(k) for k in ("others_cores", "fps")}
        records.append(rec)
        head = f"[modes {i}/{len(jobs)}] {job['variant']} ({job['frames']} frames), {job['mode']}"
        if "error" in rec:
            common.log(f"{head}: FAILED: {rec['error']}")
        else:
            common.log(f"{head}: {_num(rec['fps'], 2)} frames/s, latency "
                       f"{_num(rec['latency_ms']['mean'], 0)} ms, compute "
                       f"{_num(rec['compute_ms'], 0)} ms/frame, {rec['points']:.0f} points, "
                       f"{rec['missed']:.1f} / {rec['ghosts']:.1f} missed / ghosts; "
                       f"{time.perf_counter() - t_start:.0f} s")
    load_end = os.getloadavg() if hasattr(os, "getloadavg") else None
    summary = summarize_modes(records, variants, args.workers)
    plots = []
    if args.bench_dir is not None and not args.no_plots:
        plots = plot_modes(records, variants, summary, args.bench_dir, args.workers)
        for p in plots:
            common.log(f"wrote {p}")
    body = report_modes(records, variants, summary, args, plots, load_start, load_end,
                        time.perf_counter() - t_start)
    payload = {"machine": common.machine(), "workers": args.workers,
               "batch_frames": args.batch_frames, "batches_in_flight": args.batches_in_flight,
               "runtime_timeouts": RUNTIME_TIMEOUTS, "ring": RING,
               "variants": [asdict(v) for v in variants], "summary": summary,
               "plots": [p.name for p in plots], "records": records}
    return body, payload


# -- derived figures ---------------------------------------------------------------------------
