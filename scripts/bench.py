"""Speed benchmarks, into docs/results.md.

One module per section (``_bench_centralized``, ``_bench_modes`` with ``_bench_modes_report`` and
``_bench_modes_plots``, ``_bench_floor``, ``_bench_tree_cost``; what they share in
``_bench_base``); this file is the command line.

Every process runs single-threaded (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1, set before numpy is
imported and inherited by every child process).

Benchmarks come in named *sections*; each writes its own ``<!-- results:NAME -->`` section of
docs/results.md with ``--write``, its records to ``docs/bench/NAME.json`` and (``modes``) its
plots to ``docs/bench/*.png``:

- ``centralized`` (section ``centralized-speed``): the centralized reconstructor on thesis-128,
  thesis-256, thesis-512 and thesis-1024 at sigma = 0.25 px, pinned to one CPU
  (``os.sched_setaffinity``, where the platform has it). Per scenario: setup (visibility
  grid, camera-pair order, fundamental matrices) timed once; one warm-up call (compiles or loads
  the numba kernels, builds caches) timed and reported apart; then at least ``--reps``
  repetitions over the first ``--frames`` frames, more until ``--seconds`` of calls have passed
  (this VM's speed drifts by about a third over seconds), each call = undistortion +
  reconstruction of one frame; median, 10-90 % range and min per frame. Target (issue 3):
  thesis-256 in at most 30 ms per frame (median) on one core.
- ``modes`` (section ``bench-modes``): on every core this process may use (not pinned), four
  ways to reconstruct the same frames, in one run: the centralized reconstructor in one
  process; the centralized reconstructor frame-parallel on ``--workers`` processes (each with
  its own reconstructor, frames handed to whichever is free); the tree in one process; the
  distributed runtime (one OS process per tree node). Scenario groups: ``stream`` (thesis-256,
  ``--stream-frames`` frames), ``cameras`` (8 to 1024 cameras: wall rings of 8-64 around the
  thesis-256 people, then thesis §5.5's ceiling grids 128-1024), ``markers`` (thesis §5.7:
  141-1692 markers under 256 cameras), ``noise`` (§5.8: 0.125-2 px), ``plans`` (§5.1-5.2:
  affinity against a random plan). Each (scenario, mode) runs in a fresh process (so that its
  peak memory and CPU are its own), one after the other. Reported per frame: compute,
  communication, end-to-end latency, throughput, CPU, memory; per level of the distributed
  runtime the communication share of the latency; growth of time with cameras and markers.
- ``floor`` (section ``runtime-floor``): the distributed runtime on the thesis-256 plan (255 node
  processes) with ``EmptyProgram``, a program that computes nothing, at ``--floor-batches``
  frames per message (default 1 2 4 8 16 32), ``--floor-frames`` frames each (real centroids
  from the source, 8 generated frames renumbered): frames/s, latency and the CPU per frame of
  the node processes (over the stream, from /proc) and of the coordinator. What the runtime
  costs before any reconstruction (issue 5's per-node overhead x 255 nodes). Next to it, at the
  same batch sizes: a bare ZeroMQ relay of the same 255-process tree (``scripts/_relay.py``: the
  same sockets and bytes, nothing else: what any one-Python-process-per-node runtime costs
  here; then with 13 parts per message, the runtime's framing), and the reconstruction alone
  (``TreeReconstructor.run_nodes`` in this process, batches of 1 4 8 32 and the floor's batch
  sizes, 64 frames): together, what issue 5's target (60 frames/s under 100 ms on 2 cores)
  needs at each batch size.
- ``scale`` (section ``scale``, issue 17): a discrete-event model of the pipelined tree on P
  cores over H hosts (``scripts/_scale.py``), fed by this machine's measurements (node steps of
  thesis-256/512/1024 in this process, the runtime floor's per-message and per-byte costs, hops
  over ipc, tcp and a veth between network namespaces); validated against a real stream on this
  machine and over two namespaced workers (predicted / measured, +-25 %); then its predictions
  for 2-256 cores and the cores a rig needs at 100 and 200 Hz.
- ``tree-cost`` (section ``tree-cost``, issue 15): thesis-256 at 0.25 px, 8 frames; the
  centralized reconstructor, the tree on single frames and the tree on batches of 8 frames,
  interleaved repetition by repetition (``--reps``): tree work (the sum of all node steps) and
  eq. 3.1 (the sum over levels of the slowest node) against the centralized time, the root's
  share of eq. 3.1, per-level ms, and the root's ``_finish`` timed part by part. Prints the
  line ``tree work / centralized = X.XXx; eq. 3.1 / centralized = Y.YYx`` (batches of 8).
  ``--cost-scenarios`` adds other scenarios (thesis-512, thesis-1024: the issue's trend).
  ``scripts/tree_cost_ab.py`` runs it for a baseline revision and this one, alternated.

Usage::

    python scripts/bench.py                      # all sections, tables on stdout
    python scripts/bench.py --write              # ... and into docs/results.md, docs/bench/
    python scripts/bench.py --quick              # about a minute: thesis-128/256, m141, few frames
    python scripts/bench.py --sections modes --groups cameras markers --write
    python scripts/bench.py --sections modes --variants thesis-256 --stream-frames 400
    python scripts/bench.py --sections floor --floor-batches 1 8 --floor-frames 200
    python scripts/bench.py --sections tree-cost --reps 3
    python scripts/bench.py --profile            # cProfile top 25 by tottime on thesis-256
    python scripts/bench.py --scenarios thesis-256 thesis-512 --reps 10 --frames 2

The plots need matplotlib (``pip install -e ".[bench]"``); ``--no-plots`` skips them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common  # noqa: E402

# first, before numpy is imported: the thread limits (every section module imports numpy)
from _bench_base import (  # noqa: E402
    BATCH_FRAMES,
    BUSY_RETRY_CORES,
    CENTRALIZED_SCENARIOS,
    GROUPS,
    JOB_TIMEOUT_S,
    MODES,
    PROFILE_TOP,
    QUICK_STREAM_FRAMES,
    STREAM_FRAMES,
    TARGET_SCENARIO,
    WORKERS,
)
import numpy as np  # noqa: E402

from _bench_centralized import bench_centralized, profile_centralized  # noqa: E402
from _bench_floor import (  # noqa: E402, F401 (NODE_OUTPUT_PARTS... for tests/test_bench.py)
    FLOOR_BATCHES,
    FLOOR_FRAMES,
    NODE_OUTPUT_PARTS,
    QUICK_FLOOR_BATCHES,
    QUICK_FLOOR_FRAMES,
    _batched,
    bench_floor,
    relay_payloads,
    time_floor,
    time_tree_compute,
)
from _bench_modes import (  # noqa: E402, F401 (Variant... for tests/test_bench.py)
    Variant,
    _batch_and_frames,
    _jobs,
    _ring,
    bench_modes,
    run_job,
    select_variants,
)
from _bench_modes_plots import plot_modes, require_matplotlib  # noqa: E402, F401
from _bench_modes_report import _mode_name, _slope  # noqa: E402, F401
from _bench_tree_cost import (  # noqa: E402, F401
    COST_SCENARIO,
    _node_costs,
    bench_tree_cost,
    cost_line,
)

from _scale import bench_scale  # noqa: E402

BENCHMARKS = {"centralized": (bench_centralized, "centralized-speed", profile_centralized, True),
              "modes": (bench_modes, "bench-modes", None, False),
              "floor": (bench_floor, "runtime-floor", None, False),
              "tree-cost": (bench_tree_cost, "tree-cost", None, False),
              "scale": (bench_scale, "scale", None, False)}
"""Section name -> (benchmark, results.md section, profiler or None, pinned to one CPU)."""


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------


class _Pinned:
    """Pin this process to one CPU for a section (`common.pin_to_one_cpu`), then give back
    every CPU it had (the modes section's child processes inherit the affinity)."""

    def __init__(self, args, active):
        self.args, self.active = args, active
        self.saved = None

    def __enter__(self):
        if self.active:
            if hasattr(os, "sched_getaffinity"):
                self.saved = os.sched_getaffinity(0)
            self.args.pinned_cpu = common.pin_to_one_cpu(self.args.cpu)
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            os.sched_setaffinity(0, self.saved)
        return False


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked and completed (defaults that depend on --quick, the pinned
    CPU placeholder, ``bench_dir`` = bench/ beside --out when --write, else None)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--replot", action="store_true",
                    help="Only redraw the modes section's plots (docs/bench/*.png) from the "
                         "records it wrote (docs/bench/bench-modes.json).")
    ap.add_argument("--sections", nargs="+", choices=sorted(BENCHMARKS), default=None,
                    help="Benchmark sections to run (default all).")
    ap.add_argument("--quick", action="store_true",
                    help="About a minute: centralized on thesis-256 only; modes on thesis-128, "
                         f"thesis-256 ({QUICK_STREAM_FRAMES} frames) and thesis-256-m141.")
    ap.add_argument("--write", action="store_true",
                    help="Also write each section into --out, its records into BENCH_DIR/"
                         "SECTION.json and the plots into BENCH_DIR (BENCH_DIR = bench/ beside "
                         "--out: docs/bench).")
    ap.add_argument("--out", type=Path, default=common.RESULTS_MD,
                    help="Markdown file for --write (default docs/results.md).")
    g = ap.add_argument_group("centralized section")
    g.add_argument("--scenarios", nargs="+", default=None,
                   help="Scenarios of the centralized section (default "
                        f"{' '.join(CENTRALIZED_SCENARIOS)}; --quick: {TARGET_SCENARIO}).")
    g.add_argument("--frames", type=int, default=None,
                   help="First frames timed per scenario (default 3; --quick 1).")
    g.add_argument("--reps", type=int, default=None,
                   help="Repetitions over those frames (default 5; --quick 3).")
    g.add_argument("--seconds", type=float, default=None,
                   help="Keep repeating until this many seconds of calls per scenario "
                        "(default 20; --quick 2).")
    g.add_argument("--cpu", type=int, default=None,
                   help="CPU to pin to (default the lowest this process may use).")
    g.add_argument("--profile", action="store_true",
                   help=f"Instead of timing: print the cProfile top {PROFILE_TOP} by tottime "
                        f"({TARGET_SCENARIO}, or the first --scenarios).")
    g = ap.add_argument_group("modes section")
    g.add_argument("--groups", nargs="+", choices=GROUPS, default=None,
                   help="Scenario groups (default all; --quick: stream cameras markers).")
    g.add_argument("--variants", nargs="+", default=None,
                   help="Only these scenarios of the chosen groups (names as in the table, "
                        "e.g. thesis-256 ring-8 thesis-256@1px thesis-256/random-1).")
    g.add_argument("--modes", nargs="+", choices=MODES, default=None,
                   help=f"Modes to measure (default all: {' '.join(MODES)}).")
    g.add_argument("--stream-frames", type=int, default=None,
                   help=f"Frames of thesis-256 (default {STREAM_FRAMES}; --quick "
                        f"{QUICK_STREAM_FRAMES}).")
    g.add_argument("--frame-scale", type=float, default=1.0,
                   help="Multiply every other scenario's frame count (default 1).")
    g.add_argument("--workers", type=int, default=WORKERS,
                   help=f"Processes of the frame-parallel centralized mode (default {WORKERS}).")
    g.add_argument("--batch-frames", type=int, default=BATCH_FRAMES,
                   help="Most frames per message of the distributed runtime (default "
                        f"{BATCH_FRAMES}; at most half a scenario's frames).")
    g.add_argument("--batches-in-flight", type=int, default=1,
                   help="credit_window of the distributed runtime, in batches (default 1).")
    g.add_argument("--job-timeout", type=float, default=JOB_TIMEOUT_S,
                   help=f"Seconds one (scenario, mode) may take (default {JOB_TIMEOUT_S:g}).")
    g.add_argument("--busy-retry", type=float, default=BUSY_RETRY_CORES,
                   help="Measure a (scenario, mode) again when other programs used more than "
                        f"this many cores meanwhile (default {BUSY_RETRY_CORES:g}; "
                        "negative: never).")
    g = ap.add_argument_group("floor section")
    g.add_argument("--floor-batches", nargs="+", type=int, default=None,
                   help="Batch sizes of the floor section (default "
                        f"{' '.join(map(str, FLOOR_BATCHES))}; --quick "
                        f"{' '.join(map(str, QUICK_FLOOR_BATCHES))}).")
    g.add_argument("--floor-frames", type=int, default=None,
                   help=f"Frames streamed per batch size (default {FLOOR_FRAMES}; --quick "
                        f"{QUICK_FLOOR_FRAMES}).")
    g = ap.add_argument_group("tree-cost section")
    g.add_argument("--cost-scenarios", nargs="+", default=None,
                   help=f"Scenarios of the tree-cost section (default {COST_SCENARIO}; the "
                        "line for a script is printed for it).")
    g = ap.add_argument_group("modes section (plots)")
    g.add_argument("--no-plots", action="store_true",
                   help="Do not draw the PNG plots (no matplotlib needed).")
    args = ap.parse_args(argv)
    args.frames = args.frames if args.frames is not None else (1 if args.quick else 3)
    args.reps_given = args.reps is not None
    args.reps = args.reps if args.reps is not None else (3 if args.quick else 5)
    args.seconds = args.seconds if args.seconds is not None else (2.0 if args.quick else 20.0)
    if args.frames < 1 or args.reps < 1:
        ap.error("--frames and --reps must be >= 1")
    if not args.seconds >= 0:
        ap.error("--seconds must be >= 0")
    if args.workers < 1 or args.batch_frames < 1 or args.batches_in_flight < 1:
        ap.error("--workers, --batch-frames and --batches-in-flight must be >= 1")
    if args.stream_frames is not None and args.stream_frames < 2:
        ap.error("--stream-frames must be >= 2")
    if not args.frame_scale > 0:
        ap.error("--frame-scale must be > 0")
    if args.quick and args.groups is None:
        args.groups = ["stream", "cameras", "markers"]
    if args.busy_retry is not None and args.busy_retry < 0:
        args.busy_retry = None
    args.pinned_cpu = None
    args.sections = args.sections or sorted(BENCHMARKS)
    args.bench_dir = args.out.resolve().parent / "bench" if args.write else None
    return args


def replot(bench_dir=common.BENCH_DIR) -> list:
    """The modes section's plots, redrawn from its records (docs/bench/bench-modes.json)."""
    data = json.loads((bench_dir / "bench-modes.json").read_text())
    variants = [Variant(**{**v, "groups": tuple(v["groups"])}) for v in data["variants"]]
    return plot_modes(data["records"], variants, data["summary"], bench_dir, data["workers"],
                      commit=data.get("commit"))


def main(argv=None):
    args = parse_args(argv)
    if args.replot:
        for path in replot():
            common.log(f"wrote {path}")
        return
    sections = args.sections
    if args.write and not args.no_plots and "modes" in sections and not args.profile:
        require_matplotlib()  # before a long run, not after it

    if args.profile:
        for name in sections:
            _, _, profiler, pinned = BENCHMARKS[name]
            if profiler is not None:
                with _Pinned(args, pinned):
                    profiler(args)
        return

    for name in sections:
        bench, section, _, pinned = BENCHMARKS[name]
        with _Pinned(args, pinned):
            body, payload = bench(args)
        print(body)
        print()
        if args.write:
            out = common.write_section(section, body, args.out)
            common.log(f"wrote section {section!r} of {out}")
            path = args.bench_dir / f"{section}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            data = payload if isinstance(payload, dict) else {"records": payload}
            path.write_text(json.dumps({"command": common.command_line(),
                                        "commit": common.git_commit(), **data},
                                       indent=1, default=_json_default) + "\n")
            common.log(f"wrote {path}")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


if __name__ == "__main__":
    main()
