"""The kernels' cold compile and cached load of two revisions, in one run, alternated.

A new user's first run compiles every numba kernel (``cache=True``: into the package's
``__pycache__`` or ``NUMBA_CACHE_DIR``); every later run loads them from that cache. This
script exports a baseline revision (``git archive``) into a temporary directory and, for it and
for this checkout one after the other, ``--rounds`` times, starts a fresh process with an empty
``NUMBA_CACHE_DIR`` that imports distmocap and runs `distmocap.runtime.preload.warm_kernels`
(what the fork server runs before it forks: the centralized reconstructor and the tree over a
small scene, so every kernel a run uses is compiled), then a second process on the filled
cache, then a third that only imports the reconstructors and the node process (no kernel
called). It reports per revision the median CPU time of each process, the ratio of this
checkout's to the baseline's, and the cache files each left.

Usage::

    python scripts/compile_ab.py --base 96c6dc6
    python scripts/compile_ab.py --base 96c6dc6 --rounds 3 --write   # docs/results.md
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

CHILD = ("from distmocap.runtime.preload import warm_kernels; warm_kernels()")
IMPORT = ("import distmocap.reconstruct.centralized, distmocap.reconstruct.tree, "
          "distmocap.runtime.node")


def one_process(root: Path, cache: Path, code: str = CHILD) -> float:
    """CPU seconds (user + system) of one process that runs `code` (default: imports the
    package at `root` and warms the kernels) with numba's cache in `cache`. CPU time rather
    than wall time: on a shared machine the wall time of a compile doubles with the load."""
    env = {**os.environ, "PYTHONPATH": str(root), "NUMBA_CACHE_DIR": str(cache)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         cwd=root)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        raise SystemExit(f"compile_ab: {root}: {out.stderr[-2000:]}")
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="baseline revision (git)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--write", action="store_true", help="write section compile-ab of "
                    "docs/results.md")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="compile-ab-") as tmp:
        tmp = Path(tmp)
        roots = {"base": common.export_revision(args.base, tmp / "base"), "this": common.REPO}
        times = {k: {"cold": [], "cached": [], "import": [], "files": 0} for k in roots}
        for r in range(args.rounds):
            for which in (("base", "this") if r % 2 == 0 else ("this", "base")):
                cache = tmp / f"cache-{which}-{r}"
                cold = one_process(roots[which], cache)
                cached = one_process(roots[which], cache)
                imported = one_process(roots[which], cache, IMPORT)
                times[which]["cold"].append(cold)
                times[which]["cached"].append(cached)
                times[which]["import"].append(imported)
                times[which]["files"] = sum(1 for _ in cache.rglob("*.nb[ic]"))
                common.log(f"round {r + 1} {which}: cold {cold:.1f} s, cached {cached:.1f} s, "
                           f"import {imported:.2f} s")
    kinds = ("cold", "cached", "import")
    med = {k: {m: statistics.median(v[m]) for m in kinds} for k, v in times.items()}
    body = "\n".join([
        "## Kernel compile: baseline and this revision in one run (issue 16)", "",
        common.provenance(), "",
        f"Fresh processes with an empty `NUMBA_CACHE_DIR` running `warm_kernels` (cold: every "
        f"kernel compiled), again on the filled cache (cached), and one importing the "
        f"reconstructors and the node process only (import); `{args.base}` exported with "
        f"`git archive`, {args.rounds} alternated rounds, median CPU seconds (user + system) of "
        f"the process.", "",
        common.md_table(["process", f"`{args.base}` (s)", "this (s)", "this / base"], [
            [m, f"{med['base'][m]:.2f}", f"{med['this'][m]:.2f}",
             f"{med['this'][m] / med['base'][m]:.2f}"] for m in kinds]), "",
        f"Cache files: `{args.base}` {times['base']['files']}, this {times['this']['files']}."])
    print(body)
    if args.write:
        common.write_section("compile-ab", body)


if __name__ == "__main__":
    main()
