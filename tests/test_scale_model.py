"""scripts/_scale.py, the scaling model: its simulation against what a pipeline must do."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import _scale as scale  # noqa: E402

FREE = scale.Hop("free", 0.0, 1e18)


def three_nodes(leaf_ms=4.0, root_ms=2.0, msg_ms=0.0, coord_ms=0.0, out_bytes=0.0):
    """Two leaves under a root; step CPU per batch = a + b B with a = 0, b = the ms given."""
    return scale.TreeCosts("t3", [[], [], [0, 1]], np.array([100.0, 100.0, 0.0]),
                           np.array([out_bytes, out_bytes, 10.0]), np.zeros(3),
                           np.array([leaf_ms, leaf_ms, root_ms]), msg_ms, 0.0,
                           coord_ms, 0.0, 5.0)


def test_one_core_does_all_the_work_one_after_the_other():
    costs = three_nodes()
    r = scale.simulate(costs, scale.Machine((1,), FREE, FREE), batch=1, credit_window=8,
                       n_frames=200)
    assert r.fps == pytest.approx(1e3 / costs.work_ms_per_frame(1), rel=0.02)  # 100 frames/s
    assert r.busy[0] == pytest.approx(1.0, abs=0.02)


def test_enough_cores_run_the_leaves_side_by_side_and_the_slowest_process_bounds_the_rate():
    costs = three_nodes(leaf_ms=4.0, root_ms=2.0)
    r = scale.simulate(costs, scale.Machine((3,), FREE, FREE), batch=1, credit_window=8,
                       n_frames=400)
    assert r.fps == pytest.approx(250.0, rel=0.03)  # a leaf: 4 ms a frame
    # a frame alone takes the critical path: a leaf then the root
    lone = scale.simulate(costs, scale.Machine((3,), FREE, FREE), batch=1, credit_window=1,
                          n_frames=50)
    assert lone.latency_ms["p50"] == pytest.approx(6.0, rel=0.01)
    assert lone.fps == pytest.approx(1e3 / 6.0, rel=0.03)


def test_batching_spreads_the_per_message_cost():
    costs = three_nodes(leaf_ms=0.5, root_ms=0.5, msg_ms=2.0)
    m = scale.Machine((3,), FREE, FREE)
    one = scale.simulate(costs, m, batch=1, credit_window=4, n_frames=400)
    eight = scale.simulate(costs, m, batch=8, credit_window=32, n_frames=400)
    assert one.fps == pytest.approx(1e3 / 2.5, rel=0.05)
    assert eight.fps == pytest.approx(8e3 / (2.0 + 8 * 0.5), rel=0.05)
    assert eight.latency_ms["p50"] > one.latency_ms["p50"]


def test_a_hop_between_hosts_adds_its_time_and_counts_its_bytes():
    costs = three_nodes(leaf_ms=1.0, root_ms=1.0, out_bytes=1e6)
    slow = scale.Hop("net", 0.001, 1e9)  # 1 ms + 1 ms per MB
    one_host = scale.Machine((2,), FREE, slow, hosts=(0, 0, 0))
    two_hosts = scale.Machine((1, 1), FREE, slow, hosts=(0, 1, 0))
    a = scale.simulate(costs, one_host, batch=1, credit_window=1, n_frames=20)
    b = scale.simulate(costs, two_hosts, batch=1, credit_window=1, n_frames=20)
    assert a.cross_host_bytes_per_frame == 0
    assert b.cross_host_bytes_per_frame == pytest.approx(1e6 + 100.0)  # leaf 1 up, and its input
    assert b.latency_ms["p50"] == pytest.approx(a.latency_ms["p50"] + 2.0 + 1.0, rel=0.05)


def test_subtree_placement_keeps_subtrees_together():
    # a 7-node binary tree over 8 cameras: 4 leaves, 2 middles, the root
    children = [[], [], [], [], [0, 1], [2, 3], [4, 5]]
    costs = scale.TreeCosts("t7", children, np.array([1.0] * 4 + [0.0] * 3), np.ones(7),
                            np.zeros(7), np.ones(7), 0.0, 0.0, 0.0, 0.0, 1.0)
    host = scale.subtree_hosts(costs, 2)
    assert host[0] == host[1] == host[4] and host[2] == host[3] == host[5]
    assert host[4] != host[5]


def test_calibration_fits_the_model_to_a_real_streams_cpu():
    costs = three_nodes(leaf_ms=1.0, root_ms=1.0, msg_ms=0.5, coord_ms=0.1)
    run = {"batch_frames": 4, "nodes_cpu_ms_per_frame": 2 * costs.work_ms_per_frame(4),
           "coordinator_cpu_ms_per_frame": 3 * costs.coordinator_ms(4) / 4}
    fitted = scale.calibrate(costs, run)
    assert fitted.cpu_factor == pytest.approx(2.0) and fitted.coord_factor == pytest.approx(3.0)
    assert fitted.work_ms_per_frame(4) == pytest.approx(run["nodes_cpu_ms_per_frame"])
    assert scale.calibrate(fitted, run).cpu_factor == pytest.approx(2.0)  # idempotent
