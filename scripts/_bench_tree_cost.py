"""scripts/bench.py, section tree-cost: the tree's work and critical path against the
centralized reconstructor."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

import numpy as np

from distmocap.plan.affinity import make_plan
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import TreeReconstructor

from _bench_base import SIGMA_PX, _num, _pct
from _bench_centralized import _prepare
from _bench_modes import _grid


# --------------------------------------------------------------------------------------------
# tree-cost: the tree's work and critical path against the centralized reconstructor (issue 15)
# --------------------------------------------------------------------------------------------

COST_SCENARIO, COST_FRAMES, COST_BATCH = "thesis-256", 8, 8
COST_REPS, QUICK_COST_REPS = 5, 2
ROOT_PHASES = ("settle", "round_candidates", "resolve", "take_fragments", "borrow")
"""The functions of the root's `_finish` timed apart: settling, the C.1 recovery over camera
pairs, its claims and C.2, the fragments taken back, the borrowing. They are wrapped where the
root's end of the frame looks them up: `node.py`'s namespace, and `stages.py`'s (its
`finish_frame`) where they are there; a revision without a name is not timed for it."""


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
    `ROOT_PHASES` timed (wrapped for this call only): ms per phase (a phase called from
    another is that one's), the whole step and its `_finish`."""
    from distmocap.reconstruct import node as node_mod
    from distmocap.reconstruct import stages as stages_mod

    setup = tree.setups[tree.plan.root.id]
    inputs = [outputs[ref] for _, ref in setup.children]
    while len(inputs) < 2:
        inputs.append(type(inputs[0]).empty())
    spent = dict.fromkeys(ROOT_PHASES + ("_finish",), 0.0)
    calls = dict.fromkeys(spent, 0)
    saved = [(mod, name, getattr(mod, name)) for mod in (node_mod, stages_mod)
             for name in spent if hasattr(mod, name)]
    depth = [0]  # wrapped calls under way: a phase counts only directly under `_finish`

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            depth[0] += 1
            try:
                return fn(*a, **k)
            finally:
                depth[0] -= 1
                if name == "_finish" or depth[0] == 1:
                    spent[name] += time.perf_counter() - t0
                    calls[name] += 1
        return wrapper

    for mod, name, fn in saved:
        setattr(mod, name, timed(name, fn))
    try:
        t0 = time.perf_counter()
        setup.step(inputs[0], inputs[1], tree.rig, tree.params, tree.grid)
        step_s = time.perf_counter() - t0
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)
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
