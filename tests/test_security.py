"""Issue 14, part 1: what a peer that reaches a worker's port, or a run's sockets, can do.

Each attack of the issue is replayed against a live `distmocap worker` on loopback (a
subprocess, or a `Worker` in a thread where the test needs its knobs): running a command through
a program's import path, a malformed spec, an ipc endpoint over an existing file, a fork flood, a
coordinator that locks the worker out; then CURVE: a client without keys or with an unknown key
gets no answer at all, a run with keys gives the same result as without, and plaintext injected
into a keyed run's sockets reaches nobody; and a fuzzed worker protocol never ends the daemon.
"""

from __future__ import annotations

import os
import re
import stat
import threading
import time
from contextlib import contextmanager

import msgpack
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_multihost import (  # noqa: F401  (workers: the fixture)
    RunKeys,
    assert_points_of_the_tree,
    free_port_base,
    reconstruction_scene,
    remote_config,
    wait_until,
    workers,
)
from test_runtime import CONCAT, frames_of, seq_plan

from distmocap.errors import ConfigError, NodeFailed
from distmocap.runtime import wire
from distmocap.runtime.coordinator import Coordinator
from distmocap.runtime.keys import load_public, load_secret, make_keys
from distmocap.runtime.node import NodeSpec
from distmocap.runtime.topology import NodePlace, RuntimeConfig, Topology
from distmocap.runtime.wire.workers import Exited, Spawned
from distmocap.runtime.worker import Worker

V = wire.WORKER_SCHEMA_VERSION
SETUP = {"preload_kernels": False, "heartbeat_interval_s": 0.25, "coordinator_timeout_s": 10.0}


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.destroy(linger=0)


class Peer:
    """A raw client of a worker: sends any header, checked by nothing on this side."""

    def __init__(self, ctx, endpoint, keys=None, server_key=None):
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.linger = 0
        if keys is not None:
            keys.client(self.sock, server_key)
        self.sock.connect(endpoint)

    def send(self, header, blobs=()):
        self.sock.send_multipart([wire.PROTOCOL, b"W", msgpack.packb(header, use_bin_type=True),
                                  *blobs])

    def op(self, kind, blobs=(), **fields):
        """Send a message of `kind` with these header fields, unchecked."""
        self.send({"v": V, "kind": kind, **fields}, blobs)

    def recv(self, timeout_s=5.0):
        """The next message other than a beat, or None after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.sock.poll(int(left * 1000) + 1):
                return None
            msg = wire.decode_worker(self.sock.recv_multipart())
            if msg.kind != "beat":
                return msg

    def wait(self, *kinds, timeout_s=10.0):
        """The next message of one of `kinds` (others skipped); fails after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(deadline - time.monotonic())
            if msg is not None and msg.kind in kinds:
                return msg
        raise AssertionError(f"no {'/'.join(kinds)} within {timeout_s} s")

    def hello(self, run="attack"):
        self.op("hello", run=run)
        return self.wait("welcome", "busy")

    def set_up(self, program=None, **timings):
        self.op("setup", (b"", b""), program=program or {"name": "concat"},
                **{**SETUP, **timings})
        return self.wait("ready", "refused", timeout_s=60.0)

    def notices(self, n, timeout_s=20.0) -> list:
        out = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < deadline:
            msg = self.recv(deadline - time.monotonic())
            if isinstance(msg, (Spawned, Exited)):
                out.append(msg)
        return out


def node_spec(node_id, port, **place) -> dict:
    """A valid spec of a leaf node binding tcp://*:`port` whose coordinator is nowhere (the
    node gives up after a few seconds)."""
    cfg = RuntimeConfig(transport="tcp", port_base=port - node_id, preload_kernels=False,
                        coordinator_timeout_s=2.0, ready_timeout_s=1.0)
    p = NodePlace(id=node_id, level=1, children=(("camera", 0),), cameras=(0,), parent=-1,
                  endpoint=f"tcp://127.0.0.1:{port}", source_endpoint=None, host="w1",
                  bind_endpoint=f"tcp://*:{port}")
    d = NodeSpec(p, cfg, "tcp://127.0.0.1:9", ("tcp://127.0.0.1:9",), 1).to_dict()
    d["place"].update(place)
    return d


@contextmanager
def thread_worker(**kw):
    """A `Worker` serving in a thread of the test (loopback, ephemeral port)."""
    w = Worker("tcp://127.0.0.1:*", **kw)
    listening = threading.Event()
    codes = []
    t = threading.Thread(target=lambda: codes.append(w.serve(ready=lambda ep: listening.set())),
                         daemon=True)
    t.start()
    assert listening.wait(20)
    try:
        yield w, t
    finally:
        w.request_stop()
        t.join(20)
        assert not t.is_alive() and codes == [0]


# --- the attacks of the issue ------------------------------------------------------------------

def test_a_program_named_by_import_path_runs_nothing(workers, ctx, tmp_path):
    w = workers()
    marker = tmp_path / "pwned"
    command = {"args": ["sh", "-c", f"id > {marker}"]}
    peer = Peer(ctx, w.endpoint)
    for program in ({"target": "distmocap.runtime.forkserver:subprocess.run", "params": command},
                    {"name": "distmocap.runtime.forkserver:subprocess.run", "params": command},
                    {"name": "subprocess.run", "params": command},
                    {"name": "concat", "params": {"__class__": 1}}):
        assert peer.hello().kind == "welcome"
        reply = peer.set_up(program)
        assert reply.kind == "refused", reply
        assert "program" in reply.reason
    time.sleep(0.5)
    assert not marker.exists()
    assert not w.descendants()  # not even a fork server was started
    assert w.proc.poll() is None
    log = w.log.read_text()
    assert "Traceback" not in log and log.count("refused setup") == 4, log


def test_a_malformed_spec_is_refused_and_the_worker_goes_on(workers, ctx):
    w = workers()
    peer = Peer(ctx, w.endpoint)
    assert peer.hello().kind == "welcome"
    assert peer.set_up().ok
    port = free_port_base(1)
    good = node_spec(0, port)
    bad_specs = [
        ({"place": [1, 2, 3]}, "spec lacks|spec.place must be a map"),
        ({**good, "place": [1, 2, 3]}, "spec.place must be a map"),
        ({**good, "place": {**good["place"], "id": "0"}}, r"spec.place.id must be an integer"),
        ({**good, "place": {**good["place"], "children": [["shell", 0]]}}, "children"),
        ({**good, "config": {"hwm": -1}}, "spec.config"),
        ({**good, "config": [1]}, "spec.config must be a map"),
        ({**good, "curve": {"allowed": ["x"], "servers": {}}}, "spec.curve"),
        ({**good, "rm": 1}, "spec has no field 'rm'"),
        ({**good, "connect_endpoints": ["inproc://x"]}, "connects to tcp://host:port"),
        ({**good, "control_endpoint": "tcp://127.0.0.1:0"}, "connects to tcp://host:port"),
    ]
    for spec, match in bad_specs:
        peer.op("spawn", spec=spec)
        (note,) = peer.notices(1)
        assert isinstance(note, Exited) and note.pid == 0 and note.returncode == 1, note
        assert re.search(match, note.error), (match, note)
    assert peer.hello().kind == "welcome"  # the same run, still served
    assert w.proc.poll() is None
    assert len(w.descendants()) == 1  # the fork server; no node was forked
    assert "Traceback" not in w.log.read_text()


def test_a_rig_that_expands_beyond_its_limit_is_refused_at_setup(workers, ctx):
    import io
    import zipfile

    w = workers()
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("K.npy", b"\0" * (70 * 2**20))  # 70 MiB in about 70 KiB
    peer = Peer(ctx, w.endpoint)
    assert peer.hello().kind == "welcome"
    peer.op("setup", (bomb.getvalue(), b""), program={"name": "concat"}, **SETUP)
    reply = peer.wait("ready", timeout_s=60)
    assert not reply.ok
    assert "the rig file expands to 73400320 bytes, limit 67108864" in reply.error
    assert wait_until(lambda: not w.descendants(), 10)
    assert Peer(ctx, w.endpoint).hello().kind == "welcome" and w.proc.poll() is None


def test_a_node_binds_only_its_workers_ports_and_private_folder(workers, ctx, tmp_path):
    w = workers("--ports", "20000-40000")
    victim = tmp_path / "victim"
    victim.write_text("precious")
    peer = Peer(ctx, w.endpoint)
    peer.hello()
    assert peer.set_up().ok
    port = free_port_base(1)
    bad = [({"bind_endpoint": f"ipc://{victim}"}, "ipc endpoints of a node here lie in"),
           ({"bind_endpoint": None, "endpoint": f"ipc://{victim}"}, "lie in"),
           ({"bind_endpoint": f"ipc:///tmp/../{victim}"}, "lie in"),
           ({"bind_endpoint": "tcp://*:80"}, r"port 80 is outside .*20000-40000"),
           ({"bind_endpoint": "tcp://*:45000"}, "outside"),
           ({"bind_endpoint": f"tcp://10.9.9.9:{port}"}, r"binds tcp://\*:PORT"),
           ({"bind_endpoint": "inproc://x"}, r"binds tcp://\*:PORT")]
    for place, match in bad:
        peer.op("spawn", spec=node_spec(0, port, **place))
        (note,) = peer.notices(1)
        assert note.returncode == 1 and re.search(match, note.error), \
            (place, note)
    assert stat.S_ISREG(os.lstat(victim).st_mode) and victim.read_text() == "precious"
    assert len(w.descendants()) == 1 and w.proc.poll() is None


def test_a_run_whose_ports_a_worker_refuses_is_named_at_start(workers):
    w = workers("--ports", "2000-2100")
    plan = seq_plan(4)
    cfg = remote_config([w.endpoint], len(plan.nodes), worker_timeout_s=10.0)
    with pytest.raises(NodeFailed) as err:
        Coordinator(None, plan, CONCAT, cfg).start()
    text = str(err.value)
    assert re.search(rf"node \d+ .*port {cfg.port_base}\d* is outside the ports of this "
                     r"worker's nodes \(2000-2100, distmocap worker --ports\)", text), text
    assert "\n" not in text
    assert wait_until(lambda: not w.descendants(), 10) and w.proc.poll() is None


def test_spawns_beyond_the_cap_are_refused(workers, ctx):
    w = workers("--max-nodes", "4")
    peer = Peer(ctx, w.endpoint)
    peer.hello()
    assert peer.set_up().ok
    base = free_port_base(30)
    for i in range(30):
        peer.op("spawn", spec=node_spec(i, base + i))
    notes = peer.notices(30)
    spawned = [n for n in notes if isinstance(n, Spawned)]
    refused = [n for n in notes if isinstance(n, Exited) and n.pid == 0]
    assert len(spawned) == 4 and len(refused) == 26, notes
    assert all("at most 4 nodes at once (distmocap worker --max-nodes)" in n.error
               for n in refused)
    assert len(w.descendants()) <= 1 + 4
    peer.op("close")
    peer.wait("bye", timeout_s=15)
    assert wait_until(lambda: not w.descendants(), 10)
    # 26 refusals: a few lines, then one that counts the rest once the second is over
    assert wait_until(lambda: "more messages refused in the last" in w.log.read_text(), 5)
    assert w.log.read_text().count("worker: refused") < 26


def test_a_silent_coordinator_cannot_lock_the_worker_out(workers, ctx):
    w = workers()
    first = Peer(ctx, w.endpoint)
    assert first.hello().kind == "welcome"
    reply = first.set_up(coordinator_timeout_s=1e300)
    assert reply.kind == "refused"
    assert "coordinator_timeout_s must be > 0 and <= 3600" in reply.reason
    second = Peer(ctx, w.endpoint)
    assert second.hello().kind == "welcome"  # the refused run ended at once
    assert second.set_up(coordinator_timeout_s=1.0).ok
    third = Peer(ctx, w.endpoint)
    assert third.hello().kind == "busy"  # while the second is heard from
    t0 = time.monotonic()
    while third.hello().kind == "busy":  # the second goes silent: released within its timeout
        assert time.monotonic() - t0 < 5.0
        time.sleep(0.2)
    assert 0.3 < time.monotonic() - t0 < 5.0
    assert w.proc.poll() is None


def test_a_peer_of_another_version_is_told_both_versions(ctx):
    with thread_worker() as (w, _):
        old = Peer(ctx, w.endpoint)
        old.send({"v": 1, "op": "hello", "run": "old"})
        reply = old.wait("refused")
        assert "speaks worker protocol v1, expected v3" in reply.reason
        old.op("hello", run="bad\nrun id")
        assert "is not 1 to 64 letters" in old.wait("refused").reason
        assert w.session is None and old.hello().kind == "welcome"


def test_the_worker_serves_others_while_a_run_sets_up(workers, ctx):
    w = workers()
    first, second = Peer(ctx, w.endpoint), Peer(ctx, w.endpoint)
    assert first.hello().kind == "welcome"
    # preloading compiles or loads the kernels: seconds in which the worker is not stuck
    first.op("setup", (b"", b""), program={"name": "concat"},
             **{**SETUP, "preload_kernels": True})
    time.sleep(0.2)
    t0 = time.monotonic()
    assert second.hello().kind == "busy"
    answered = time.monotonic() - t0
    ready = first.wait("ready", timeout_s=120)
    assert ready.ok and ready.warm_s > 0
    # answered at once (ms), not after the fork server's start (seconds: 2.6 s here)
    assert answered < min(0.5, ready.preload_s / 3), (answered, ready)
    assert w.proc.poll() is None


def test_a_coordinator_that_never_sets_up_is_released_after_the_setup_timeout(ctx):
    with thread_worker(setup_timeout_s=1.0) as (w, _):
        assert Peer(ctx, w.endpoint).hello().kind == "welcome"  # then nothing
        late = Peer(ctx, w.endpoint)
        assert late.hello().kind == "busy"
        assert wait_until(lambda: w.session is None, 5)
        assert late.hello().kind == "welcome"  # and it beats, but never sets up either
        t0 = time.monotonic()
        while w.session is not None and time.monotonic() - t0 < 5:
            late.op("beat")
            time.sleep(0.1)
        assert w.session is None and time.monotonic() - t0 < 3


# --- CURVE --------------------------------------------------------------------------------------

def test_without_the_right_key_a_client_gets_nothing(workers, ctx, tmp_path):
    keys = RunKeys(tmp_path / "keys", ("w1",))
    w = workers(*keys.worker_args("w1"))
    server = load_public(keys.public("w1"), "w1")
    plain = Peer(ctx, w.endpoint)
    plain.op("hello", run="plain")
    make_keys("stranger", tmp_path / "other")
    stranger = load_secret(tmp_path / "other" / "stranger.key_secret", "stranger")
    wrong = Peer(ctx, w.endpoint, stranger, server)
    wrong.op("hello", run="stranger")
    # a client that has the coordinator's key but the wrong idea of the worker's key: nothing
    coordinator = load_secret(keys.coordinator, "coordinator")
    confused = Peer(ctx, w.endpoint, coordinator, load_public(keys.coordinator_public, "c"))
    confused.op("hello", run="confused")
    # none of the three hears anything in the 1.5 s after its hello (waited for together)
    t0 = time.monotonic()
    for peer in (plain, wrong, confused):
        assert peer.recv(max(0.01, t0 + 1.5 - time.monotonic())) is None  # 10 ms: a poll
    assert time.monotonic() - t0 >= 1.5
    good = Peer(ctx, w.endpoint, coordinator, server)
    assert good.hello("good").kind == "welcome"
    assert w.proc.poll() is None
    # and a real coordinator with an unknown key is named, with what to check
    cfg = remote_config([w.endpoint], 3, keys=keys, worker_timeout_s=1.5)
    cfg = cfg.model_copy(update={"secret_key": str(tmp_path / "other" / "stranger.key_secret")})
    with pytest.raises(NodeFailed, match=r"did not answer hello within 1.5 s \(with keys: is it "
                                         r"started with --secret-key"):
        Coordinator(None, seq_plan(4), CONCAT, cfg).start()


def _intrude(endpoints):
    """Plaintext junk at each endpoint, sent by sockets without keys (each waits up to 2 s to
    deliver it: where a handshake fails it never does)."""
    c = zmq.Context()
    socks = []
    for ep, kind in endpoints:
        s = c.socket(kind)
        s.linger = 2000
        s.connect(ep)
        socks.append(s)
        for _ in range(5):
            try:
                s.send_multipart([wire.PROTOCOL, b"junk"], flags=zmq.NOBLOCK)
            except zmq.Again:
                pass
    for s in socks:
        s.close()
    c.term()
    time.sleep(0.3)


@pytest.mark.parametrize("with_keys", [True, False], ids=["curve", "plaintext"])
def test_two_workers_with_keys_give_the_tree_and_plaintext_reaches_no_one(workers, tmp_path,
                                                                         with_keys):
    from distmocap.jobs import plan_for

    keys = RunKeys(tmp_path / "keys") if with_keys else None
    w1 = workers(*(keys.worker_args("w1") if keys else ()))
    w2 = workers(*(keys.worker_args("w2") if keys else ()))
    rig, frames = reconstruction_scene()
    plan = plan_for(rig)
    params = {"camera_error_px": 0.05}
    cfg = remote_config([w1.endpoint, w2.endpoint], len(plan.nodes), keys=keys, batch_frames=2)
    with Coordinator(rig, plan, ("reconstruct", {"params": params}), cfg) as coord:
        assert (coord.keys is not None) == with_keys
        first = list(coord.run(frames[:2]))
        # plaintext at a node's data socket on each worker, and at the coordinator's own
        targets = [(p.endpoint, zmq.PUSH) for p in coord.topology.nodes]
        _intrude(targets + [(coord.control_endpoint, zmq.DEALER),
                            (coord.sink_endpoint, zmq.PUSH)])
        out = first + list(coord.run(frames[2:]))
    assert_points_of_the_tree(out, frames, rig, plan, params)
    m = coord.metrics
    node_bad = sum(n.stats.get("bad_messages", 0) for n in m.nodes.values())
    if with_keys:  # nothing got through a handshake
        assert node_bad == 0 and m.bad_messages == 0
    else:  # the same junk, counted by every socket it reached
        assert node_bad > 0 and m.bad_messages > 0


def test_keys_in_the_config_are_checked_at_start(tmp_path):
    keys = RunKeys(tmp_path / "keys", ("w1",))
    base = {"transport": "tcp", "port_base": 5600}
    worker = {"address": "tcp://10.0.0.2:7100"}
    for kw, match in (
            ({"secret_key": "c.key_secret", "workers": [worker]},
             "worker 'w1' has no public_key"),
            ({"workers": [{**worker, "public_key": "w1.key"}]},
             "has a public_key but secret_key .* is not set"),
            ({"transport": "ipc", "port_base": 0, "secret_key": "c.key_secret"},
             "secret_key encrypts tcp sockets"),
            ({"secret_key": "c", "workers": [{**worker, "public_key": "w", "nope": 1}]}, "nope")):
        with pytest.raises(ValueError, match=match):
            RuntimeConfig(**{**base, **kw})
    rel = RuntimeConfig(**base, secret_key="keys/coordinator.key_secret",
                        workers=[{**worker, "public_key": "keys/w1.key"}]).relative_to(tmp_path)
    assert rel.secret_key == str(keys.coordinator)
    assert rel.workers[0].public_key == str(keys.public("w1"))
    (tmp_path / "junk.key").write_text("public-key = \"short\"\n")
    plan = seq_plan(4)
    for update, match in (
            ({"secret_key": str(tmp_path / "none")}, r"runtime.secret_key: .*none: key file "
                                                     "not found"),
            ({"secret_key": str(keys.public("w1"))}, "holds no secret key"),
            ({"workers": [rel.workers[0].model_copy(
                update={"public_key": str(tmp_path / "junk.key")})]},
             r"runtime.workers \(w1\): public_key: .*junk.key: ")):
        with pytest.raises(ConfigError, match=match) as err:
            Coordinator(None, plan, CONCAT, rel.model_copy(update=update)).start()
        assert "\n" not in str(err.value)


def test_a_run_beyond_loopback_without_keys_says_so(caplog):
    plan = seq_plan(4)
    cfg = RuntimeConfig(transport="tcp", port_base=free_port_base(len(plan.nodes)),
                        host="0.0.0.0", advertise="127.0.0.1", preload_kernels=False)
    with Coordinator(None, plan, CONCAT, cfg) as coord:
        assert all(o.ok for o in coord.run(frames_of(4, 2)))
    (line,) = [r.getMessage() for r in caplog.records if "secret_key" in r.getMessage()]
    assert line.startswith("runtime: tcp sockets on 0.0.0.0 without runtime.secret_key: anyone "
                           "who reaches them can read and inject the run's messages")


def test_a_one_host_ipc_run_keeps_its_sockets_in_a_private_folder(tmp_path):
    top = Topology.from_plan(seq_plan(4), RuntimeConfig(ipc_dir=str(tmp_path)))
    try:
        assert stat.S_IMODE(os.stat(top.run_dir).st_mode) == 0o700
        assert all(p.endpoint.startswith("ipc://" + top.run_dir) for p in top.nodes)
    finally:
        top.remove()


@pytest.mark.parametrize("bind", ["receiver", "sender"])
def test_a_local_tcp_run_with_a_key_encrypts_its_sockets(tmp_path, bind):
    # no workers: the coordinator's own nodes use its key pair on both ends
    keys = RunKeys(tmp_path / "keys", ())
    plan = seq_plan(4)
    cfg = RuntimeConfig(transport="tcp", port_base=free_port_base(len(plan.nodes)), bind=bind,
                        secret_key=str(keys.coordinator), preload_kernels=False)
    thief = zmq.Context()
    try:
        with Coordinator(None, plan, CONCAT, cfg) as coord:
            assert coord.keys is not None
            frames = list(frames_of(4, 6))
            first = list(coord.run(frames[:3]))
            if bind == "receiver":  # nodes bind PULL: plaintext pushed at them
                _intrude([(p.endpoint, zmq.PUSH) for p in coord.topology.nodes])
            else:  # nodes bind PUSH: a plaintext PULL would take a share of their output
                pulls = []
                for p in coord.topology.nodes:
                    pull = thief.socket(zmq.PULL)
                    pull.linger = 0
                    pull.connect(p.endpoint)
                    pulls.append(pull)
                time.sleep(0.3)
            out = first + list(coord.run(frames[3:]))
        if bind == "sender":
            assert not any(pull.poll(200) for pull in pulls)
    finally:
        thief.destroy(linger=0)
    assert len(out) == 6 and all(o.ok for o in out)
    assert sum(n.stats.get("bad_messages", 0) for n in coord.metrics.nodes.values()) == 0


# --- fuzzing the worker protocol ---------------------------------------------------------------

_SCALARS = (st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
            | st.binary(max_size=12))
_VALUES = st.recursive(_SCALARS, lambda c: st.lists(c, max_size=4)
                       | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=10)
_FIELDS = st.sampled_from(["run", "spec", "program", "pid", "t0_ns", "preload_kernels",
                           "heartbeat_interval_s", "coordinator_timeout_s", "reason", "note",
                           "ok"]) | st.text(max_size=6)


def _mutated(spec, draw):
    """`spec` with one value somewhere inside replaced by a random one."""
    path, node = [], spec
    while isinstance(node, (dict, list)) and node and draw(st.booleans()):
        key = draw(st.sampled_from(list(node) if isinstance(node, dict) else
                                   list(range(len(node)))))
        path.append(key)
        node = node[key]
    if not path:
        return draw(_VALUES)
    target = spec
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = draw(_VALUES)
    return spec


@st.composite
def worker_messages(draw):
    header = draw(st.dictionaries(_FIELDS, _VALUES, max_size=6))
    if draw(st.booleans()):
        header["v"] = V
    if draw(st.booleans()):
        header["kind"] = draw(st.sampled_from(wire.WORKER_KINDS) | _VALUES)
    if header.get("kind") == "spawn" and draw(st.booleans()):
        header["spec"] = _mutated(node_spec(0, 30000), draw)
    if draw(st.integers(0, 9)) == 0:
        header = draw(_VALUES)  # not even a map
    blobs = draw(st.lists(st.binary(max_size=16), max_size=3))
    return header, blobs


def test_a_fuzzed_worker_protocol_never_ends_the_daemon(ctx, caplog):
    with thread_worker(setup_timeout_s=5.0, max_nodes=8) as (w, thread):
        fuzzer, probe = Peer(ctx, w.endpoint), Peer(ctx, w.endpoint)

        @settings(max_examples=250, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(worker_messages())
        def attack(message):
            header, blobs = message
            try:
                packed = msgpack.packb(header, use_bin_type=True)
            except (OverflowError, ValueError, TypeError):
                return
            fuzzer.sock.send_multipart([wire.PROTOCOL, b"W", packed, *blobs])

        attack()
        assert thread.is_alive()
        # the daemon still answers (welcome, or busy while the fuzzer's own run lasts)
        assert probe.hello("probe").kind in ("welcome", "busy")
        assert w.bad_messages > 0
        # then spawns of mutated specs in a run that is set up: each is refused with an exit
        # notice or forked (and then exits: its coordinator is nowhere), the run goes on
        fuzzer.op("close")
        probe.op("close")
        assert wait_until(lambda: w.session is None, 5)
        owner = Peer(ctx, w.endpoint)
        assert owner.hello("owner").kind == "welcome"
        assert owner.set_up().ok

        @settings(max_examples=100, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(st.data())
        def spawn(data):
            spec = _mutated(node_spec(0, 30000), data.draw)
            # a spec that is not a map is refused by the schema (and ends the run, above)
            owner.op("spawn", spec=spec if isinstance(spec, dict) else {"place": spec})

        spawn()
        notes = owner.notices(100, timeout_s=20)
        assert len(notes) >= 100
        assert owner.hello("owner").kind == "welcome" and w.session is not None
        assert thread.is_alive()
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_a_mutated_spec_is_a_spec_or_a_one_line_value_error(data):
    spec = _mutated(node_spec(0, 30000), data.draw)
    try:
        NodeSpec.from_dict(spec)
    except ValueError as exc:
        assert "\n" not in str(exc)


def test_the_coordinator_drops_a_workers_malformed_notices(ctx, caplog):
    from distmocap.runtime.topology import WorkerConfig
    from distmocap.runtime.worker import RemoteHost

    router = ctx.socket(zmq.ROUTER)
    router.linger = 0
    port = router.bind_to_random_port("tcp://127.0.0.1")
    host = RemoteHost(ctx, "w1", WorkerConfig(address=f"tcp://127.0.0.1:{port}"),
                      RuntimeConfig(transport="tcp", port_base=5600))
    host.connect()
    try:
        assert router.poll(5000)
        ident = router.recv_multipart()[0]
        notes = [{"kind": "exited", "node": "7", "pid": 1, "returncode": 0},
                 {"kind": "spawned", "node": 3}, {"kind": "rm", "node": 1},
                 {"kind": "exited", "node": 2, "pid": 5, "returncode": 1, "error": ["x"]},
                 {"kind": "spawned", "node": 3, "pid": 99, "attempt": 0}]
        for note in notes:
            router.send_multipart([ident, wire.PROTOCOL, b"W",
                                   msgpack.packb({"v": V, **note}, use_bin_type=True)])
        got = []
        assert wait_until(lambda: got.extend(host.notices()) or got, 5)
        time.sleep(0.3)  # anything after the good one would be here by now
        assert got + host.notices() == [Spawned(3, 99, 0)]
        refused = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
        assert len(refused) == 4 and all(
            line.startswith(f"worker message from worker w1 (tcp://127.0.0.1:{port})")
            for line in refused), refused
        assert "(exited) rejected: node must be int" in refused[0]
    finally:
        host.sock.close(0)
