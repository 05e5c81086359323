"""The compiled sorts of the kernels against a baseline revision's, in one run, alternated.

The kernels' two compiled merge sorts (the score order of `resolve`'s passes, the
slot-then-x order of `merge_close`'s neighbour sweep) are one implementation specialised per
comparator (`distmocap.reconstruct.kernels.sort.merge_sort_by`). This script takes a baseline's
two sorts, written out one per comparator, from ``git show BASE:distmocap/reconstruct/kernels.py``
(the functions ``_score_before``, ``_score_order`` and ``_slot_x_sort``, compiled here without
numba's cache), checks that both revisions give the same order on every input, and times them
alternated, ``--rounds`` times: per input, the median over the rounds of the time per call
and of the ratio of the two in each round.

Inputs, like what the kernels sort on thesis-256 (about 850 points a frame): a queue of
``--points`` hypotheses with 3-40 rays and RMS residuals (some non-finite, some ties), and
``--points`` positions in one frame slot and in 8 (a batch of 8 frames).

Usage::

    python scripts/sort_ab.py --base 96c6dc6
    python scripts/sort_ab.py --base 96c6dc6 --rounds 15 --points 2000
    python scripts/sort_ab.py --base 96c6dc6 --write      # docs/results.md
"""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

BASE_FUNCS = ("_score_before", "_score_order", "_slot_x_sort")


def base_sorts(rev: str):
    """The baseline's `_score_order` and `_slot_x_sort`, compiled (no cache)."""
    import numpy as np
    from numba import njit

    src = subprocess.run(["git", "-C", str(common.REPO), "show",
                          f"{rev}:distmocap/reconstruct/kernels.py"], check=True,
                         capture_output=True, text=True).stdout
    tree = ast.parse(src)
    namespace = {"np": np, "njit": njit}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name in BASE_FUNCS:
            node.decorator_list = []
            code = compile(ast.Module([node], []), f"{rev}:kernels.py", "exec")
            exec(code, namespace)
            namespace[node.name] = njit(nogil=True)(namespace[node.name])
    missing = [f for f in BASE_FUNCS if f not in namespace]
    if missing:
        raise SystemExit(f"sort_ab: {rev}:distmocap/reconstruct/kernels.py has no {missing}")
    return namespace["_score_order"], namespace["_slot_x_sort"]


def inputs(n: int, seed: int = 0) -> dict:
    import numpy as np

    rng = np.random.default_rng(seed)
    H = 2 * n
    rays = rng.integers(3, 41, H).astype(np.int64)
    rms = rng.gamma(2.0, 0.15, H)
    rms[rng.random(H) < 0.02] = np.nan
    rms[rng.random(H) < 0.05] = 0.25  # ties: the lower index decides
    q = np.sort(rng.choice(H, n, replace=False)).astype(np.int64)
    x = rng.uniform(-4.0, 4.0, n)
    return {"score order": (q, rays, rms),
            "slot, x (1 frame)": (np.zeros(n, np.int64), x.copy()),
            "slot, x (8 frames)": (np.sort(rng.integers(0, 8, n)).astype(np.int64), x.copy())}


def time_call(fn, args, reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn(*args)
    return (time.perf_counter() - t0) / reps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="baseline revision (git)")
    ap.add_argument("--rounds", type=int, default=11)
    ap.add_argument("--reps", type=int, default=2000, help="calls per timing")
    ap.add_argument("--points", type=int, default=850)
    ap.add_argument("--write", action="store_true", help="write section sort-ab of "
                    "docs/results.md")
    args = ap.parse_args(argv)
    import numpy as np

    from distmocap.reconstruct.kernels.sort import rank_by_score, slot_x_order

    old_score, old_slot_x = base_sorts(args.base)
    new = {"score order": rank_by_score, "slot, x (1 frame)": slot_x_order,
           "slot, x (8 frames)": slot_x_order}
    old = {"score order": old_score, "slot, x (1 frame)": old_slot_x,
           "slot, x (8 frames)": old_slot_x}
    data = inputs(args.points)
    for name, a in data.items():  # compile, and the same order from both
        np.testing.assert_array_equal(new[name](*a), old[name](*a), err_msg=name)
        if name.startswith("slot"):
            np.testing.assert_array_equal(new[name](*a), np.lexsort((a[1], a[0])))
    times = {name: {"base": [], "new": []} for name in data}
    for r in range(args.rounds):
        for name, a in data.items():
            order = ("base", "new") if r % 2 == 0 else ("new", "base")
            for which in order:
                fn = old[name] if which == "base" else new[name]
                times[name][which].append(time_call(fn, a, args.reps))
    body = "\n".join([
        "## Compiled sorts: baseline and this revision in one run (issue 16)", "",
        common.provenance(), "",
        f"The score order and the slot, x order of `{args.base}` (one merge sort per "
        f"comparator, compiled here) and of this revision (`merge_sort_by`), {args.points} "
        f"elements, {args.rounds} alternated rounds of {args.reps} calls; the median time per "
        f"call and the median over the rounds of each round's ratio. Both give the same order "
        f"on every input.", "",
        common.md_table(["input", f"`{args.base}` (us)", "this (us)", "this / base"], [
            [name, f"{np.median(t['base']) * 1e6:.2f}", f"{np.median(t['new']) * 1e6:.2f}",
             f"{np.median(np.array(t['new']) / np.array(t['base'])):.3f}"]
            for name, t in times.items()])])
    print(body)
    if args.write:
        common.write_section("sort-ab", body)


if __name__ == "__main__":
    main()
