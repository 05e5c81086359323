"""The coordinator's supervisor and control channel without processes: host notices in, kills,
restarts, lost frames and failure reports out."""

from collections import defaultdict
from types import SimpleNamespace

import pytest
from test_lifecycle import started

from distmocap.errors import NodeFailed
from distmocap.runtime import wire
from distmocap.runtime.config import RuntimeConfig
from distmocap.runtime.control import ControlChannel
from distmocap.runtime.lifecycle import Phase
from distmocap.runtime.supervisor import Supervisor, node_list
from distmocap.runtime.wire.workers import Bye, Exited, Spawned


class Host:
    """A host that reports what the test says and records what it is asked."""

    name = "local"
    clock_offset_ns = 0

    def __init__(self):
        self.queue, self.spawned, self.killed = [], [], []
        self.up = True
        self.bye = {"bye": 9, "cpu_user_s": 1.0}

    def notices(self):
        out, self.queue = self.queue, []
        return out

    def spawn(self, spec):
        self.spawned.append(spec)

    def kill_node(self, pid):
        self.killed.append(pid)

    def alive(self):
        return self.up

    def death_text(self):
        return "the fork server (pid 9) was killed by SIGKILL: its nodes are gone"

    def node_verdict(self, live, pid, now):
        return None


class Control:
    """What the supervisor sends to the nodes, decoded."""

    limits = wire.DEFAULT_LIMITS

    def __init__(self):
        self.sent = []

    def broadcast(self, states, parts, but=None):
        for s in states:
            if s.id != but:
                self.sent.append((s.id, wire.decode(parts)))

    def send_control(self, node_id, kind, **fields):
        self.sent.append((node_id, wire.decode(wire.encode_control(kind, -1, **fields))))

    def drain_for(self, timeout_s):
        pass


def supervisor(max_restarts=1, inflight=(5, 6)):
    nodes = started(3, max_restarts)
    host, control, lost = Host(), Control(), []
    ledger = SimpleNamespace(inflight=set(inflight), stalled=lambda now, t: ([], 0.0))
    metrics = SimpleNamespace(failures=[], forkserver={}, nodes=defaultdict(
        lambda: SimpleNamespace(exit_codes=[], pids=[], ready_ns=[])))
    net = SimpleNamespace(node_spec=lambda place, attempt, offset: (place.id, attempt))
    sup = Supervisor(RuntimeConfig(), nodes, ledger, metrics, {"local": host}, control, net,
                     lambda frames, reason: lost.append((list(frames), reason)))
    return sup, host, control, lost


def test_a_node_that_dies_loses_its_frames_and_is_restarted():
    sup, host, control, lost = supervisor()
    host.queue = [Exited(1, 101, -9)]
    sup.drain_notices(closing=False)
    (frames, reason), = lost
    assert frames == [5, 6] and reason == "node 1 (pid 101, level 1) was killed by SIGKILL"
    # the other live nodes forget the frames; the dead one is spawned again, attempt 1
    assert sorted(n for n, m in control.sent if m.kind == "lost") == [0, 2]
    assert all(m.frames == (5, 6) and m.fields["lost_node"] == 1 for _, m in control.sent)
    assert host.spawned == [(1, 1)] and sup.nodes[1].phase is Phase.SPAWNING
    assert sup.fatal is None and sup.metrics.failures[0].lost_frames == 2
    # back: its READY, then it is told what was lost before it came back and STARTed
    host.queue = [Spawned(1, 201, 1)]
    sup.drain_notices(closing=False)
    sup.on_ready(sup.nodes[1], SimpleNamespace(fields={"pid": 201}))
    assert sup.resume_restarted() is False
    assert [(n, m.kind) for n, m in control.sent[-2:]] == [(1, "lost"), (1, "start")]
    assert control.sent[-2][1].frames == (6,)


def test_the_failure_without_a_restart_left_ends_the_run_and_later_ones_are_counted():
    sup, host, control, lost = supervisor(max_restarts=0)
    host.queue = [Exited(2, 102, 1), Exited(0, 100, -9)]
    sup.drain_notices(closing=False)
    assert isinstance(sup.fatal, NodeFailed)
    assert str(sup.fatal).startswith("node 2 (pid 102, level 1) exited with status 1; "
                                     "2 frames in flight lost")
    assert sup.later_failures == 1 and len(sup.metrics.failures) == 2
    assert host.spawned == []


def test_a_lost_host_names_its_nodes_and_ends_the_run():
    sup, host, control, lost = supervisor()
    host.up = False
    sup.check_liveness(0.0)
    assert str(sup.fatal) == ("the fork server (pid 9) was killed by SIGKILL: its nodes are "
                              "gone (nodes 0, 1, 2); 2 frames in flight lost")
    assert lost == [([5, 6], host.death_text())]
    assert [f.reason for f in sup.metrics.failures] == [
        f"is gone with its host: {host.death_text()}"] * 3


def test_a_refused_spawn_fails_the_start_naming_why_and_bye_is_recorded():
    sup, host, control, lost = supervisor()
    state = sup.nodes[0]
    sup.nodes.all_started = False
    state.phase, state.pid = Phase.SPAWNING, None
    host.queue = [Exited(0, 0, 1, "spec.place must be a map"), Bye(9, cpu_user_s=1.0)]
    sup.drain_notices(closing=False)
    assert str(sup.fatal) == "node 0 (level 1) could not be started: spec.place must be a map"
    assert sup.metrics.forkserver == host.bye


def test_node_lists_stay_short():
    assert node_list([3]) == "3"
    assert node_list(range(10)) == "0, 1, 2, 3, 4, 5, 6, 7 and 2 more"


def test_the_control_channel_refuses_a_node_that_speaks_for_another():
    import zmq

    from distmocap.runtime.node import identity_of

    ctx = zmq.Context()
    router, dealer = ctx.socket(zmq.ROUTER), ctx.socket(zmq.DEALER)
    try:
        router.bind("inproc://ctrl")
        dealer.setsockopt(zmq.ROUTING_ID, identity_of(1))
        dealer.connect("inproc://ctrl")
        nodes = started(3)
        bad, got = [], []
        metrics = SimpleNamespace(bad_messages=0)
        channel = ControlChannel(router, nodes, metrics, wire.DEFAULT_LIMITS,
                                 {"stats": lambda s, m: got.append((s.id, m.kind))},
                                 lambda s, reason: bad.append((s.id, str(reason))))
        dealer.send_multipart(wire.encode_control("stats", 2, stats={"x": 1}))
        dealer.send_multipart(wire.encode_control("stats", 1, stats={"x": 1}))
        dealer.send_multipart(wire.encode_control("credit", 1, credits=1))
        for _ in range(3):
            assert router.poll(2000)
            channel.drain(budget=1)
        assert got == [(1, "stats")]
        assert bad[0] == (1, "message from node 1 (stats) rejected: node 1 claims to be node 2")
        assert bad[1] == (1, "unexpected control message 'credit'")
    finally:
        dealer.close(0)
        router.close(0)
        ctx.term()


@pytest.mark.parametrize("closing", [False, True])
def test_a_node_stopped_at_the_end_is_not_a_failure(closing):
    sup, host, control, lost = supervisor()
    sup.nodes.stop()
    host.queue = [Exited(n, 100 + n, 0) for n in range(3)]
    sup.drain_notices(closing=closing)
    assert sup.fatal is None and not lost and not sup.metrics.failures
    assert all(s.phase is Phase.EXITED for s in sup.nodes)
