"""The process runtime: topology, joining, streaming, back-pressure, failures and shutdown.

Every test runs on loopback/ipc with at most a fork server and 3 nodes (+ one subprocess), under
pytest-timeout, and a fixture checks after every test that no child process is left.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import zmq
from conftest import free_port_base, ring_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from distmocap.errors import ConfigError, NodeFailed
from distmocap.plan.affinity import build_tree
from distmocap.plan.tree import Plan
from distmocap.reconstruct.frame import Centroids, Hypotheses
from distmocap.runtime import wire
from distmocap.runtime.coordinator import Coordinator
from distmocap.runtime.node import (
    ConcatProgram,
    Joiner,
    NodeProcess,
    NodeSpec,
    ProgramRef,
    identity_of,
)
from distmocap.runtime.node.joiner import _Input
from distmocap.runtime.topology import SINK, SOURCE, NodePlace, RuntimeConfig, Topology

pytestmark = pytest.mark.timeout(60)

TESTS = Path(__file__).resolve().parent
CONCAT = "concat"
FAULT = "fault"
PER_CAMERA = 3


# ------------------------------------------------------------------------------------------------
# helpers

@pytest.fixture(autouse=True)
def no_process_left():
    """Fail a test that leaves a child process behind (and clean up after it)."""
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    yield
    deadline = time.monotonic() + 5.0
    left = []
    while time.monotonic() < deadline:
        left = [p for p in me.children(recursive=True) if p.pid not in before and _running(p)]
        if not left:
            break
        time.sleep(0.05)
    for p in left:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    assert not left, f"processes left behind: {[p.pid for p in left]}"


def _running(p) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _gone(pid) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def seq_plan(n: int) -> Plan:
    """A plan pairing groups in order (cameras 0+1, 2+3, ...; an odd group goes up)."""
    def pair(cost, shared):
        g = len(cost)
        k = g // 2
        return np.arange(2 * k).reshape(k, 2), (g - 1 if g % 2 else -1)

    nodes, _ = build_tree(n, pair, np.zeros((n, n)))
    return Plan(tuple(f"cam_{i:03d}" for i in range(n)), nodes, "random", 0)


def frames_of(n_cameras, n_frames, seed=5, start=0):
    """(frame, Centroids) with PER_CAMERA centroids per camera, gids 0..K-1."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(start, start + n_frames):
        cam = np.repeat(np.arange(n_cameras, dtype=np.int32), PER_CAMERA)
        uv = rng.uniform(0.0, 2000.0, (len(cam), 2))
        out.append((f, Centroids(np.full(len(cam), f), cam, uv, np.arange(len(cam)))))
    return out


def config(tmp_path, **kw):
    kw.setdefault("preload_kernels", False)
    kw.setdefault("ipc_dir", str(tmp_path))
    kw.setdefault("max_restarts", 0)  # a failure ends the run (the tests of failures)
    if "latency_budget_ms" not in kw:  # these tests name frames per message: a fixed batch
        kw.setdefault("batch_frames", 1)
    return RuntimeConfig(**kw)


def check_concat(outcome, source: Centroids, plan: Plan):
    """The root output of ConcatProgram for one frame: every centroid once, one tag per node."""
    assert outcome.ok, outcome.reason
    c = outcome.centroids
    order = np.argsort(c.gid)
    np.testing.assert_array_equal(c.gid[order], source.gid)
    np.testing.assert_array_equal(c.cam[order], source.cam)
    np.testing.assert_array_equal(c.uv[order], source.uv)
    h = outcome.hypotheses
    tags = h.X[np.argsort(h.X[:, 0])]
    np.testing.assert_array_equal(tags[:, 0], [n.id for n in plan.nodes])
    np.testing.assert_array_equal(tags[:, 1], [PER_CAMERA * len(n.cameras) for n in plan.nodes])
    np.testing.assert_array_equal(tags[:, 2], outcome.frame)


# ------------------------------------------------------------------------------------------------
# topology and config

def test_topology_places_the_plan(tmp_path):
    plan = seq_plan(3)  # node 0: cameras 0+1; node 1: node 0 + camera 2 (mixed children)
    top = Topology.from_plan(plan, config(tmp_path))
    try:
        assert [n.parent for n in top.nodes] == [1, SINK]
        assert top.nodes[1].senders == (SOURCE, 0)
        assert top.nodes[0].senders == (SOURCE,)
        assert top.nodes[1].camera_children == (2,) and top.nodes[1].node_children == (0,)
        assert [leaf.id for leaf in top.leaves] == [0, 1]
        assert top.camera_node == (0, 0, 1)
        assert all(n.endpoint.startswith("ipc://" + str(tmp_path)) for n in top.nodes)
        assert len({n.endpoint for n in top.nodes} | {top.sink_endpoint,
                                                       top.control_endpoint}) == 4
        assert os.path.isdir(top.run_dir)
    finally:
        top.remove()
    assert not os.path.exists(top.run_dir)
    tcp = Topology.from_plan(plan, RuntimeConfig(transport="tcp", port_base=41000,
                                                 coordinator_port=0, bind="sender"))
    assert [n.endpoint for n in tcp.nodes] == ["tcp://127.0.0.1:41000", "tcp://127.0.0.1:41001"]
    assert tcp.sink_endpoint is None and tcp.control_endpoint == "tcp://127.0.0.1:*"
    assert [n.source_endpoint for n in tcp.nodes] == ["tcp://127.0.0.1:*"] * 2


def test_topology_errors_name_the_key(tmp_path):
    plan = seq_plan(4)
    deep = tmp_path / ("x" * 120)
    deep.mkdir()
    with pytest.raises(ConfigError, match="runtime.ipc_dir"):
        Topology.from_plan(plan, config(tmp_path, ipc_dir=str(deep)))
    with pytest.raises(ConfigError, match="not one of the workers"):
        Topology.from_plan(plan, config(tmp_path), hosts={1: "worker-1"})
    with pytest.raises(ConfigError, match="port_base"):
        Topology.from_plan(plan, RuntimeConfig(transport="tcp", port_base=65534))
    for bad, match in (({"transport": "tcp"}, "port_base must be set"),
                       ({"batch_frames": 8, "credit_window": 4}, "batch_frames"),
                       ({"heartbeat_timeout_s": 0.1}, "heartbeat_timeout_s"),
                       ({"batch_frames": 2, "latency_budget_ms": 50}, "not both"),
                       ({"latency_budget_ms": 0}, "latency_budget_ms"),
                       ({"hwmm": 3}, "hwmm")):
        with pytest.raises(ValueError, match=match):
            RuntimeConfig(**bad)


def test_program_ref_builds_by_name_from_the_registry_only(tmp_path):
    prog = ProgramRef(CONCAT, {"work_s": 0.0}).build()
    assert isinstance(prog, ConcatProgram)
    assert ProgramRef.coerce((FAULT, {"node": 1})).params == {"node": 1}
    # distmocap's own import paths are exact aliases of the names; nothing else is looked up
    assert ProgramRef("distmocap.runtime.node:ConcatProgram").name == "concat"
    assert ProgramRef.from_dict(ProgramRef("empty").to_dict()) == ProgramRef("empty")
    for bad in ("no_colon", "collections:OrderedDict",
                "distmocap.runtime.forkserver:subprocess.run", "distmocap.runtime.node:ProgramRef",
                "Concat", " concat"):
        with pytest.raises(ValueError, match="unknown program .*a program is one of concat, "
                                             "empty, fault, reconstruct"):
            ProgramRef(bad)
    for params, match in (({"nope": 1}, "takes no parameter 'nope'"),
                          ({"work_s": float("nan")}, "finite"),
                          ({"work_s": [[[[[[[1]]]]]]]}, "nest deeper"),
                          ({"work_s": list(range(300))}, "more than 256 values"),
                          ({"work_s": "x" * 2000}, "2000 characters"),
                          ({"work_s": b"bytes"}, "not a JSON value")):
        with pytest.raises(ValueError, match=match):
            ProgramRef(CONCAT, params)
    with pytest.raises(ValueError, match="program .concat.: could not convert"):  # one line
        ProgramRef(CONCAT, {"work_s": "slow"}).build()
    with pytest.raises(ValueError, match="cannot wrap another fault"):
        ProgramRef(FAULT, {"inner": "fault"}).build()
    with pytest.raises(ValueError, match="unknown program"):
        ProgramRef(FAULT, {"inner": "os:system"}).build()


# ------------------------------------------------------------------------------------------------
# joining

def _item(frames, lost=None):
    return _Input(tuple(frames), payload=("data", frames), lost=lost)


@settings(max_examples=60, deadline=None)
@given(st.permutations(list(range(8)) * 2), st.lists(st.integers(0, 15), max_size=6))
def test_joiner_any_order_each_batch_once(arrivals, dups):
    # 8 batches from 2 senders in any interleaving, plus duplicates of some arrivals
    senders = (0, 1)
    seen = {0: set(), 1: set()}
    sequence = []
    for key in arrivals:
        sender = 0 if key not in seen[0] else 1
        seen[sender].add(key)
        sequence.append((sender, key))
    for i in dups:
        sequence.insert(min(i + 1, len(sequence)), sequence[min(i, len(sequence) - 1)])
    j = Joiner(senders, capacity=16)
    ready = []
    for sender, key in sequence:
        for ev in j.add(sender, key, _item([key])):
            assert ev.kind == "ready"
            assert set(ev.inputs) == {0, 1}
            ready.append(ev.key)
    assert sorted(ready) == list(range(8))
    assert j.duplicates == len(sequence) - 16
    assert len(j) == 0 and j.max_pending <= 8


def test_joiner_gaps_lost_and_purge():
    j = Joiner((SOURCE, 4), capacity=2)
    assert j.add(SOURCE, 10, _item([10, 11])) == []
    assert j.add(SOURCE, 12, _item([12, 13])) == []
    evs = j.add(SOURCE, 14, _item([14, 15]))  # 3 waiting > capacity 2: the oldest is a gap
    assert [(e.kind, e.key) for e in evs] == [("gap", 10)]
    assert "node 4" in evs[0].reason and evs[0].frames == (10, 11)
    assert j.add(4, 10, _item([10, 11])) == []  # too late: stale/duplicate, dropped
    assert j.duplicates == 1
    evs = j.add(4, 12, _item([12, 13], lost="node 4: boom"))
    assert [(e.kind, e.key, e.reason) for e in evs] == [("lost", 12, "node 4: boom")]
    assert j.add(SOURCE, 16, _item([16])) == []
    assert j.purge(15) == [14]
    assert j.add(4, 14, _item([14, 15])) == [] and j.stale == 1
    evs = j.add(4, 16, _item([16]))
    assert [e.kind for e in evs] == ["ready"]
    mism = Joiner((0, 1), 4)
    mism.add(0, 3, _item([3]))
    evs = mism.add(1, 3, _item([3, 4]))
    assert evs[0].kind == "lost" and "different frames" in evs[0].reason
    assert [e.key for e in Joiner((0, 1), 4).drain()] == []


def test_node_loop_joins_out_of_order_and_counts_bad_messages(tmp_path):
    """Drive one node (in a thread) as its coordinator and its two children would."""
    ctx = zmq.Context()
    ctx.linger = 0
    ctrl = ctx.socket(zmq.ROUTER)
    ctrl_ep = f"ipc://{tmp_path}/ctrl"
    ctrl.bind(ctrl_ep)
    sink = ctx.socket(zmq.PULL)
    sink_ep = f"ipc://{tmp_path}/sink"
    sink.bind(sink_ep)
    place = NodePlace(2, 2, (("node", 0), ("node", 1)), (0, 1, 2, 3), SINK,
                      f"ipc://{tmp_path}/2", None)
    cfg = RuntimeConfig(reorder_frames=3, preload_kernels=False, linger_ms=0)
    spec = NodeSpec(place, cfg, ctrl_ep, (sink_ep,), 4)
    node = NodeProcess(spec, ConcatProgram())
    codes = []
    thread = threading.Thread(target=lambda: codes.append(node.run()), daemon=True)
    thread.start()
    limits = wire.DEFAULT_LIMITS
    try:
        while True:  # READY on the control socket (heartbeats come on their own socket)
            ident, *parts = ctrl.recv_multipart()
            kind = wire.decode(parts).kind
            if ident == identity_of(2) and kind == "ready":
                break
            assert ident == identity_of(2, heartbeat=True) and kind == "heartbeat"
        ctrl.send_multipart([ident, *wire.encode_control("start", SOURCE)])
        child = ctx.socket(zmq.PUSH)
        child.connect(place.endpoint)

        def output(sender, f):
            cams = np.array([2 * sender, 2 * sender + 1] * 2, np.int32)
            cent = Centroids(np.full(4, f), cams, np.full((4, 2), float(f)),
                             np.arange(4) + 4 * sender)
            hyp = Hypotheses(np.array([f]), [[float(sender), 4.0, float(f)]], [0.0],
                             [0, 0], np.zeros(0, np.int64), np.zeros(0, np.int32),
                             np.zeros((0, 2)))
            return wire.encode_node_output(cent, hyp, [f], sender)

        sends = [(0, 3), (1, 1), (0, 1), (0, 1), (1, 3), (0, 2), (1, 2), (1, 2), (1, 0), (0, 0)]
        for sender, f in sends:
            child.send_multipart(output(sender, f))
        child.send_multipart([b"DMC/1", b"\xc1garbage"])  # a bad message: counted, not fatal
        child.send_multipart(output(7, 9))  # not a child of node 2: bad too
        for f in (10, 11, 12, 13):  # only child 0 sends: the buffer (3) overflows -> a gap
            child.send_multipart(output(0, f))
        got = {}
        lost = {}
        sink.setsockopt(zmq.RCVTIMEO, 5000)
        while len(got) < 4 or not lost:
            msg = wire.decode(sink.recv_multipart(), limits)
            if msg.kind == "lost":
                lost[msg.frames] = msg.fields["reason"]
            else:
                got[msg.frames] = (wire.message_centroids(msg), wire.message_hypotheses(msg))
        assert sorted(got) == [(0,), (1,), (2,), (3,)]
        for (f,), (cent, hyp) in got.items():
            assert sorted(cent.gid.tolist()) == list(range(8))
            assert sorted(hyp.X[:, 0].tolist()) == [0.0, 1.0, 2.0]
            assert np.all(hyp.X[:, 2] == f) and np.all(cent.frame == f)
        assert list(lost) == [(10,)] and "no input from node 1" in lost[(10,)]
        ctrl.send_multipart([ident, *wire.encode_control("stop", SOURCE)])
        thread.join(10)
        assert codes == [0]
        stats = {}
        while ctrl.poll(1000):
            _, *parts = ctrl.recv_multipart()
            msg = wire.decode(parts, limits)
            if msg.kind == "stats":
                stats.update(msg.fields["stats"])
        assert stats["final"] == 1
        assert stats["duplicates"] == 2 and stats["gaps"] == 1 and stats["bad_messages"] == 2
        assert stats["bad_from.7"] == 1 and stats["frames"] == 4
        assert stats["max_pending"] <= 3
    finally:
        if thread.is_alive():
            ctrl.send_multipart([identity_of(2), *wire.encode_control("stop", SOURCE)])
            thread.join(5)
        ctx.destroy(linger=0)


# ------------------------------------------------------------------------------------------------
# streaming

@pytest.mark.parametrize("n_cameras, batch, bind", [(4, 1, "receiver"), (4, 4, "receiver"),
                                                    (3, 2, "sender"), (1, 1, "receiver"),
                                                    (4, None, "receiver")])  # None: adaptive
def test_tree_over_ipc_every_frame_in_order(tmp_path, n_cameras, batch, bind):
    t0 = time.monotonic()
    rig = ring_rig(n_cameras)
    plan = seq_plan(n_cameras)
    frames = frames_of(n_cameras, 30)
    batching = {"batch_frames": batch} if batch else {"latency_budget_ms": 100.0}
    cfg = config(tmp_path, bind=bind, credit_window=8, **batching)
    with Coordinator(rig, plan, CONCAT, cfg) as coord:
        pids = dict(coord.pids)
        out = list(coord.run(frames))
        # a stream the consumer leaves early, then another on the same tree
        for o in coord.run(frames_of(n_cameras, 20, seed=8, start=50)):
            if o.frame == 52:
                break
        more = list(coord.run(frames_of(n_cameras, 5, seed=9, start=100)))
    assert time.monotonic() - t0 < 10.0
    assert [o.frame for o in out] == list(range(30))
    for o, (_, src) in zip(out, frames):
        check_concat(o, src, plan)
    assert [o.frame for o in more] == list(range(100, 105)) and all(o.ok for o in more)
    m = coord.metrics
    # 30 + 5 frames, the 3 seen of the stream left early, and what it had taken: in flight
    # (lost: abandoned, at most the window) or back before the consumer left (ok)
    assert m.n_ok >= 38 and m.n_lost <= 8 and m.max_in_flight <= 8
    reasons = m.to_dict()["frames"]["lost_reasons"]
    assert all(int(f) > 52 and r.startswith("abandoned") for f, r in reasons.items())
    assert coord.exit_codes == {n: 0 for n in pids}
    chose = m.to_dict()["batching"]
    assert chose["adaptive"] == (batch is None) and chose["batches"] >= 1
    assert chose["batch_frames"]["max"] <= (batch or 8) and chose["budget_met"] in (
        (True, False) if batch is None else (None,))
    assert "batching: adaptive, budget 100 ms" in m.summary_table() or batch is not None
    assert all(_gone(p) for p in pids.values())
    for node in plan.nodes:
        nm = m.nodes[node.id]
        assert int(nm.table["n_frames"].sum()) >= 38
        assert nm.stats["final"] == 1 and nm.stats["bad_messages"] == 0
        assert (nm.table["compute_ns"] > 0).all() and (nm.table["in0_transport_ns"] > 0).all()
        assert nm.cpu_s > 0
    d = json.loads(json.dumps(m.to_dict()))
    assert d["frames"]["ok"] == m.n_ok and len(d["levels"]) == plan.n_levels
    assert d["levels"][-1]["bytes_per_frame"] > d["levels"][0]["bytes_per_frame"] / 2
    assert d["eq31_compute_ms"] > 0 and d["throughput_fps"] > 0
    table = m.summary_table()
    assert table.splitlines()[0].split()[:2] == ["level", "nodes"]
    assert f"{m.n_ok} ok, {m.n_lost} lost" in table
    head = table.splitlines()[0]
    assert head.count("CPU") == 0 and len(set(head.split("  ")) - {""}) == 9
    detailed = m.summary_table(detailed=True).splitlines()
    assert detailed[0].count("CPU ms/frame") == 2
    assert len(detailed[1].split()) == len(table.splitlines()[1].split()) + 2


def test_empty_program_outputs_nothing_and_every_node_sees_its_input(tmp_path):
    """The floor program: no points, no centroids at the root, every frame ok; each node took
    in every centroid of its camera children (its stats count them)."""
    n_cameras = 6
    rig, plan = ring_rig(n_cameras), seq_plan(n_cameras)
    frames = frames_of(n_cameras, 12)
    with Coordinator(rig, plan, "empty",
                     config(tmp_path, batch_frames=4, credit_window=8)) as coord:
        out = list(coord.run(frames))
    assert [o.frame for o in out] == list(range(12))
    assert all(o.ok and len(o.hypotheses) == 0 and len(o.centroids) == 0 for o in out)
    m = coord.metrics
    taken = {n.id: m.nodes[n.id].stats["program.centroids_in"] for n in plan.nodes}
    assert all(taken[n.id] == 12 * PER_CAMERA * sum(k == "camera" for k, _ in n.children)
               for n in plan.nodes)


def test_source_items_are_checked(tmp_path):
    rig = ring_rig(1)
    plan = seq_plan(1)
    (_, c0), (_, c1) = frames_of(1, 2)
    with Coordinator(rig, plan, CONCAT, config(tmp_path)) as coord:
        # a bare Centroids gives its frame number; an empty one takes the next number
        out = list(coord.run([c0, Centroids.empty(), (5, c1.take([]))]))
        assert [(o.frame, o.ok) for o in out] == [(0, True), (1, True), (5, True)]
        with pytest.raises(ValueError, match="increasing order: frame 3 after 5"):
            list(coord.run([(3, c0.take([]))]))
        with pytest.raises(ValueError, match="marked with other frame numbers"):
            list(coord.run([(9, c1)]))
        with pytest.raises(TypeError, match="Centroids or a"):
            list(coord.run([object()]))
        assert [o.frame for o in coord.run([(20, c1.take([]))])] == [20]
    with pytest.raises(RuntimeError, match="start the coordinator first"):
        list(coord.run([c0]))


def test_backpressure_bounds_frames_in_flight_without_loss(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    slow = {"node": 2, "slow_s": 0.02}  # the root takes 20 ms per frame, the source is instant
    cfg = config(tmp_path, credit_window=4, hwm=2, batch_frames=1)  # a fixed window
    with Coordinator(rig, plan, (FAULT, slow), cfg) as coord:
        out = list(coord.run(frames_of(4, 40)))
    assert [o.frame for o in out] == list(range(40)) and all(o.ok for o in out)
    m = coord.metrics
    assert m.max_in_flight == 4
    assert all(m.nodes[n].stats["max_pending"] <= 4 for n in (0, 1, 2))
    # with 4 frames in flight ahead of a 20 ms stage, no frame waits much more than 4 x 20 ms
    lat = m.frames["latency_s"]
    assert np.nanmax(lat) < 0.5
    assert np.median(m.nodes[2].per_frame("compute_ns")) > 15e6
    assert np.median(m.nodes[0].per_frame("compute_ns")) < 10e6
    # the slow root sleeps: 20 ms of wall time per frame, next to no CPU
    assert np.median(m.nodes[2].per_frame("compute_cpu_ns")) < 5e6
    cpu = m.cpu_s()
    assert 0 < cpu["nodes_step"] < cpu["nodes"] and 0 < cpu["nodes_wire"] < cpu["nodes"]
    row = m.level_summary()[-1]
    assert row["compute_cpu_ms"] < row["compute_ms"] / 3


def test_latency_policy_drops_frames_and_reports_them(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)

    def live(frames):  # a camera system: one frame every 2 ms, whatever the tree does
        for item in frames:
            time.sleep(0.002)
            yield item

    cfg = config(tmp_path, credit_window=2, policy="latency")
    with Coordinator(rig, plan, (FAULT, {"node": 2, "slow_s": 0.03}), cfg) as coord:
        out = list(coord.run(live(frames_of(4, 60))))
    assert [o.frame for o in out] == list(range(60))
    lost = [o for o in out if not o.ok]
    assert 10 < len(lost) < 60
    assert all("dropped" in o.reason and "credit window" in o.reason for o in lost)
    assert coord.metrics.max_in_flight <= 2
    assert max(o.latency_s for o in out if o.ok) < 0.3


def test_distributed_equals_the_in_process_tree(tmp_path):
    from conftest import observe

    from distmocap.reconstruct.frame import centroids_from_frame
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.reconstruct.tree import TreeReconstructor

    rng = np.random.default_rng(11)
    rig = ring_rig(5, radius=3.5)
    plan = seq_plan(5)  # a camera carried up: mixed children
    params = {"camera_error_px": 0.05}
    frames = []
    for f in range(6):
        X = rng.uniform([-0.6, -0.6, 0.5], [0.6, 0.6, 1.5], (12, 3))
        cam, uv, _, _ = observe(rig, X, sigma_px=0.1, rng=rng)
        frames.append((f, centroids_from_frame(f, cam, uv, rig)))
    tree = TreeReconstructor(rig, plan, ReconstructionParams(**params))
    program = ("reconstruct", {"params": params})
    for batch in (1, 3, None):  # None: adaptive batching
        batching = {"batch_frames": batch} if batch else {"latency_budget_ms": 100.0}
        with Coordinator(rig, plan, program, config(tmp_path, preload_kernels=True,
                                                    **batching)) as coord:
            out = list(coord.run(frames))
        for o, (f, cent) in zip(out, frames):
            assert o.ok, o.reason
            outputs, _ = tree.run_nodes(cent)
            want = outputs[plan.root.id]
            assert len(want.hyp) >= 10
            got = o.hypotheses
            key = np.lexsort(got.X.T)
            ref = np.lexsort(want.hyp.X.T)
            np.testing.assert_allclose(got.X[key], want.hyp.X[ref], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(got.n_rays[key], want.hyp.n_rays[ref])
            np.testing.assert_array_equal(np.sort(got.ray_gid), np.sort(want.hyp.ray_gid))
            np.testing.assert_array_equal(np.sort(o.centroids.gid), np.sort(want.cent.gid))
            if batch == 1:  # one frame per message: the very same arrays, in the same order
                np.testing.assert_array_equal(got.X, want.hyp.X)
                np.testing.assert_array_equal(got.ray_gid, want.hyp.ray_gid)
        programs = coord.metrics.nodes[plan.root.id].stats
        assert programs["program.n3d_big"] >= 6 * 10


# ------------------------------------------------------------------------------------------------
# failures

def test_killed_node_is_named_its_frames_lost_and_it_restarts(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    cfg = config(tmp_path, max_restarts=1, credit_window=6)
    frames = frames_of(4, 80)

    def paced():
        for item in frames:
            time.sleep(0.002)
            yield item

    killed = {}
    out = []
    with Coordinator(rig, plan, CONCAT, cfg) as coord:
        old = coord.pids[0]
        for o in coord.run(paced()):
            out.append(o)
            if o.frame == 20:
                killed["t"] = time.monotonic_ns()
                os.kill(old, signal.SIGKILL)
        new = coord.pids[0]
    assert new != old and _gone(old) and _gone(new)
    assert [o.frame for o in out] == list(range(80))  # every frame accounted for, in order
    (failure,) = coord.metrics.failures
    assert failure.node == 0 and failure.pid == old and failure.returncode == -signal.SIGKILL
    assert "killed by SIGKILL" in failure.reason and failure.restarted
    assert (failure.t_ns - killed["t"]) / 1e9 < 1.0
    lost = [o for o in out if not o.ok]
    assert 1 <= len(lost) <= 6 and all(o.frame > 20 for o in lost)
    assert all("node 0" in o.reason and "SIGKILL" in o.reason for o in lost)
    assert len(lost) == failure.lost_frames
    for o in out:
        if o.ok:
            check_concat(o, frames[o.frame][1], plan)
    assert out[-1].ok and sum(o.ok for o in out if o.frame > lost[-1].frame) > 20
    assert coord.metrics.nodes[0].exit_codes[0] == -signal.SIGKILL


def test_killed_node_without_restart_ends_the_run_with_node_failed(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    cfg = config(tmp_path, credit_window=4)
    out = []
    t0 = time.monotonic()
    with pytest.raises(NodeFailed, match=r"node 1 \(pid \d+, level 1\) was killed by SIGKILL"):
        with Coordinator(rig, plan, (FAULT, {"node": 1, "at_frame": 10,
                                             "action": "sigkill"}), cfg) as coord:
            for o in coord.run(frames_of(4, 50)):
                out.append(o)
    assert time.monotonic() - t0 < 10.0
    assert [o.frame for o in out] == list(range(len(out)))
    # frames before the fault came back, the ones in flight (at most the window) are lost
    ok = [o.frame for o in out if o.ok]
    assert ok == list(range(len(ok))) and 10 - 4 <= len(ok) <= 10
    lost = [o for o in out if not o.ok]
    assert 1 <= len(lost) <= 4 and 10 in [o.frame for o in lost]
    assert all("node 1" in o.reason and "SIGKILL" in o.reason for o in lost)


def test_node_that_raises_sends_its_last_words(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    fault = {"node": 2, "at_frame": 7, "action": "raise"}
    cfg = config(tmp_path, on_step_error="lose_frames")
    with Coordinator(rig, plan, (FAULT, fault), cfg) as coord:
        out = list(coord.run(frames_of(4, 15)))
    assert [o.frame for o in out if not o.ok] == [7]
    assert "RuntimeError: injected fault at frame 7" in out[7].reason
    (err,) = coord.metrics.errors
    assert err["node"] == 2 and err["exc_type"] == "RuntimeError" and err["frames"] == [7]
    assert "injected fault" in err["traceback"]
    assert coord.exit_codes[2] == 0  # it went on

    with pytest.raises(NodeFailed, match="exited with status 1.*RuntimeError: injected fault"):
        with Coordinator(rig, plan, (FAULT, fault), config(tmp_path)) as coord:
            out = list(coord.run(frames_of(4, 15)))


@pytest.mark.parametrize("action, at_frame, reason", [
    ("nan", 5, "non-finite hypothesis X"),  # caught where it was made: the node's last words
    ("misframe", 5, "overtaken by frame 6"),  # rejected by the parent: later frames overtake it
    ("misframe", 9, "no result for"),  # the last frame rejected: the stall timeout ends it
])
def test_a_frame_lost_inside_the_tree_is_reported_not_waited_for(tmp_path, action, at_frame,
                                                                  reason):
    rig = ring_rig(4)
    plan = seq_plan(4)
    fault = {"node": 0, "at_frame": at_frame, "action": action}
    cfg = config(tmp_path, on_step_error="lose_frames", stall_timeout_s=1.5, credit_window=4)
    t0 = time.monotonic()
    with Coordinator(rig, plan, (FAULT, fault), cfg) as coord:
        out = list(coord.run(frames_of(4, 10)))
    assert time.monotonic() - t0 < 8.0
    assert [o.frame for o in out] == list(range(10))
    assert [o.frame for o in out if not o.ok] == [at_frame]
    assert reason in out[at_frame].reason
    if action == "misframe":
        assert coord.metrics.nodes[2].stats["bad_from.0"] == 1


def test_hung_node_is_detected_and_killed(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    fault = {"node": 0, "at_frame": 5, "action": "sigstop"}
    cfg = config(tmp_path, heartbeat_interval_s=0.1, heartbeat_timeout_s=0.6)
    t0 = time.monotonic()
    pid = None
    try:
        with pytest.raises(NodeFailed, match=r"node 0 .* is hung: stopped \(state T\), no heartbeat for"):
            with Coordinator(rig, plan, (FAULT, fault), cfg) as coord:
                pid = coord.pids[0]
                list(coord.run(frames_of(4, 30)))
    finally:
        if pid and not _gone(pid):  # never leave a stopped process behind
            os.kill(pid, signal.SIGCONT)
            os.kill(pid, signal.SIGKILL)
    assert time.monotonic() - t0 < 8.0
    assert coord.metrics.failures[0].returncode == -signal.SIGKILL
    assert _gone(pid)


def test_slow_joiner_nothing_processed_before_every_node_is_ready(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    t0 = time.monotonic()
    with Coordinator(rig, plan, (FAULT, {"node": 1, "setup_delay_s": 1.0}),
                     config(tmp_path)) as coord:
        assert time.monotonic() - t0 >= 1.0
        out = list(coord.run(frames_of(4, 10)))
    assert all(o.ok for o in out)
    m = coord.metrics
    last_ready = max(m.nodes[n].ready_ns[0] for n in (0, 1, 2))
    first_step = min(int(m.nodes[n].table["t_start_ns"].min()) for n in (0, 1, 2))
    assert first_step > last_ready
    assert m.nodes[1].ready_ns[0] - min(m.nodes[n].ready_ns[0] for n in (0, 2)) > 0.8e9


def test_ports_in_use_give_an_error_naming_the_endpoint(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    try:
        cfg = RuntimeConfig(transport="tcp", coordinator_port=port, port_base=port + 10,
                            preload_kernels=False)
        with pytest.raises(ConfigError, match=f"runtime.coordinator_port: cannot bind "
                                              f"tcp://127.0.0.1:{port} .*sink"):
            Coordinator(rig, plan, CONCAT, cfg).start()
        cfg = RuntimeConfig(transport="tcp", port_base=port - 1, preload_kernels=False)
        with pytest.raises(NodeFailed, match=f"node 1 .* cannot bind tcp://127.0.0.1:{port}"):
            with Coordinator(rig, plan, CONCAT, cfg):
                pass
    finally:
        taken.close()


def test_tree_over_tcp(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    base = free_port_base(3)
    cfg = RuntimeConfig(transport="tcp", port_base=base, preload_kernels=False, bind="sender")
    frames = frames_of(4, 10)
    with Coordinator(rig, plan, CONCAT, cfg) as coord:
        out = list(coord.run(frames))
    for o, (_, src) in zip(out, frames):
        check_concat(o, src, plan)


def test_version_mismatch_is_refused_before_any_data(tmp_path):
    rig = ring_rig(4)
    plan = seq_plan(4)
    coord = Coordinator(rig, plan, (FAULT, {"node": 1, "protocol": "DMC/2"}), config(tmp_path))
    with pytest.raises(NodeFailed, match=r"node 1 .*refused before any data flowed: speaks "
                                         r"DMC/2, expected DMC/1"):
        with coord:
            pytest.fail("the run must not start")
    for n in (0, 2):
        assert coord.metrics.nodes[n].stats.get("started", 0) == 0
        assert coord.metrics.nodes[n].stats.get("batches", 0) == 0


def test_setup_error_names_the_node(tmp_path):
    rig = ring_rig(4)
    with pytest.raises(NodeFailed, match="node 2 .*failed before it was ready: RuntimeError: "
                                         "no calibration"):
        with Coordinator(rig, seq_plan(4), (FAULT, {"node": 2, "setup_error": "no calibration"}),
                         config(tmp_path)):
            pass


# ------------------------------------------------------------------------------------------------
# shutdown: a killed coordinator and Ctrl-C

SCRIPT = """
import json, sys, time
sys.path.insert(0, {tests!r})
import numpy as np
from test_runtime import seq_plan, frames_of, config, CONCAT
from conftest import ring_rig
from distmocap import interrupt
from distmocap.runtime.coordinator import Coordinator
from pathlib import Path

interrupt.install()

def endless():
    f = 0
    while True:
        for item in frames_of(4, 1, start=f):
            yield item
        f += 1
        time.sleep(0.01)

try:
    with Coordinator(ring_rig(4), seq_plan(4), CONCAT, config(Path({tmp!r}))) as coord:
        n = 0
        for o in coord.run(endless()):
            n += 1
            if n == 5:
                print(json.dumps({{"pids": list(coord.pids.values()),
                                  "fs": coord.forkserver_pid}}), flush=True)
except interrupt.Interrupted as e:
    print(json.dumps({{"exit_codes": list(coord.exit_codes.values()), "frames": n}}), flush=True)
    sys.exit(e.exit_code)
"""


def _start_script(tmp_path):
    path = tmp_path / "run.py"
    path.write_text(SCRIPT.format(tests=str(TESTS), tmp=str(tmp_path)))
    proc = subprocess.Popen([sys.executable, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=str(tmp_path))
    line = proc.stdout.readline()
    assert line, f"the script ended with status {proc.wait()}"
    return proc, json.loads(line)


def test_killed_coordinator_leaves_no_node_behind(tmp_path):
    proc, info = _start_script(tmp_path)
    procs = info["pids"] + [info["fs"]]
    assert len(procs) == 4 and not any(_gone(p) for p in procs)
    proc.kill()
    proc.wait(5)
    proc.stdout.close()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not all(_gone(p) for p in procs):
        time.sleep(0.05)
    left = [p for p in procs if not _gone(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left


def test_nodes_wait_for_start_while_the_coordinator_is_busy_spawning(tmp_path):
    # 1023 nodes on 2 cores: the coordinator's spawn requests queue on the fork server's pipe
    # for many seconds, and it sends no heartbeat meanwhile. A node that is READY must not give
    # its coordinator up before START (it did, with "no message from the coordinator").
    class SlowSpawner(Coordinator):
        def _spawn(self, state):
            super()._spawn(state)
            if not self.nodes.all_started:
                time.sleep(0.5)  # the coordinator blocked, as on a full pipe

    plan = seq_plan(4)  # 3 nodes: the first one waits 1.5 s > coordinator_timeout_s
    cfg = config(tmp_path, coordinator_timeout_s=0.6, ready_timeout_s=5.0)
    with SlowSpawner(None, plan, CONCAT, cfg) as coord:
        out = list(coord.run(frames_of(4, 5)))
    assert all(o.ok for o in out)
    assert all(rc == 0 for rc in coord.exit_codes.values())


def test_watchdog_timings_grow_with_nodes_per_core_unless_set():
    from distmocap.runtime.topology import scaled_for

    base = RuntimeConfig()
    assert scaled_for(base, 255, cores=2) is base  # thesis-256 on 2 cores: the defaults
    big = scaled_for(base, 1023, cores=2)  # thesis-1024: about 4x
    factor = 1023 / 2 / 128
    assert big.heartbeat_interval_s == pytest.approx(0.25 * factor)
    assert big.heartbeat_timeout_s == pytest.approx(1.0 * factor)
    assert big.coordinator_timeout_s == pytest.approx(10.0 * factor)
    assert big.stall_timeout_s == pytest.approx(30.0 * factor)
    assert big.heartbeat_timeout_s > big.heartbeat_interval_s
    assert scaled_for(base, 1023, cores=64) is base
    mine = RuntimeConfig(heartbeat_timeout_s=2.0, coordinator_timeout_s=5.0)
    kept = scaled_for(mine, 1023, cores=2)
    assert (kept.heartbeat_timeout_s, kept.coordinator_timeout_s) == (2.0, 5.0)
    assert kept.heartbeat_interval_s == pytest.approx(0.5)  # a quarter of the explicit timeout
    tight = scaled_for(RuntimeConfig(heartbeat_timeout_s=1.0), 1023, cores=2)
    assert tight.heartbeat_interval_s == pytest.approx(0.25)


def test_ctrl_c_stops_the_tree_cleanly(tmp_path):
    proc, info = _start_script(tmp_path)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(10)
    tail = proc.stdout.read()
    proc.stdout.close()
    assert rc == 130 and time.monotonic() - t0 < 5.0
    report = json.loads(tail.strip().splitlines()[-1])
    assert report["exit_codes"] == [0, 0, 0]  # every node got STOP and exited 0
    assert report["frames"] >= 5
    assert all(_gone(p) for p in info["pids"] + [info["fs"]])
    assert not list(tmp_path.glob("dmc-*"))  # the socket folder is gone


WARM_CHECK = r"""
import importlib, sys
import numpy as np
from numba.core.registry import CPUDispatcher
from distmocap.runtime.forkserver import warm_kernels
import distmocap.reconstruct.kernels
MODULES = ["distmocap.reconstruct.frame", "distmocap.reconstruct.intsets",
           "distmocap.reconstruct.candidates", "distmocap.reconstruct.camera_pair",
           "distmocap.geometry.triangulate", "distmocap.geometry.volume", "distmocap.assignment"]
MODULES += sorted(m for m in sys.modules if m.startswith("distmocap.reconstruct.kernels."))
def compiled():
    return {m + "." + k: len(v.signatures) for m in MODULES
            for k, v in vars(importlib.import_module(m)).items() if isinstance(v, CPUDispatcher)}
warm_kernels()
before = compiled()
sys.path.insert(0, sys.argv[1])
from conftest import observe, ring_rig, spread_points
from distmocap.plan.affinity import make_plan
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.frame import concat_centroids
from distmocap.reconstruct.node import NodeOutput
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import TreeReconstructor
from distmocap.runtime import wire
from distmocap.runtime.node import child_input
def relay(out):  # as the runtime hands a node's output to its parent
    frames = tuple(np.unique(np.concatenate([out.cent.frame, out.hyp.frame])).tolist())
    msg = wire.decode(wire.encode_node_output(out.cent, out.hyp, frames or (0,), 0))
    return NodeOutput(*child_input(msg))
rng = np.random.default_rng(3)
rig = ring_rig(12)
tables, gid = [], 0
for frame in range(3):
    X = spread_points(rng, 80, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.02)
    cam, uv, _, _ = observe(rig, X, 1.0, rng)
    tables.append(centroids_from_frame(frame, cam, uv, rig, gid))
    gid += len(cam)
tree = TreeReconstructor(rig, make_plan(rig, "affinity"), ReconstructionParams(camera_error_px=1.0))
outputs, _ = tree.run_nodes(concat_centroids(tables), relay=relay)
assert len(outputs[-1].hyp) > 200, len(outputs[-1].hyp)
print({k: (before.get(k), n) for k, n in compiled().items() if n != before.get(k)})
"""


def test_warm_kernels_compiles_what_a_node_runs():
    # whatever a node compiles after the fork, every node compiles on a cold cache (a 255-node
    # tree stalled for minutes): the fork server's warm-up must cover the kernels and argument
    # types of a node's work, its inputs as the runtime hands them over included
    out = subprocess.run([sys.executable, "-c", WARM_CHECK, str(Path(__file__).parent)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "{}", out.stdout
