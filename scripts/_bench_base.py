"""scripts/bench.py: what its sections share (constants, number formatting, the thread note).

Imported before numpy (it imports none): `SINGLE_THREAD` says whether the thread limits came in
time."""

from __future__ import annotations

import math

import _common as common

SINGLE_THREAD = common.force_single_thread()  # before numpy is imported

SIGMA_PX = 0.25
CENTRALIZED_SCENARIOS = ("thesis-128", "thesis-256", "thesis-512", "thesis-1024")
TARGET_SCENARIO, TARGET_MS = "thesis-256", 30.0
PROFILE_TOP = 25

MODES = ("centralized", "parallel", "tree", "distributed")
MODE_LABELS = {"centralized": "centralized, 1 process", "parallel": "centralized, frame-parallel",
               "tree": "tree, in-process", "distributed": "distributed runtime"}
MODE_SHORT = {"centralized": "centr.", "parallel": "centr. x{w}", "tree": "tree",
              "distributed": "distr."}
GROUPS = ("stream", "cameras", "markers", "noise", "plans")
WORKERS = 2
BATCH_FRAMES = 8
STREAM_FRAMES, QUICK_STREAM_FRAMES = 200, 16
BUSY_RETRY_CORES, BUSY_PAUSE_S, MAX_BUSY_RETRIES = 0.25, 10.0, 12
"""A measurement during which other programs used more than this many cores is measured once
more after a pause (at most 12 per run); the less disturbed of the two is kept."""
JOB_TIMEOUT_S = 1200.0
"""A (scenario, mode) that has not answered in this long is killed and reported failed."""

RING = {"height": 4.0, "radius": 15.0, "d_max": 40.0}
"""Wall rings of 8-64 cameras around the thesis-256 people (the thesis's 5.5 grids start at 128:
fewer ceiling cameras 2 m or more apart, seeing 6.4 m, leave most markers with < 3 views)."""

RUNTIME_TIMEOUTS = {"coordinator_timeout_s": 60.0, "ready_timeout_s": 180.0,
                    "heartbeat_timeout_s": 10.0, "stall_timeout_s": 180.0,
                    "stop_timeout_s": 20.0}
"""Watchdog limits of the benchmark's runs: with the defaults, 1023 node processes starting on
2 cores hear nothing from the coordinator for 10 s and leave (NodeFailed, exit status 2)."""

THESIS_CAMERAS = {128: 0.075, 256: 0.075, 512: 0.055, 1024: 0.09}
"""Thesis §5.5 Tables 5.4-5.7: eq. 3.1 total time (s) per camera count (128: d_max 8 m)."""
THESIS_MARKERS = {141: 0.014, 212: 0.018, 282: 0.023, 424: 0.033, 846: 0.075, 1692: 0.251}
"""Thesis §5.7 Tables 5.12-5.16 and 5.5: eq. 3.1 total time (s) per marker count, 256 cameras."""
THESIS_RATIO_256 = 1.40
"""Thesis §5.9: the centralized code 40 % slower than the (simulated, eq. 3.1) tree, 256 cameras."""


def _num(x, digits=1):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _ratio(x):
    return "-" if x is None else f"{x:.2f}x"


def _pct(x):
    return "-" if x is None else f"{100 * x:.0f} %"


def _exp(x):
    return "-" if x is None else f"{x + 0.0:.2f}".replace("-0.00", "0.00")


def _thread_note(cpu):
    pin = f"pinned to CPU {cpu}" if cpu is not None else "not pinned (no sched_setaffinity)"
    env = "" if SINGLE_THREAD else " (warning: numpy was imported before the thread setup)"
    return f"one thread (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1){env}, {pin}"
