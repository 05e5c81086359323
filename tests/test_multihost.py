"""Several hosts: `distmocap worker`, node placement, the worker protocol, clock offsets, a lost
host; on loopback, and on hosts made of network namespaces (``ip netns`` + veth) where the
machine allows them."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import free_port_base, observe, ring_rig
from test_runtime import CONCAT, FAULT, frames_of, seq_plan

from distmocap.errors import ConfigError, NodeFailed
from distmocap.runtime.coordinator import Coordinator
from distmocap.runtime.topology import (
    LOCAL,
    RuntimeConfig,
    Topology,
    WorkerConfig,
    place_nodes,
)

REPO = Path(__file__).resolve().parents[1]
LISTENING = re.compile(r"listening on (tcp://\S+) \(pid (\d+)\)")


# --- helpers ------------------------------------------------------------------------------------

class WorkerProc:
    """A `distmocap worker` subprocess (optionally inside a network namespace)."""

    def __init__(self, tmp_path, listen="tcp://127.0.0.1:*", extra=(), netns=None, name="w"):
        self.log = tmp_path / f"{name}.log"
        cmd = [sys.executable, "-m", "distmocap.cli", "worker", "--listen", listen, *extra]
        if netns is not None:
            cmd = ["ip", "netns", "exec", netns, *cmd]
        self.fh = open(self.log, "w")
        self.proc = subprocess.Popen(cmd, stdout=self.fh, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        deadline = time.monotonic() + 60
        while True:
            m = LISTENING.search(self.log.read_text())
            if m:
                self.endpoint, self.pid = m[1], int(m[2])
                break
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"worker did not start: {self.log.read_text()}")
            time.sleep(0.05)

    def descendants(self) -> list:
        try:
            return psutil.Process(self.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            return []

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.fh.close()


@pytest.fixture
def workers(tmp_path):
    started = []

    def start(*extra, **kw):
        kw.setdefault("name", f"w{len(started) + 1}")
        w = WorkerProc(tmp_path, extra=extra, **kw)
        started.append(w)
        return w

    yield start
    for w in started:
        w.stop()


def reconstruction_scene(n_cameras=8, n_frames=6, seed=11):
    from distmocap.reconstruct.frame import centroids_from_frame

    rng = np.random.default_rng(seed)
    rig = ring_rig(n_cameras, radius=3.5)
    frames = []
    for f in range(n_frames):
        X = rng.uniform([-0.6, -0.6, 0.5], [0.6, 0.6, 1.5], (12, 3))
        cam, uv, _, _ = observe(rig, X, sigma_px=0.1, rng=rng)
        frames.append((f, centroids_from_frame(f, cam, uv, rig)))
    return rig, frames


def assert_points_of_the_tree(out, frames, rig, plan, params):
    """Every outcome `out` of a distributed run holds the points (positions and rays) of the
    in-process tree on the same frames (`frames`: (frame, Centroids) pairs)."""
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.reconstruct.tree import TreeReconstructor

    tree = TreeReconstructor(rig, plan, ReconstructionParams(**params))
    for o, (f, cent) in zip(out, frames):
        assert o.ok, o.reason
        want = tree.run_nodes(cent)[0][plan.root.id]
        key, ref = np.lexsort(o.hypotheses.X.T), np.lexsort(want.hyp.X.T)
        np.testing.assert_allclose(o.hypotheses.X[key], want.hyp.X[ref], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(np.sort(o.hypotheses.ray_gid), np.sort(want.hyp.ray_gid))


def remote_config(worker_endpoints, n_nodes, keys=None, **kw):
    """A tcp RuntimeConfig over workers at `worker_endpoints` (w1, w2, ...); with `keys`
    (`run_keys`) CURVE on, the coordinator's and the workers' key files set."""
    kw.setdefault("preload_kernels", False)
    kw.setdefault("max_restarts", 0)  # a failure ends the run (the tests of failures)
    if "latency_budget_ms" not in kw:  # these tests name frames per message: a fixed batch
        kw.setdefault("batch_frames", 1)
    workers = [WorkerConfig(address=e) for e in worker_endpoints]
    if keys is not None:
        kw["secret_key"] = str(keys.coordinator)
        workers = [w.model_copy(update={"public_key": str(keys.public(f"w{i + 1}"))})
                   for i, w in enumerate(workers)]
    return RuntimeConfig(transport="tcp", port_base=free_port_base(n_nodes), workers=workers,
                         **kw)


class RunKeys:
    """Key pairs of a coordinator and workers, made as `distmocap keys` makes them, in
    `folder`; the coordinator's public key alone in ``folder/authorized`` (the workers'
    --authorized)."""

    def __init__(self, folder, workers=("w1", "w2")):
        from distmocap.runtime.keys import make_keys

        self.folder = folder
        public, self.coordinator = make_keys("coordinator", folder)
        self.authorized = folder / "authorized"
        self.authorized.mkdir()
        shutil.copy(public, self.authorized / "coordinator.key")
        self.coordinator_public = public
        for w in workers:
            make_keys(w, folder)

    def public(self, name) -> Path:
        return self.folder / f"{name}.key"

    def secret(self, name) -> Path:
        return self.folder / f"{name}.key_secret"

    def worker_args(self, name) -> tuple:
        """`distmocap worker` options of worker `name`."""
        return ("--secret-key", str(self.secret(name)), "--authorized", str(self.authorized))


def gone(pids) -> bool:
    for pid in pids:
        try:
            p = psutil.Process(pid)
            if p.status() != psutil.STATUS_ZOMBIE:
                return False
        except psutil.NoSuchProcess:
            pass
    return True


def wait_until(predicate, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


# --- placement and config -----------------------------------------------------------------------

def _workers(n, **kw):
    return [WorkerConfig(address=f"tcp://10.0.0.{i + 2}:7100", **kw) for i in range(n)]


@pytest.mark.parametrize("n_cameras", [8, 13, 32])
@pytest.mark.parametrize("n_workers", [2, 3, 4])
def test_subtree_placement_balances_levels_and_keeps_subtrees_whole(n_cameras, n_workers):
    plan = seq_plan(n_cameras)
    cfg = RuntimeConfig(transport="tcp", port_base=5600, workers=_workers(n_workers))
    hosts = place_nodes(plan, cfg)
    assert sorted(hosts) == list(range(len(plan.nodes)))
    names = set(hosts.values())
    assert names == set(cfg.worker_names)  # every worker gets a share
    load = [sum(1 for h in hosts.values() if h == n) for n in cfg.worker_names]
    assert max(load) - min(load) <= max(2, len(plan.nodes) // n_workers)
    # few edges cross hosts: at most the edges above the cut (one per extra subtree and upper
    # node), far fewer than a round-robin deal
    parents = plan.parents
    crossing = sum(1 for n, p in enumerate(parents) if p >= 0 and hosts[n] != hosts[p])
    assert crossing <= 2 * n_workers
    rr = place_nodes(plan, cfg.model_copy(update={"placement": "round_robin"}))
    rr_crossing = sum(1 for n, p in enumerate(parents) if p >= 0 and rr[n] != rr[p])
    assert rr_crossing >= crossing
    # round robin: every level dealt evenly
    for level in {n.level for n in plan.nodes}:
        ids = [n.id for n in plan.nodes if n.level == level]
        counts = [sum(1 for i in ids if rr[i] == w) for w in cfg.worker_names]
        assert max(counts) - min(counts) <= 1


def test_explicit_nodes_win_and_bad_ones_are_named():
    plan = seq_plan(8)  # 7 nodes
    ws = _workers(2)
    ws[1] = ws[1].model_copy(update={"nodes": [plan.root.id]})
    cfg = RuntimeConfig(transport="tcp", port_base=5600, workers=ws)
    hosts = place_nodes(plan, cfg)
    assert hosts[plan.root.id] == "w2"
    bad = [ws[0].model_copy(update={"nodes": [99]}), ws[1]]
    with pytest.raises(ConfigError, match="names node 99; the plan has 7 nodes"):
        place_nodes(plan, cfg.model_copy(update={"workers": bad}))
    twice = [ws[0].model_copy(update={"nodes": [plan.root.id]}), ws[1]]
    with pytest.raises(ConfigError, match="placed on both 'w1' and 'w2'"):
        place_nodes(plan, cfg.model_copy(update={"workers": twice}))


def test_remote_endpoints_bind_everywhere_and_connect_to_the_advertised_host():
    plan = seq_plan(4)
    ws = [WorkerConfig(name="left", address="tcp://10.0.0.2:7100"),
          WorkerConfig(name="right", address="tcp://10.0.0.3:7100", advertise="right.lab")]
    cfg = RuntimeConfig(transport="tcp", port_base=5600, host="0.0.0.0", advertise="10.0.0.1",
                        workers=ws)
    top = Topology.from_plan(plan, cfg)
    for p in top.nodes:
        assert p.host in ("left", "right")
        assert p.binds == f"tcp://*:{5600 + p.id}"
        want = "10.0.0.2" if p.host == "left" else "right.lab"
        assert p.endpoint == f"tcp://{want}:{5600 + p.id}"
    assert set(top.hosts) == {"left", "right"}
    local = Topology.from_plan(plan, cfg.model_copy(update={"workers": []}))
    assert all(p.host == LOCAL and p.binds == f"tcp://0.0.0.0:{5600 + p.id}"
               and p.endpoint == f"tcp://10.0.0.1:{5600 + p.id}" for p in local.nodes)


@pytest.mark.parametrize("kw, match", [
    ({"transport": "ipc", "workers": _workers(1)}, "workers need transport"),
    ({"transport": "tcp", "port_base": 5600, "host": "0.0.0.0", "workers": _workers(1)},
     "set advertise"),
    ({"transport": "tcp", "port_base": 5600,
      "workers": [{"name": "a", "address": "tcp://h:1"}, {"name": "a", "address": "tcp://g:1"}]},
     "distinct"),
    ({"transport": "tcp", "port_base": 5600, "workers": [{"address": "http://h:1"}]},
     "tcp://host:port"),
    ({"transport": "tcp", "port_base": 5600, "workers": [{"address": "tcp://h:1",
                                                          "nodes": [1, 1]}]}, "distinct node"),
])
def test_worker_config_errors(kw, match):
    with pytest.raises(Exception, match=match):
        RuntimeConfig(**kw)


# --- workers on loopback ------------------------------------------------------------------------

def test_two_workers_give_the_tree_and_measure_their_clocks(workers):
    from distmocap.jobs import plan_for

    rig, frames = reconstruction_scene()
    plan = plan_for(rig)
    w1 = workers()
    w2 = workers("--clock-skew-ms", "5000")  # a host whose clock is 5 s ahead
    params = {"camera_error_px": 0.05}
    program = ("reconstruct", {"params": params})
    cfg = remote_config([w1.endpoint, w2.endpoint], len(plan.nodes), batch_frames=2)
    with Coordinator(rig, plan, program, cfg) as coord:
        out = list(coord.run(frames))
        placed = {p.host for p in coord.topology.nodes}
        node_pids = [pid for pid in coord.pids.values()]
    assert placed == {"w1", "w2"}
    assert_points_of_the_tree(out, frames, rig, plan, params)
    m = coord.metrics
    h1, h2 = m.hosts["w1"], m.hosts["w2"]
    assert abs(h1["clock_offset_ns"]) <= h1["clock_rtt_ns"]
    assert abs(h2["clock_offset_ns"] - 5_000_000_000) <= max(h2["clock_rtt_ns"], 1_000_000)
    # every node's timestamps are on the coordinator's clock: send -> receive stays positive and
    # short across the skewed host (uncorrected it would be -5 s or +5 s)
    for level in m.level_summary():
        assert 0.0 <= level["transport_ms"] < 2000.0, level
    assert re.search(r"host w2 .*clock offset \+(4999|5000)\.\d+ ms", m.summary_table())
    assert wait_until(lambda: gone(node_pids), 10)
    assert w1.proc.poll() is None and w2.proc.poll() is None  # the workers wait for more


def test_a_worker_serves_runs_one_after_another_and_refuses_a_second_coordinator(workers):
    w = workers()
    plan = seq_plan(4)
    cfg = remote_config([w.endpoint], len(plan.nodes), worker_timeout_s=5.0)
    with Coordinator(None, plan, CONCAT, cfg) as first:
        second = Coordinator(None, plan, CONCAT, cfg.model_copy(
            update={"port_base": free_port_base(len(plan.nodes))}))
        with pytest.raises(NodeFailed, match=r"worker w1 \(tcp://127.0.0.1:\d+\) refused this "
                                             r"run: busy with run"):
            second.start()
        assert all(o.ok for o in first.run(frames_of(4, 5)))
    with Coordinator(None, plan, CONCAT, cfg) as again:  # the worker is free again
        assert all(o.ok for o in again.run(frames_of(4, 3)))


def test_a_worker_runs_only_the_programs_it_allows(workers):
    w = workers()
    plan = seq_plan(4)
    cfg = remote_config([w.endpoint], len(plan.nodes), worker_timeout_s=10.0)
    with pytest.raises(NodeFailed, match=r"worker w1 .* refused setup: program 'fault' is not "
                                         r"allowed on this worker \(it runs reconstruct, concat, "
                                         r"empty; see distmocap worker --allow-program\)"):
        Coordinator(None, plan, FAULT, cfg).start()
    assert not w.descendants()  # no fork server was started for it
    with Coordinator(None, plan, CONCAT, cfg) as coord:  # and it serves the next run
        assert all(o.ok for o in coord.run(frames_of(4, 3)))


def test_a_worker_nobody_runs_is_named_at_start():
    port = free_port_base(1)
    cfg = remote_config([f"tcp://127.0.0.1:{port}"], 3, worker_timeout_s=1.0)
    t0 = time.monotonic()
    with pytest.raises(NodeFailed, match=rf"worker w1 \(tcp://127.0.0.1:{port}\) did not answer "
                                         r"hello within 1 s"):
        Coordinator(None, seq_plan(4), CONCAT, cfg).start()
    assert time.monotonic() - t0 < 10


def test_a_killed_worker_is_named_its_frames_lost_and_nothing_is_left(workers):
    w1, w2 = workers(), workers()
    plan = seq_plan(8)
    cfg = remote_config([w1.endpoint, w2.endpoint], len(plan.nodes), credit_window=4)
    outcomes = []
    with Coordinator(None, plan, (CONCAT, {"work_s": 0.02}), cfg) as coord:
        w2_nodes = [p.id for p in coord.topology.nodes if p.host == "w2"]
        w2_family = [p.pid for p in w2.descendants()]
        assert w2_nodes and w2_family
        t_kill = None
        with pytest.raises(NodeFailed) as err:
            for o in coord.run(frames_of(8, 400)):
                outcomes.append(o)
                if len(outcomes) == 10:
                    os.killpg(w2.proc.pid, signal.SIGKILL)  # the worker, its server, its nodes
                    t_kill = time.monotonic()
        detected = time.monotonic() - t_kill
    text = str(err.value)
    assert re.search(r"worker w2 \(tcp://127.0.0.1:\d+\) is cut off: nothing heard for "
                     r"[\d.]+ s: its nodes are lost \(nodes ", text), text
    assert "frames in flight lost" in text
    assert detected < 5.0
    lost = [o for o in outcomes if not o.ok]
    assert lost and all("w2" in o.reason for o in lost)
    assert [o.frame for o in outcomes] == list(range(len(outcomes)))  # none silently missing
    names = {f.node for f in coord.metrics.failures}
    assert set(w2_nodes) <= names
    assert wait_until(lambda: gone(w2_family), 10)
    assert wait_until(lambda: not w1.descendants(), 10)  # w1 ended its share of the run
    assert w1.proc.poll() is None


def test_a_hung_node_on_a_live_worker_is_named_not_its_worker(workers):
    # the node stops (SIGSTOP: alive, silent) while its worker keeps beating: the node is hung,
    # and its host, heard from all along, is not taken for cut off
    w1, w2 = workers("--allow-program", "fault"), workers("--allow-program", "fault")
    plan = seq_plan(4)
    cfg = remote_config([w1.endpoint, w2.endpoint], len(plan.nodes), heartbeat_interval_s=0.1,
                        heartbeat_timeout_s=0.6)
    victim = None
    t0 = time.monotonic()
    try:
        with Coordinator(ring_rig(4), plan, (FAULT, {"node": 0, "at_frame": 5,
                                                     "action": "sigstop"}), cfg) as coord:
            victim = coord.pids[0]
            host = next(p.host for p in coord.topology.nodes if p.id == 0)
            with pytest.raises(NodeFailed) as err:
                list(coord.run(frames_of(4, 40)))
    finally:
        if victim is not None and not gone([victim]):  # never leave a stopped process behind
            os.kill(victim, signal.SIGCONT)
            os.kill(victim, signal.SIGKILL)
    text = str(err.value)
    assert re.search(rf"node 0 \(pid \d+, level \d+, on worker {host}\) is hung: no heartbeat "
                     r"for [\d.]+ s", text), text
    assert "cut off" not in text
    assert time.monotonic() - t0 < 10.0
    assert w1.proc.poll() is None and w2.proc.poll() is None


def test_a_silent_coordinator_makes_the_worker_end_the_run(workers, tmp_path):
    w = workers()
    plan = seq_plan(4)
    cfg = remote_config([w.endpoint], len(plan.nodes), coordinator_timeout_s=1.5)
    script = tmp_path / "coord.py"
    script.write_text(
        "import sys, time\n"
        f"sys.path.insert(0, {str(REPO / 'tests')!r})\n"
        "from test_runtime import seq_plan, CONCAT\n"
        "from distmocap.runtime.coordinator import Coordinator\n"
        "from distmocap.runtime.topology import RuntimeConfig\n"
        f"cfg = RuntimeConfig.model_validate_json({cfg.model_dump_json()!r})\n"
        "c = Coordinator(None, seq_plan(4), CONCAT, cfg); c.start()\n"
        "print('started', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        assert wait_until(lambda: len(w.descendants()) >= 1 + len(plan.nodes), 10)
        proc.send_signal(signal.SIGSTOP)  # alive but silent, like a cut cable
        assert wait_until(lambda: not w.descendants(), 15), w.log.read_text()
        assert "nothing heard from the coordinator" in w.log.read_text()
    finally:
        proc.kill()
        proc.wait(10)
    assert w.proc.poll() is None


# --- hosts made of network namespaces -----------------------------------------------------------

def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _netns_unavailable() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if shutil.which("ip") is None:
        return "the `ip` tool (iproute2) is not installed"
    probe = f"dmcprobe{os.getpid()}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"this machine forbids network namespaces (ip netns add: {r.stderr.strip()})"
    _ip("netns", "del", probe, check=False)
    return None


class Lab:
    """Hosts as network namespaces on one bridge: host 0 (the coordinator) and workers 1..n, at
    10.<a>.<b>.1, .2, ... /24; the bridge lives in a namespace of its own, so nothing touches
    the machine's own network."""

    def __init__(self, n_hosts: int):
        tag = f"{os.getpid() % 100000}"
        self.switch = f"dmcsw{tag}"
        self.hosts = [f"dmch{i}x{tag}" for i in range(n_hosts)]
        a, b = 200 + os.getpid() % 50, (os.getpid() // 50) % 250
        self.addr = [f"10.{a}.{b}.{i + 1}" for i in range(n_hosts)]
        self.cables = [f"dmc{i}x{tag}" for i in range(n_hosts)]
        self.made: list = []
        try:
            self._build()
        except BaseException:
            self.remove()
            raise

    def _build(self):
        _ip("netns", "add", self.switch)
        self.made.append(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for ns, addr, cable in zip(self.hosts, self.addr, self.cables):
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("link", "add", cable, "type", "veth", "peer", "name", cable + "p")
            _ip("link", "set", cable, "netns", self.switch)
            _ip("link", "set", cable + "p", "netns", ns)
            _ip("-n", self.switch, "link", "set", cable, "master", "br0")
            _ip("-n", self.switch, "link", "set", cable, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", cable + "p", "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def cut(self, i: int):
        """Pull host i's cable out of the switch."""
        _ip("-n", self.switch, "link", "set", self.cables[i], "down")

    def remove(self):
        for ns in reversed(self.made):
            for pid in self.pids_of(ns):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            _ip("netns", "del", ns, check=False)
        self.made = []

    @staticmethod
    def pids_of(ns) -> list:
        r = _ip("netns", "pids", ns, check=False)
        return [int(x) for x in r.stdout.split()]


@pytest.fixture
def lab(request):
    why = _netns_unavailable()
    if why:
        pytest.skip(why)
    made = []

    def make(n):
        made.append(Lab(n))
        return made[-1]

    yield make
    for x in made:
        x.remove()
    left = _ip("netns", "list").stdout
    assert not any(ns in left for x in made for ns in x.made)


def _run_config(path, lab, port_base, keys=None, **runtime):
    """The run config of a lab; with `keys` (a `RunKeys` in ``path.parent/"keys"``) the key
    files are given relative to the config file, as a user writes them."""
    runtime = {"batch_frames": 4, **runtime}
    # as in the compose demo: the coordinator binds every interface and advertises its address
    lines = ["[runtime]", 'transport = "tcp"', 'host = "0.0.0.0"', f'advertise = "{lab.addr[0]}"',
             f"port_base = {port_base}"]
    lines += [f"{k} = {v}" for k, v in runtime.items()]
    if keys is not None:
        lines.append(f'secret_key = "{keys.coordinator.relative_to(path.parent)}"')
    for i, addr in enumerate(lab.addr[1:], start=1):
        lines += ["[[runtime.workers]]", f'name = "host{i}"', f'address = "tcp://{addr}:7100"']
        if keys is not None:
            lines.append(f'public_key = "{keys.public(f"host{i}").relative_to(path.parent)}"')
    path.write_text("\n".join(lines) + "\n")
    return path


def _cli(*args, netns=None, **kw):
    cmd = [sys.executable, "-m", "distmocap.cli", *args]
    if netns is not None:
        cmd = ["ip", "netns", "exec", netns, *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def demo_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("capture") / "demo"
    r = _cli("generate", "--config", str(REPO / "configs" / "demo.toml"), "--out", str(out),
             "--frames", "240", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def test_hosts_in_namespaces_give_the_one_host_reconstruction(lab, demo_capture, tmp_path):
    net = lab(3)  # the coordinator and two workers, each its own network stack
    keys = RunKeys(tmp_path / "keys", ("host1", "host2"))  # CURVE on every socket between hosts
    for i in (1, 2):
        WorkerProc(tmp_path, f"tcp://{net.addr[i]}:7100", netns=net.hosts[i], name=f"host{i}",
                   extra=keys.worker_args(f"host{i}"))
    cfg = _run_config(tmp_path / "hosts.toml", net, 5600, keys=keys)
    # a worker beyond loopback without keys does not start
    r = _cli("worker", "--listen", f"tcp://{net.addr[1]}:7200", netns=net.hosts[1], timeout=60)
    assert r.returncode == 1 and "has no keys; make them with `distmocap keys" in r.stderr
    sliced = tmp_path / "centroids.csv"  # 24 frames are enough for an exact comparison
    with open(demo_capture / "centroids.csv") as src, open(sliced, "w") as dst:
        for line in src:
            head = line.split(",", 1)[0]
            if not head.isdigit() or int(head) < 24:
                dst.write(line)
    common = ["--calibration", str(demo_capture / "calibration.toml"), "--centroids",
              str(sliced), "--quiet"]
    r = _cli("reconstruct", *common, "--out", str(tmp_path / "hosts.csv"), "--mode",
             "distributed", "--config", str(cfg), "--metrics", str(tmp_path / "m.json"),
             netns=net.hosts[0], timeout=300)
    assert r.returncode == 0, r.stderr
    r = _cli("reconstruct", *common, "--out", str(tmp_path / "one.csv"), "--mode", "tree",
             timeout=300)
    assert r.returncode == 0, r.stderr
    # the same rows, byte for byte (within a frame, a batch of 4 may list points in another
    # order than one frame at a time)
    hosts_rows = (tmp_path / "hosts.csv").read_text().splitlines()
    one_rows = (tmp_path / "one.csv").read_text().splitlines()
    assert len(one_rows) > 24 * 150
    assert hosts_rows[0] == one_rows[0] and sorted(hosts_rows) == sorted(one_rows)
    import json

    m = json.loads((tmp_path / "m.json").read_text())
    assert set(m["hosts"]) == {"host1", "host2"}
    assert {n["host"] for n in m["nodes"]} == {"host1", "host2"}
    for h in m["hosts"].values():
        assert abs(h["clock_offset_ns"]) <= h["clock_rtt_ns"]
    assert m["frames"]["ok"] == 24


def test_cutting_a_host_off_mid_stream_is_reported_like_a_dead_node(lab, demo_capture,
                                                                    tmp_path):
    net = lab(3)
    ws = {i: WorkerProc(tmp_path, f"tcp://{net.addr[i]}:7100", netns=net.hosts[i],
                        name=f"host{i}", extra=("--insecure",)) for i in (1, 2)}  # no keys
    assert "--insecure: listening on" in ws[1].log.read_text()
    cfg = _run_config(tmp_path / "hosts.toml", net, 5700, batch_frames=1,
                      coordinator_timeout_s=2.0)
    out = tmp_path / "hosts.csv"
    cmd = [sys.executable, "-m", "distmocap.cli", "reconstruct",
           "--calibration", str(demo_capture / "calibration.toml"),
           "--centroids", str(demo_capture / "centroids.csv"), "--out", str(out),
           "--mode", "distributed", "--config", str(cfg), "--quiet"]
    proc = subprocess.Popen(["ip", "netns", "exec", net.hosts[0], *cmd],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # streaming: both workers have their nodes (and fork servers) up
        assert wait_until(lambda: proc.poll() is not None
                          or all(len(w.descendants()) >= 3 for w in ws.values()), 120)
        time.sleep(1.5)
        assert proc.poll() is None, f"the run ended before the cable was cut: {proc.stderr.read()}"
        net.cut(2)
        t_cut = time.monotonic()
        _, err = proc.communicate(timeout=60)
        detected = time.monotonic() - t_cut
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 1, err
    lines = [x for x in err.strip().splitlines() if x.startswith("distmocap reconstruct")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(r"error: worker host2 \(tcp://[\d.]+:7100\) is cut off: nothing heard for "
                     r"[\d.]+ s: its nodes are lost \(nodes [\d, ]+", lines[0]), lines[0]
    assert "frames in flight lost" in lines[0]
    assert detected < 10, detected
    # the frames done before the cut are written, every other frame is logged lost with why
    log = (tmp_path / "hosts.frames.csv").read_text().splitlines()[1:]
    status = [row.split(",")[1] for row in log]
    n_ok = status.count("ok")
    assert out.exists() and status == ["ok"] * n_ok + ["lost"] * (len(status) - n_ok)
    assert n_ok < len(status) and all("cut off" in row for row in log[n_ok:]), log[n_ok:][:3]
    # the cut-off host ends its share by itself (its coordinator went silent), and so does the
    # host that saw the run end
    assert wait_until(lambda: not ws[2].descendants(), 20), ws[2].log.read_text()
    assert wait_until(lambda: not ws[1].descendants(), 20), ws[1].log.read_text()
    assert ws[2].proc.poll() is None and ws[1].proc.poll() is None
    for w in ws.values():
        w.stop()


def test_a_worker_that_cannot_listen_says_so_in_one_line(workers):
    w = workers()
    port = w.endpoint.rsplit(":", 1)[1]
    for listen, why in ((f"tcp://127.0.0.1:{port}", "Address already in use"),
                        ("udp://127.0.0.1:7100",
                         "The protocol is not compatible with the socket type"),
                        ("tcp://203.0.113.9:7100", "Cannot assign requested address")):
        r = subprocess.run([sys.executable, "-m", "distmocap.cli", "worker", "--listen", listen,
                            "--insecure"], capture_output=True, text=True, timeout=60,
                           check=False)
        assert r.returncode == 1
        assert r.stderr.strip() == (f"distmocap worker: error: worker --listen: cannot bind "
                                    f"{listen}: {why}"), r.stderr
