"""Speed benchmarks, one core: per-frame reconstruction time (issue 3), into docs/results.md.

The process runs single-threaded (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1, set before numpy is
imported) and pinned to one CPU (``os.sched_setaffinity``, where the platform has it).

Benchmarks come in named *sections*; each writes its own ``<!-- results:NAME -->`` section of
docs/results.md with ``--write``:

- ``centralized`` (section ``centralized-speed``): the centralized reconstructor on thesis-128,
  thesis-256, thesis-512 and thesis-1024 at sigma = 0.25 px. Per scenario: setup (visibility
  grid, camera-pair order, fundamental matrices) timed once; one warm-up call (compiles or loads
  the numba kernels, builds caches) timed and reported apart; then ``--reps`` repetitions over
  the first ``--frames`` frames, each call = undistortion + reconstruction of one frame; median
  and min per frame. Target (issue 3): thesis-256 in at most 30 ms per frame on one core.

Usage::

    python scripts/bench.py                      # all sections, table on stdout
    python scripts/bench.py --write              # ... and into docs/results.md
    python scripts/bench.py --quick              # about a minute: thesis-256 only, fewer reps
    python scripts/bench.py --profile            # cProfile top 25 by tottime on thesis-256
    python scripts/bench.py --scenarios thesis-256 thesis-512 --reps 10 --frames 2
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

SINGLE_THREAD = common.force_single_thread()  # before numpy is imported

import numpy as np

from distmocap.evaluate import score_frame
from distmocap.reconstruct.centralized import (
    CentralizedReconstructor,
    centroids_from_frame,
)
from distmocap.reconstruct.params import ReconstructionParams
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


def time_centralized(scenario, n_frames, reps, sigma_px=SIGMA_PX):
    """Time the centralized reconstructor on one scenario; returns a record (dict)."""
    prep = _prepare(scenario, n_frames, sigma_px)
    rec, rig, frames = prep["reconstructor"], prep["scene"].rig, prep["frames"]
    t0 = time.perf_counter()
    _one_frame(rec, rig, frames[0])
    warm_s = time.perf_counter() - t0
    times = []
    results = {}
    for _ in range(reps):
        for fr in frames:
            t0 = time.perf_counter()
            res = _one_frame(rec, rig, fr)
            times.append(time.perf_counter() - t0)
            results[fr.frame] = res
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
                "frames": len(frames), "reps": reps, "calls": len(times), "setup_s": prep["setup_s"],
                "warm_s": warm_s, "median_ms": float(np.median(ms)), "min_ms": float(ms.min()),
                "max_ms": float(ms.max()), "points": points / len(frames),
                "missed": missed / len(frames), "ghosts": ghosts / len(frames), "sigma_px": sigma_px}


def bench_centralized(args):
    """Section ``centralized-speed``: returns (markdown body, records)."""
    scenarios = args.scenarios or ((TARGET_SCENARIO,) if args.quick else CENTRALIZED_SCENARIOS)
    records = []
    for name in scenarios:
        common.log(f"centralized: {name}, {args.frames} frame(s) x {args.reps} reps ...")
        r = time_centralized(name, args.frames, args.reps)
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
                     f"{r['median_ms']:.1f}", f"{r['min_ms']:.1f}", num(r["points"]),
                     f"{num(r['missed'])} / {num(r['ghosts'])}", target])
    table = common.md_table(
        ["scenario", "cameras", "camera pairs", "markers", "centroids / frame", "setup s",
         "first call s", "median ms / frame", "min ms / frame", "points", "missed / ghosts",
         "target"], rows)
    reps = records[0]["reps"] if records else args.reps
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
        f"below; then {reps} repetitions over the first {frames} frame(s), "
        f"{reps * frames} calls; a call = undistortion + reconstruction of one frame (scene "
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


BENCHMARKS = {"centralized": (bench_centralized, "centralized-speed", profile_centralized)}
"""Section name -> (benchmark, results.md section, profiler or None)."""


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------


def _thread_note(cpu):
    pin = f"pinned to CPU {cpu}" if cpu is not None else "not pinned (no sched_setaffinity)"
    env = "" if SINGLE_THREAD else " (warning: numpy was imported before the thread setup)"
    return f"one thread (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1){env}, {pin}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", nargs="+", choices=sorted(BENCHMARKS), default=None,
                    help="Benchmark sections to run (default all).")
    ap.add_argument("--scenarios", nargs="+", default=None,
                    help="Scenarios of the centralized section (default "
                         f"{' '.join(CENTRALIZED_SCENARIOS)}; --quick: {TARGET_SCENARIO}).")
    ap.add_argument("--frames", type=int, default=None,
                    help="First frames timed per scenario (default 3; --quick 1).")
    ap.add_argument("--reps", type=int, default=None,
                    help="Repetitions over those frames (default 5; --quick 3).")
    ap.add_argument("--quick", action="store_true", help="About a minute: thesis-256 only.")
    ap.add_argument("--cpu", type=int, default=None,
                    help="CPU to pin to (default the lowest this process may use).")
    ap.add_argument("--write", action="store_true",
                    help="Also write each section into --out (and its records into docs/bench/).")
    ap.add_argument("--out", type=Path, default=common.RESULTS_MD,
                    help="Markdown file for --write (default docs/results.md).")
    ap.add_argument("--profile", action="store_true",
                    help=f"Instead of timing: print the cProfile top {PROFILE_TOP} by tottime "
                         f"({TARGET_SCENARIO}, or the first --scenarios).")
    args = ap.parse_args(argv)
    args.frames = args.frames if args.frames is not None else (1 if args.quick else 3)
    args.reps = args.reps if args.reps is not None else (3 if args.quick else 5)
    if args.frames < 1 or args.reps < 1:
        ap.error("--frames and --reps must be >= 1")
    args.pinned_cpu = common.pin_to_one_cpu(args.cpu)
    sections = args.sections or sorted(BENCHMARKS)

    if args.profile:
        for name in sections:
            profiler = BENCHMARKS[name][2]
            if profiler is not None:
                profiler(args)
        return

    for name in sections:
        bench, section, _ = BENCHMARKS[name]
        body, records = bench(args)
        print(body)
        print()
        if args.write:
            out = common.write_section(section, body, args.out)
            common.log(f"wrote section {section!r} of {out}")
            if args.out.resolve() == common.RESULTS_MD.resolve():
                path = common.BENCH_DIR / f"{section}.json"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps({"command": common.command_line(),
                                            "commit": common.git_commit(),
                                            "records": records}, indent=1) + "\n")
                common.log(f"wrote {path}")


if __name__ == "__main__":
    main()
