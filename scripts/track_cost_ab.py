"""The tracker's time per frame, this revision against a base revision, interleaved (A/B).

Both trackers (``distmocap/track/tracker.py`` and ``kalman.py`` of ``--base``, read from git,
and this working tree's) track the same reconstructed frames (a reconstruction CSV, e.g. the
``plain.csv`` that ``scripts/track_results.py --cache DIR`` keeps) at their defaults, in
turn, ``--rounds`` times; each round times each tracker over all the frames as thread CPU time
(what ``scripts/track_results.py`` reports), one thread. The shared VM's load drifts, so only
the ratio within a round means much; the median over rounds of each is printed.

Usage::

    python scripts/track_cost_ab.py --base 96c6dc6 --recon /tmp/trk/thesis-256-1-100/plain.csv
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

common.force_single_thread()


def base_tracker_class(base: str, folder: Path):
    """The `Tracker` class of revision `base`, imported from a copy of its track package."""
    pkg = folder / "_base_track"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in ("tracker.py", "kalman.py"):
        text = subprocess.run(["git", "show", f"{base}:distmocap/track/{name}"],
                              cwd=common.REPO, check=True, capture_output=True,
                              text=True).stdout
        (pkg / name).write_text(text.replace("from ..assignment", "from distmocap.assignment"))
    sys.path.insert(0, str(folder))
    return importlib.import_module("_base_track.tracker").Tracker


def run(make, frames, rate_hz: float) -> float:
    """Thread CPU seconds of one tracker over all `frames` (push each, then flush)."""
    tracker = make(rate_hz)
    t0 = time.thread_time()
    for f in frames:
        tracker.push(f.frame, f.X)
    tracker.flush()
    return time.thread_time() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="git revision to compare with")
    ap.add_argument("--recon", type=Path, required=True, help="reconstruction CSV to track")
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    import numpy as np

    from distmocap.io.recon import iter_recon
    from distmocap.track import TrackingParams

    frames = list(iter_recon(args.recon))
    with tempfile.TemporaryDirectory(prefix="dmc-track-ab-") as tmp:
        Base = base_tracker_class(args.base, Path(tmp))
        makers = {"base": lambda rate: Base(rate),
                  "this": lambda rate: TrackingParams().tracker(rate)}
        for make in makers.values():  # warm up (imports, caches)
            run(make, frames[:10], args.rate_hz)
        times = {k: [] for k in makers}
        for r in range(args.rounds):
            for k in (("base", "this") if r % 2 == 0 else ("this", "base")):
                times[k].append(run(makers[k], frames, args.rate_hz))
    n = len(frames)
    ratio = [t / b for t, b in zip(times["this"], times["base"])]
    for k, v in times.items():
        common.log(f"{k}: ms per frame by round " + " ".join(f"{1000 * x / n:.2f}" for x in v)
                   + f"; median {1000 * float(np.median(v)) / n:.2f}")
    common.log(f"this / base by round: " + " ".join(f"{x:.2f}" for x in ratio)
               + f"; median {float(np.median(ratio)):.2f} ({n} frames, {args.recon})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
