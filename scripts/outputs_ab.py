"""Reconstruction outputs of a baseline revision and of this checkout, compared byte for byte.

A change meant to keep every output as it was (a restructuring) is checked by reconstructing the
same captures with both revisions in every mode and comparing the files with ``cmp``. This
script exports a baseline revision (``git archive``) into a temporary directory, makes the
captures once with this checkout (``distmocap generate`` and ``distmocap plan``): thesis-256
at 0.25 px and at 2 px (``--frames`` frames) and c3d-demo (4 x ``--frames`` frames, real C3D
trajectories); then runs ``distmocap reconstruct --mode M`` of each revision (its own package
first on ``PYTHONPATH``) for M = centralized, tree, distributed, into CSV (and C3D for
c3d-demo), and compares every points file (and each frame log without its timing columns).
Exit status 1 when any file differs.

Usage::

    python scripts/outputs_ab.py --base 96c6dc6
    python scripts/outputs_ab.py --base 96c6dc6 --frames 3 --keep /tmp/outputs-ab
    python scripts/outputs_ab.py --base 96c6dc6 --write    # docs/results.md
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

MODES = ("centralized", "tree", "distributed")
CLI = "import sys; from distmocap.cli import main; sys.argv[0] = 'distmocap'; main()"


def distmocap(root: Path, *args) -> None:
    """``distmocap ARGS`` with the package at `root`."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", CLI, *map(str, args)], env=env,
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"outputs_ab: distmocap {' '.join(map(str, args))} ({root}):\n"
                         f"{out.stderr[-2000:]}")


def captures(into: Path, frames: int) -> dict:
    """{name: folder} of the captures, made with this checkout."""
    configs = common.REPO / "configs"
    made = {"thesis-256": (configs / "thesis-256.toml", frames, None),
            "thesis-256-2px": (configs / "thesis-256.toml", frames, 2.0),
            "c3d-demo": (configs / "c3d-demo.toml", 4 * frames, None)}
    out = {}
    for name, (cfg, n, noise) in made.items():
        folder = into / name
        args = ["generate", "--quiet", "--config", cfg, "--frames", n, "--out", folder]
        if noise is not None:
            args += ["--noise-px", noise]
        distmocap(common.REPO, *args)
        distmocap(common.REPO, "plan", "--calibration", folder / "calibration.toml",
                  "--out", folder / "plan.json")
        out[name] = folder
    return out


def reconstruct_all(root: Path, caps: dict, into: Path) -> None:
    into.mkdir(parents=True, exist_ok=True)
    for name, folder in caps.items():
        for mode in MODES:
            plan = [] if mode == "centralized" else ["--plan", folder / "plan.json"]
            for ext in (("csv", "c3d") if name.startswith("c3d") else ("csv",)):
                distmocap(root, "reconstruct", "--quiet", "--calibration",
                          folder / "calibration.toml", "--centroids", folder / "centroids.csv",
                          *plan, "--mode", mode, "--out", into / f"{name}-{mode}.{ext}")
            common.log(f"{root.name}: {name} {mode}")


def frame_log(path: Path) -> list:
    """The frame log's rows without its timing columns."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if not k.endswith(("_ms", "_s"))} for r in rows]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="baseline revision (git)")
    ap.add_argument("--frames", type=int, default=6, help="frames of thesis-256 (c3d-demo: 4x)")
    ap.add_argument("--keep", type=Path, help="keep the captures and outputs here")
    ap.add_argument("--write", action="store_true", help="write section outputs-ab of "
                    "docs/results.md")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="outputs-ab-") as tmp:
        tmp = Path(tmp)
        base = common.export_revision(args.base, tmp / "base")
        caps = captures(tmp / "captures", args.frames)
        reconstruct_all(base, caps, tmp / "out-base")
        reconstruct_all(common.REPO, caps, tmp / "out-this")
        rows, differ = [], 0
        for a in sorted((tmp / "out-base").iterdir()):
            b = tmp / "out-this" / a.name
            if a.name.endswith(".frames.csv"):
                same = b.exists() and frame_log(a) == frame_log(b)
            else:
                same = b.exists() and filecmp.cmp(a, b, shallow=False)
            differ += not same
            rows.append([a.name, str(a.stat().st_size), "same" if same else "DIFFERENT"])
        if args.keep:
            shutil.copytree(tmp, args.keep, dirs_exist_ok=True,
                            ignore=shutil.ignore_patterns("base"))
    body = "\n".join([
        "## Outputs: baseline and this revision, byte for byte (issue 16)", "",
        common.provenance(), "",
        f"`distmocap reconstruct --mode centralized|tree|distributed` of `{args.base}` "
        f"(exported with `git archive`) and of this revision on the same captures (thesis-256, "
        f"{args.frames} frames at 0.25 and 2 px; c3d-demo, {4 * args.frames} frames), each "
        f"points file compared byte for byte, each frame log without its timing columns.", "",
        common.md_table(["file", "bytes", f"`{args.base}` against this"], rows), "",
        "Every file identical." if not differ else f"**{differ} files differ.**"])
    print(body)
    if args.write:
        common.write_section("outputs-ab", body)
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
