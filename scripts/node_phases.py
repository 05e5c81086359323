"""Where the tree's node steps spend their time, by phase (issue 15), printed as a table.

Runs the tree (affinity plan) on the frames of a scenario, on single frames and on batches, with
the calls `node_step` makes wrapped by a timer (thread CPU time, ``time.thread_time``): the
compiled phases (`compiled_claims`: claims, 2D+2D, claims; `compiled_association`: 3D+2D;
`merge_close`: 3D+3D; `_camera_pair_step`: a level-1 node whole; `_finish`: the root's
settling, recovery and borrowing, its own merges and set operations included) and the glue
around them; a wrapped call inside another counts in the outer one only, so the rows add up,
and the rest is what `node_step` does between the calls. Per frame, mean over the repetitions; shares of the sum
of all node steps (their own `run_nodes(clock=)` times). Nothing is written.

Usage::

    python scripts/node_phases.py                      # thesis-256, 0.25 px, 8 frames
    python scripts/node_phases.py --scenario thesis-512 --reps 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_centralized import _prepare  # noqa: E402
from _bench_modes import _grid  # noqa: E402

from distmocap.plan.affinity import make_plan  # noqa: E402
from distmocap.reconstruct.frame import centroids_from_frame  # noqa: E402
from distmocap.reconstruct.params import ReconstructionParams  # noqa: E402
from distmocap.reconstruct.tree import TreeReconstructor  # noqa: E402

PHASES = ("compiled_claims", "_finish", "merge_close", "compiled_association",
          "_camera_pair_step", "_pool", "_without", "by_frame", "concat_hypotheses",
          "concat_centroids", "_frame_chunks", "_pass_through", "_camera_mask")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="thesis-256")
    ap.add_argument("--sigma", type=float, default=0.25, help="Noise, px (default 0.25).")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    from distmocap.reconstruct import node as node_mod
    from distmocap.reconstruct.frame import stack_frames

    prep = _prepare(args.scenario, args.frames, args.sigma)
    rig = prep["scene"].rig
    params = ReconstructionParams(camera_error_px=args.sigma)
    grid = _grid(rig, params)
    tree = TreeReconstructor(rig, make_plan(rig, "affinity", seed=0, grid=grid),
                                   params, grid)
    tables = [centroids_from_frame(fr.frame, fr.cam, fr.uv, rig) for fr in prep["frames"]]
    batch = stack_frames(tables)[0]
    clock = time.thread_time
    spent = dict.fromkeys(PHASES, 0.0)
    saved = {name: getattr(node_mod, name) for name in PHASES}

    depth = [0]

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = clock()
            depth[0] += 1
            try:
                return fn(*a, **k)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    spent[name] += clock() - t0
        return wrapper

    tree.run_nodes(batch)  # compile / load the kernels
    rows = []
    try:
        for name, fn in saved.items():
            setattr(node_mod, name, timed(name, fn))
        for mode in ("single frames", f"batches of {len(tables)}"):
            for name in spent:
                spent[name] = 0.0
            total = 0.0
            for _ in range(args.reps):
                runs = ([tree.run_nodes(t, clock=clock)[1] for t in tables]
                        if mode == "single frames" else [tree.run_nodes(batch, clock=clock)[1]])
                total += sum(s.compute_s for stats in runs for s in stats)
            per = 1e3 / (len(tables) * args.reps)
            rows.append((mode, total * per, {k: v * per for k, v in spent.items()}))
    finally:
        for name, fn in saved.items():
            setattr(node_mod, name, fn)
    print(f"{prep['name']} at {args.sigma:g} px, {len(tables)} frames, {args.reps} repetitions;"
          " ms per frame (share of all node steps)")
    width = max(len(p) for p in PHASES)
    print(f"{'':{width}}  " + "  ".join(f"{m:>22}" for m, _, _ in rows))
    print(f"{'all node steps':{width}}  " + "  ".join(f"{t:15.1f} (100 %)" for _, t, _ in rows))
    for name in PHASES:
        cells = [f"{s[name]:15.1f} ({s[name] / t:4.0%})" for _, t, s in rows]
        print(f"{name:{width}}  " + "  ".join(cells))
    rest = [t - sum(s.values()) for _, t, s in rows]
    print(f"{'rest of node_step':{width}}  " + "  ".join(
        f"{r:15.1f} ({r / t:4.0%})" for r, (_, t, _) in zip(rest, rows)))


if __name__ == "__main__":
    main()
