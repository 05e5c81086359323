"""The tree-cost bench of two revisions in one run, alternated (issue 15), into docs/results.md.

Every speed claim of issue 15 is a ratio against a baseline measured in the same run on this
shared machine. This script exports a baseline revision (`git archive`) into a temporary
directory, lays this checkout's measuring files over it (``--overlay``: the bench itself; and
``distmocap/reconstruct/tree.py`` for ``TreeReconstructor.run_nodes(clock=)``, that it times
node steps with, where the baseline's has none; the node steps stay the baseline's), then
runs ``scripts/bench.py --sections tree-cost`` of the baseline and of this checkout one after
the other, ``--rounds`` times, and reports per revision the median over the
rounds of each ratio the bench prints (``tree work / centralized``, ``eq. 3.1 /
centralized``, on single frames and batches of 8, and the root's share of eq. 3.1).

Usage::

    python scripts/tree_cost_ab.py --base 6294a73 --rounds 3 --reps 4
    python scripts/tree_cost_ab.py --base 6294a73 --scenarios thesis-256 thesis-512
    python scripts/tree_cost_ab.py --base 6294a73 --write      # section tree-cost-ab
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

SECTION = "tree-cost-ab"
OVERLAY = ("scripts/bench.py", "scripts/_common.py")
CLOCK_FILE = "distmocap/reconstruct/tree.py"
"""Laid over a baseline whose ``run_nodes`` takes no ``clock`` (revisions before 9bc38fa); a later
baseline keeps its own (this checkout's may import modules the baseline does not have)."""
ROW = re.compile(r"^\| ([\w-]+) \| (single frames|batches of \d+) \| ([\d.]+) \| "
                 r"([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+)x \| ([\d.]+)x \| "
                 r"(\d+) % \|$")
FIELDS = ("central_ms", "work_ms", "eq31_ms", "root_ms", "work_ratio", "eq31_ratio",
          "root_pct")


def export(rev: str, into: Path, overlay) -> tuple:
    """Revision `rev` of this repository under `into`, with this checkout's `overlay` files
    (and `CLOCK_FILE` where the baseline needs it); returns the folder and the files laid."""
    common.export_revision(rev, into)
    if "clock=None" not in (into / CLOCK_FILE).read_text():
        overlay = [*overlay, CLOCK_FILE]
    for rel in overlay:
        (into / rel).write_bytes((common.REPO / rel).read_bytes())
    return into, list(overlay)


def run_bench(root: Path, reps: int, scenarios) -> dict:
    """One ``bench.py --sections tree-cost`` of the tree at `root` (its own package first on
    the path); returns {(scenario, "single frames" or "batches of 8"): {...}} of the table's
    figures."""
    env = {**__import__("os").environ, "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, str(root / "scripts" / "bench.py"), "--sections",
                          "tree-cost", "--reps", str(reps), "--cost-scenarios", *scenarios],
                         check=True, capture_output=True,
                         text=True, env=env, cwd=tempfile.gettempdir()).stdout
    rows = {}
    for line in out.splitlines():
        m = ROW.match(line.strip())
        if m:
            rows[m.group(1), m.group(2)] = dict(zip(FIELDS, map(float, m.groups()[2:])))
    if len(rows) != 2 * len(scenarios):
        raise SystemExit(f"{root}: no tree-cost table in the bench's output:\n{out[-2000:]}")
    return rows


def median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="Baseline revision (git rev).")
    ap.add_argument("--rounds", type=int, default=3, help="Alternations (default 3).")
    ap.add_argument("--reps", type=int, default=4, help="--reps of each bench run (default 4).")
    ap.add_argument("--scenarios", nargs="+", default=["thesis-256"],
                    help="--cost-scenarios of each bench run (default thesis-256).")
    ap.add_argument("--overlay", nargs="*", default=list(OVERLAY),
                    help="Files of this checkout laid over the baseline (default: the bench; "
                         "run_nodes(clock=) too where the baseline has none).")
    ap.add_argument("--write", action="store_true", help="Write the section into --out.")
    ap.add_argument("--out", type=Path, default=common.RESULTS_MD)
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.reps < 1:
        ap.error("--rounds and --reps must be >= 1")
    head = common.git_commit()
    t0 = time.perf_counter()
    runs = {"base": [], "head": []}
    with tempfile.TemporaryDirectory(prefix="tree-cost-ab-") as tmp:
        base, args.overlay = export(args.base, Path(tmp), args.overlay)
        for r in range(args.rounds):
            for name, root in (("base", base), ("head", common.REPO)):
                runs[name].append(run_bench(root, args.reps, args.scenarios))
                b = runs[name][-1][args.scenarios[0], "batches of 8"]
                common.log(f"[round {r + 1}/{args.rounds}] {name}: work {b['work_ratio']:.2f}x, "
                           f"eq. 3.1 {b['eq31_ratio']:.2f}x (batches of 8)")
    rows = []
    for key in runs["head"][0]:
        for name, label in (("base", f"`{args.base}`"), ("head", f"`{head}`")):
            med = {f: median([run[key][f] for run in runs[name]]) for f in FIELDS}
            rows.append((*key, label, f"{med['central_ms']:.1f}", f"{med['work_ms']:.1f}",
                         f"{med['eq31_ms']:.1f}", f"{med['root_ms']:.1f}",
                         f"{med['work_ratio']:.2f}x", f"{med['eq31_ratio']:.2f}x",
                         f"{med['root_pct']:.0f} %"))
    body = "\n".join([
        "## Tree cost: baseline and this revision in one run (issue 15)", "",
        common.provenance(), "",
        f"`scripts/bench.py --sections tree-cost --reps {args.reps} --cost-scenarios "
        f"{' '.join(args.scenarios)}` (0.25 px, 8 frames, thread CPU time, centralized and "
        "tree interleaved frame by frame) run "
        f"{args.rounds} times for each revision, alternated. The baseline `{args.base}` is "
        "exported with `git archive` and runs with this revision's "
        f"{', '.join(f'`{o}`' for o in args.overlay)} (the bench, and `run_nodes(clock=)` it "
        "times node steps with where the baseline had none; the node steps are the "
        "baseline's). Each figure is the median over the rounds of what the bench printed; "
        "the ratios are each run's own (tree and centralized of the same minutes), so compare "
        "ratios, not milliseconds.", "",
        common.md_table(("scenario", "tree on", "revision", "centralized ms / frame", "tree work ms / frame",
                         "eq. 3.1 ms / frame", "root ms / frame", "work / centralized",
                         "eq. 3.1 / centralized", "root / eq. 3.1"), rows), "",
        f"_{time.perf_counter() - t0:.0f} s in all._"])
    print(body)
    if args.write:
        common.write_section(SECTION, body, args.out)
        common.log(f"wrote section {SECTION!r} of {args.out}")


if __name__ == "__main__":
    main()
