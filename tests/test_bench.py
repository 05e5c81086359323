"""scripts/bench.py, the modes section: four modes on a tiny scene, the figures derived from
them, the report and the plots."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"
sys.path.insert(0, str(SCRIPTS))
import bench  # scripts/bench.py

TINY = bench.Variant(
    "tiny", "thesis-256", 4, ("stream", "cameras", "markers"),
    overrides={**bench._ring(8),
               "subjects": [{"kind": "people", "name": "people", "count": 1, "groups": 1,
                             "group_ring_radius_m": 3.0, "group_radius_m": 0.5,
                             "motion": {"kind": "sway"}}]},
    note="one person inside a ring of 8 cameras")


@pytest.fixture(scope="module")
def tiny_run():
    args = bench.parse_args(["--sections", "modes", "--batch-frames", "2",
                             "--job-timeout", "150", "--busy-retry", "-1"])
    body, payload = bench.bench_modes(args, variants=[TINY])
    return body, payload


def _records(payload):
    return {r["mode"]: r for r in payload["records"]}


def test_every_mode_reconstructs_every_frame(tiny_run):
    _, payload = tiny_run
    recs = _records(payload)
    assert set(recs) == set(bench.MODES)
    for mode, r in recs.items():
        assert "error" not in r, (mode, r.get("error"), r.get("traceback"))
        assert r["frames"] == 4 and r["frames_ok"] == 4, mode
        assert r["cameras"] == 8 and r["markers"] == 47
        assert r["fps"] > 0 and r["latency_ms"]["mean"] > 0
        assert r["cpu_ms"] > 0
        assert 0 <= r["others_cores"] <= os.cpu_count() + 0.5  # what other programs used
        # one person seen by a ring of 8: nearly every reconstructable marker is found
        assert r["missed"] <= 0.1 * r["reconstructable"], mode
        assert r["ghosts"] <= 2, mode
    # the process tree gives exactly the in-process tree's points
    assert recs["distributed"]["points"] == recs["tree"]["points"]
    # frame-parallel: the pipe costs something, never a negative time
    assert recs["parallel"]["workers"] == 2
    assert recs["parallel"]["comm_ms"] >= 0
    assert recs["parallel"]["latency_ms"]["mean"] >= recs["parallel"]["compute_ms"]


def test_distributed_levels_and_shares(tiny_run):
    _, payload = tiny_run
    d = _records(payload)["distributed"]
    levels = d["levels"]
    assert [lv["level"] for lv in levels] == [1, 2, 3]  # 8 cameras: 4 + 2 + 1 nodes
    assert [lv["nodes"] for lv in levels] == [4, 2, 1]
    assert d["nodes"] == 7 and d["batch_frames"] == 2
    for lv in levels:
        assert 0 < lv["comm_share"] < 1
        assert lv["batch_comm_ms"] == pytest.approx(lv["batch_coding_ms"]
                                                    + lv["transport_ms"])
    assert d["comm_share"] == pytest.approx(sum(lv["comm_share"] for lv in levels))
    assert d["comm_ms"] < d["latency_ms"]["mean"]
    mem = d["memory"]
    assert 0 < mem["node_uss_mean"] < 100 and mem["node_pss_mean"] >= mem["node_uss_mean"]
    assert mem["footprint_mb"] > mem["nodes_pss_sum"]


def test_summary_ratios_come_from_the_records(tiny_run):
    _, payload = tiny_run
    recs = _records(payload)
    r = payload["summary"]["ratios"]["tiny"]
    assert r["distributed_over_centralized"] == pytest.approx(
        recs["distributed"]["fps"] / recs["centralized"]["fps"])
    assert r["distributed_over_parallel"] == pytest.approx(
        recs["distributed"]["fps"] / recs["parallel"]["fps"])
    assert r["centralized_over_tree_eq31"] == pytest.approx(
        recs["centralized"]["compute_ms"] / recs["tree"]["eq31_ms"])
    assert payload["summary"]["memory"]["tiny"]["nodes"] == 7
    assert payload["summary"]["failed"] == []


def test_report_states_command_machine_and_rows(tiny_run):
    body, payload = tiny_run
    assert body.startswith("## Distributed runtime against the centralized reconstructor")
    assert "- command: `python" in body and "- machine: " in body
    row = next(line for line in body.splitlines() if line.startswith("| tiny | 8 | 47 |"))
    fps = _records(payload)["distributed"]["fps"]
    assert f"| {fps:.2f} |" in row
    for mode in bench.MODES:
        assert bench._mode_name(mode, 2) in body
    assert "share of latency" in body  # the per-level table of the headline scenario
    assert "FAILED" not in body


def test_plots_are_png_files(tiny_run, tmp_path):
    pytest.importorskip("matplotlib")
    _, payload = tiny_run
    paths = bench.plot_modes(payload["records"], [TINY], payload["summary"], tmp_path, 2)
    names = {p.name for p in paths}
    assert {"bench-levels.png", "bench-memory.png"} <= names
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_missing_matplotlib_is_one_line_before_any_measurement(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    monkeypatch.setattr(bench, "run_job", lambda *a, **k: pytest.fail("measured anyway"))
    with pytest.raises(SystemExit) as info:
        bench.main(["--sections", "modes", "--write", "--out", str(tmp_path / "r.md")])
    msg = str(info.value)
    assert "matplotlib" in msg and "pip install" in msg and "\n" not in msg
    assert not (tmp_path / "r.md").exists()


def test_failed_measurement_is_a_row_not_a_crash():
    job = bench._jobs([bench.Variant("bad", "no-such-scenario", 2, ("stream",))],
                      ["centralized"], bench.parse_args([]))[0]
    rec = bench.run_job(job, timeout_s=60)
    assert "unknown scenario 'no-such-scenario'" in rec["error"]
    assert rec["variant"] == "bad" and rec["mode"] == "centralized"


def test_unknown_variant_names_the_choices():
    with pytest.raises(SystemExit, match="unknown --variants nope: choose from .*ring-8"):
        bench.select_variants(bench.parse_args(["--variants", "nope"]))


@pytest.mark.parametrize(("frames", "batch", "expected"),
                         [(200, 8, (8, 200)), (8, 8, (4, 8)), (5, 8, (2, 6)), (16, 8, (8, 16)),
                          (2, 8, (1, 2))])
def test_batches_are_whole(frames, batch, expected):
    assert bench._batch_and_frames(frames, batch) == expected


def test_growth_exponent():
    assert bench._slope([1, 2, 4, 8], [3, 12, 48, 192]) == pytest.approx(2.0)
    assert bench._slope([128, 1024], [5.0, 5.0]) == pytest.approx(0.0, abs=1e-12)
    assert bench._slope([1, 2], [None, 4]) is None


def _ring8_tables():
    import numpy as np
    from conftest import ring_rig

    from distmocap.plan.affinity import make_plan
    from distmocap.reconstruct.frame import Centroids

    rig = ring_rig(8)
    plan = make_plan(rig, "affinity", seed=0)
    rng = np.random.default_rng(3)
    cam = np.repeat(np.arange(8, dtype=np.int32), 5)
    tables = [Centroids(np.zeros(40, np.int64), cam, rng.uniform(0, 1000, (40, 2)),
                        np.arange(40)) for _ in range(2)]
    return rig, plan, tables


def test_floor_streams_every_frame_and_splits_the_cpu():
    """The floor section's measurement on a ring of 8 cameras (7 node processes)."""
    rig, plan, tables = _ring8_tables()
    rec = bench.time_floor(4, 24, tables, rig, plan, batches_in_flight=2)
    assert rec["lost"] == 0 and rec["frames"] == 24 and rec["nodes"] == 7
    assert rec["credit_window"] == 8 and rec["fps"] > 0
    c = rec["cpu_ms_per_frame"]
    assert c["nodes_stream"] >= 0 and c["coordinator_stream"] > 0
    assert c["nodes_wire"] > 0 and c["nodes_step"] >= 0
    assert rec["latency_ms"]["p50"] <= rec["latency_ms"]["p95"]


def test_bare_relay_carries_every_batch_and_leaves_no_process():
    """The floor section's bare relay (scripts/_relay.py) on the 7 nodes of a ring of 8."""
    import _relay

    from distmocap.runtime.topology import RuntimeConfig, Topology

    rig, plan, tables = _ring8_tables()
    topology = Topology.from_plan(plan, RuntimeConfig())
    try:
        payloads, up = bench.relay_payloads(tables, topology)
        assert set(payloads) == {leaf.id for leaf in topology.leaves}
        # a leaf's payloads: its real centroid message of each table, every part joined
        assert all(len(p) == 2 and all(m.startswith(b"DMC/1") for m in p)
                   for p in payloads.values())
        before = set(os.listdir("/proc"))
        rec = _relay.time_relay(topology, payloads, up, 22, 4, batches_in_flight=2)
        multi = _relay.time_relay(topology, payloads, up, 8, 2, parts=bench.NODE_OUTPUT_PARTS)
        with pytest.raises(ValueError, match="parts must be >= 1"):
            _relay.time_relay(topology, payloads, up, 8, 2, parts=0)
    finally:
        topology.remove()
    from distmocap.reconstruct.frame import Centroids, Hypotheses
    from distmocap.runtime import wire
    assert bench.NODE_OUTPUT_PARTS == len(wire.encode_node_output(
        Centroids.empty(), Hypotheses.empty(), (0,), 0))
    assert multi["parts"] == 13 and multi["frames"] == 8 and multi["nodes"] == 7
    assert rec["frames"] == 24 and rec["batch_frames"] == 4 and rec["nodes"] == 7
    assert rec["fps"] > 0 and rec["up_bytes"] == up
    assert rec["latency_ms"]["p50"] <= rec["latency_ms"]["p95"]
    assert rec["cpu_ms_per_frame"]["nodes"] > 0 and rec["cpu_ms_per_frame"]["source_sink"] > 0
    # every relay node was killed and reaped: no process it forked is left
    left = [p for p in set(os.listdir("/proc")) - before if p.isdigit()
            and os.path.exists(f"/proc/{p}/status")
            and f"PPid:\t{os.getpid()}\n" in open(f"/proc/{p}/status").read()]
    assert left == []


def test_tree_compute_batches_frames_as_the_runtime_does():
    import numpy as np

    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.reconstruct.tree import TreeReconstructor

    rig, plan, tables = _ring8_tables()
    cent = bench._batched(tables, 3, 4)
    assert np.array_equal(np.unique(cent.frame), [3, 4, 5, 6])
    assert len(np.unique(cent.gid)) == len(cent) == 4 * 40  # gids shifted frame after frame
    rec = bench.time_tree_compute(
        TreeReconstructor(rig, plan, ReconstructionParams(camera_error_px=0.25)), tables, 4, 8)
    assert rec["frames"] == 8 and rec["batch_frames"] == 4
    assert rec["cpu_ms_per_frame"] > 0 and rec["wall_ms_per_frame"] > 0


def test_tree_cost_sums_node_steps_and_slowest_per_level_per_frame():
    # run_nodes(clock=) times every node step with the clock given: a clock that advances one
    # second per reading makes every step last exactly 1 s
    import itertools

    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.reconstruct.tree import TreeReconstructor

    rig, plan, tables = _ring8_tables()
    tree = TreeReconstructor(rig, plan, ReconstructionParams(camera_error_px=0.25))
    ticks = itertools.count()
    _, stats = tree.run_nodes(bench._batched(tables, 0, 4), clock=lambda: float(next(ticks)))
    assert [s.compute_s for s in stats] == [1.0] * len(plan.nodes)
    costs = bench._node_costs(tree, stats, 4)
    assert costs["work_ms"] == 1e3 * len(plan.nodes) / 4
    assert costs["eq31_ms"] == 1e3 * len(plan.levels) / 4 and costs["root_ms"] == 250.0
    assert [lv["nodes"] for lv in costs["levels"]] == [len(ids) for ids in plan.levels]
    rec = {"central_ms": 500.0, "batched": costs}
    assert bench.cost_line(rec) == (f"tree work / centralized = {len(plan.nodes) / 2:.2f}x; "
                                    f"eq. 3.1 / centralized = {len(plan.levels) / 2:.2f}x")


@pytest.mark.parametrize("script", sorted(p.stem for p in SCRIPTS.glob("*.py")))
def test_every_script_imports(script):
    # a module moved inside the package breaks a script only when it runs: import each (the
    # command-line ones run nothing on import)
    import importlib
    importlib.import_module(script)
