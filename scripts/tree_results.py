"""The tree reconstruction against the thesis (issue 4), into docs/results.md.

Three sections, each between its own ``<!-- results:NAME -->`` markers (the rest of the file is
kept), each with the raw records in ``docs/bench/NAME.json``:

``tree-accuracy``
    thesis-256 at the noise levels of the centralized section (sigma = 1/8 .. 2 px), several
    seeds: the centralized reconstructor and the tree (affinity plan) on the same frames, scored
    with scripts/results.py's scorings (15 mm, noise-scaled, correspondence, oracle); the
    difference tree - centralized per frame against the issue's criterion (the tree within one
    missed and one ghost per 846 markers of the centralized reconstructor).
``plan-affinity-vs-random``
    thesis-256 at 0.25 px: the affinity plan against random plans (several plan seeds per scene
    seed): eq. 3.1 time, one-core time, the 2D points left after each of the first levels and
    the per-level table of each strategy (thesis §5.1-5.3, Tables 5.1-5.2).
``tree-levels-big40m``
    big-40m with 256/128/64/32/16 cameras (configs big-40m, big-40m-128 ... -16) at the configs'
    noise, affinity plan: markers first reconstructed at each level and remaining after each
    level, next to the thesis's Exp. 2A-2E (§4.6), and the tree's missed / ghosts.

Usage::

    python scripts/tree_results.py                       # every section, 3 seeds
    python scripts/tree_results.py --quick               # 1 seed, fewer sigmas (about a minute)
    python scripts/tree_results.py --sections tree-accuracy --seeds 5 --sigmas 1 2

Node times are wall times of Python code (``time.perf_counter`` around each node) in one
process, one thread; the plan comparison runs each frame ``--repeats`` times, the strategies
interleaved, and keeps per level the smallest time over the repeats. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

common.force_single_thread()  # modest CPU use on a shared machine; before numpy is imported

import numpy as np
import results as accuracy  # scripts/results.py: the scorings of the centralized section

from distmocap.plan.affinity import make_plan
from distmocap.geometry.volume import CaptureVolume, visibility_grid
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import (
    LEVEL_KEYS,
    TreeReconstructor,
    level_table,
    markers_by_level,
)
from distmocap.scene.scenarios import generate_scene, load_scene_config

SECTIONS = ("tree-accuracy", "plan-affinity-vs-random", "tree-levels-big40m")
THESIS_SCENARIO = "thesis-256"
SIGMAS = accuracy.SIGMAS
QUICK_SIGMAS = (0.25, 2.0)
PLAN_SIGMA = 0.25
"""Noise of the plan comparison (thesis §5.1-5.2: the 1/4-pixel case)."""
REPEATS = 7
QUICK_REPEATS = 1
CRITERION_PER_MARKERS = 846
"""Issue 4: the tree within one missed and one ghost per 846 markers of the centralized."""

THESIS_PLAN = {
    # thesis Tables 5.2 (ordered = affinity) and 5.1 (random, mean of 10): per level
    # (total time s, MAX time s, 2D data, 3D data); 2D data is what is left after the level
    "affinity": [(0.036, 0.005, 7588, 1892), (0.034, 0.004, 5349, 2256),
                 (0.031, 0.006, 3436, 2169), (0.032, 0.01, 2856, 2072),
                 (0.026, 0.011, 2157, 1923), (0.043, 0.02, 1496, 1966),
                 (0.025, 0.017, 492, 1313), (0.019, 0.019, 102, 853)],
    "random": [(0.0130, 0.0030, 7588, 123), (0.0298, 0.0045, 7530, 409),
               (0.0378, 0.0065, 7348, 810), (0.0583, 0.0148, 6767, 1454),
               (0.0830, 0.0218, 5542, 2050), (0.0780, 0.0280, 3046, 2205),
               (0.0395, 0.0208, 750, 1618), (0.0193, 0.0183, 148, 906)],
}
THESIS_EQ31 = {"affinity": 0.092, "random": 0.1175}
"""Thesis §5.3 'General consideration': random 27 % slower."""

BIG40M = (("big-40m", "2A", 256), ("big-40m-128", "2B", 128), ("big-40m-64", "2C", 64),
          ("big-40m-32", "2D", 32), ("big-40m-16", "2E", 16))
THESIS_EXP2 = {
    # thesis §4.6: markers reconstructed at each level, remaining after each level (as printed;
    # the thesis prints fewer levels than its trees have for 2B-2E), never reconstructable
    "2A": ([0, 846, 0, 0, 0, 0, 0, 0], [846, 0, 0, 0, 0, 0, 0, 0], 0),
    "2B": ([0, 846, 0, 0, 0, 0], [846, 0, 0, 0, 0, 0], 0),
    "2C": ([0, 779, 67, 0, 0], [846, 67, 0, 0, 0], 0),
    "2D": ([0, 632, 192, 22], [846, 214, 22, 0], 0),
    "2E": ([0, 538, 27], [846, 308, 281], 281),
}


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


class _Keep:
    """A reconstructor that remembers its last `FrameResult` (`measure_frame` returns counts)."""

    def __init__(self, reconstructor):
        self.reconstructor = reconstructor
        self.last = None

    def reconstruct(self, cent):
        self.last = self.reconstructor.reconstruct(cent)
        return self.last


class _Setups:
    """Visibility grid and plans per rig, so that the noise levels of one seed share them.

    The grid is the one both reconstructors build from default parameters, and the plans are
    what ``distmocap plan`` makes with its defaults (voxel 0.25 m, default volume).
    """

    def __init__(self):
        self._rigs = {}

    def get(self, key, rig, params, strategy="affinity", plan_seed=None):
        entry = self._rigs.get(key)
        if entry is None or not _same_rig(entry["rig"], rig):
            volume = (CaptureVolume(tuple(params.volume[:3]), tuple(params.volume[3:]))
                      if params.volume else None)
            t0 = time.perf_counter()
            grid = visibility_grid(rig, volume, params.voxel_m)
            entry = {"rig": rig, "grid": grid, "plans": {}, "grid_s": time.perf_counter() - t0}
            self._rigs[key] = entry
        pkey = (strategy, plan_seed)
        if pkey not in entry["plans"]:
            t0 = time.perf_counter()
            plan = make_plan(rig, strategy, seed=plan_seed, grid=entry["grid"])
            entry["plans"][pkey] = (plan, time.perf_counter() - t0)
        return entry["grid"], entry["plans"][pkey][0]


def _same_rig(a, b) -> bool:
    return (a.names == b.names and np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
            and np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist))


def _scene(path, seed, sigma=None, frames=None):
    overrides = {"seed": int(seed)}
    if sigma is not None:
        overrides["detection"] = {"noise_px": float(sigma)}
    if frames is not None:
        overrides["frames"] = int(frames)
    return generate_scene(load_scene_config(path, overrides))


def _warm(reconstructors, scene):
    """First calls compile numba kernels and fill caches: not timed."""
    fr = scene.frame(0)
    cent = centroids_from_frame(fr.frame, fr.cam, fr.uv, scene.rig)
    for r in reconstructors:
        r.reconstruct(cent)


def _both_modes(path, seed, scene, sigma, setups, warm):
    """The centralized and the tree reconstructor of a scene (shared grid and plan), warmed
    once; returns (centralized, tree, median focal length px)."""
    rig = scene.rig
    params = ReconstructionParams(camera_error_px=sigma)
    grid, plan = setups.get((str(path), seed), rig, params)
    central = CentralizedReconstructor(rig, params, grid=grid)
    tree = _Keep(TreeReconstructor(rig, plan, params, grid=grid))
    if warm:
        _warm([central, tree], scene)
    return central, tree, float(np.median(rig.focal_px))


def _tree_fields(result) -> dict:
    """The JSON-able per-frame statistics of a tree result."""
    st = result.stats
    return {"eq31_s": st["eq31_s"], "nodes_s": st["nodes_s"], "compute_s": st["compute_s"],
            "levels": st["levels"], "free_centroids": st["free_centroids"]}


def run_accuracy(path, seeds, sigmas, frames, setups):
    """Centralized and tree (affinity plan) records of every (seed, sigma, frame)."""
    records, warmed = [], False
    total, done, t_start = len(seeds) * len(sigmas), 0, time.perf_counter()
    for seed in seeds:
        for sigma in sigmas:
            scene = _scene(path, seed, sigma, frames)
            rig = scene.rig
            central, tree, focal_px = _both_modes(path, seed, scene, float(sigma), setups,
                                                  warm=not warmed)
            warmed = True
            for fr in scene.frames():
                rc = accuracy.measure_frame(central, rig, fr, sigma, focal_px)
                rc.update(mode="centralized", sigma=float(sigma), seed=int(seed))
                rt = accuracy.measure_frame(tree, rig, fr, sigma, focal_px)
                rt.update(mode="tree", sigma=float(sigma), seed=int(seed),
                          **_tree_fields(tree.last))
                records += [rc, rt]
            done += 1
            common.log(f"[tree-accuracy {done}/{total}] seed {seed} sigma {sigma:g} px: "
                       f"(a) centralized {rc['a_missed']}/{rc['a_ghosts']}, "
                       f"tree {rt['a_missed']}/{rt['a_ghosts']} missed/ghosts; "
                       f"{time.perf_counter() - t_start:.0f} s")
    return records


def _min_levels(stats_runs):
    """Per-level smallest max_s / total_s over repeated runs of one frame (counts must agree)."""
    first = stats_runs[0]
    levels = []
    for L, lv in enumerate(first["levels"]):
        runs = [s["levels"][L] for s in stats_runs]
        for k in LEVEL_KEYS:
            if k in ("max_s", "total_s"):
                continue
            if any(r[k] != lv[k] for r in runs):
                raise RuntimeError(f"level {L + 1}: {k} differs between repeats of one frame "
                                   f"({[r[k] for r in runs]}): the tree is not deterministic")
        out = dict(lv)
        out["max_s"] = min(r["max_s"] for r in runs)
        out["total_s"] = min(r["total_s"] for r in runs)
        levels.append(out)
    return {"levels": levels, "eq31_s": float(sum(lv["max_s"] for lv in levels)),
            "nodes_s": float(sum(lv["total_s"] for lv in levels)),
            "eq31_runs_s": [s["eq31_s"] for s in stats_runs],
            "nodes_runs_s": [s["nodes_s"] for s in stats_runs]}


def run_plans(path, seeds, plan_seeds, repeats, frames, setups):
    """Affinity and random-plan records of every (scene seed, frame): accuracy and timings."""
    records, warmed = [], False
    t_start = time.perf_counter()
    for i, seed in enumerate(seeds):
        scene = _scene(path, seed, PLAN_SIGMA, frames)
        rig = scene.rig
        focal_px = float(np.median(rig.focal_px))
        params = ReconstructionParams(camera_error_px=PLAN_SIGMA)
        strategies = [("affinity", None)] + [("random", s) for s in plan_seeds]
        trees = {}
        for strategy, pseed in strategies:
            grid, plan = setups.get((str(path), seed), rig, params, strategy, pseed)
            trees[(strategy, pseed)] = _Keep(TreeReconstructor(rig, plan, params, grid=grid))
        if not warmed:
            _warm(trees.values(), scene)
            warmed = True
        for fr in scene.frames():
            cent = centroids_from_frame(fr.frame, fr.cam, fr.uv, rig)
            runs = {k: [] for k in trees}
            recs = {}
            for rep in range(repeats):  # strategies interleaved: a load change hits them all
                for key, tree in trees.items():
                    if rep == 0:
                        recs[key] = accuracy.measure_frame(tree, rig, fr, PLAN_SIGMA, focal_px)
                        first = tree.last
                        recs[key]["_result"] = first
                    else:
                        first = tree.reconstruct(cent)
                    runs[key].append(first.stats)
            for (strategy, pseed), rec in recs.items():
                result = rec.pop("_result")
                reco, remain = markers_by_level([result], [fr])
                timing = _min_levels(runs[(strategy, pseed)])
                rec.update(strategy=strategy, plan_seed=pseed, seed=int(seed),
                           sigma=PLAN_SIGMA, repeats=repeats, markers_first=reco.tolist(),
                           markers_remaining=remain.tolist(), **timing)
                records.append(rec)
        aff = [r for r in records if r["seed"] == seed and r["strategy"] == "affinity"][-1]
        rnd = [r for r in records if r["seed"] == seed and r["strategy"] == "random"]
        common.log(f"[plans {i + 1}/{len(seeds)}] seed {seed}: eq. 3.1 affinity "
                   f"{aff['eq31_s'] * 1000:.1f} ms, random "
                   f"{np.mean([r['eq31_s'] for r in rnd]) * 1000:.1f} ms (mean of {len(rnd)}); "
                   f"{time.perf_counter() - t_start:.0f} s")
    return records


def run_big40m(seeds, frames, setups):
    """Tree (affinity) and centralized records of big-40m and its camera subsets."""
    records, warmed = [], False
    t_start = time.perf_counter()
    for name, exp, _n in BIG40M:
        path = common.scenario_path(name)
        for seed in seeds:
            scene = _scene(path, seed, None, frames)
            rig = scene.rig
            sigma = float(load_scene_config(path, {"seed": int(seed)}).detection.noise_px)
            central, tree, focal_px = _both_modes(path, seed, scene, sigma, setups,
                                                  warm=not warmed)
            warmed = True
            for fr in scene.frames():
                rc = accuracy.measure_frame(central, rig, fr, sigma, focal_px)
                rt = accuracy.measure_frame(tree, rig, fr, sigma, focal_px)
                reco, remain = markers_by_level([tree.last], [fr])
                rt.update(**_tree_fields(tree.last), markers_first=reco.tolist(),
                          markers_remaining=remain.tolist())
                for mode, rec in (("centralized", rc), ("tree", rt)):
                    rec.update(mode=mode, scenario=name, exp=exp, cameras=len(rig),
                               seed=int(seed), sigma=sigma,
                               unreconstructable=int(np.sum(fr.n_views < accuracy.MIN_RAYS)))
                    records.append(rec)
            common.log(f"[big-40m] {name} seed {seed}: first {reco.tolist()}, remaining "
                       f"{remain.tolist()}; tree (a) {rt['a_missed']}/{rt['a_ghosts']}, "
                       f"centralized {rc['a_missed']}/{rc['a_ghosts']}; "
                       f"{time.perf_counter() - t_start:.0f} s")
    return records


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------

_num, _sig, _mg = accuracy._num, accuracy._sig, accuracy._mg


def _json_safe(records):
    return json.loads(json.dumps(records, default=lambda o: o.tolist()
                                 if isinstance(o, np.ndarray) else str(o)))


def _load_line(load_start) -> str:
    end = os.getloadavg() if hasattr(os, "getloadavg") else None
    if load_start is None or end is None:
        return ""
    return (f" Load average (1 min) of the machine: {load_start[0]:.1f} at the start, "
            f"{end[0]:.1f} at the end of this section's run.")


def _config_text(path) -> str:
    try:
        return str(Path(path).resolve().relative_to(common.REPO))
    except ValueError:
        return str(path)


def _criterion(cent_recs, tree_recs, s):
    """Difference tree - centralized (missed, ghosts) under scoring `s` against the limit (one
    per 846 markers): worst frame, mean per frame, pass on the means, pass on every frame."""
    key = lambda r: (r["seed"], r["frame"])
    by = {key(r): r for r in cent_recs}
    dm, dg, limits, every = [], [], [], True
    for t in tree_recs:
        c = by[key(t)]
        limits.append(t["markers"] / CRITERION_PER_MARKERS)
        dm.append(t[f"{s}_missed"] - c[f"{s}_missed"])
        dg.append(t[f"{s}_ghosts"] - c[f"{s}_ghosts"])
        every &= dm[-1] <= limits[-1] and dg[-1] <= limits[-1]
    mm, mg, limit = float(np.mean(dm)), float(np.mean(dg)), float(np.mean(limits))
    return max(dm), max(dg), mm, mg, bool(mm <= limit and mg <= limit), bool(every)


def report_accuracy(path, records, seeds, sigmas, quick, load_start) -> str:
    scenario = Path(path).stem
    n_frames = sum(1 for r in records if r["mode"] == "tree" and r["sigma"] == sigmas[0])
    per_seed = n_frames // max(1, len(seeds))
    markers = records[0]["markers"] if records else 0
    lines = [f"## Tree reconstruction: accuracy next to the centralized reconstructor on "
             f"{scenario}" + (" (quick run)" if quick else ""), "", common.provenance(), ""]
    lines.append(
        f"Scenario `{_config_text(path)}`; seeds {', '.join(map(str, seeds))}; {per_seed} "
        f"frame{'s' if per_seed != 1 else ''} per seed ({n_frames} per noise level). Each frame "
        "is generated with `{seed, detection.noise_px = sigma}` and reconstructed by both "
        "`CentralizedReconstructor` and `TreeReconstructor` on the affinity plan of its rig "
        "(`make_plan(rig, \"affinity\")`, what `distmocap plan` makes with its defaults), both "
        "with `ReconstructionParams(camera_error_px=sigma)`. Scorings (a) 15 mm, (b) "
        "noise-scaled, (c) correspondence and (d) oracle are those of the "
        "`centralized-accuracy` section (`scripts/results.py`, imported, not copied). Figures "
        "are **means per frame** (missed / ghosts); rms_mm = RMS error of the matched pairs of "
        "(a), pooled.")
    lines.append("")
    lines.append(
        f"Criterion (issue 4): per frame, tree - centralized <= 1 missed and <= 1 ghost per "
        f"{CRITERION_PER_MARKERS} markers (here {markers} markers: limit "
        f"{markers / CRITERION_PER_MARKERS:g}). Judged on the means per frame (the thesis's "
        "figures, and the issue's, are means per frame): **pass** when the mean difference is "
        "within the limit; *every frame* says whether each single frame is too (at 2 px, where "
        "both modes miss about 70 markers per frame, single frames differ by a few markers "
        "either way). Shown as the worst frame's difference missed / ghosts, and the mean "
        "difference in brackets.")
    lines.append("")
    header = ["sigma px", "reconstructable", "centr. (a) m / g", "tree (a) m / g",
              "centr. (c) m / g", "tree (c) m / g", "centr. rms_mm", "tree rms_mm",
              "tree - centr. (a) worst (mean)", "(a) criterion", "(a) every frame",
              "tree - centr. (c) worst (mean)", "(c) criterion", "(c) every frame"]
    rows, json_aggs = [], []
    for sigma in sigmas:
        rc = [r for r in records if r["sigma"] == sigma and r["mode"] == "centralized"]
        rt = [r for r in records if r["sigma"] == sigma and r["mode"] == "tree"]
        gc, gt = accuracy.aggregate(rc, sigma), accuracy.aggregate(rt, sigma)
        crit = {s: _criterion(rc, rt, s) for s in "ac"}
        row = [_sig(sigma), _num(gt["reconstructable"]), _mg(gc, "a"), _mg(gt, "a"),
               _mg(gc, "c"), _mg(gt, "c"), f"{gc['a_rms']:.2f}", f"{gt['a_rms']:.2f}"]
        for s in "ac":
            wm, wg, mm, mg, ok, every = crit[s]
            row += [f"{wm:+d} / {wg:+d} ({mm:+.1f} / {mg:+.1f})", "pass" if ok else "FAIL",
                    "yes" if every else "no"]
        rows.append(row)
        json_aggs.append({"sigma": sigma, "centralized": gc, "tree": gt,
                          "criterion": {s: dict(zip(("worst_missed", "worst_ghosts",
                                                     "mean_missed", "mean_ghosts", "pass",
                                                     "every_frame"),
                                                    crit[s])) for s in "ac"}})
    lines.append(common.md_table(header, rows))
    lines.append("")
    lines.append("Scorings (b) and (d), and time per frame (median wall time of undistortion + "
                 "reconstruction, one thread, Python, on this shared machine):")
    lines.append("")
    rows = []
    for a in json_aggs:
        gc, gt = a["centralized"], a["tree"]
        rows.append([_sig(a["sigma"]), f"{gt['b_tol_mm']:.0f} mm", _mg(gc, "b"), _mg(gt, "b"),
                     _mg(gt, "d"), f"{gc['ms']:.0f}", f"{gt['ms']:.0f}"])
    lines.append(common.md_table(["sigma px", "(b) tolerance", "centr. (b) m / g",
                                  "tree (b) m / g", "oracle (d) m / g", "centr. ms/frame",
                                  "tree ms/frame"], rows))
    lines.append("")
    lines.append("<details><summary>Per frame</summary>")
    lines.append("")
    key = lambda r: (r["sigma"], r["seed"], r["frame"])
    cent = {key(r): r for r in records if r["mode"] == "centralized"}
    rows = []
    for t in (r for r in records if r["mode"] == "tree"):
        c = cent[key(t)]
        rows.append([_sig(t["sigma"]), t["seed"], t["frame"], t["reconstructable"],
                     f"{c['a_missed']} / {c['a_ghosts']}", f"{t['a_missed']} / {t['a_ghosts']}",
                     f"{c['c_missed']} / {c['c_ghosts']}", f"{t['c_missed']} / {t['c_ghosts']}",
                     c["points"], t["points"], f"{c['ms']:.0f}", f"{t['ms']:.0f}",
                     f"{t['eq31_s'] * 1000:.0f}"])
    lines.append(common.md_table(
        ["sigma px", "seed", "frame", "reconstructable", "centr. (a)", "tree (a)",
         "centr. (c)", "tree (c)", "centr. points", "tree points", "centr. ms", "tree ms",
         "tree eq. 3.1 ms"], rows))
    lines.append("")
    lines.append("</details>")
    lines.append("")
    lines.append("Times: Python wall times on a shared machine (other jobs running), only "
                 "indicative." + _load_line(load_start))
    return "\n".join(lines), json_aggs


def _left_after(rec, L):
    """Fraction of the frame's 2D points still alive after level L (what its nodes hand up)."""
    lv = rec["levels"]
    n0 = lv[0]["n2d_in"]
    left = lv[L]["n2d_in"] if L < len(lv) else rec["free_centroids"]
    return left / n0 if n0 else math.nan


def report_plans(path, records, seeds, plan_seeds, repeats, quick, load_start) -> str:
    scenario = Path(path).stem
    aff = [r for r in records if r["strategy"] == "affinity"]
    rnd = [r for r in records if r["strategy"] == "random"]
    lines = [f"## Affinity plan against random plans on {scenario}, {PLAN_SIGMA:g} px"
             + (" (quick run)" if quick else ""), "", common.provenance(), ""]
    lines.append(
        f"Scenario `{_config_text(path)}` with `detection.noise_px = {PLAN_SIGMA:g}`; scene "
        f"seeds {', '.join(map(str, seeds))}; per scene the affinity plan and random plans "
        f"with plan seeds {', '.join(map(str, plan_seeds))} (`make_plan(rig, \"random\", "
        f"seed=...)`), `TreeReconstructor` with `ReconstructionParams(camera_error_px="
        f"{PLAN_SIGMA:g})`. Means over the {len(aff)} affinity and {len(rnd)} random runs "
        "(frames).")
    lines.append("")
    lines.append(
        f"**Node times are Python wall times** (`time.perf_counter` around each node, one "
        f"process, one thread) **on the shared machine of the provenance line above**, with "
        f"other jobs running: each frame ran {repeats} time{'s' if repeats != 1 else ''}, the "
        "strategies interleaved, and each level keeps its smallest MAX / total time over the "
        "repeats. eq. 3.1 time = sum over levels of the slowest node (no communication); "
        "one-core time = sum of all node times. Only the ratios are comparable with the "
        "thesis's C++ times." + _load_line(load_start))
    lines.append("")
    lines.append(
        "2D left after level L = alive 2D centroids the nodes of level L hand up (= *2D in* of "
        "level L + 1), as a fraction of the frame's 2D points (*2D in* of level 1). The thesis's "
        "*2D Data* column of Tables 5.1-5.2 is read as this count (its level 1 shows all 7588 "
        "points: two cameras make no BIG point, so level 1 deletes nothing), which gives its "
        "45 % (3436 / 7588) and 97 % (7348 / 7588) after level 3.")
    lines.append("")

    def mean(rs, f):
        return float(np.mean([f(r) for r in rs]))

    eq_a, eq_r = mean(aff, lambda r: r["eq31_s"]), mean(rnd, lambda r: r["eq31_s"])
    one_a, one_r = mean(aff, lambda r: r["nodes_s"]), mean(rnd, lambda r: r["nodes_s"])
    th = {k: [lv[2] / table[0][2] for lv in table] for k, table in THESIS_PLAN.items()}
    rows = []
    for name, rs, eq, one in (("affinity", aff, eq_a, one_a), ("random", rnd, eq_r, one_r)):
        rows.append([name, len(rs), f"{eq * 1000:.1f}", f"{one * 1000:.1f}",
                     *[f"{100 * mean(rs, lambda r, L=L: _left_after(r, L)):.0f} %"
                       for L in (1, 2, 3)],
                     f"{100 * th[name][2]:.0f} %", f"{THESIS_EQ31[name] * 1000:.1f}",
                     _mg(accuracy.aggregate(rs, PLAN_SIGMA), "a")])
    lines.append(common.md_table(
        ["plan", "runs", "eq. 3.1 ms", "one-core ms", "2D left after L1", "after L2",
         "after L3", "thesis after L3", "thesis eq. 3.1 ms", "(a) 15 mm m / g"], rows))
    lines.append("")
    med_a = mean(aff, lambda r: np.median(r["eq31_runs_s"]))
    med_r = mean(rnd, lambda r: np.median(r["eq31_runs_s"]))
    ratios = []
    for seed in seeds:
        a = [r["eq31_s"] for r in aff if r["seed"] == seed]
        b = [r["eq31_s"] for r in rnd if r["seed"] == seed]
        ratios.append(float(np.mean(b) / np.mean(a)))
    lines.append(
        f"Ratio random / affinity of the eq. 3.1 time: **{eq_r / eq_a:.2f}** (per scene seed: "
        f"{', '.join(f'{x:.2f}' for x in ratios)}; thesis: "
        f"{THESIS_EQ31['random'] / THESIS_EQ31['affinity']:.2f}, 'random 27 % slower'); of "
        f"the one-core time: {one_r / one_a:.2f}. With each run's median eq. 3.1 time over its "
        f"repeats instead of the per-level minima: {med_r / med_a:.2f} (Python timing noise on a "
        f"shared machine: see the per-repeat column). 2D points left after level 3: "
        f"{100 * mean(aff, lambda r: _left_after(r, 3)):.0f} % with affinity, "
        f"{100 * mean(rnd, lambda r: _left_after(r, 3)):.0f} % random (thesis: "
        f"{100 * th['affinity'][2]:.0f} % and {100 * th['random'][2]:.0f} %).")
    lines.append("")
    for name, rs in (("affinity", aff), ("random", rnd)):
        reco = np.sum([r["markers_first"] for r in rs], axis=0)
        remain = np.sum([r["markers_remaining"] for r in rs], axis=0)
        lines.append(f"Per-level table, {name} plan (`level_table`, means over {len(rs)} runs; "
                     "times: the per-level minimum over the repeats):")
        lines.append("")
        lines.append("```")
        lines.append(level_table(rs, markers=(reco, remain)))
        lines.append("```")
        lines.append("")
    lines.append("The thesis (Tables 5.2 and 5.1, C++; 2D / 3D data as it prints them):")
    lines.append("")
    rows = []
    for L in range(len(THESIS_PLAN["affinity"])):
        a, r = THESIS_PLAN["affinity"][L], THESIS_PLAN["random"][L]
        rows.append([L + 1, f"{a[0]:.3f}", f"{a[1]:.3f}", a[2], a[3], f"{r[0]:.4f}",
                     f"{r[1]:.4f}", r[2], r[3]])
    lines.append(common.md_table(
        ["Level", "affinity total s", "affinity MAX s", "affinity 2D", "affinity 3D",
         "random total s", "random MAX s", "random 2D", "random 3D"], rows))
    lines.append("")
    lines.append("<details><summary>Per run</summary>")
    lines.append("")
    rows = []
    for r in records:
        rows.append([r["seed"], r["strategy"], "-" if r["plan_seed"] is None else r["plan_seed"],
                     r["frame"], f"{r['eq31_s'] * 1000:.1f}", f"{r['nodes_s'] * 1000:.1f}",
                     " ".join(f"{x * 1000:.0f}" for x in r["eq31_runs_s"]),
                     *[f"{100 * _left_after(r, L):.0f} %" for L in (1, 2, 3)],
                     " ".join(map(str, r["markers_first"])),
                     f"{r['a_missed']} / {r['a_ghosts']}"])
    lines.append(common.md_table(
        ["scene seed", "plan", "plan seed", "frame", "eq. 3.1 ms", "one-core ms",
         "eq. 3.1 ms per repeat", "left L1", "left L2", "left L3", "markers first per level",
         "(a) m / g"], rows))
    lines.append("")
    lines.append("</details>")
    summary = {"eq31_s": {"affinity": eq_a, "random": eq_r}, "nodes_s": {"affinity": one_a,
               "random": one_r}, "ratio_eq31": eq_r / eq_a, "ratio_eq31_per_seed": ratios,
               "ratio_eq31_median_of_repeats": med_r / med_a,
               "left_after_level3": {"affinity": mean(aff, lambda r: _left_after(r, 3)),
                                     "random": mean(rnd, lambda r: _left_after(r, 3))}}
    return "\n".join(lines), summary


def _vec(xs) -> str:
    return " ".join(f"[{_num(x)}]" for x in xs)


def report_big40m(records, seeds, quick, load_start) -> str:
    lines = ["## Tree reconstruction: markers per level on big-40m, 256 to 16 cameras"
             + (" (quick run)" if quick else ""), "", common.provenance(), ""]
    lines.append(
        "Configs `configs/big-40m.toml`, `big-40m-128`, `-64`, `-32`, `-16` (thesis §4.6, "
        f"Exp. 2A-2E: 846 markers in a 40 x 40 x 5 m room) at their own noise; seeds "
        f"{', '.join(map(str, seeds))}; affinity plan (`make_plan(rig, \"affinity\")`), "
        "`TreeReconstructor` with `ReconstructionParams(camera_error_px=noise)`. "
        "`markers_by_level(min_rays=3)`: a marker is *first reconstructed* at the first level "
        "where a BIG hypothesis handed up by one of its nodes holds at least 3 of its "
        "centroids; *remaining* after a level = markers (all 846, seen or not) not yet "
        "reconstructed. Means per frame over the seeds. Missed / ghosts: scoring (a), 15 mm; "
        "unreconstructable = markers seen by fewer than 3 cameras.")
    lines.append("")
    rows = []
    summary = []
    for name, exp, _n in BIG40M:
        rt = [r for r in records if r["scenario"] == name and r["mode"] == "tree"]
        rc = [r for r in records if r["scenario"] == name and r["mode"] == "centralized"]
        if not rt:
            continue
        T = len(rt)
        first = np.sum([r["markers_first"] for r in rt], axis=0) / T
        remain = np.sum([r["markers_remaining"] for r in rt], axis=0) / T
        gt, gc = accuracy.aggregate(rt, rt[0]["sigma"]), accuracy.aggregate(rc, rc[0]["sigma"])
        unrec = float(np.mean([r["unreconstructable"] for r in rt]))
        th_first, th_remain, th_unrec = THESIS_EXP2[exp]
        rows.append([f"{exp} ({rt[0]['cameras']} cams)", "ours", _vec(first), _vec(remain),
                     _num(unrec), _mg(gt, "a"), _mg(gc, "a"), _mg(gt, "c"),
                     f"{np.mean([r['eq31_s'] for r in rt]) * 1000:.0f}"])
        rows.append(["", "thesis", _vec(th_first), _vec(th_remain), th_unrec, "-", "-", "-", "-"])
        summary.append({"scenario": name, "exp": exp, "cameras": rt[0]["cameras"], "frames": T,
                        "markers_first": first.tolist(), "markers_remaining": remain.tolist(),
                        "unreconstructable": unrec, "tree": gt, "centralized": gc})
    lines.append(common.md_table(
        ["Exp.", "", "reconstructed at level 1, 2, ...", "remaining after level 1, 2, ...",
         "unreconstructable", "tree (a) m / g", "centr. (a) m / g", "tree (c) m / g",
         "tree eq. 3.1 ms"], rows, align="llllrrrrr"))
    lines.append("")
    lines.append("The thesis prints fewer levels than its trees have for 2B-2E (a 64-camera "
                 "tree has 6 levels); its rows are copied as printed. Times: Python wall times "
                 "on the shared machine of the provenance line, one thread, indicative only."
                 + _load_line(load_start))
    lines.append("")
    lines.append("<details><summary>Per-level tables (level_table)</summary>")
    lines.append("")
    for name, exp, _n in BIG40M:
        rt = [r for r in records if r["scenario"] == name and r["mode"] == "tree"]
        if not rt:
            continue
        reco = np.sum([r["markers_first"] for r in rt], axis=0)
        remain = np.sum([r["markers_remaining"] for r in rt], axis=0)
        lines.append(f"{name} (Exp. {exp}, {rt[0]['cameras']} cameras):")
        lines.append("")
        lines.append("```")
        lines.append(level_table(rt, markers=(reco, remain)))
        lines.append("```")
        lines.append("")
    lines.append("</details>")
    return "\n".join(lines), summary


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def _write(section, body, out, json_dir, payload):
    path = common.write_section(section, body, out)
    common.log(f"wrote section {section!r} of {path}")
    if json_dir is not None:
        json_dir.mkdir(parents=True, exist_ok=True)
        jp = json_dir / f"{section}.json"
        jp.write_text(json.dumps(_json_safe({"section": section, "command": common.command_line(),
                                             "commit": common.git_commit(), **payload}),
                                 indent=1) + "\n")
        common.log(f"wrote {jp}")
    print(body)
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS),
                    help="Sections to measure (default all).")
    ap.add_argument("--seeds", type=int, default=None,
                    help="Number of scene seeds, and of random-plan seeds (default 3).")
    ap.add_argument("--first-seed", type=int, default=None,
                    help="First scene seed (default: the scenario's own); seeds are consecutive.")
    ap.add_argument("--sigmas", type=float, nargs="+", default=None,
                    help=f"Noise levels of tree-accuracy in px (default "
                         f"{' '.join(map(str, SIGMAS))}).")
    ap.add_argument("--repeats", type=int, default=None,
                    help=f"Timed runs per frame in plan-affinity-vs-random (default {REPEATS}).")
    ap.add_argument("--frames", type=int, default=None,
                    help="Frames per seed (default: the scenario's, 1 for these scenes).")
    ap.add_argument("--quick", action="store_true",
                    help=f"1 seed, sigmas {' '.join(map(str, QUICK_SIGMAS))}, "
                         f"{QUICK_REPEATS} repeat (unless given).")
    ap.add_argument("--out", type=Path, default=common.RESULTS_MD,
                    help="Markdown file to write the sections into (default docs/results.md).")
    ap.add_argument("--json-dir", type=Path, default=None,
                    help="Write the raw records of each section to DIR/<section>.json (default "
                         "docs/bench when --out is docs/results.md).")
    args = ap.parse_args(argv)

    n_seeds, sigmas = common.seeds_and_sigmas(ap, args, SIGMAS, QUICK_SIGMAS)
    repeats = args.repeats if args.repeats is not None else \
        (QUICK_REPEATS if args.quick else REPEATS)
    if repeats < 1:
        ap.error("--repeats must be >= 1")
    if args.frames is not None and args.frames < 1:
        ap.error("--frames must be >= 1")
    json_dir = args.json_dir
    if json_dir is None and args.out.resolve() == common.RESULTS_MD.resolve():
        json_dir = common.BENCH_DIR

    path = common.scenario_path(THESIS_SCENARIO)
    first = args.first_seed if args.first_seed is not None else load_scene_config(path).seed
    seeds = list(range(first, first + n_seeds))
    plan_seeds = list(range(1, 1 + n_seeds))
    setups = _Setups()
    getload = os.getloadavg if hasattr(os, "getloadavg") else (lambda: None)
    common.log(f"tree_results: sections {args.sections}, seeds {seeds}, sigmas {list(sigmas)}, "
               f"random plan seeds {plan_seeds}, repeats {repeats}")

    if "tree-accuracy" in args.sections:
        load = getload()
        records = run_accuracy(path, seeds, sigmas, args.frames, setups)
        body, aggs = report_accuracy(path, records, seeds, sigmas, args.quick, load)
        _write("tree-accuracy", body, args.out, json_dir,
               {"scenario": path.stem, "seeds": seeds, "sigmas": list(sigmas),
                "summary": aggs, "records": records})
    if "plan-affinity-vs-random" in args.sections:
        load = getload()
        records = run_plans(path, seeds, plan_seeds, repeats, args.frames, setups)
        body, summary = report_plans(path, records, seeds, plan_seeds, repeats, args.quick,
                                     load)
        _write("plan-affinity-vs-random", body, args.out, json_dir,
               {"scenario": path.stem, "seeds": seeds, "plan_seeds": plan_seeds,
                "sigma": PLAN_SIGMA, "repeats": repeats, "summary": summary,
                "records": records})
    if "tree-levels-big40m" in args.sections:
        load = getload()
        records = run_big40m(seeds, args.frames, setups)
        body, summary = report_big40m(records, seeds, args.quick, load)
        _write("tree-levels-big40m", body, args.out, json_dir,
               {"seeds": seeds, "summary": summary, "records": records})


if __name__ == "__main__":
    main()
