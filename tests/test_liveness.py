"""The liveness judge (distmocap.runtime.liveness): pure, driven with made-up events and
samples; and the OS view it reads, on real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from distmocap.runtime.liveness import NodeLiveness, ProcSample, read_proc_sample

HB, STEP = 1.0, 60.0
RUNNING = ProcSample("R", 1_000)
ASLEEP = ProcSample("S", 1_000)
STOPPED = ProcSample("T", 1_000)


def judge() -> NodeLiveness:
    live = NodeLiveness(HB, STEP, now=0.0)
    live.heard(0.0, seq=1)
    return live


def test_a_node_heard_in_time_is_alive():
    live = judge()
    for t in range(1, 50):
        live.heard(t * 0.5, seq=t)
        assert not live.overdue(t * 0.5 + 0.9)
        assert live.verdict(t * 0.5 + 0.9) is None


def test_a_stopped_node_is_hung_as_soon_as_it_is_overdue():
    live = judge()
    assert live.verdict(0.9, STOPPED) is None  # not overdue yet
    why = live.verdict(1.1, STOPPED)
    assert why is not None and why.startswith("is hung: stopped (state T), no heartbeat for 1.1")


def test_a_starved_node_that_runs_is_not_hung_until_the_step_timeout():
    live = judge()
    cpu = 1_000
    for t in (1.5, 3.0, 10.0, 30.0, 59.0):
        assert live.verdict(t, ProcSample("R", cpu)) is None, t
    why = live.verdict(61.0, ProcSample("R", cpu))
    assert why is not None and "runs but sent no heartbeat for 61.0 s" in why


def test_a_node_that_gains_cpu_time_while_asleep_at_each_look_is_not_hung():
    live = judge()
    for i, t in enumerate((1.5, 2.5, 3.5, 4.5)):
        assert live.verdict(t, ProcSample("S", 1_000 + 10 * i)) is None


def test_a_mute_node_that_neither_runs_nor_gains_cpu_is_hung_after_the_baseline():
    live = judge()
    assert live.verdict(1.5, ASLEEP) is None  # the first look is the baseline
    assert live.verdict(2.0, ASLEEP) is None
    why = live.verdict(2.6, ASLEEP)
    assert why is not None and why.startswith("is hung: no heartbeat and no CPU time for 1.1")


def test_a_heartbeat_after_a_silence_starts_the_next_silence_afresh():
    live = judge()
    assert live.verdict(1.5, ASLEEP) is None
    live.heard(2.0, seq=2)
    # overdue again at 3.1: a new baseline, not the old one
    assert live.verdict(3.2, ASLEEP) is None
    assert live.verdict(4.0, ASLEEP) is None
    assert live.verdict(4.3, ASLEEP) is not None


def test_a_process_that_ended_is_left_to_its_exit_notice():
    live = judge()
    assert live.verdict(5.0, ProcSample("Z", 0)) is None


def test_heard_but_its_loop_still_is_stuck():
    live = judge()
    for t in range(1, 62):
        live.heard(float(t), seq=1)  # heartbeats, but the loop counter does not move
    why = live.verdict(61.5)
    assert why is not None and why.startswith("is stuck: its loop has not moved for 61.5 s")
    live.heard(62.0, loop=True)
    assert live.verdict(62.5) is None


def test_without_an_os_view_the_timeout_stretches_with_the_load():
    live = judge()
    assert live.verdict(1.5, None, load=1.0) is not None
    live = judge()
    assert live.verdict(1.5, None, load=3.0) is None
    assert live.verdict(3.1, None, load=3.0) is not None


def test_reset_forgets_what_came_before():
    live = judge()
    live.reset(100.0)
    assert live.verdict(100.5, ASLEEP) is None
    assert live.verdict(101.5, RUNNING) is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_read_proc_sample_sees_running_sleeping_and_stopped_processes():
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.5)
        a = read_proc_sample(busy.pid)
        time.sleep(0.2)
        b = read_proc_sample(busy.pid)
        assert b.cpu_ns > a.cpu_ns > 0
        s = read_proc_sample(idle.pid)
        assert s.state == "S" and not s.runnable and not s.stopped
        os.kill(idle.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 5.0
        while not read_proc_sample(idle.pid).stopped and time.monotonic() < deadline:
            time.sleep(0.02)
        assert read_proc_sample(idle.pid).stopped
    finally:
        for p in (busy, idle):
            p.kill()
            p.wait(5)
    assert read_proc_sample(busy.pid) is None  # reaped: no view
