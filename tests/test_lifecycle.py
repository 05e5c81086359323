"""The node lifecycle (phases, transitions, restart policy), without processes."""

from types import SimpleNamespace

import pytest

from distmocap.runtime.lifecycle import (
    Exit,
    InvalidTransition,
    Lifecycle,
    Phase,
    Ready,
    RestartPolicy,
)
from distmocap.runtime.liveness import NodeLiveness
from distmocap.runtime.metrics import NodeFailure


def lifecycle(n=3, max_restarts=1):
    places = [SimpleNamespace(id=i, level=1, host="local") for i in range(n)]
    return Lifecycle(places, lambda: NodeLiveness(1.0, 1.0, 0.0), max_restarts)


def started(n=3, max_restarts=1):
    """Every node spawned, forked, READY and STARTed (pid 100 + id)."""
    lc = lifecycle(n, max_restarts)
    for s in lc:
        lc.spawn(s, 0.0)
        assert lc.forked(s, 100 + s.id)
        assert lc.ready(s, 100 + s.id) is Ready.READY
        lc.started(s, 1.0)
    lc.all_started = True
    return lc


def failure(state):
    return NodeFailure(state.id, state.pid, 1, "killed by signal SIGKILL")


def test_phases_of_a_normal_run():
    lc = lifecycle()
    s = lc[0]
    assert s.phase is Phase.NEW
    lc.spawn(s, 2.0)
    assert s.phase is Phase.SPAWNING and s.t_spawn == 2.0 and s.pid is None
    assert lc.ready(s, 55) is Ready.READY and s.pid == 55 and s.phase is Phase.READY
    assert lc.ready(s, 55) is Ready.UNEXPECTED  # a second READY changes nothing
    lc.started(s, 3.0)
    assert s.phase is Phase.RUNNING
    lc2 = started()
    assert [st.id for st in lc2.stop()] == [0, 1, 2]
    assert lc2.exited(lc2[0], 100, 0) is Exit.STOPPED and lc2[0].phase is Phase.EXITED
    assert [st.id for st in lc2.awaiting_exit()] == [1, 2]
    assert lc2.ready(lc2[1], 101) is Ready.STOP_AGAIN  # STOP went out before it connected


def test_illegal_transitions_are_refused():
    lc = lifecycle()
    s = lc[0]
    with pytest.raises(InvalidTransition, match="node 0: new -> running"):
        lc.started(s, 0.0)
    lc.spawn(s, 0.0)
    with pytest.raises(InvalidTransition, match="spawning -> spawning"):
        lc.spawn(s, 0.0)
    s.to(Phase.EXITED)
    with pytest.raises(InvalidTransition):
        s.to(Phase.RUNNING)


def test_exit_verdicts():
    lc = started()
    a, b, c = lc[0], lc[1], lc[2]
    assert lc.exited(a, 100, -9) is Exit.FAILED and a.returncode == -9
    assert lc.exited(b, 999, 1) is Exit.EARLIER and b.phase is Phase.RUNNING  # an old process
    assert lc.kill(c, 5.0) and c.phase is Phase.DYING and c.t_dying == 5.0
    c.failure = failure(c)
    assert lc.exited(c, 102, -9) is Exit.KILLED and c.failure.returncode == -9
    assert lc.exited(c, 102, -9) is Exit.EARLIER  # handled once
    assert not lc.kill(c, 6.0)  # exited: nothing to kill
    fresh = lifecycle(1)
    fresh.spawn(fresh[0], 0.0)
    assert fresh.exited(fresh[0], None, 1) is Exit.NOT_STARTED


def test_a_failure_restarts_while_the_policy_allows():
    lc = started(max_restarts=1)
    a, b = lc[0], lc[1]
    lc.exited(a, 100, -9)
    assert lc.failed(a, failure(a)) and a.failure.restarted
    assert lc.restart_due(a, run_ending=False) and a.attempt == 1 and a.failure is None
    lc.spawn(a, 10.0)
    assert lc.resume() == ([], True)  # a restart is on its way: no new frames meanwhile
    lc.ready(a, 200)
    back, waiting = lc.resume()
    assert back == [a] and not waiting
    lc.started(a, 11.0)
    lc.exited(b, 101, -9)
    assert not lc.failed(b, failure(b))  # no restart left: the run ends
    assert not lc.restart_due(b, run_ending=True)
    lc.restarts.reset()
    assert lc.restarts.used == 0


def test_no_restart_once_the_run_ends_or_closes():
    lc = started(max_restarts=5)
    a, b = lc[0], lc[1]
    lc.exited(a, 100, -9)
    lc.failed(a, failure(a))
    assert not lc.restart_due(a, run_ending=True) and a.attempt == 0
    lc.closing = True
    lc.exited(b, 101, -9)  # closing: whatever its phase, an exit only ends the node
    assert b.phase is Phase.EXITED


def test_overdue_restarts_and_exit_notices():
    lc = started()
    a, b = lc[0], lc[1]
    lc.exited(a, 100, -9)
    lc.failed(a, failure(a))
    lc.restart_due(a, False)
    lc.spawn(a, 10.0)
    lc.kill(b, 10.0)
    assert lc.overdue(12.0, ready_timeout_s=5.0) == ([], [])
    never, no_exit = lc.overdue(16.0, ready_timeout_s=5.0)
    assert never == [a] and no_exit == [b]
    lc.gone(b)
    assert b.phase is Phase.EXITED
    fresh = lifecycle(1)  # at start-up the ready timeout is the start's (not judged here)
    fresh.spawn(fresh[0], 0.0)
    assert fresh.overdue(100.0, 5.0) == ([], [])


def test_restart_policy():
    p = RestartPolicy(2)
    assert p.take() and p.take() and not p.take()
    assert p.describe() == " (restarts used: 2 of 2)"
    assert RestartPolicy(0).describe() == ""
