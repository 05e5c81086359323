"""Accuracy of the centralized reconstructor against the thesis (issue 3), into docs/results.md.

For a scenario (default thesis-256: 256 ceiling cameras, 846 markers), several seeds and the noise
levels of thesis §5.8 (sigma = 1/8 .. 2 px), each frame is generated with
``{"seed": s, "detection": {"noise_px": sigma}}``, reconstructed with
``ReconstructionParams(camera_error_px=sigma)`` (the one knob) and scored four ways:

(a) the contract's tolerance, 15 mm (``distmocap evaluate`` default);
(b) a noise-scaled tolerance ``max(15 mm, 4 * sigma * 4 m / f)``: ``sigma * 4 m / f`` is the
    per-axis position error the thesis quotes for a ray of a marker 4 m from the camera;
(c) correspondence: a point is correct when more than half of its rays come from one marker
    and no better point (more rays of that marker, then closer to it) already took the marker;
(d) oracle: every reconstructable marker triangulated from exactly its own true centroids,
    scored at 15 mm: the misses and ghosts that position error alone forces.

The thesis's and the issue's targets are judged under (c), the definition of §5.8 ("missed: the
real markers the algorithm cannot reconstruct; ghosts: markers reconstructed that are not present
in the real data"): a point made of one marker's rays is that marker wherever noise puts it. A
position tolerance cannot judge them: at 2 px even the oracle misses about 35 markers per frame
within 15 mm, so a target of 17 would be out of reach of any reconstructor. (a) and (b) stay in
the tables, with rms_mm, as the measure of position error.

The ``--rings`` section (issue 18) runs ring rigs and the 256-camera ceiling rig with real C3D
subjects at the **default** parameters (``camera_error_px = "auto"``), centralized and tree, and
the misestimate check (``camera_error_px`` given as 0.5x and 2x the true noise).

Usage::

    python scripts/results.py                 # 3 seeds, 5 noise levels, writes docs/results.md
    python scripts/results.py --rings --frames 5   # the ring-rigs section
    python scripts/results.py --quick         # 1 seed, 3 noise levels
    python scripts/results.py --seeds 5 --sigmas 1 2 --scenario thesis-512 --out /tmp/r.md

Progress goes to stderr; the section goes between ``<!-- results:centralized-accuracy -->``
markers (``centralized-accuracy:SCENARIO`` for another scenario), keeping the rest of the file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

common.force_single_thread()  # modest CPU use on a shared machine; before numpy is imported

import numpy as np

from distmocap.evaluate import score_frame
from distmocap.geometry.triangulate import triangulate
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.scene.scenarios import generate_scene, load_scene_config

SIGMAS = (0.125, 0.25, 0.5, 1.0, 2.0)
QUICK_SIGMAS = (0.25, 1.0, 2.0)
TOLERANCE_M = 0.015
"""Contract default of ``distmocap evaluate --tolerance-mm``."""
MIN_RAYS = 3
"""Contract default of ``distmocap evaluate --min-rays``: reconstructable = seen by >= 3 cameras."""
REF_DISTANCE_M = 4.0
"""Distance at which the thesis quotes the per-axis error of a noise level (§5.8)."""
TOLERANCE_FACTOR = 4.0

THESIS_SCENARIO = "thesis-256"
THESIS = {0.125: (0, 0), 0.25: (0, 0), 0.5: (3, 1), 1.0: (20, 33), 2.0: (45, 97)}
"""Thesis §5.8, Tables 5.17-5.21 (distributed, thesis-256): missed, ghosts per frame."""
ISSUE_TARGET = {1.0: (4, 4), 2.0: (17, 17)}
"""Issue 3: at most this many missed and ghosts per frame (and no worse than the thesis)."""

SECTION = "centralized-accuracy"


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------


def noise_tolerance_m(sigma_px: float, focal_px: float) -> float:
    """Scoring (b): ``max(15 mm, 4 * sigma * 4 m / f)``."""
    return max(TOLERANCE_M, TOLERANCE_FACTOR * sigma_px * REF_DISTANCE_M / focal_px)


def correspondence_score(points, marker_of_centroid, X, n_views, min_rays=MIN_RAYS):
    """Scoring (c): correct points by their rays' markers.

    A point is a candidate for marker m when more than half of its rays are centroids of m;
    each marker keeps its best candidate (most rays of m, then nearest to m); the others, and
    the points without a majority marker, are ghosts.

    Parameters
    ----------
    points : Hypotheses, the reconstruction (``ray_gid`` = row of the frame's centroid table)
    marker_of_centroid : (K,) int, marker row of each centroid, -1 spurious
    X : (M, 3) truth marker positions, metres
    n_views : (M,) int, cameras that report each marker

    Returns
    -------
    dict with missed, ghosts, correct, sum_sq_mm2 (squared errors of the correct points)
    """
    H, M = len(points), len(X)
    reconstructable = np.asarray(n_views) >= min_rays
    if H == 0:
        return {"missed": int(reconstructable.sum()), "ghosts": 0, "correct": 0, "sum_sq_mm2": 0.0}
    _, won_marker, won_dist = _winners(points, marker_of_centroid, X)
    correct_marker = np.zeros(M, dtype=bool)
    correct_marker[won_marker] = True
    n_correct = len(won_marker)
    return {"missed": int((reconstructable & ~correct_marker).sum()),
                "ghosts": H - n_correct, "correct": n_correct,
                "sum_sq_mm2": float(np.sum((won_dist * 1000.0) ** 2))}


def _winners(points, marker_of_centroid, X):
    """The points scoring (c) counts correct: (point rows, their markers, their distances to
    them in metres), one per marker at most."""
    M = len(X)
    owner = points.ray_owner
    marker = np.asarray(marker_of_centroid)[points.ray_gid]
    real = marker >= 0
    key, count = np.unique(owner[real] * (M + 1) + marker[real], return_counts=True)
    k_owner, k_marker = key // (M + 1), key % (M + 1)
    # the majority marker of each point: the largest count (a strict majority is unique)
    majority = count * 2 > points.n_rays[k_owner]
    c_owner, c_marker, c_count = k_owner[majority], k_marker[majority], count[majority]
    dist = np.linalg.norm(points.X[c_owner] - X[c_marker], axis=1)
    # best candidate per marker: most rays of that marker, then nearest
    order = np.lexsort((dist, -c_count, c_marker))
    first = np.ones(len(order), dtype=bool)
    first[1:] = c_marker[order][1:] != c_marker[order][:-1]
    win = order[first]
    return c_owner[win], c_marker[win], dist[win]


def oracle_points(cent, marker_of_centroid, P, n_markers, min_rays=MIN_RAYS):
    """Scoring (d): each marker with >= `min_rays` true centroids triangulated from exactly them.

    Returns (N, 3) points (markers that cannot be triangulated left out) and the number left out.
    """
    marker = np.asarray(marker_of_centroid)[cent.gid]
    keep = marker >= 0
    marker, cam, uv = marker[keep], cent.cam[keep], cent.uv[keep]
    counts = np.bincount(marker, minlength=n_markers)
    use = counts[marker] >= min_rays
    marker, cam, uv = marker[use], cam[use], uv[use]
    order = np.argsort(marker, kind="stable")
    counts = np.bincount(marker, minlength=n_markers)
    counts = counts[counts > 0]
    ptr = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    X, _ = triangulate(P, ptr, cam[order], uv[order])
    ok = np.all(np.isfinite(X), axis=1)
    return X[ok], int((~ok).sum())


def measure_frame(reconstructor, rig, fr, sigma, focal_px):
    """Reconstruct and score one SceneFrame; returns a flat dict of counts and timings."""
    t0 = time.perf_counter()
    cent = centroids_from_frame(fr.frame, fr.cam, fr.uv, rig)
    result = reconstructor.reconstruct(cent)
    elapsed = time.perf_counter() - t0
    pts = result.points
    finite = np.all(np.isfinite(pts.X), axis=1)
    n_bad = int((~finite).sum())  # non-finite points count as ghosts in (a), (b), (d)
    Xr = pts.X[finite]
    a = score_frame(fr.X, fr.n_views, Xr, TOLERANCE_M, MIN_RAYS)
    tol_b = noise_tolerance_m(sigma, focal_px)
    b = score_frame(fr.X, fr.n_views, Xr, tol_b, MIN_RAYS)
    c = correspondence_score(pts, fr.marker_of_centroid, fr.X, fr.n_views)
    Xo, o_bad = oracle_points(cent, fr.marker_of_centroid, rig.P, len(fr.X))
    d = score_frame(fr.X, fr.n_views, Xo, TOLERANCE_M, MIN_RAYS)
    e = score_frame(fr.X, fr.n_views, Xo, tol_b, MIN_RAYS)  # the oracle at tolerance (b)
    return {
        "frame": int(fr.frame), "markers": len(fr.X), "reconstructable": a.reconstructable,
        "centroids": len(cent), "points": len(pts), "ms": elapsed * 1000.0,
        "a_missed": a.missed, "a_ghosts": a.ghosts + n_bad, "a_found": a.found, "a_sum_sq": a.sum_sq_mm2,
        "b_tol_mm": tol_b * 1000.0, "b_missed": b.missed, "b_ghosts": b.ghosts + n_bad,
        "c_missed": c["missed"], "c_ghosts": c["ghosts"], "c_correct": c["correct"],
        "c_sum_sq": c["sum_sq_mm2"],
        "d_missed": d.missed, "d_ghosts": d.ghosts + o_bad, "d_found": d.found, "d_sum_sq": d.sum_sq_mm2,
        "e_missed": e.missed, "e_ghosts": e.ghosts + o_bad,
    }


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def run(scenario, seeds, sigmas, frames):
    """Every (sigma, seed, frame) record, sigma-major."""
    path = common.scenario_path(scenario)
    records = []
    warmed = False
    total = len(sigmas) * len(seeds)
    done = 0
    t_start = time.perf_counter()
    for sigma in sigmas:
        for seed in seeds:
            overrides = {"seed": int(seed), "detection": {"noise_px": float(sigma)}}
            if frames is not None:
                overrides["frames"] = int(frames)
            scene = generate_scene(load_scene_config(path, overrides))
            rig = scene.rig
            focal_px = float(np.median(rig.focal_px))
            t0 = time.perf_counter()
            reconstructor = CentralizedReconstructor(
                rig, ReconstructionParams(camera_error_px=float(sigma)))
            setup_s = time.perf_counter() - t0
            if not warmed:  # the first call compiles numba kernels and builds caches
                fr0 = scene.frame(0)
                reconstructor.reconstruct(centroids_from_frame(fr0.frame, fr0.cam, fr0.uv, rig))
                warmed = True
            for fr in scene.frames():
                rec = measure_frame(reconstructor, rig, fr, sigma, focal_px)
                rec.update(sigma=float(sigma), seed=int(seed), setup_s=setup_s)
                records.append(rec)
            done += 1
            last = records[-1]
            common.log(f"[{done}/{total}] sigma {sigma:g} px seed {seed}: "
                       f"(a) {last['a_missed']}/{last['a_ghosts']} "
                       f"(c) {last['c_missed']}/{last['c_ghosts']} "
                       f"(d) {last['d_missed']}/{last['d_ghosts']} missed/ghosts, "
                       f"{last['ms']:.0f} ms/frame, {time.perf_counter() - t_start:.0f} s")
    return records


def aggregate(records, sigma):
    """Per-sigma totals, per-frame means and worst frames."""
    rs = [r for r in records if r["sigma"] == sigma]
    n = len(rs)
    tot = {k: sum(r[k] for r in rs) for k in rs[0] if isinstance(rs[0][k], (int, float))}

    def mean(k):
        return tot[k] / n

    def worst(k):
        return max(r[k] for r in rs)

    def rms(found, sum_sq):
        return math.sqrt(tot[sum_sq] / tot[found]) if tot[found] else math.nan

    out = {"sigma": sigma, "frames": n, "seeds": sorted({r["seed"] for r in rs}),
               "reconstructable": mean("reconstructable"), "markers": mean("markers"),
               "centroids": mean("centroids"), "points": mean("points"),
               "ms": float(np.median([r["ms"] for r in rs])),
               "b_tol_mm": rs[0]["b_tol_mm"],
               "a_rms": rms("a_found", "a_sum_sq"), "c_rms": rms("c_correct", "c_sum_sq"),
               "d_rms": rms("d_found", "d_sum_sq")}
    for s in "abcde":
        for k in ("missed", "ghosts"):
            out[f"{s}_{k}"] = mean(f"{s}_{k}")
            out[f"{s}_{k}_sum"] = tot[f"{s}_{k}"]
            out[f"{s}_{k}_worst"] = worst(f"{s}_{k}")
    return out


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def _num(x, digits=1):
    if isinstance(x, float) and math.isnan(x):
        return "-"
    if float(x).is_integer():
        return str(int(x))
    return f"{x:.{digits}f}"


def _sig(sigma):
    return f"{sigma:g}"


def _mg(agg, s):
    return f"{_num(agg[s + '_missed'])} / {_num(agg[s + '_ghosts'])}"


def _check(agg, s, limit):
    """'pass'/'FAIL' of the worst frame against (missed, ghosts) limits, or '-'."""
    if limit is None:
        return "-"
    wm, wg = agg[f"{s}_missed_worst"], agg[f"{s}_ghosts_worst"]
    ok = wm <= limit[0] and wg <= limit[1]
    return f"{'pass' if ok else 'FAIL'} ({wm}/{wg})"


def report(scenario, config_text, records, sigmas, seeds, quick) -> str:
    aggs = [aggregate(records, s) for s in sigmas]
    thesis = scenario == THESIS_SCENARIO
    n_frames = aggs[0]["frames"] if aggs else 0
    per_seed = n_frames // max(1, len(seeds))
    lines = [f"## Centralized reconstructor: accuracy on {scenario}"
             + (" (quick run)" if quick else ""), "", common.provenance(), ""]
    lines.append(
        f"Scenario `{config_text}`; seeds {', '.join(map(str, seeds))}; "
        f"{per_seed} frame{'s' if per_seed != 1 else ''} per seed "
        f"({n_frames} frame{'s' if n_frames != 1 else ''} per noise level). Per frame: generate with overrides "
        "`{seed, detection.noise_px = sigma}`, reconstruct with "
        "`ReconstructionParams(camera_error_px=sigma)` (all other parameters at their defaults), "
        "score. **Figures are means per frame over the seeds** (missed / ghosts); pass/fail is "
        "judged on the **worst frame** (shown in brackets as missed/ghosts). Reconstructable = "
        f"seen by at least {MIN_RAYS} cameras. rms_mm = RMS distance of the matched pairs of (a), "
        "pooled over frames. ms/frame = median wall time of undistortion + reconstruction, one "
        "thread, not pinned (speed figures: the `centralized-speed` section).")
    lines.append("")
    lines.append("Scorings:")
    lines.append(f"- (a) contract tolerance: one-to-one match within {TOLERANCE_M * 1000:g} mm "
                 "(`distmocap evaluate` default).")
    lines.append(f"- (b) noise-scaled tolerance: max(15 mm, {TOLERANCE_FACTOR:g} x sigma x "
                 f"{REF_DISTANCE_M:g} m / f), f = focal length in pixels (median over the rig); "
                 f"sigma x {REF_DISTANCE_M:g} m / f is the per-axis error the thesis quotes for a "
                 f"marker {REF_DISTANCE_M:g} m from a camera.")
    lines.append("- (c) correspondence: a point is correct when more than half of its rays are "
                 "centroids of one marker and no better point (more rays of that marker, then "
                 "nearer to it) took that marker first; missed = reconstructable markers without "
                 "a correct point, ghosts = all other points.")
    lines.append("- (d) oracle: every reconstructable marker triangulated from exactly its own "
                 "true centroids (`triangulate(rig.P, ...)`, undistorted as the reconstructor "
                 "sees them), scored as (a): the misses and ghosts that position error alone "
                 "forces at 15 mm.")
    lines.append("")
    header = ["sigma px", "reconstructable", "points", "rms_mm (a)", "ms/frame",
              "(a) 15 mm m / g", "(b) tol: m / g", "(c) corr. m / g", "(d) oracle m / g"]
    if thesis:
        header += ["thesis m / g", "issue target m / g", "(c) no worse than thesis",
                   "(c) issue target"]
    rows = []
    for g in aggs:
        row = [_sig(g["sigma"]), _num(g["reconstructable"]), _num(g["points"]),
               f"{g['a_rms']:.2f}", f"{g['ms']:.0f}", _mg(g, "a"),
               f"{g['b_tol_mm']:.0f} mm: {_mg(g, 'b')}", _mg(g, "c"), _mg(g, "d")]
        if thesis:
            th = THESIS.get(g["sigma"])
            tg = ISSUE_TARGET.get(g["sigma"])
            row += [f"{th[0]} / {th[1]}" if th else "-", f"{tg[0]} / {tg[1]}" if tg else "-",
                    _check(g, "c", th), _check(g, "c", tg)]
        rows.append(row)
    lines.append(common.md_table(header, rows))
    lines.append("")
    if thesis:
        lines.append("The thesis's figures are its distributed reconstructor on one frame of "
                     "this scene (§5.8, Tables 5.17-5.21, with parameters tuned per noise "
                     "level); the issue's targets: at most 4 / 4 at 1 px and 17 / 17 at 2 px, "
                     "no worse than the thesis anywhere. They are judged under (c), the thesis's "
                     "definition (missed: real markers not reconstructed; ghosts: points that are "
                     "no real marker); a position tolerance cannot judge them, since at 2 px the "
                     "oracle itself misses about 35 markers per frame within 15 mm (column (d)).")
        lines.append("")
        lines.append("Both targets (no worse than the thesis, and the issue's target where it "
                     "states one) under each scoring, worst frame:")
        lines.append("")
        rows = []
        for g in aggs:
            th, tg = THESIS.get(g["sigma"]), ISSUE_TARGET.get(g["sigma"])
            limit = None if th is None else \
                (min(th[0], tg[0]), min(th[1], tg[1])) if tg else th
            rows.append([_sig(g["sigma"]),
                         f"{limit[0]} / {limit[1]}" if limit else "-",
                         *[_check(g, s, limit) for s in "abc"],
                         _mg(g, "d"), _mg(g, "e"), f"{g['c_rms']:.2f}", f"{g['d_rms']:.2f}"])
        lines.append(common.md_table(
            ["sigma px", "limit m / g", "(a) 15 mm", "(b) noise-scaled", "(c) correspondence",
             "oracle at (a)", "oracle at (b)", "rms_mm (c)", "rms_mm (d) oracle"], rows))
        lines.append("")
        lines.append("Oracle columns: mean per frame, as in the first table; when the oracle "
                     "itself exceeds a limit, no reconstructor can meet it under that scoring.")
        lines.append("")
    lines.append("Totals over all frames (sums, not means):")
    lines.append("")
    rows = []
    for g in aggs:
        rows.append([_sig(g["sigma"]), g["frames"],
                     *[f"{g[s + '_missed_sum']} / {g[s + '_ghosts_sum']}" for s in "abcd"]])
    lines.append(common.md_table(["sigma px", "frames", "(a) m / g", "(b) m / g", "(c) m / g",
                                  "(d) m / g"], rows))
    lines.append("")
    lines.append("<details><summary>Per frame</summary>")
    lines.append("")
    rows = []
    for r in records:
        rows.append([_sig(r["sigma"]), r["seed"], r["frame"], r["markers"],
                     r["reconstructable"], r["centroids"], r["points"],
                     f"{r['a_missed']} / {r['a_ghosts']}", f"{r['b_missed']} / {r['b_ghosts']}",
                     f"{r['c_missed']} / {r['c_ghosts']}", f"{r['d_missed']} / {r['d_ghosts']}",
                     f"{math.sqrt(r['a_sum_sq'] / r['a_found']) if r['a_found'] else math.nan:.2f}",
                     f"{r['ms']:.0f}", f"{r['setup_s']:.2f}"])
    lines.append(common.md_table(
        ["sigma px", "seed", "frame", "markers", "reconstructable", "centroids", "points",
         "(a) m / g", "(b) m / g", "(c) m / g", "(d) m / g", "rms_mm", "ms", "setup s"], rows))
    lines.append("")
    lines.append("</details>")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Ring rigs (issue 18): the default parameters (camera_error_px = "auto") on real C3D subjects
# --------------------------------------------------------------------------------------------

RING_SECTION = "ring-rigs"
RING_SCENES = ("ring-16", "ring-32", "ring-64")
RING_SIGMAS = (0.25, 0.5, 1.0)
CEILING_SCENE = "ceiling-256-c3d"
MISESTIMATE = (0.5, 2.0)
"""camera_error_px given as these multiples of the true noise (the misestimate target)."""
RING_TARGET = 0.5
"""Issue 18: missed and ghosts at most this % of the reconstructable markers on ring rigs."""
CEILING_TARGET = 0.75
"""Issue 18: the same on the 256-camera ceiling rig with 18 C3D subjects at 1 px."""


def _ring_scene(name, sigma, frames, seed):
    over = {"detection": {"noise_px": float(sigma)}, "seed": int(seed)}
    if frames is not None:
        over["frames"] = int(frames)
    return generate_scene(load_scene_config(common.scenario_path(name), over))


def _fragment_count(pts, fr, radius_m=0.03):
    """Ghosts of scoring (c) within `radius_m` of a marker (fragments or mixed points)."""
    if len(pts) == 0:
        return 0
    c_owner = correspondence_winners(pts, fr.marker_of_centroid, fr.X)
    ghost = np.ones(len(pts), dtype=bool)
    ghost[c_owner] = False
    if not ghost.any():
        return 0
    d = np.linalg.norm(pts.X[ghost][:, None, :] - fr.X[None], axis=2).min(axis=1)
    return int((d < radius_m).sum())


def correspondence_winners(points, marker_of_centroid, X):
    """Rows of the points scoring (c) counts correct (see `correspondence_score`)."""
    return _winners(points, marker_of_centroid, X)[0]


def ring_case(name, sigma, given, modes, frames, seed, plan_cache):
    """One scene at one noise level, camera_error_px `given` ("auto" or a factor of sigma)."""
    from distmocap.plan.affinity import make_plan
    from distmocap.reconstruct.camera_error import resolve_camera_error
    from distmocap.reconstruct.tree import TreeReconstructor

    scene = _ring_scene(name, sigma, frames, seed)
    rig = scene.rig
    focal_px = float(np.median(rig.focal_px))
    tables = [centroids_from_frame(f.frame, f.cam, f.uv, rig) for f in scene.frames()]
    params = ReconstructionParams() if given == "auto" else \
        ReconstructionParams(camera_error_px=float(given) * sigma)
    t0 = time.perf_counter()
    params, error = resolve_camera_error(params, rig, tables[:3])
    resolve_s = time.perf_counter() - t0
    out = []
    for mode in modes:
        if mode == "centralized":
            rec = CentralizedReconstructor(rig, params)
        else:
            key = (name, seed)
            if key not in plan_cache:
                plan_cache[key] = make_plan(rig, "affinity")
            rec = TreeReconstructor(rig, plan_cache[key], params)
        fr0 = scene.frame(0)
        rec.reconstruct(centroids_from_frame(fr0.frame, fr0.cam, fr0.uv, rig))  # warm-up
        for fr in scene.frames():
            r = measure_frame(rec, rig, fr, sigma, focal_px)
            pts = rec.reconstruct(centroids_from_frame(fr.frame, fr.cam, fr.uv, rig)).points
            r.update(scene=name, sigma=float(sigma), given=given, mode=mode, seed=int(seed),
                     used_px=float(params.camera_error_px), measured_px=error.rig_px,
                     resolve_s=resolve_s, near_ghosts=_fragment_count(pts, fr),
                     views=float(np.mean(fr.n_views[fr.n_views >= MIN_RAYS])))
            out.append(r)
    return out


def ring_run(scenes, sigmas, frames, seeds, ceiling=True, ceiling_frames=None):
    records = []
    plans = {}
    t_start = time.perf_counter()
    jobs = []
    for name in scenes:
        for sigma in sigmas:
            jobs.append((name, sigma, "auto", ("centralized", "tree")))
            for f in MISESTIMATE:
                jobs.append((name, sigma, f, ("centralized",)))
            jobs.append((name, sigma, 1.0, ("centralized",)))
    if ceiling:
        jobs.append((CEILING_SCENE, 1.0, "auto", ("centralized", "tree")))
        jobs.append((CEILING_SCENE, 1.0, 1.0, ("centralized",)))
        for f in MISESTIMATE:
            jobs.append((CEILING_SCENE, 1.0, f, ("centralized",)))
    for i, (name, sigma, given, modes) in enumerate(jobs):
        for seed in seeds:
            fr = ceiling_frames if name == CEILING_SCENE else frames
            records += ring_case(name, sigma, given, modes, fr, seed, plans)
        last = records[-1]
        common.log(f"  [{i + 1}/{len(jobs)}] {name} {sigma:g} px given {given}: "
                   f"used {last['used_px']:.3g} px, c missed/ghosts "
                   f"{last['c_missed']}/{last['c_ghosts']} of {last['reconstructable']} "
                   f"({time.perf_counter() - t_start:.0f} s)")
    return records


def _ring_agg(rs):
    tot = lambda k: sum(r[k] for r in rs)  # noqa: E731
    rec = tot("reconstructable")
    pct = lambda k: 100.0 * tot(k) / rec if rec else math.nan  # noqa: E731
    return {"frames": len(rs), "reconstructable": rec / len(rs), "views": np.mean([r["views"] for r in rs]),
            "used": np.mean([r["used_px"] for r in rs]),
            "measured": np.mean([r["measured_px"] for r in rs if r["measured_px"] is not None] or [math.nan]),
            "a_m": pct("a_missed"), "a_g": pct("a_ghosts"), "c_m": pct("c_missed"),
            "c_g": pct("c_ghosts"), "d_m": pct("d_missed"), "d_g": pct("d_ghosts"),
            "near": 100.0 * tot("near_ghosts") / max(tot("c_ghosts"), 1),
            "ms": float(np.median([r["ms"] for r in rs]))}


def _pct(x):
    return "-" if math.isnan(x) else f"{x:.2f}"


def ring_report(records, scenes, sigmas, frames, seeds) -> str:
    lines = ["## Ring rigs and real C3D subjects, default parameters (issue 18)", "",
             common.provenance(), ""]
    lines.append(
        "Scenes `configs/ring-16.toml` (16 cameras, 1 subject, 41 markers), `ring-32` (32 "
        "cameras, 6 subjects), `ring-64` (64 cameras, 12 subjects): a ring of cameras near the "
        "walls of a 10 x 10 m room, all aimed at the middle, subjects of real C3D trajectories "
        "(`../shared/data/`); and `ceiling-256-c3d` (thesis-256's 256 ceiling cameras, 18 C3D "
        f"subjects). Seeds {', '.join(map(str, seeds))}; frames per seed as listed. Each frame "
        "is generated with `detection.noise_px = sigma` and reconstructed with the **default "
        "parameters** (`camera_error_px = \"auto\"`: measured on the scene's first 3 frames by "
        "`resolve_camera_error`, the same resolved parameters for both modes), or with "
        "`camera_error_px` given as 0.5x, 1x or 2x the true sigma (the misestimate check; a "
        "given value is used as given). Figures are **% of the reconstructable markers** (seen "
        "by >= 3 cameras), pooled over frames: (a) 15 mm tolerance (`distmocap evaluate`), (c) "
        "correspondence (a point is its rays' majority marker, see `centralized-accuracy`), "
        "(d) the oracle at 15 mm (each marker triangulated from exactly its own centroids: what "
        "position error alone forces). near = share of the (c) ghosts that lie within 30 mm of a "
        "real marker (fragments of a marker or points mixing two). ms = median wall time of a "
        "frame (undistortion + reconstruction; tree: all nodes one after the other in one "
        "process), one thread, on a loaded shared 2-core VM. Distributed mode: the same points as "
        "the tree by construction (same resolved parameters; tests/test_runtime.py checks the "
        "identity); not rerun here.")
    lines.append("")
    header = ["scene", "sigma px", "given", "mode", "views/marker", "used px", "frames",
              "(a) missed %", "(a) ghosts %", "(c) missed %", "(c) ghosts %", "near %",
              "(d) missed %", "(d) ghosts %", "ms/frame"]
    rows = []
    keys = []
    for r in records:
        k = (r["scene"], r["sigma"], str(r["given"]), r["mode"])
        if k not in keys:
            keys.append(k)
    for k in keys:
        rs = [r for r in records if (r["scene"], r["sigma"], str(r["given"]), r["mode"]) == k]
        a = _ring_agg(rs)
        given = "auto" if k[2] == "auto" else f"{float(k[2]):g}x"
        rows.append([k[0], f"{k[1]:g}", given, k[3], f"{a['views']:.1f}", f"{a['used']:.3g}",
                     str(a["frames"]), _pct(a["a_m"]), _pct(a["a_g"]), _pct(a["c_m"]),
                     _pct(a["c_g"]), f"{a['near']:.0f}", _pct(a["d_m"]), _pct(a["d_g"]),
                     f"{a['ms']:.0f}"])
    lines.append(common.md_table(header, rows))
    lines.append("")
    # targets
    checks = []
    for k in keys:
        if k[2] != "auto":
            continue
        rs = [r for r in records if (r["scene"], r["sigma"], str(r["given"]), r["mode"]) == k]
        a = _ring_agg(rs)
        limit = CEILING_TARGET if k[0] == CEILING_SCENE else RING_TARGET
        ok = max(a["a_m"], a["a_g"]) <= limit
        checks.append(f"{k[0]} {k[1]:g} px {k[3]}: (a) {_pct(a['a_m'])} / {_pct(a['a_g'])} % "
                      f"-> {'pass' if ok else 'FAIL'} (target <= {limit:g} %)")
    lines.append("Targets at the defaults, scoring (a): " + "; ".join(checks) + ".")
    lines.append("")
    mis = []
    for scene in dict.fromkeys(r["scene"] for r in records):
        for sigma in dict.fromkeys(r["sigma"] for r in records if r["scene"] == scene):
            sel = lambda g: [r for r in records if r["scene"] == scene and r["sigma"] == sigma  # noqa: E731
                             and str(r["given"]) == str(g) and r["mode"] == "centralized"]
            right = sel(1.0)
            if not right:
                continue
            base = _ring_agg(right)
            parts = []
            for f in MISESTIMATE:
                if sel(f):
                    m = _ring_agg(sel(f))
                    ok = (m["a_m"] <= max(2 * base["a_m"], 0.05) and
                          m["a_g"] <= max(2 * base["a_g"], 0.05))
                    parts.append(f"{f:g}x {_pct(m['a_m'])}/{_pct(m['a_g'])} "
                                 f"{'pass' if ok else 'FAIL'}")
            mis.append(f"{scene} {sigma:g} px (1x {_pct(base['a_m'])}/{_pct(base['a_g'])}): "
                       + ", ".join(parts))
    lines.append("Misestimate (centralized, (a) missed/ghosts %, pass = no more than twice the "
                 "1x figure, or 0.05 % when that is 0): " + "; ".join(mis) + ".")
    return "\n".join(lines) + "\n"


def ring_main(args):
    scenes = args.ring_scenes or list(RING_SCENES)
    sigmas = args.sigmas or list(RING_SIGMAS)
    seeds = list(range(1, 1 + (args.seeds or 1)))
    common.log(f"ring rigs: {scenes}, sigmas {sigmas}, seeds {seeds}, frames {args.frames}")
    records = ring_run(scenes, sigmas, args.frames, seeds, ceiling=not args.no_ceiling,
                       ceiling_frames=args.ceiling_frames)
    body = ring_report(records, scenes, sigmas, args.frames, seeds)
    out = common.write_section(RING_SECTION, body, args.out)
    common.log(f"wrote section {RING_SECTION!r} of {out}")
    if args.out.resolve() == common.RESULTS_MD.resolve():
        path = common.BENCH_DIR / f"{RING_SECTION}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"command": common.command_line(), "commit": common.git_commit(),
                                    "records": records}, separators=(",", ":"),
                                   default=float) + "\n")
        common.log(f"wrote {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=THESIS_SCENARIO,
                    help="Scenario name in configs/ (thesis-128, thesis-256, thesis-512, ...) or a "
                         "TOML path (default thesis-256).")
    ap.add_argument("--seeds", type=int, default=None, help="Number of seeds (default 3).")
    ap.add_argument("--first-seed", type=int, default=None,
                    help="First seed (default: the scenario's own seed); seeds are consecutive.")
    ap.add_argument("--sigmas", type=float, nargs="+", default=None,
                    help=f"Noise levels in px (default {' '.join(map(str, SIGMAS))}).")
    ap.add_argument("--frames", type=int, default=None,
                    help="Frames per seed (default: the scenario's, 1 for the thesis scenes).")
    ap.add_argument("--quick", action="store_true",
                    help=f"1 seed, sigmas {' '.join(map(str, QUICK_SIGMAS))} (unless given).")
    ap.add_argument("--out", type=Path, default=common.RESULTS_MD,
                    help="Markdown file to write the section into (default docs/results.md).")
    ap.add_argument("--json", type=Path, default=None,
                    help="Also write every per-frame record here (default "
                         "docs/bench/<section>.json when --out is docs/results.md).")
    ap.add_argument("--rings", action="store_true",
                    help="The ring-rigs section instead (issue 18): ring-16/32/64 and "
                         "ceiling-256-c3d at the default parameters, and the misestimate check.")
    ap.add_argument("--ring-scenes", nargs="+", default=None,
                    help=f"Ring scenes (default {' '.join(RING_SCENES)}).")
    ap.add_argument("--no-ceiling", action="store_true", help="Skip ceiling-256-c3d (--rings).")
    ap.add_argument("--ceiling-frames", type=int, default=None,
                    help="Frames of ceiling-256-c3d (default: its config's, 3).")
    ap.add_argument("--plots", action="store_true",
                    help="Only draw docs/bench/accuracy-noise.png and accuracy-views.png from "
                         "the records the accuracy sections wrote (docs/bench/*.json).")
    args = ap.parse_args(argv)
    if args.plots:
        import _accuracy_plots
        for path in _accuracy_plots.write_plots(THESIS):
            common.log(f"wrote {path}")
        return None
    if args.rings:
        return ring_main(args)

    path = common.scenario_path(args.scenario)
    scenario = path.stem
    n_seeds, sigmas = common.seeds_and_sigmas(ap, args, SIGMAS, QUICK_SIGMAS)
    first = args.first_seed if args.first_seed is not None else \
        load_scene_config(path).seed
    seeds = list(range(first, first + n_seeds))

    common.log(f"results: {scenario}, seeds {seeds}, sigmas {list(sigmas)}")
    records = run(path, seeds, sigmas, args.frames)
    section = SECTION if scenario == THESIS_SCENARIO else f"{SECTION}:{scenario}"
    try:
        config_text = str(path.resolve().relative_to(common.REPO))
    except ValueError:
        config_text = str(path)
    body = report(scenario, config_text, records, sigmas, seeds, args.quick)
    out = common.write_section(section, body, args.out)
    common.log(f"wrote section {section!r} of {out}")
    json_path = args.json
    if json_path is None and args.out.resolve() == common.RESULTS_MD.resolve():
        json_path = common.BENCH_DIR / f"{section.replace(':', '-')}.json"
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"scenario": scenario, "seeds": seeds,
                                         "sigmas": list(sigmas), "command": common.command_line(),
                                         "commit": common.git_commit(), "records": records},
                                        indent=1) + "\n")
        common.log(f"wrote {json_path}")
    print(body)


if __name__ == "__main__":
    main()
