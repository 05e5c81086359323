"""The run clock: every timestamp of a run on one clock, across hosts.

Every timestamp on the wire (``t_send_ns``, the nodes' timing records) is on the *run clock*:
the coordinator's ``time.monotonic_ns()``. A process on another host reads its own monotonic
clock and subtracts the offset its coordinator measured for that host (`set_clock_offset`), so
that send -> receive differences across hosts stay meaningful. On the coordinator's host the
offset is 0.
"""

from __future__ import annotations

import os
import time

__all__ = ["clock_ns", "host_clock_ns", "set_clock_offset", "set_host_clock_skew"]

_clock_offset_ns = 0
_HOST_SKEW_NS = int(os.environ.get("DISTMOCAP_CLOCK_SKEW_NS", "0") or 0)
"""Added to this host's monotonic clock: simulates a host whose clock differs from the
coordinator's (``distmocap worker --clock-skew-ms``), to test the offset estimate."""


def set_host_clock_skew(skew_ns: int) -> None:
    """Simulate a host whose clock is off by `skew_ns` (this process and the processes it
    starts: the variable ``DISTMOCAP_CLOCK_SKEW_NS`` is inherited)."""
    global _HOST_SKEW_NS
    _HOST_SKEW_NS = int(skew_ns)
    os.environ["DISTMOCAP_CLOCK_SKEW_NS"] = str(_HOST_SKEW_NS)


def host_clock_ns() -> int:
    """This host's monotonic clock, nanoseconds (what the coordinator's offset estimate reads)."""
    return time.monotonic_ns() + _HOST_SKEW_NS


def clock_ns() -> int:
    """The run clock (the coordinator's monotonic clock), nanoseconds."""
    return time.monotonic_ns() + _HOST_SKEW_NS - _clock_offset_ns


def set_clock_offset(offset_ns: int) -> None:
    """This process's host clock minus the coordinator's (measured by the coordinator)."""
    global _clock_offset_ns
    _clock_offset_ns = int(offset_ns)

