"""Fixed against adaptive batching through the real process tree, in one run (issue 17, target 3).

    python scripts/batching_ab.py [--scenario thesis-256] [--frames 48] [--rounds 1]
        [--budgets 100 500] [--json out.json] [--write]

One generated capture (frames made before any clock starts), one plan, then per round each
choice in turn (interleaved, so that the load of a shared machine falls on all of them alike):
a fixed batch of 1 frame (window 1), a fixed batch of 8 (window 8: the bench's distributed
default), and adaptive batching at each budget (``latency_budget_ms``, window cap 32). Each runs
a fresh `Coordinator` with `ReconstructProgram` over the same frames; it prints frames/s (first
frame in to last result out), p95 latency, frames ok / lost, what adaptive batching chose, and
checks that every run's points equal the fixed-1 run's. Only ratios within one run mean
anything on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

import numpy as np

from _bench_base import RUNTIME_TIMEOUTS, SIGMA_PX
from _bench_modes import _grid

from distmocap.plan.affinity import make_plan
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.runtime.config import RuntimeConfig
from distmocap.runtime.coordinator import Coordinator
from distmocap.scene.scenarios import generate_scene, load_scene_config


def choices(budgets) -> list:
    out = [("fixed 1", {"batch_frames": 1, "credit_window": 1}),
           ("fixed 8", {"batch_frames": 8, "credit_window": 8})]
    out += [(f"adaptive {b:g} ms", {"latency_budget_ms": b, "credit_window": 32})
            for b in budgets]
    return out


def run_one(rig, plan, params, frames, runtime) -> dict:
    config = RuntimeConfig(**runtime, **RUNTIME_TIMEOUTS)
    program = ("reconstruct", {"params": params.model_dump(mode="json")})
    X, lost = {}, []
    with Coordinator(rig, plan, program, config) as coord:
        for o in coord.run(iter(frames)):
            if o.ok:
                X[o.frame] = np.sort(np.round(o.hypotheses.X, 9), axis=0)
            else:
                lost.append((o.frame, o.reason))
    m = coord.metrics
    lat = m.frames["latency_s"]
    return {"fps": m.throughput_fps(), "p95_ms": float(np.nanpercentile(lat, 95)) * 1e3,
            "p50_ms": float(np.nanpercentile(lat, 50)) * 1e3, "ok": m.n_ok, "lost": lost,
            "batching": m.batching(), "line": m.batching_line(), "X": X}


def report(records, scenario, n_nodes, n_frames, command=None, commit=None) -> str:
    """The markdown section: one row per run, and the summary line of what each chose."""
    base = {r["round"]: r for r in records if r["name"] == "fixed 1"}
    rows = []
    for rec in records:
        b = base[rec["round"]]
        bb = rec["batching"]
        chose = (f"B median {bb['batch_frames']['median']:g} ({bb['batch_frames']['min']:g}-"
                 f"{bb['batch_frames']['max']:g}), k median {bb['batches_in_flight']['median']:g}"
                 f" ({bb['batches_in_flight']['min']:g}-{bb['batches_in_flight']['max']:g})")
        rows.append((rec["name"], rec["round"], f"{rec['fps']:.2f}", f"{rec['fps'] / b['fps']:.2f}",
                     f"{rec['p50_ms']:.0f}", f"{rec['p95_ms']:.0f}",
                     f"{rec['ok']} / {len(rec['lost'])}",
                     "yes" if rec["same_points_as_fixed_1"] else "NO", chose))
    lines = [f"## Adaptive batching against fixed batches, {scenario} (issue 17)", "",
             f"`{command or common.command_line()}` (commit {commit or common.git_commit()}): "
             f"{scenario}, "
             f"{n_nodes} node processes, {n_frames} generated frames streamed from memory "
             "(undistorted before the stream) through the real process tree with "
             "`ReconstructProgram`, one fresh `Coordinator` per run, the runs interleaved in "
             "each round. fixed 1: `batch_frames = 1`, `credit_window = 1`; fixed 8: 8 and 8 "
             "(the bench's distributed default); adaptive: `latency_budget_ms` as named, "
             "`credit_window = 32` (the most it may choose). frames/s: first frame in to last "
             "result out; latency: source to sink per frame. Only ratios within one run "
             "mean anything on this shared 2-core machine.", "",
             common.md_table(("choice", "round", "frames/s", "x fixed 1", "p50 ms", "p95 ms",
                              "ok / lost", "points = fixed 1", "what it chose"), rows,
                             align="lrrrrrrll"), ""]
    lines += [f"- {rec['name']} (round {rec['round']}): {rec['line']}" for rec in records]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="thesis-256")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--budgets", type=float, nargs="+", default=[100.0, 500.0])
    ap.add_argument("--json", type=Path, default=None, help="Also save the records here.")
    ap.add_argument("--write", action="store_true",
                    help="Also write the section 'batching-ab' of docs/results.md.")
    ap.add_argument("--report", type=Path, default=None,
                    help="Only print (and with --write, write) the section from saved records.")
    args = ap.parse_args(argv)
    if args.report is not None:
        saved = json.loads(args.report.read_text())
        body = report(saved["records"], saved["scenario"], saved["nodes"], saved["frames"],
                      saved.get("command"), saved.get("commit"))
        print(body)
        if args.write:
            common.write_section("batching-ab", body)
        return
    scene = generate_scene(load_scene_config(common.scenario_path(args.scenario),
                                             {"frames": args.frames,
                                              "detection": {"noise_px": SIGMA_PX}}))
    rig = scene.rig
    params = ReconstructionParams(camera_error_px=SIGMA_PX)
    plan = make_plan(rig, "affinity", grid=_grid(rig, params))
    frames = []
    for f in range(args.frames):
        fr = scene.frame(f)
        frames.append((f, centroids_from_frame(f, fr.cam, fr.uv, rig)))
    common.log(f"{args.scenario}: {len(plan.nodes)} nodes, {args.frames} frames")
    records = []
    for r in range(args.rounds):
        for name, runtime in choices(args.budgets):
            t0 = time.perf_counter()
            rec = run_one(rig, plan, params, frames, runtime)
            rec.update(name=name, round=r, job_s=time.perf_counter() - t0)
            records.append(rec)
            common.log(f"round {r} {name}: {rec['fps']:.2f} frames/s, p95 {rec['p95_ms']:.0f} ms,"
                       f" {rec['ok']} ok, {len(rec['lost'])} lost ({rec['job_s']:.0f} s)")
    ref = records[0]["X"]
    for rec in records:
        same = rec["X"].keys() == ref.keys() and all(np.array_equal(rec["X"][f], ref[f])
                                                     for f in ref)
        rec["same_points_as_fixed_1"] = bool(same)
    body = report(records, args.scenario, len(plan.nodes), args.frames)
    print(body)
    if args.write:
        common.log(f"wrote section 'batching-ab' of {common.write_section('batching-ab', body)}")
    if args.json:
        args.json.write_text(json.dumps(
            {"command": common.command_line(), "commit": common.git_commit(),
             "scenario": args.scenario, "nodes": len(plan.nodes), "frames": args.frames,
             "records": [{k: v for k, v in r.items() if k != "X"} for r in records]},
            indent=1, default=str))
    bad = [r["name"] for r in records if r["lost"] or not r["same_points_as_fixed_1"]]
    if bad:
        print(f"error: frames lost or points differ in: {', '.join(bad)}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
