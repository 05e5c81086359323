"""What the root's end of the frame buys in accuracy and costs on the critical path (issue 15).

    python scripts/root_finish_ab.py [--cases thesis-256:0.25:6 ring-64:1.0:4] [--write]

The tree's root ends a frame as the centralized reconstructor does (`stages.finish_frame`:
settle, C.1 recovery, fragments, borrow, take along the depth); the thesis's tree has no such
pass. Per case (scenario : noise px : frames) this runs, frame by frame in one process, the
centralized reconstructor and the tree three times with the root's end of the frame replaced
(`distmocap.reconstruct.node._finish`): none (the root's BIG points go out, as in the thesis),
`settle` only, and the whole of it. It scores each against the truth (scoring (a) at 15 mm,
markers with >= 3 views) and times every node step with the thread's CPU clock: the root's
step, eq. 3.1 (the sum over levels of the slowest step) and the work (all steps), against the
centralized reconstructor's time of the same frames. Single frames, default parameters
(camera error measured on the first frames).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

common.force_single_thread()  # before numpy: one thread, as every bench

import numpy as np  # noqa: E402

from distmocap.evaluate import score_frame  # noqa: E402
from distmocap.plan.affinity import make_plan  # noqa: E402
from distmocap.reconstruct import node, stages  # noqa: E402
from distmocap.reconstruct.camera_error import resolve_camera_error  # noqa: E402
from distmocap.reconstruct.centralized import CentralizedReconstructor  # noqa: E402
from distmocap.reconstruct.frame import centroids_from_frame  # noqa: E402
from distmocap.reconstruct.params import ReconstructionParams  # noqa: E402
from distmocap.reconstruct.tree import TreeReconstructor  # noqa: E402
from distmocap.scene.scenarios import generate_scene, load_scene_config  # noqa: E402

SECTION = "root-finish"
TOLERANCE_M = 0.015
FINISH = "_finish"
"""The root's end of the frame in `distmocap.reconstruct.node`, replaced here by name as the
tree-cost bench times it (scripts/_bench_tree_cost.py)."""
FULL = getattr(node, FINISH)


def _none(big, small, pool, rig, p, grid, recovery_data):
    return big


def _settle_only(big, small, pool, rig, p, grid, recovery_data):
    return stages.settle(big, pool, rig, p, grid)[0]


VARIANTS = (("none (the thesis's tree)", _none), ("settle only", _settle_only),
            ("the whole end of the frame", FULL))


def run_case(name: str, sigma: float, frames: int, seed: int = 1) -> list:
    """Rows of one case: (variant, missed %, ghosts %, root ms, eq. 3.1 ms, work ms, centralized
    ms), medians over the frames (the first frame, compiling, is left out)."""
    over = {"detection": {"noise_px": float(sigma)}, "seed": int(seed), "frames": frames + 1}
    scene = generate_scene(load_scene_config(common.scenario_path(name), over))
    rig = scene.rig
    shots = list(scene.frames())
    tables = [centroids_from_frame(f.frame, f.cam, f.uv, rig) for f in shots]
    params, _ = resolve_camera_error(ReconstructionParams(), rig, tables[:3])
    tree = TreeReconstructor(rig, make_plan(rig, "affinity"), params)
    central = CentralizedReconstructor(rig, params)
    root = tree.plan.root.id
    score = {k: np.zeros(3) for k, _ in VARIANTS + (("centralized", None),)}
    times = {k: [] for k, _ in VARIANTS + (("centralized", None),)}
    try:
        central.reconstruct(tables[0])
        for _, finish in VARIANTS:
            setattr(node, FINISH, finish)
            tree.run_nodes(tables[0])
        for shot, cent in zip(shots[1:], tables[1:]):
            t0 = time.thread_time()
            points = central.reconstruct(cent).points
            times["centralized"].append(time.thread_time() - t0)
            s = score_frame(shot.X, shot.n_views, points.X, TOLERANCE_M, 3)
            score["centralized"] += (s.missed, s.ghosts, s.reconstructable)
            for k, finish in VARIANTS:
                setattr(node, FINISH, finish)
                outputs, stats = tree.run_nodes(cent, clock=time.thread_time)
                points = outputs[root].hyp
                points = points.take(points.n_rays >= params.rays_out)
                s = score_frame(shot.X, shot.n_views, points.X, TOLERANCE_M, 3)
                score[k] += (s.missed, s.ghosts, s.reconstructable)
                times[k].append((stats[root].compute_s,
                                 sum(max(stats[i].compute_s for i in ids) for ids in tree.levels),
                                 sum(st.compute_s for st in stats)))
    finally:
        setattr(node, FINISH, FULL)
    central_ms = 1e3 * float(np.median(times["centralized"]))
    rows = []
    for k in [v for v, _ in VARIANTS] + ["centralized"]:
        missed, ghosts, n = score[k]
        acc = (100.0 * missed / max(n, 1), 100.0 * ghosts / max(n, 1))
        if k == "centralized":
            rows.append((k, *acc, None, None, None, central_ms))
        else:
            root_ms, eq31_ms, work_ms = (1e3 * float(np.median(col)) for col in zip(*times[k]))
            rows.append((k, *acc, root_ms, eq31_ms, work_ms, central_ms))
    return rows


def table(rows) -> str:
    out = []
    for k, missed, ghosts, root_ms, eq31_ms, work_ms, central_ms in rows:
        if root_ms is None:
            out.append([k, f"{missed:.2f}", f"{ghosts:.2f}", "-", "-", "-", "-",
                        f"{central_ms:.1f} ms"])
            continue
        out.append([k, f"{missed:.2f}", f"{ghosts:.2f}", f"{root_ms:.1f}", f"{eq31_ms:.1f}",
                    f"{eq31_ms / central_ms:.2f}x", f"{100 * root_ms / eq31_ms:.0f} %",
                    f"{work_ms / central_ms:.2f}x"])
    return common.md_table(["root's end of the frame", "missed %", "ghosts %", "root ms",
                            "eq. 3.1 ms", "eq. 3.1 / centralized", "root / eq. 3.1",
                            "work / centralized"], out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["thesis-256:0.25:6", "thesis-256:1.0:6",
                                                   "ring-64:0.5:4", "ring-64:1.0:4"],
                    help="scenario:noise_px:frames")
    ap.add_argument("--write", action="store_true", help=f"Write section {SECTION!r}.")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    parts = [f"## What the root's end of the frame buys and costs (issue 15)\n\n"
             f"{common.provenance()}\n\n{__doc__.split(chr(10) + chr(10), 2)[2].strip()}"]
    for case in args.cases:
        name, sigma, frames = case.split(":")
        common.log(f"{name} at {sigma} px, {frames} frames ...")
        rows = run_case(name, float(sigma), int(frames))
        parts.append(f"{name}, {float(sigma):g} px, {int(frames)} frames (centralized "
                     f"{rows[-1][-1]:.1f} ms per frame; its accuracy in the last row):\n\n"
                     f"{table(rows)}")
        print(parts[-1] + "\n", flush=True)
    parts.append(f"_{time.perf_counter() - t0:.0f} s in all._")
    body = "\n\n".join(parts)
    if args.write:
        common.log(f"wrote section {SECTION!r} of {common.write_section(SECTION, body)}")


if __name__ == "__main__":
    main()
