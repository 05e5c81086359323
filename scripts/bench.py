"""Speed benchmarks (issues 3, 5 and 6), into docs/results.md.

Every process runs single-threaded (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1, set before numpy is
imported and inherited by every child process).

Benchmarks come in named *sections*; each writes its own ``<!-- results:NAME -->`` section of
docs/results.md with ``--write``, its records to ``docs/bench/NAME.json`` and (``modes``) its
plots to ``docs/bench/*.png``:

- ``centralized`` (section ``centralized-speed``): the centralized reconstructor on thesis-128,
  thesis-256, thesis-512 and thesis-1024 at sigma = 0.25 px, pinned to one CPU
  (``os.sched_setaffinity``, where the platform has it). Per scenario: setup (visibility
  grid, camera-pair order, fundamental matrices) timed once; one warm-up call (compiles or loads
  the numba kernels, builds caches) timed and reported apart; then at least ``--reps``
  repetitions over the first ``--frames`` frames, more until ``--seconds`` of calls have passed
  (this VM's speed drifts by about a third over seconds), each call = undistortion +
  reconstruction of one frame; median, 10-90 % range and min per frame. Target (issue 3):
  thesis-256 in at most 30 ms per frame (median) on one core.
- ``modes`` (section ``bench-modes``): on every core this process may use (not pinned), four
  ways to reconstruct the same frames, in one run: the centralized reconstructor in one
  process; the centralized reconstructor frame-parallel on ``--workers`` processes (each with
  its own reconstructor, frames handed to whichever is free); the tree in one process; the
  distributed runtime (one OS process per tree node). Scenario groups: ``stream`` (thesis-256,
  ``--stream-frames`` frames), ``cameras`` (8 to 1024 cameras: wall rings of 8-64 around the
  thesis-256 people, then thesis §5.5's ceiling grids 128-1024), ``markers`` (thesis §5.7:
  141-1692 markers under 256 cameras), ``noise`` (§5.8: 0.125-2 px), ``plans`` (§5.1-5.2:
  affinity against a random plan). Each (scenario, mode) runs in a fresh process (so that its
  peak memory and CPU are its own), one after the other. Reported per frame: compute,
  communication, end-to-end latency, throughput, CPU, memory; per level of the distributed
  runtime the communication share of the latency; growth of time with cameras and markers.
- ``floor`` (section ``runtime-floor``): the distributed runtime on the thesis-256 plan (255 node
  processes) with ``EmptyProgram``, a program that computes nothing, at ``--floor-batches``
  frames per message (default 1 2 4 8 16 32), ``--floor-frames`` frames each (real centroids
  from the source, 8 generated frames renumbered): frames/s, latency and the CPU per frame of
  the node processes (over the stream, from /proc) and of the coordinator. What the runtime
  costs before any reconstruction (issue 5's per-node overhead x 255 nodes). Next to it, at the
  same batch sizes: a bare ZeroMQ relay of the same 255-process tree (``scripts/_relay.py``: the
  same sockets and bytes, nothing else: what any one-Python-process-per-node runtime costs
  here; then with 13 parts per message, the runtime's framing), and the reconstruction alone
  (``TreeReconstructor.run_nodes`` in this process, batches of 1 4 8 32 and the floor's batch
  sizes, 64 frames): together, what issue 5's target (60 frames/s under 100 ms on 2 cores)
  needs at each batch size.
- ``tree-cost`` (section ``tree-cost``, issue 15): thesis-256 at 0.25 px, 8 frames; the
  centralized reconstructor, the tree on single frames and the tree on batches of 8 frames,
  interleaved repetition by repetition (``--reps``): tree work (the sum of all node steps) and
  eq. 3.1 (the sum over levels of the slowest node) against the centralized time, the root's
  share of eq. 3.1, per-level ms, and the root's ``_finish`` timed part by part. Prints the
  line ``tree work / centralized = X.XXx; eq. 3.1 / centralized = Y.YYx`` (batches of 8).
  ``--cost-scenarios`` adds other scenarios (thesis-512, thesis-1024: the issue's trend).
  ``scripts/tree_cost_ab.py`` runs it for a baseline revision and this one, alternated.

Usage::

    python scripts/bench.py                      # all sections, tables on stdout
    python scripts/bench.py --write              # ... and into docs/results.md, docs/bench/
    python scripts/bench.py --quick              # about a minute: thesis-128/256, m141, few frames
    python scripts/bench.py --sections modes --groups cameras markers --write
    python scripts/bench.py --sections modes --variants thesis-256 --stream-frames 400
    python scripts/bench.py --sections floor --floor-batches 1 8 --floor-frames 200
    python scripts/bench.py --sections tree-cost --reps 3
    python scripts/bench.py --profile            # cProfile top 25 by tottime on thesis-256
    python scripts/bench.py --scenarios thesis-256 thesis-512 --reps 10 --frames 2

The plots need matplotlib (``pip install -e ".[bench]"``); ``--no-plots`` skips them.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import multiprocessing as mp
import os
import pstats
import resource
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

SINGLE_THREAD = common.force_single_thread()  # before numpy is imported

import numpy as np

from distmocap.evaluate import score_frame
from distmocap.plan.affinity import make_plan
from distmocap.plan.volume import CaptureVolume, visibility_grid
from distmocap.reconstruct.centralized import (
    CentralizedReconstructor,
    centroids_from_frame,
)
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import TreeReconstructor
from distmocap.scene.scenarios import generate_scene, load_scene_config

SIGMA_PX = 0.25
CENTRALIZED_SCENARIOS = ("thesis-128", "thesis-256", "thesis-512", "thesis-1024")
TARGET_SCENARIO, TARGET_MS = "thesis-256", 30.0
PROFILE_TOP = 25


# --------------------------------------------------------------------------------------------
# centralized
# --------------------------------------------------------------------------------------------


def _prepare(scenario, n_frames, sigma_px):
    """Scene frames and a set-up reconstructor for one scenario; returns a dict."""
    path = common.scenario_path(scenario)
    base = load_scene_config(path)
    cfg = load_scene_config(path, {"detection": {"noise_px": sigma_px},
                                   "frames": max(base.frames, n_frames)})
    scene = generate_scene(cfg)
    frames = [scene.frame(f) for f in range(n_frames)]
    t0 = time.perf_counter()
    reconstructor = CentralizedReconstructor(scene.rig,
                                             ReconstructionParams(camera_error_px=sigma_px))
    setup_s = time.perf_counter() - t0
    return {"name": path.stem, "scene": scene, "frames": frames, "reconstructor": reconstructor,
                "setup_s": setup_s}


def _one_frame(reconstructor, rig, fr):
    """What a frame costs: undistortion + reconstruction."""
    cent = centroids_from_frame(fr.frame, fr.cam, fr.uv, rig)
    return reconstructor.reconstruct(cent)


def time_centralized(scenario, n_frames, reps, sigma_px=SIGMA_PX, seconds=0.0):
    """Time the centralized reconstructor on one scenario; returns a record (dict).

    `reps` repetitions over the frames, more until `seconds` of timed calls have passed (the
    VM's speed drifts by a third over seconds: a window of many seconds gives the typical
    figure, its percentiles the spread)."""
    prep = _prepare(scenario, n_frames, sigma_px)
    rec, rig, frames = prep["reconstructor"], prep["scene"].rig, prep["frames"]
    t0 = time.perf_counter()
    _one_frame(rec, rig, frames[0])
    warm_s = time.perf_counter() - t0
    times = []
    results = {}
    done = 0
    while done < reps or sum(times) < seconds:
        for fr in frames:
            t0 = time.perf_counter()
            res = _one_frame(rec, rig, fr)
            times.append(time.perf_counter() - t0)
            results[fr.frame] = res
        done += 1
    missed = ghosts = points = 0
    for fr in frames:
        pts = results[fr.frame].points
        s = score_frame(fr.X, fr.n_views, pts.X[np.all(np.isfinite(pts.X), axis=1)])
        missed += s.missed
        ghosts += s.ghosts + int((~np.all(np.isfinite(pts.X), axis=1)).sum())
        points += len(pts)
    ms = np.asarray(times) * 1000.0
    return {"scenario": prep["name"], "cameras": len(rig), "camera_pairs": len(rec.pairs),
            "markers": float(np.mean([len(fr.X) for fr in frames])),
            "centroids": float(np.mean([len(fr.cam) for fr in frames])),
            "frames": len(frames), "reps": done, "calls": len(times), "setup_s": prep["setup_s"],
            "warm_s": warm_s, "median_ms": float(np.median(ms)), "min_ms": float(ms.min()),
            "max_ms": float(ms.max()), "p10_ms": float(np.percentile(ms, 10)),
            "p90_ms": float(np.percentile(ms, 90)), "timed_s": float(sum(times)),
            "points": points / len(frames), "missed": missed / len(frames),
            "ghosts": ghosts / len(frames), "sigma_px": sigma_px}


def bench_centralized(args):
    """Section ``centralized-speed``: returns (markdown body, records)."""
    scenarios = args.scenarios or ((TARGET_SCENARIO,) if args.quick else CENTRALIZED_SCENARIOS)
    records = []
    for name in scenarios:
        common.log(f"centralized: {name}, {args.frames} frame(s) x {args.reps} reps, at least "
                   f"{args.seconds:g} s ...")
        r = time_centralized(name, args.frames, args.reps, seconds=args.seconds)
        common.log(f"  setup {r['setup_s']:.2f} s, first call {r['warm_s']:.2f} s, "
                   f"median {r['median_ms']:.1f} ms, min {r['min_ms']:.1f} ms per frame "
                   f"({r['centroids']:.0f} centroids)")
        records.append(r)

    def num(x):
        return str(int(x)) if float(x).is_integer() else f"{x:.1f}"

    rows = []
    for r in records:
        target = "-"
        if r["scenario"] == TARGET_SCENARIO:
            target = f"{'pass' if r['median_ms'] <= TARGET_MS else 'FAIL'} (<= {TARGET_MS:g} ms)"
        rows.append([r["scenario"], r["cameras"], r["camera_pairs"], num(r["markers"]),
                     num(r["centroids"]), f"{r['setup_s']:.2f}", f"{r['warm_s']:.2f}",
                     r["calls"], f"{r['median_ms']:.1f}",
                     f"{r['p10_ms']:.1f} - {r['p90_ms']:.1f}", f"{r['min_ms']:.1f}",
                     num(r["points"]), f"{num(r['missed'])} / {num(r['ghosts'])}", target])
    table = common.md_table(
        ["scenario", "cameras", "camera pairs", "markers", "centroids / frame", "setup s",
         "first call s", "calls", "median ms / frame", "10-90 % ms", "min ms", "points",
         "missed / ghosts", "target"], rows)
    frames = records[0]["frames"] if records else args.frames
    body = "\n".join([
        "## Centralized reconstructor: speed, one core" + (" (quick run)" if args.quick else ""),
        "",
        common.provenance(),
        f"- threads: {_thread_note(args.pinned_cpu)}",
        "",
        (f"Noise sigma = {SIGMA_PX:g} px, `ReconstructionParams(camera_error_px={SIGMA_PX:g})`, "
        f"scenario seeds as in their configs. Per scenario: setup = building the "
        "reconstructor (visibility grid, camera-pair order, fundamental matrices), timed once; "
        "first call = the warm-up frame (numba compilation or cache load, caches), not counted "
        f"below; then repetitions over the first {frames} frame(s): at least {args.reps}, "
        f"and more until {args.seconds:g} s of calls have passed (the VM's speed drifts by about "
        "a third over seconds; the 10-90 % column is that spread); a call = undistortion + "
        "reconstruction of one frame (scene "
        "generation excluded). camera pairs = pairs that share volume (the ones C.1 may try). "
        "missed / ghosts: per frame, 15 mm tolerance, reconstructable = seen by >= 3 cameras "
        f"(accuracy: the `centralized-accuracy` section). Target (issue 3): "
        f"{TARGET_SCENARIO} at {SIGMA_PX:g} px in at most {TARGET_MS:g} ms per frame (median)."),
        "",
        table,
    ])
    return body, records


def profile_centralized(args):
    """cProfile of the centralized reconstructor on thesis-256 (or the first --scenarios)."""
    name = args.scenarios[0] if args.scenarios else TARGET_SCENARIO
    common.log(f"profile: {name}, {args.frames} frame(s) x {args.reps} reps after a warm-up")
    prep = _prepare(name, args.frames, SIGMA_PX)
    rec, rig, frames = prep["reconstructor"], prep["scene"].rig, prep["frames"]
    _one_frame(rec, rig, frames[0])
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(args.reps):
        for fr in frames:
            _one_frame(rec, rig, fr)
    prof.disable()
    calls = args.reps * len(frames)
    wall = time.perf_counter() - t0
    out = io.StringIO()
    stats = pstats.Stats(prof, stream=out)
    stats.sort_stats("tottime").print_stats(PROFILE_TOP)
    print(f"# cProfile: {name}, sigma {SIGMA_PX:g} px, {calls} calls, "
          f"{1000 * wall / calls:.1f} ms per call under the profiler "
          f"(times below are totals over the {calls} calls); {_thread_note(args.pinned_cpu)}")
    print(out.getvalue())


# --------------------------------------------------------------------------------------------
# modes: centralized, frame-parallel centralized, in-process tree, distributed runtime
# --------------------------------------------------------------------------------------------

MODES = ("centralized", "parallel", "tree", "distributed")
MODE_LABELS = {"centralized": "centralized, 1 process", "parallel": "centralized, frame-parallel",
               "tree": "tree, in-process", "distributed": "distributed runtime"}
MODE_SHORT = {"centralized": "centr.", "parallel": "centr. x{w}", "tree": "tree",
              "distributed": "distr."}
GROUPS = ("stream", "cameras", "markers", "noise", "plans")
WORKERS = 2
BATCH_FRAMES = 8
STREAM_FRAMES, QUICK_STREAM_FRAMES = 200, 16
BUSY_RETRY_CORES, BUSY_PAUSE_S, MAX_BUSY_RETRIES = 0.25, 10.0, 12
"""A measurement during which other programs used more than this many cores is measured once
more after a pause (at most 12 per run); the less disturbed of the two is kept."""
JOB_TIMEOUT_S = 1200.0
"""A (scenario, mode) that has not answered in this long is killed and reported failed."""

RING = {"height": 4.0, "radius": 15.0, "d_max": 40.0}
"""Wall rings of 8-64 cameras around the thesis-256 people (the thesis's 5.5 grids start at 128:
fewer ceiling cameras 2 m or more apart, seeing 6.4 m, leave most markers with < 3 views)."""

RUNTIME_TIMEOUTS = {"coordinator_timeout_s": 60.0, "ready_timeout_s": 180.0,
                    "heartbeat_timeout_s": 10.0, "stall_timeout_s": 180.0,
                    "stop_timeout_s": 20.0}
"""Watchdog limits of the benchmark's runs: with the defaults, 1023 node processes starting on
2 cores hear nothing from the coordinator for 10 s and leave (NodeFailed, exit status 2)."""

THESIS_CAMERAS = {128: 0.075, 256: 0.075, 512: 0.055, 1024: 0.09}
"""Thesis §5.5 Tables 5.4-5.7: eq. 3.1 total time (s) per camera count (128: d_max 8 m)."""
THESIS_MARKERS = {141: 0.014, 212: 0.018, 282: 0.023, 424: 0.033, 846: 0.075, 1692: 0.251}
"""Thesis §5.7 Tables 5.12-5.16 and 5.5: eq. 3.1 total time (s) per marker count, 256 cameras."""
THESIS_RATIO_256 = 1.40
"""Thesis §5.9: the centralized code 40 % slower than the (simulated, eq. 3.1) tree, 256 cameras."""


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


def _by(records) -> dict:
    return {(r["variant"], r["mode"]): r for r in records if "error" not in r}


def _slope(xs, ys):
    """Exponent b of y ~ x^b (least squares in log-log), or None with < 2 usable points."""
    pts = [(x, y) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def _ms_per_frame(rec):
    """Wall time per frame of a mode on this machine (1 / throughput), ms."""
    return 1000.0 / rec["fps"] if rec and rec.get("fps") else None


SERIES_METRICS = (
    ("centralized compute", "centralized", lambda r: r.get("compute_ms")),
    ("frame-parallel wall", "parallel", _ms_per_frame),
    ("tree one-core", "tree", lambda r: r.get("compute_ms")),
    ("tree eq. 3.1", "tree", lambda r: r.get("eq31_ms")),
    ("distributed wall", "distributed", _ms_per_frame),
    ("distributed eq. 3.1", "distributed", lambda r: r.get("eq31_ms")),
)
"""The per-frame times whose growth is fitted: (label, mode, value of a record in ms)."""


def _series(variants, by, group, pick):
    """(variant, x) of a group's series: cameras or markers, sorted by x."""
    out = []
    for v in variants:
        if group not in v.groups or not pick(v):
            continue
        rec = next((by[(v.name, m)] for m in MODES if (v.name, m) in by), None)
        if rec is None:
            continue
        x = rec["cameras"] if group == "cameras" else rec["markers"]
        out.append((v, x))
    return sorted(out, key=lambda t: t[1])


def _growth(variants, by, group, pick, thesis=None) -> dict:
    series = _series(variants, by, group, pick)
    xs = [x for _, x in series]
    fits = {}
    for label, mode, get in SERIES_METRICS:
        ys = [get(by[(v.name, mode)]) if (v.name, mode) in by else None for v, _ in series]
        fits[label] = {"exponent": _slope(xs, ys), "ms": ys}
    if thesis:
        tx = [x for x in xs if round(x) in thesis]
        fits["thesis eq. 3.1"] = {"exponent": _slope(tx, [thesis[round(x)] for x in tx]),
                                  "ms": [thesis[round(x)] * 1000.0 if round(x) in thesis
                                         else None for x in xs]}
    return {"variants": [v.name for v, _ in series], "x": xs, "fits": fits}


def summarize_modes(records, variants, workers) -> dict:
    """The figures of the section: ratios, growth exponents, per-level shares, memory."""
    by = _by(records)
    ratios = {}
    for v in variants:
        c, _, t, d = (by.get((v.name, m)) for m in MODES)
        fps = {m: (by[(v.name, m)]["fps"] if (v.name, m) in by else None) for m in MODES}

        def ratio(a, b):
            return a / b if a and b else None
        ratios[v.name] = {
            "fps": fps,
            "distributed_over_centralized": ratio(fps["distributed"], fps["centralized"]),
            "distributed_over_parallel": ratio(fps["distributed"], fps["parallel"]),
            "parallel_over_centralized": ratio(fps["parallel"], fps["centralized"]),
            "tree_over_centralized": ratio(fps["tree"], fps["centralized"]),
            "centralized_over_tree_eq31": ratio(c and c.get("compute_ms"),
                                                t and t.get("eq31_ms")),
            "centralized_over_distributed_eq31": ratio(c and c.get("compute_ms"),
                                                       d and d.get("eq31_ms")),
        }
    growth = {
        "cameras_ceiling": _growth(variants, by, "cameras",
                                   lambda v: not v.name.startswith("ring-"), THESIS_CAMERAS),
        "cameras_ring": _growth(variants, by, "cameras", lambda v: v.name.startswith("ring-")),
        "markers": _growth(variants, by, "markers", lambda v: True, THESIS_MARKERS),
    }
    memory = {}
    for v in variants:
        d = by.get((v.name, "distributed"))
        if d:
            mem = d["memory"]
            memory[v.name] = {"nodes": d["nodes"], "node_uss_mb": mem.get("node_uss_mean"),
                              "node_pss_mb": mem.get("node_pss_mean"),
                              "nodes_pss_sum_mb": mem.get("nodes_pss_sum"),
                              "footprint_mb": mem.get("footprint_mb")}
    return {"ratios": ratios, "growth": growth, "memory": memory,
            "failed": [f"{r['variant']} {r['mode']}: {r['error']}" for r in records
                       if "error" in r]}


# -- report --------------------------------------------------------------------------------------


def _num(x, digits=1):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _ratio(x):
    return "-" if x is None else f"{x:.2f}x"


def _pct(x):
    return "-" if x is None else f"{100 * x:.0f} %"


def _exp(x):
    return "-" if x is None else f"{x + 0.0:.2f}".replace("-0.00", "0.00")


def _mode_name(mode, workers):
    return MODE_LABELS[mode] + (f" ({workers} processes)" if mode == "parallel" else "")


def _main_variant(variants):
    """The variant of the headline figures: thesis-256 at 0.25 px, affinity plan."""
    for v in variants:
        if v.scenario == "thesis-256" and not v.overrides and v.strategy == "affinity" \
                and v.sigma == SIGMA_PX:
            return v
    return variants[0] if variants else None


def _levels_table(rec) -> str:
    rows = []
    for lv in rec["levels"]:
        rows.append([lv["level"], lv["nodes"], _num(lv["batch_compute_ms"]),
                     _num(lv.get("batch_compute_cpu_ms")),
                     _num(lv["batch_compute_slowest_ms"]), _num(lv["batch_wait_ms"]),
                     _num(lv["batch_coding_ms"]), _num(lv.get("transport_ms")),
                     _num(lv.get("transport_p95_ms")), _num(lv["batch_comm_ms"]),
                     _pct(lv["comm_share"]),
                     _num(lv["bytes_per_frame"] / 1024.0 if lv.get("bytes_per_frame") else None)])
    rows.append(["all", sum(lv["nodes"] for lv in rec["levels"]), "", "", "", "", "", "", "",
                 _num(rec["comm_ms"]), _pct(rec["comm_share"]), ""])
    return common.md_table(
        ["level", "nodes", "compute ms (mean node)", "CPU ms (mean node)", "slowest node ms",
         "wait ms",
         "enc+dec ms", "transport ms", "transport p95 ms", "communication ms",
         "share of latency", "KiB in / frame"], rows)


def report_modes(records, variants, summary, args, plots, load_start, load_end, elapsed):
    by = _by(records)
    w = args.workers
    main = _main_variant(variants)
    quick = " (quick run)" if args.quick else ""
    title = (f"## Distributed runtime against the centralized reconstructor, "
             f"{os.cpu_count()} cores{quick}")
    lines = [title, "", common.provenance()]
    lines.append(f"- processes: every process single-threaded "
                 f"(OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1), not pinned: the OS spreads them over "
                 f"the {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()} "
                 "cores this run may use")
    if load_start and load_end:
        lines.append(f"- load average (1 min): {load_start[0]:.1f} at the start, "
                     f"{load_end[0]:.1f} at the end; this section took {elapsed / 60:.1f} min")
    others = [r["others_cores"] for r in records if r.get("others_cores") is not None]
    if others:
        lines.append(
            f"- other programs on the machine used {np.mean(others):.2f} cores on average "
            f"during the measurements (at most {max(others):.2f} during one; /proc/stat busy "
            "time minus the measurement's own CPU time): "
            + ("quiet." if max(others) < 0.1 else
               "the 2-core modes had that much less; see the *others* column below.")
            + (f" A measurement disturbed by more than {args.busy_retry:g} cores was "
               "measured once more and the less disturbed kept "
               f"({sum('disturbed_attempt' in r for r in records)} of them)."
               if args.busy_retry is not None else ""))
    lines.append("")
    lines.append(
        "Four ways to reconstruct the same frames, measured one after the other in this run, "
        "each (scenario, mode) in a fresh process: **centralized** (`CentralizedReconstructor`, "
        f"one process); **frame-parallel** ({w} forked worker processes, each with its own "
        "`CentralizedReconstructor`; the parent hands each frame's centroid arrays over a pipe "
        "to whichever worker is free, one frame per worker at a time, and gets its points "
        "back); **tree** (`TreeReconstructor`, the plan's nodes one after the other in one "
        "process); **distributed** (`distmocap.runtime` `Coordinator` with `ReconstructProgram`: "
        "one OS process per tree node, ZeroMQ ipc, "
        f"`batch_frames` = {args.batch_frames} (at most half the frames of a scenario), "
        f"`credit_window` = {args.batches_in_flight} batch(es), other watchdog limits raised: "
        + ", ".join(f"`{k}` = {v:g}" for k, v in RUNTIME_TIMEOUTS.items()) + "). "
        f"Noise sigma = {SIGMA_PX:g} px unless named, `ReconstructionParams(camera_error_px="
        "sigma)`, affinity plan (`make_plan(rig, \"affinity\")`) unless named. Frames are "
        "generated before the clock starts; every mode undistorts them inside its timed work "
        "(`centroids_from_frame`).")
    lines.append("")
    lines.append(
        "Definitions. *Throughput* = frames reconstructed / (first frame in to last result "
        "out). *Latency* = a frame entering the mode (the call, the pipe, the coordinator) to "
        "its result. *Compute* per frame: centralized and tree, the wall time of a call "
        "(undistortion + reconstruction, one core); frame-parallel, the workers' call time; "
        "distributed, the sum over all nodes of their step time (wall time of `step`, which on "
        "2 saturated cores includes waiting for a core). *eq. 3.1* = per frame the sum over "
        "levels of the slowest node (thesis eq. 3.1: the tree's time with every node on its "
        "own core and no communication). *Communication* (ms in a frame's latency): "
        "frame-parallel, latency - worker compute (pickling, pipes); distributed, per level "
        "the encode + decode time of a node for one batch (`level_summary` enc+dec per frame x "
        "frames per batch) + the transport latency of a batch message into the level "
        "(sender's send to the receiver reading it, queueing included), summed over the "
        "levels; its **share of the end-to-end latency** = that sum / mean latency (the "
        "root-to-sink edge is not in the node tables and is left out). *CPU* per frame: "
        "user + system time of the mode's processes during the stream (distributed: all "
        "nodes' whole life + the coordinator during the stream; not the fork server's "
        "preparation, which is start-up). *Start-up*: building the reconstructor(s), forking "
        "the workers, or the coordinator's start (fork server, kernels, every node READY). "
        "*Memory*: peak RSS of the measuring process (it holds the pre-generated frames); "
        "footprint = sum of PSS of all the mode's processes (frame-parallel: parent and "
        "workers; distributed: nodes + fork server peak RSS + coordinator). Missed / ghosts: "
        "per frame, 15 mm, reconstructable = seen by >= 3 cameras.")
    lines.append("")
    lines += _headline(by, variants, summary, main, w)
    lines.append("")
    lines.append("### Throughput per scenario (frames/s, this machine)")
    lines.append("")
    rows = []
    for v in variants:
        r = summary["ratios"][v.name]
        any_rec = next((by[(v.name, m)] for m in MODES if (v.name, m) in by), None)
        if any_rec is None:
            continue
        d = by.get((v.name, "distributed"))
        rows.append([v.name, any_rec["cameras"], _num(any_rec["markers"], 0),
                     _num(any_rec["centroids"], 0), any_rec["frames"],
                     *[_num(r["fps"][m], 2) for m in MODES],
                     _ratio(r["distributed_over_centralized"]),
                     _ratio(r["distributed_over_parallel"]),
                     _ratio(r["parallel_over_centralized"]),
                     _ratio(r["centralized_over_tree_eq31"]),
                     _num(d["latency_ms"]["mean"], 0) if d else "-",
                     _pct(d["comm_share"]) if d else "-"])
    lines.append(common.md_table(
        ["scenario", "cameras", "markers", "centroids / frame", "frames", "centralized",
         f"frame-parallel x{w}", "tree", "distributed", "distr. / centr.",
         f"distr. / parallel x{w}", f"parallel x{w} / centr.",
         "centr. compute / tree eq. 3.1", "distr. latency ms", "distr. comm. share"], rows))
    lines.append("")
    notes = [f"- `{v.name}`: {v.note}" for v in variants if v.note]
    if notes:
        lines += notes + [""]
    if main is not None and (main.name, "distributed") in by:
        rec = by[(main.name, "distributed")]
        lines.append(f"### Distributed runtime, per level: {main.name}, {rec['frames']} frames, "
                     f"{rec['batch_frames']} frames per batch")
        lines.append("")
        lines.append(
            "Per batch (one message) at each level: compute of the mean and of the slowest "
            "node (wall time; CPU = the mean node's CPU time in its steps, without the waits "
            "for a core), wait for the slower child, encode + decode, transport of the message into "
            "the level; communication = enc+dec + transport; share = communication / mean "
            f"end-to-end latency ({_num(rec['latency_ms']['mean'], 0)} ms; p95 "
            f"{_num(rec['latency_ms']['p95'], 0)} ms). What the levels do not account for is "
            "waiting for a core (hundreds of processes on 2 cores), the joins and the "
            "coordinator.")
        lines.append("")
        lines.append(_levels_table(rec))
        lines.append("")
    lines += _growth_lines(summary)
    lines.append("")
    lines += _memory_lines(by, variants, summary)
    lines.append("")
    if plots:
        lines.append("### Plots")
        lines.append("")
        for p in plots:
            lines.append(f"![{p.stem}](bench/{p.name})")
        lines.append("")
    lines.append("<details><summary>Every measurement</summary>")
    lines.append("")
    rows = []
    for rec in records:
        if "error" in rec:
            rows.append([rec["variant"], _mode_name(rec["mode"], w), rec.get("frames", "-"),
                         f"FAILED: {rec['error']}"] + [""] * 15)
            continue
        mem = rec["memory"]
        rows.append([rec["variant"], _mode_name(rec["mode"], w),
                     f"{rec['frames_ok']} / {rec['frames']}", _num(rec.get("plan_s"), 2),
                     _num(rec["setup_s"], 2), _num(rec["compute_ms"]), _num(rec["eq31_ms"]),
                     _num(rec.get("comm_ms")), _num(rec.get("wire_cpu_ms")),
                     _num(rec["latency_ms"]["mean"]), _num(rec["latency_ms"]["p95"]),
                     _num(rec["fps"], 2), _num(rec["cpu_ms"]),
                     _num(mem.get("peak_rss_mb"), 0), _num(mem.get("footprint_mb"), 0),
                     _num(mem.get("node_uss_mean"), 1), _num(rec["points"], 1),
                     f"{rec['missed']:.1f} / {rec['ghosts']:.1f}",
                     _num(rec.get("others_cores"), 2)])
    lines.append(common.md_table(
        ["scenario", "mode", "frames ok", "plan s", "start-up s", "compute ms / frame",
         "eq. 3.1 ms", "communication ms", "wire CPU ms / frame", "latency ms", "p95 ms",
         "frames/s", "CPU ms / frame", "peak RSS MiB", "footprint MiB", "node USS MiB",
         "points", "missed / ghosts", "others (cores)"], rows))
    lines.append("")
    lines.append("wire CPU = sum over the nodes of the CPU time of encode + decode per frame "
                 "(compute ms is wall time, which on saturated cores holds the waits for a "
                 "core); others = cores "
                 "other programs used during the measurement. Per-level tables of every "
                 "distributed run:")
    lines.append("")
    for v in variants:
        rec = by.get((v.name, "distributed"))
        if rec is None or (main is not None and v.name == main.name):
            continue
        lines.append(f"{v.name} ({rec['frames']} frames, {rec['batch_frames']} per batch, "
                     f"latency {_num(rec['latency_ms']['mean'], 0)} ms):")
        lines.append("")
        lines.append(_levels_table(rec))
        lines.append("")
    lines.append("</details>")
    if summary["failed"]:
        lines.append("")
        lines.append("Failed measurements: " + "; ".join(summary["failed"]))
    return "\n".join(lines)


def _headline(by, variants, summary, main, w) -> list:
    if main is None:
        return []
    r = summary["ratios"][main.name]
    c, p, d = (by.get((main.name, m)) for m in ("centralized", "parallel", "distributed"))
    out = [f"### Figures ({main.name})", ""]
    if c and d:
        out.append(
            f"- **Throughput, distributed / centralized on {os.cpu_count()} cores: "
            f"{_ratio(r['distributed_over_centralized'])}** ({_num(d['fps'], 2)} against "
            f"{_num(c['fps'], 2)} frames/s); against the frame-parallel centralized on {w} "
            f"processes ({_num(p['fps'], 2) if p else '-'} frames/s): "
            f"{_ratio(r['distributed_over_parallel'])}. The thesis's simulated tree (eq. 3.1, "
            f"no communication) was {THESIS_RATIO_256:.1f}x faster than its centralized code "
            "at 256 cameras (§5.9); ours, the same comparison (centralized compute / tree "
            f"eq. 3.1 per frame): {_ratio(r['centralized_over_tree_eq31'])} in one process, "
            f"{_ratio(r['centralized_over_distributed_eq31'])} from the distributed run's "
            "node times.")
    if d:
        shares = ", ".join(f"L{lv['level']} {_pct(lv['comm_share'])}" for lv in d["levels"])
        out.append(f"- **Communication share of the end-to-end latency: "
                   f"{_pct(d['comm_share'])}** ({_num(d['comm_ms'], 0)} ms of a frame's "
                   f"{_num(d['latency_ms']['mean'], 0)} ms from source to sink, batches of "
                   f"{d['batch_frames']}); per level: {shares}.")
    g = summary["growth"]
    cam, mk = g["cameras_ceiling"], g["markers"]
    if len(cam["x"]) >= 2:
        f = cam["fits"]
        out.append(
            f"- **Time against cameras** ({', '.join(str(int(x)) for x in cam['x'])}, thesis "
            "§5.5 ceiling grids, 846 markers), exponent b of time ~ cameras^b: distributed "
            f"wall {_exp(f['distributed wall']['exponent'])}, tree eq. 3.1 "
            f"{_exp(f['tree eq. 3.1']['exponent'])}, centralized "
            f"{_exp(f['centralized compute']['exponent'])}; the thesis (eq. 3.1): "
            f"{_exp(f.get('thesis eq. 3.1', {}).get('exponent'))} (flat)."
            + _cpu_growth_note(by, cam))
    if len(mk["x"]) >= 2:
        f = mk["fits"]
        worst = max((v["exponent"] for k, v in f.items()
                     if v["exponent"] is not None and not k.startswith("thesis")), default=None)
        out.append(
            f"- **Time against markers** ({', '.join(str(int(x)) for x in mk['x'])} under 256 "
            f"cameras), exponent: distributed wall {_exp(f['distributed wall']['exponent'])}, "
            f"tree eq. 3.1 {_exp(f['tree eq. 3.1']['exponent'])}, centralized "
            f"{_exp(f['centralized compute']['exponent'])}; thesis "
            f"{_exp(f.get('thesis eq. 3.1', {}).get('exponent'))}. Largest of ours "
            f"{_exp(worst)}: "
            + ("**no worse than linear**." if worst is not None and worst <= 1.0 else
               "**worse than linear** (target: <= 1)."))
    if d:
        mem = d["memory"]
        out.append(f"- **Memory per node process**: {_num(mem.get('node_uss_mean'), 1)} MiB "
                   f"private (USS), {_num(mem.get('node_pss_mean'), 1)} MiB PSS, mean over "
                   f"{d['nodes']} nodes; all nodes {_num(mem.get('nodes_pss_sum'), 0)} MiB PSS; "
                   f"the whole distributed run {_num(mem.get('footprint_mb'), 0)} MiB against "
                   f"{_num(c['memory']['peak_rss_mb'], 0) if c else '-'} MiB peak RSS of the "
                   "centralized process.")
    return out


def _cpu_growth_note(by, series) -> str:
    """The distributed runtime's CPU per frame at the ends of a camera series."""
    ends = [by.get((series["variants"][i], "distributed")) for i in (0, -1)]
    if not all(ends):
        return ""
    a, b = ends
    return (f" The distributed runtime runs cameras - 1 node processes: its CPU per frame goes "
            f"from {_num(a['cpu_ms'], 0)} ms ({a['nodes']} nodes) to {_num(b['cpu_ms'], 0)} ms "
            f"({b['nodes']} nodes), the centralized reconstructor's from "
            f"{_num(by[(series['variants'][0], 'centralized')]['cpu_ms'], 0)} to "
            f"{_num(by[(series['variants'][-1], 'centralized')]['cpu_ms'], 0)} ms."
            if (series["variants"][0], "centralized") in by
            and (series["variants"][-1], "centralized") in by else "")


def _growth_lines(summary) -> list:
    g = summary["growth"]
    rows = []
    for key, title in (("cameras_ceiling", "cameras, ceiling grids (§5.5)"),
                       ("cameras_ring", "cameras, wall rings"),
                       ("markers", "markers, 256 cameras (§5.7)")):
        s = g[key]
        if len(s["x"]) < 2:
            continue
        xs = f"{int(s['x'][0])} - {int(s['x'][-1])}"
        labels = [lab for lab, _, _ in SERIES_METRICS] + ["thesis eq. 3.1"]
        rows.append([title, xs, *[_exp(s["fits"].get(lab, {}).get("exponent")) for lab in labels]])
    if not rows:
        return []
    out = ["### Growth with cameras and markers", "",
           ("Exponent b of a least-squares fit time ~ x^b in log-log over the series (1 = "
            "linear, 2 = quadratic); per-frame times as defined above, wall = 1 / throughput. "
            "The ring series keeps the markers and grows the centroids with the cameras "
            "(every camera sees most markers); the ceiling grids keep about 30 centroids per "
            "camera."), ""]
    out.append(common.md_table(
        ["series", "x", *[lab for lab, _, _ in SERIES_METRICS], "thesis eq. 3.1"], rows))
    out.append("")
    rows = []
    for key in ("cameras_ring", "cameras_ceiling", "markers"):
        s = g[key]
        for i, (name, x) in enumerate(zip(s["variants"], s["x"])):
            rows.append([name, _num(x, 0), *[_num(s["fits"][lab]["ms"][i])
                                             for lab, _, _ in SERIES_METRICS],
                         _num((s["fits"].get("thesis eq. 3.1") or {"ms": [None] * len(s["x"])})
                              ["ms"][i])])
    out.append("<details><summary>The times fitted (ms per frame)</summary>")
    out.append("")
    out.append(common.md_table(["scenario", "x", *[lab for lab, _, _ in SERIES_METRICS],
                                "thesis eq. 3.1"], rows))
    out.append("")
    out.append("</details>")
    return out


def _memory_lines(by, variants, summary) -> list:
    rows = []
    for v in variants:
        m = summary["memory"].get(v.name)
        if m is None:
            continue
        c = by.get((v.name, "centralized"))
        p = by.get((v.name, "parallel"))
        t = by.get((v.name, "tree"))
        rows.append([v.name, m["nodes"], _num(m["node_uss_mb"], 1), _num(m["node_pss_mb"], 1),
                     _num(m["nodes_pss_sum_mb"], 0), _num(m["footprint_mb"], 0),
                     _num(c["memory"]["peak_rss_mb"], 0) if c else "-",
                     _num(p["memory"]["footprint_mb"], 0) if p else "-",
                     _num(t["memory"]["peak_rss_mb"], 0) if t else "-"])
    if not rows:
        return []
    return ["### Memory", "",
            ("Distributed: per node process the mean USS (private pages) and PSS (shared "
             "pages split among their sharers) at the end of the run; all nodes' PSS; the "
             "run's footprint (nodes + fork server + coordinator). Others: peak RSS of the "
             "process, frame-parallel the PSS of parent and workers."), "",
            common.md_table(["scenario", "nodes", "node USS MiB", "node PSS MiB",
                             "all nodes PSS MiB", "distributed footprint MiB",
                             "centralized peak RSS MiB", "frame-parallel footprint MiB",
                             "tree peak RSS MiB"], rows)]


# -- plots -----------------------------------------------------------------------------------


def require_matplotlib():
    """matplotlib with the Agg backend, or exit with a one-line message."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("bench.py: the plots of the modes section need matplotlib, which is "
                         "not installed: pip install -e \".[bench]\" (or run with --no-plots)")
    return plt


def _log_x(ax, xs):
    """Log x axis ticked at the measured x values, written plainly (8, 16, ... 1024)."""
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator(sorted({float(x) for x in xs if x})))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))


def _plain_log_y(ax):
    """Log y axis labelled 1, 2, 5, 10, 20, ... rather than in scientific notation."""
    from matplotlib.ticker import FuncFormatter

    def minor(v, _pos):
        if v <= 0:
            return ""
        mant = round(v / 10 ** math.floor(math.log10(v)))
        return f"{v:g}" if mant in (2, 5) else ""

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(minor))


_STYLE = {"centralized": ("tab:blue", "o"), "parallel": ("tab:cyan", "s"),
          "tree": ("tab:green", "^"), "distributed": ("tab:red", "D")}


def plot_modes(records, variants, summary, out_dir, workers) -> list:
    """The PNG plots of the modes section into `out_dir`; returns their paths."""
    plt = require_matplotlib()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    by = _by(records)
    paths = []
    label = {m: _mode_name(m, workers) for m in MODES}

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    g = summary["growth"]
    # throughput and per-frame time against cameras
    ring, ceil = g["cameras_ring"], g["cameras_ceiling"]
    if len(ring["x"]) + len(ceil["x"]) >= 2:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
        for mode in MODES:
            col, mk = _STYLE[mode]
            for s, filled in ((ring, False), (ceil, True)):
                xs = [x for n, x in zip(s["variants"], s["x"]) if (n, mode) in by]
                ys = [by[(n, mode)]["fps"] for n in s["variants"] if (n, mode) in by]
                a1.plot(xs, ys, marker=mk, color=col, mfc=col if filled else "white",
                        label=label[mode] if filled or not ceil["x"] else None)
        a1.set(xlabel="cameras", ylabel="frames / s",
               title="Throughput (hollow: wall rings, filled: ceiling grids)")
        _log_x(a1, ring["x"] + ceil["x"])
        _plain_log_y(a1)
        a1.legend(fontsize=8)
        for lab, col, ls in (("centralized compute", "tab:blue", "-"),
                             ("tree eq. 3.1", "tab:green", "-"),
                             ("distributed eq. 3.1", "tab:red", "-"),
                             ("distributed wall", "tab:red", ":"),
                             ("thesis eq. 3.1", "black", "--")):
            for s in (ring, ceil):
                f = s["fits"].get(lab)
                if not f:
                    continue
                pts = [(x, y) for x, y in zip(s["x"], f["ms"]) if y]
                if pts:
                    a2.plot(*zip(*pts), color=col, ls=ls, marker=".",
                            label=lab if s is ceil or not ceil["x"] else None)
        a2.set(xlabel="cameras", ylabel="ms per frame",
               title="Time per frame against cameras")
        _log_x(a2, ring["x"] + ceil["x"])
        _plain_log_y(a2)
        a2.legend(fontsize=8)
        save(fig, "bench-cameras.png")
    mk_s = g["markers"]
    if len(mk_s["x"]) >= 2:
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        for (lab, _, _), col, ls in zip(SERIES_METRICS, ("tab:blue", "tab:cyan", "tab:green",
                                                         "tab:olive", "tab:red", "tab:pink"),
                                        ("-", "-", "-", "--", "-", "--")):
            f = mk_s["fits"][lab]
            pts = [(x, y) for x, y in zip(mk_s["x"], f["ms"]) if y]
            if pts:
                ax.plot(*zip(*pts), color=col, ls=ls, marker="o", ms=4,
                        label=f"{lab} (b = {_exp(f['exponent'])})")
        th = mk_s["fits"].get("thesis eq. 3.1")
        if th:
            pts = [(x, y) for x, y in zip(mk_s["x"], th["ms"]) if y]
            if pts:
                ax.plot(*zip(*pts), color="black", ls=":", marker="x",
                        label=f"thesis eq. 3.1, C++ (b = {_exp(th['exponent'])})")
        x0, x1 = min(mk_s["x"]), max(mk_s["x"])
        ref = [y for y in mk_s["fits"]["centralized compute"]["ms"] if y]
        if ref:
            y0 = ref[0]
            ax.plot([x0, x1], [y0, y0 * x1 / x0], color="grey", lw=0.8, ls="-.",
                    label="linear (b = 1)")
        ax.set(xlabel="markers (256 cameras)",
               ylabel="ms per frame", title="Time per frame against markers")
        _log_x(ax, mk_s["x"])
        _plain_log_y(ax)
        ax.legend(fontsize=7)
        save(fig, "bench-markers.png")
    main = _main_variant(variants)
    d = by.get((main.name, "distributed")) if main else None
    if d and d["levels"]:
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        lv = d["levels"]
        L = [x["level"] for x in lv]
        parts = (("compute (slowest node)", "batch_compute_slowest_ms", "tab:green"),
                 ("wait for the slower child", "batch_wait_ms", "tab:gray"),
                 ("encode + decode", "batch_coding_ms", "tab:orange"),
                 ("transport", "transport_ms", "tab:red"))
        bottom = np.zeros(len(L))
        for name, key, col in parts:
            vals = np.array([x.get(key) or 0.0 for x in lv])
            ax.bar(L, vals, bottom=bottom, color=col, label=name)
            bottom += vals
        for x, s, top in zip(L, [x["comm_share"] for x in lv], bottom):
            ax.text(x, top, _pct(s), ha="center", va="bottom", fontsize=7)
        ax.set(xlabel="level", ylabel="ms per batch",
               title=f"{main.name}, distributed: per level per batch of {d['batch_frames']} "
                     f"(labels: communication share of the {_num(d['latency_ms']['mean'], 0)} "
                     "ms latency)")
        ax.title.set_fontsize(8)
        ax.legend(fontsize=8)
        save(fig, "bench-levels.png")
    mem_rows = [(by[(v.name, "distributed")], v) for v in variants
                if (v.name, "distributed") in by and "cameras" in v.groups]
    if mem_rows:
        mem_rows.sort(key=lambda t: t[0]["cameras"])
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        xs = [r["cameras"] for r, _ in mem_rows]
        a1.plot(xs, [r["memory"].get("node_uss_mean") for r, _ in mem_rows], "o-",
                label="node USS (private)")
        a1.plot(xs, [r["memory"].get("node_pss_mean") for r, _ in mem_rows], "s-",
                label="node PSS")
        a1.set(xlabel="cameras", ylabel="MiB", title="Memory per node process")
        _log_x(a1, xs)
        a1.set_ylim(bottom=0)
        a1.legend(fontsize=8)
        for mode in MODES:
            col, mk = _STYLE[mode]
            pts = [(by[(v.name, mode)]["cameras"], by[(v.name, mode)]["memory"].get(
                "footprint_mb", by[(v.name, mode)]["memory"].get("peak_rss_mb")))
                for _, v in mem_rows if (v.name, mode) in by]
            if pts:
                a2.plot(*zip(*pts), marker=mk, color=col, label=label[mode])
        a2.set(xlabel="cameras", ylabel="MiB",
               title="Memory of a mode (footprint or peak RSS)")
        _log_x(a2, xs)
        _plain_log_y(a2)
        a2.legend(fontsize=8)
        save(fig, "bench-memory.png")
    noise = [v for v in variants if "noise" in v.groups]
    plans = [v for v in variants if "plans" in v.groups]
    if len(noise) >= 2 or len(plans) >= 2:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        if len(noise) >= 2:
            noise.sort(key=lambda v: v.sigma)
            for mode in MODES:
                col, mk = _STYLE[mode]
                pts = [(v.sigma, by[(v.name, mode)]["fps"]) for v in noise if (v.name, mode) in by]
                if pts:
                    axes[0].plot(*zip(*pts), marker=mk, color=col, label=label[mode])
            axes[0].set(xlabel="noise sigma (px)",
                        ylabel="frames / s", title="Throughput against noise (thesis-256)")
            _log_x(axes[0], [v.sigma for v in noise])
            _plain_log_y(axes[0])
            axes[0].legend(fontsize=8)
        if len(plans) >= 2:
            width = 0.8 / len(plans)
            for j, v in enumerate(plans):
                vals = [by[(v.name, m)]["fps"] if (v.name, m) in by else 0.0 for m in MODES]
                axes[1].bar(np.arange(len(MODES)) + j * width, vals, width,
                            label=v.name if v.strategy == "random" else f"{v.name} (affinity)")
            axes[1].set_xticks(np.arange(len(MODES)) + width * (len(plans) - 1) / 2)
            axes[1].set_xticklabels([MODE_SHORT[m].format(w=workers) for m in MODES])
            axes[1].set(ylabel="frames / s", title="Affinity against a random plan")
            axes[1].legend(fontsize=8)
        save(fig, "bench-noise-plans.png")
    return paths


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
    return Centroids._raw(np.full(len(c), f, np.int64), c.cam, c.uv, c.gid)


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



# --------------------------------------------------------------------------------------------
# tree-cost: the tree's work and critical path against the centralized reconstructor (issue 15)
# --------------------------------------------------------------------------------------------

COST_SCENARIO, COST_FRAMES, COST_BATCH = "thesis-256", 8, 8
COST_REPS, QUICK_COST_REPS = 5, 2
ROOT_PHASES = ("settle", "round_candidates", "resolve", "borrow")
"""The functions of the root's `_finish` timed apart (`node.py` namespace): settling, the C.1
recovery over camera pairs, its claims and C.2, the borrowing."""


def _node_costs(tree, stats, n_frames: int) -> dict:
    """Per frame (ms): the sum of all node steps, eq. 3.1, the root's step, per level."""
    per = 1e3 / n_frames
    levels = []
    for ids in tree.levels:
        times = [stats[i].compute_s for i in ids]
        levels.append({"nodes": len(ids), "max_ms": max(times) * per,
                       "total_ms": sum(times) * per})
    return {"work_ms": sum(lv["total_ms"] for lv in levels),
            "eq31_ms": sum(lv["max_ms"] for lv in levels),
            "root_ms": stats[tree.plan.root.id].compute_s * per, "levels": levels}


def _median_costs(runs: list, average=np.median) -> dict:
    """The median (or `average`) over runs of every figure of `_node_costs`."""
    med = {k: float(average([r[k] for r in runs])) for k in ("work_ms", "eq31_ms", "root_ms")}
    med["levels"] = [{k: float(average([r["levels"][L][k] for r in runs]))
                      for k in ("nodes", "max_ms", "total_ms")}
                     for L in range(len(runs[0]["levels"]))]
    return med


def _mean_costs(runs: list) -> dict:
    """The mean over frames (or batches) of every figure of `_node_costs`."""
    return _median_costs(runs, np.mean)


def profile_root(tree, outputs) -> dict:
    """The root's step re-run alone on its children's `outputs`, with the functions of
    `ROOT_PHASES` timed (wrapped in the `node` module for this call only): ms per phase, the
    whole step and its `_finish`."""
    from distmocap.reconstruct import node as node_mod

    setup = tree.setups[tree.plan.root.id]
    inputs = [outputs[ref] for _, ref in setup.children]
    while len(inputs) < 2:
        inputs.append(type(inputs[0]).empty())
    spent = dict.fromkeys(ROOT_PHASES + ("_finish",), 0.0)
    calls = dict.fromkeys(spent, 0)
    saved = {name: getattr(node_mod, name) for name in spent}
    in_finish = [False]

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            if name == "_finish":
                in_finish[0] = True
            try:
                return fn(*a, **k)
            finally:
                if name == "_finish":
                    in_finish[0] = False
                if name == "_finish" or in_finish[0]:
                    spent[name] += time.perf_counter() - t0
                    calls[name] += 1
        return wrapper

    for name, fn in saved.items():
        setattr(node_mod, name, timed(name, fn))
    try:
        t0 = time.perf_counter()
        setup.step(inputs[0], inputs[1], tree.rig, tree.params, tree.grid)
        step_s = time.perf_counter() - t0
    finally:
        for name, fn in saved.items():
            setattr(node_mod, name, fn)
    return {"step_ms": step_s * 1e3, **{f"{k}_ms": v * 1e3 for k, v in spent.items()},
            "calls": calls}


def time_tree_cost(scenario: str, reps: int, n_frames: int = COST_FRAMES,
                   batch: int = COST_BATCH, sigma_px: float = SIGMA_PX) -> dict:
    """Centralized against the tree on the same frames, interleaved frame by frame.

    Every time is CPU time of this thread (``time.thread_time``: what another process on a
    shared core takes does not count). Per repetition, for each of the `n_frames` frames: the
    centralized reconstructor, then the tree (`run_nodes`, the affinity plan) on that frame
    alone; then the tree on batches of `batch` frames (`stack_frames`, as the distributed
    runtime batches them). Medians over `reps`; the root's `_finish` profiled
    (`profile_root`, wall time) on every single frame of the last repetition. Returns a record
    (dict)."""
    from distmocap.reconstruct.frame import stack_frames

    clock = time.thread_time
    prep = _prepare(scenario, n_frames, sigma_px)
    rig = prep["scene"].rig
    params = ReconstructionParams(camera_error_px=sigma_px)
    grid = _grid(rig, params)
    plan = make_plan(rig, "affinity", seed=0, grid=grid)
    central = CentralizedReconstructor(rig, params, grid=grid)
    tree = TreeReconstructor(rig, plan, params, grid)
    tables = [centroids_from_frame(fr.frame, fr.cam, fr.uv, rig) for fr in prep["frames"]]
    batches = [stack_frames(tables[i:i + batch])[0] for i in range(0, n_frames, batch)]
    central.reconstruct(tables[0])  # compile / load the kernels, fill caches
    tree.run_nodes(tables[0])
    tree.run_nodes(batches[0])
    central_ms, singles, batched, profiles = [], [], [], []
    for rep in range(reps):
        c_ms, single = [], []
        for t in tables:
            c0 = clock()
            central.reconstruct(t)
            c_ms.append((clock() - c0) * 1e3)
            outputs, stats = tree.run_nodes(t, clock=clock)
            single.append(_node_costs(tree, stats, 1))
            if rep == reps - 1:
                profiles.append(profile_root(tree, outputs))
        central_ms.append(float(np.mean(c_ms)))
        singles.append(_mean_costs(single))
        batched.append(_mean_costs([_node_costs(tree, tree.run_nodes(cent, clock=clock)[1],
                                                batch) for cent in batches]))
    profile = {k: float(np.mean([p[k] for p in profiles])) for k in profiles[0] if k != "calls"}
    profile["calls"] = profiles[0]["calls"]
    return {"scenario": prep["name"], "sigma_px": sigma_px, "frames": n_frames, "batch": batch,
            "reps": reps, "centroids": float(np.mean([len(t) for t in tables])),
            "central_ms": float(np.median(central_ms)), "central_ms_runs": central_ms,
            "single": _median_costs(singles), "batched": _median_costs(batched),
            "single_runs": [s["work_ms"] for s in singles],
            "batched_runs": [b["work_ms"] for b in batched], "root_profile": profile}


def cost_line(rec: dict) -> str:
    """The issue's line a script can read (batches of frames)."""
    c, b = rec["central_ms"], rec["batched"]
    return (f"tree work / centralized = {b['work_ms'] / c:.2f}x; "
            f"eq. 3.1 / centralized = {b['eq31_ms'] / c:.2f}x")


def _cost_rows(rec: dict) -> list:
    """The summary rows of one scenario's tree-cost record: single frames, batches."""
    c = rec["central_ms"]
    rows = []
    for name, r in (("single frames", rec["single"]), (f"batches of {rec['batch']}",
                                                       rec["batched"])):
        rows.append((name, _num(c, 1), _num(r["work_ms"], 1), _num(r["eq31_ms"], 1),
                     _num(r["root_ms"], 1), f"{r['work_ms'] / c:.2f}x",
                     f"{r['eq31_ms'] / c:.2f}x", _pct(r["root_ms"] / r["eq31_ms"])))
    return rows


def _cost_details(rec: dict) -> list:
    """Markdown lines of one scenario: the per-level table and the root's profile."""
    level_rows = []
    for L, (s, b) in enumerate(zip(rec["single"]["levels"], rec["batched"]["levels"]), 1):
        level_rows.append((L, int(s["nodes"]), _num(s["total_ms"], 2), _num(s["max_ms"], 2),
                           _num(b["total_ms"], 2), _num(b["max_ms"], 2)))
    p = rec["root_profile"]
    rest = p["_finish_ms"] - sum(p[f"{k}_ms"] for k in ROOT_PHASES)
    prof_rows = [("root step", _num(p["step_ms"], 1), "-"),
                 ("phases 1-3 (3D+3D, 3D+2D, 2D+2D)", _num(p["step_ms"] - p["_finish_ms"], 1),
                  "-"),
                 ("`_finish`", _num(p["_finish_ms"], 1), p["calls"]["_finish"])]
    prof_rows += [(f"- `{k}`", _num(p[f"{k}_ms"], 1), p["calls"][k]) for k in ROOT_PHASES]
    prof_rows.append(("- rest (glue)", _num(rest, 1), "-"))
    return [
        f"{rec['scenario']}, per level (ms per frame):", "",
        common.md_table(("level", "nodes", "single: total", "single: max", "batch: total",
                         "batch: max"), level_rows), "",
        f"{rec['scenario']}, the root's step on single frames, re-run alone on its children's "
        "outputs with the functions of its `_finish` timed (wall time, mean over the frames of "
        "the last repetition; `round_candidates` and `resolve` there are the C.1 recovery "
        "over camera pairs and the claims and C.2):", "",
        common.md_table(("root part", "ms / frame", "calls"), prof_rows), ""]


def bench_tree_cost(args):
    """Section ``tree-cost``: returns (markdown body, records)."""
    reps = args.reps if args.reps_given else (QUICK_COST_REPS if args.quick else COST_REPS)
    scenarios = args.cost_scenarios or [COST_SCENARIO]
    t_start = time.perf_counter()
    records = []
    for name in scenarios:
        common.log(f"tree-cost: {name} at {SIGMA_PX:g} px, {COST_FRAMES} frames, "
                   f"{reps} interleaved repetitions ...")
        records.append(time_tree_cost(name, reps))
        common.log(f"  {name}: {cost_line(records[-1])}")
    rows = [(r["scenario"], *row) for r in records for row in _cost_rows(r)]
    lines = []
    for r in records:
        if r["scenario"] == COST_SCENARIO:
            lines.append(cost_line(r))
    rec = records[0]
    body = [
        "## Tree cost against the centralized reconstructor (issue 15)", "",
        common.provenance(), "",
        f"{', '.join(r['scenario'] for r in records)} at {SIGMA_PX:g} px, {rec['frames']} "
        "frames each, affinity plan (`make_plan(rig, \"affinity\", seed=0)`), one process, "
        f"one thread. Each of {rec['reps']} repetitions runs, frame by frame, the centralized "
        "reconstructor and then the tree (`TreeReconstructor.run_nodes`) on that frame alone, "
        f"then the tree on batches of {rec['batch']} frames (`stack_frames`); medians over the "
        "repetitions, so every ratio compares figures of the same minutes on this shared "
        "machine. Times are CPU time of the thread (`time.thread_time`; `run_nodes(clock=)` "
        "times each node step with it), so that other processes on the shared cores count "
        "less. tree work = the sum of all node steps, eq. 3.1 = the sum over levels of the "
        "slowest node, per frame (a batch's times divided by its frames). Targets (issue 15): "
        "work <= 1.0x (batches) and <= 1.5x (single frames), eq. 3.1 <= 0.6x, root <= 25 % "
        "of eq. 3.1.", ""]
    if lines:
        body += ["```", *lines, "```", ""]
    body += [common.md_table(("scenario", "tree on", "centralized ms / frame",
                              "tree work ms / frame", "eq. 3.1 ms / frame", "root ms / frame",
                              "work / centralized", "eq. 3.1 / centralized", "root / eq. 3.1"),
                             rows), ""]
    for r in records:
        body += _cost_details(r)
    body.append(f"_{time.perf_counter() - t_start:.0f} s in all._")
    return "\n".join(body), records


BENCHMARKS = {"centralized": (bench_centralized, "centralized-speed", profile_centralized, True),
              "modes": (bench_modes, "bench-modes", None, False),
              "floor": (bench_floor, "runtime-floor", None, False),
              "tree-cost": (bench_tree_cost, "tree-cost", None, False)}
"""Section name -> (benchmark, results.md section, profiler or None, pinned to one CPU)."""


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------


def _thread_note(cpu):
    pin = f"pinned to CPU {cpu}" if cpu is not None else "not pinned (no sched_setaffinity)"
    env = "" if SINGLE_THREAD else " (warning: numpy was imported before the thread setup)"
    return f"one thread (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1){env}, {pin}"


class _Pinned:
    """Pin this process to one CPU for a section (`common.pin_to_one_cpu`), then give back
    every CPU it had (the modes section's child processes inherit the affinity)."""

    def __init__(self, args, active):
        self.args, self.active = args, active
        self.saved = None

    def __enter__(self):
        if self.active:
            if hasattr(os, "sched_getaffinity"):
                self.saved = os.sched_getaffinity(0)
            self.args.pinned_cpu = common.pin_to_one_cpu(self.args.cpu)
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            os.sched_setaffinity(0, self.saved)
        return False


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked and completed (defaults that depend on --quick, the pinned
    CPU placeholder, ``bench_dir`` = bench/ beside --out when --write, else None)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", nargs="+", choices=sorted(BENCHMARKS), default=None,
                    help="Benchmark sections to run (default all).")
    ap.add_argument("--quick", action="store_true",
                    help="About a minute: centralized on thesis-256 only; modes on thesis-128, "
                         f"thesis-256 ({QUICK_STREAM_FRAMES} frames) and thesis-256-m141.")
    ap.add_argument("--write", action="store_true",
                    help="Also write each section into --out, its records into BENCH_DIR/"
                         "SECTION.json and the plots into BENCH_DIR (BENCH_DIR = bench/ beside "
                         "--out: docs/bench).")
    ap.add_argument("--out", type=Path, default=common.RESULTS_MD,
                    help="Markdown file for --write (default docs/results.md).")
    g = ap.add_argument_group("centralized section")
    g.add_argument("--scenarios", nargs="+", default=None,
                   help="Scenarios of the centralized section (default "
                        f"{' '.join(CENTRALIZED_SCENARIOS)}; --quick: {TARGET_SCENARIO}).")
    g.add_argument("--frames", type=int, default=None,
                   help="First frames timed per scenario (default 3; --quick 1).")
    g.add_argument("--reps", type=int, default=None,
                   help="Repetitions over those frames (default 5; --quick 3).")
    g.add_argument("--seconds", type=float, default=None,
                   help="Keep repeating until this many seconds of calls per scenario "
                        "(default 20; --quick 2).")
    g.add_argument("--cpu", type=int, default=None,
                   help="CPU to pin to (default the lowest this process may use).")
    g.add_argument("--profile", action="store_true",
                   help=f"Instead of timing: print the cProfile top {PROFILE_TOP} by tottime "
                        f"({TARGET_SCENARIO}, or the first --scenarios).")
    g = ap.add_argument_group("modes section")
    g.add_argument("--groups", nargs="+", choices=GROUPS, default=None,
                   help="Scenario groups (default all; --quick: stream cameras markers).")
    g.add_argument("--variants", nargs="+", default=None,
                   help="Only these scenarios of the chosen groups (names as in the table, "
                        "e.g. thesis-256 ring-8 thesis-256@1px thesis-256/random-1).")
    g.add_argument("--modes", nargs="+", choices=MODES, default=None,
                   help=f"Modes to measure (default all: {' '.join(MODES)}).")
    g.add_argument("--stream-frames", type=int, default=None,
                   help=f"Frames of thesis-256 (default {STREAM_FRAMES}; --quick "
                        f"{QUICK_STREAM_FRAMES}).")
    g.add_argument("--frame-scale", type=float, default=1.0,
                   help="Multiply every other scenario's frame count (default 1).")
    g.add_argument("--workers", type=int, default=WORKERS,
                   help=f"Processes of the frame-parallel centralized mode (default {WORKERS}).")
    g.add_argument("--batch-frames", type=int, default=BATCH_FRAMES,
                   help="Most frames per message of the distributed runtime (default "
                        f"{BATCH_FRAMES}; at most half a scenario's frames).")
    g.add_argument("--batches-in-flight", type=int, default=1,
                   help="credit_window of the distributed runtime, in batches (default 1).")
    g.add_argument("--job-timeout", type=float, default=JOB_TIMEOUT_S,
                   help=f"Seconds one (scenario, mode) may take (default {JOB_TIMEOUT_S:g}).")
    g.add_argument("--busy-retry", type=float, default=BUSY_RETRY_CORES,
                   help="Measure a (scenario, mode) again when other programs used more than "
                        f"this many cores meanwhile (default {BUSY_RETRY_CORES:g}; "
                        "negative: never).")
    g = ap.add_argument_group("floor section")
    g.add_argument("--floor-batches", nargs="+", type=int, default=None,
                   help="Batch sizes of the floor section (default "
                        f"{' '.join(map(str, FLOOR_BATCHES))}; --quick "
                        f"{' '.join(map(str, QUICK_FLOOR_BATCHES))}).")
    g.add_argument("--floor-frames", type=int, default=None,
                   help=f"Frames streamed per batch size (default {FLOOR_FRAMES}; --quick "
                        f"{QUICK_FLOOR_FRAMES}).")
    g = ap.add_argument_group("tree-cost section")
    g.add_argument("--cost-scenarios", nargs="+", default=None,
                   help=f"Scenarios of the tree-cost section (default {COST_SCENARIO}; the "
                        "line for a script is printed for it).")
    g = ap.add_argument_group("modes section (plots)")
    g.add_argument("--no-plots", action="store_true",
                   help="Do not draw the PNG plots (no matplotlib needed).")
    args = ap.parse_args(argv)
    args.frames = args.frames if args.frames is not None else (1 if args.quick else 3)
    args.reps_given = args.reps is not None
    args.reps = args.reps if args.reps is not None else (3 if args.quick else 5)
    args.seconds = args.seconds if args.seconds is not None else (2.0 if args.quick else 20.0)
    if args.frames < 1 or args.reps < 1:
        ap.error("--frames and --reps must be >= 1")
    if not args.seconds >= 0:
        ap.error("--seconds must be >= 0")
    if args.workers < 1 or args.batch_frames < 1 or args.batches_in_flight < 1:
        ap.error("--workers, --batch-frames and --batches-in-flight must be >= 1")
    if args.stream_frames is not None and args.stream_frames < 2:
        ap.error("--stream-frames must be >= 2")
    if not args.frame_scale > 0:
        ap.error("--frame-scale must be > 0")
    if args.quick and args.groups is None:
        args.groups = ["stream", "cameras", "markers"]
    if args.busy_retry is not None and args.busy_retry < 0:
        args.busy_retry = None
    args.pinned_cpu = None
    args.sections = args.sections or sorted(BENCHMARKS)
    args.bench_dir = args.out.resolve().parent / "bench" if args.write else None
    return args


def main(argv=None):
    args = parse_args(argv)
    sections = args.sections
    if args.write and not args.no_plots and "modes" in sections and not args.profile:
        require_matplotlib()  # before a long run, not after it

    if args.profile:
        for name in sections:
            _, _, profiler, pinned = BENCHMARKS[name]
            if profiler is not None:
                with _Pinned(args, pinned):
                    profiler(args)
        return

    for name in sections:
        bench, section, _, pinned = BENCHMARKS[name]
        with _Pinned(args, pinned):
            body, payload = bench(args)
        print(body)
        print()
        if args.write:
            out = common.write_section(section, body, args.out)
            common.log(f"wrote section {section!r} of {out}")
            path = args.bench_dir / f"{section}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            data = payload if isinstance(payload, dict) else {"records": payload}
            path.write_text(json.dumps({"command": common.command_line(),
                                        "commit": common.git_commit(), **data},
                                       indent=1, default=_json_default) + "\n")
            common.log(f"wrote {path}")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


if __name__ == "__main__":
    main()
