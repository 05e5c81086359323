"""scripts/bench.py, section centralized: the centralized reconstructor per frame on one core."""

from __future__ import annotations

import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

import numpy as np

from distmocap.evaluate import score_frame
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.scene.scenarios import generate_scene, load_scene_config

from _bench_base import (
    CENTRALIZED_SCENARIOS,
    PROFILE_TOP,
    SIGMA_PX,
    TARGET_MS,
    TARGET_SCENARIO,
    _thread_note,
)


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
