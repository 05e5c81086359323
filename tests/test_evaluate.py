"""Tests of distmocap.evaluate: assignment, counting definitions, merge-join, validation, speed."""

from __future__ import annotations

import csv
import json
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

from distmocap.errors import FormatError
from distmocap.evaluate import evaluate, match_points, score_frame

TOL = 0.015


def T(frame, X, n_views=None):
    X = np.asarray(X, dtype=float).reshape(-1, 3)
    n = np.full(len(X), 4) if n_views is None else np.asarray(n_views)
    return SimpleNamespace(frame=frame, marker=np.array([f"m{i}" for i in range(len(X))]), X=X,
                           n_views=n)


def R(frame, X):
    X = np.asarray(X, dtype=float).reshape(-1, 3)
    return SimpleNamespace(frame=frame, X=X, n_rays=np.full(len(X), 3),
                           residual_px=np.zeros(len(X)), cameras=None)


def grid(n, spacing=0.1):
    i = np.arange(n)
    return np.stack([i % 10, (i // 10) % 10, i // 100], axis=1) * spacing


def test_perfect_match():
    X = grid(25)
    s = score_frame(X, np.full(25, 5), X.copy())
    assert (s.truth, s.reconstructable, s.found, s.found_reconstructable, s.missed, s.ghosts) == \
        (25, 25, 25, 25, 0, 0)
    assert s.rms_mm == 0.0 and s.max_error_mm == 0.0
    np.testing.assert_array_equal(s.truth_index, np.arange(25))
    np.testing.assert_array_equal(s.recon_index, np.arange(25))


def test_matching_is_one_to_one_and_permutation_invariant():
    rng = np.random.default_rng(3)
    X = grid(40)
    perm = rng.permutation(40)
    Y = X[perm] + rng.normal(0, 0.001, (40, 3))
    s = score_frame(X, np.full(40, 3), Y)
    assert s.found == 40
    # recon row k is truth row perm[k]
    np.testing.assert_array_equal(perm[s.recon_index], s.truth_index)


def test_one_ghost():
    X = grid(5)
    Y = np.vstack([X, [[5.0, 5.0, 5.0]]])
    s = score_frame(X, np.full(5, 3), Y)
    assert (s.found, s.missed, s.ghosts, s.reconstructed) == (5, 0, 1, 6)


def test_one_miss():
    X = grid(5)
    s = score_frame(X, np.full(5, 3), X[1:])
    assert (s.found, s.missed, s.ghosts) == (4, 1, 0)
    assert 0 not in s.truth_index


def test_tolerance_boundary():
    X = np.zeros((1, 3))
    inside = score_frame(X, [3], [[0.0149, 0, 0]])
    outside = score_frame(X, [3], [[0.0151, 0, 0]])
    assert (inside.found, inside.ghosts, inside.missed) == (1, 0, 0)
    assert inside.rms_mm == pytest.approx(14.9)
    assert (outside.found, outside.ghosts, outside.missed) == (0, 1, 1)
    assert math.isnan(outside.rms_mm)
    wider = score_frame(X, [3], [[0.0151, 0, 0]], tolerance_m=0.02)
    assert wider.found == 1


def test_two_recon_near_one_truth():
    X = np.zeros((1, 3))
    Y = [[0.004, 0, 0], [0.0, 0.002, 0]]
    s = score_frame(X, [3], Y)
    assert (s.found, s.ghosts, s.missed) == (1, 1, 0)
    assert s.recon_index.tolist() == [1]  # the closer one
    assert s.rms_mm == pytest.approx(2.0)


def test_non_reconstructable_marker():
    X = np.array([[0, 0, 0], [1, 0, 0]], dtype=float)
    n_views = [2, 1]  # neither reconstructable with min_rays=3
    s = score_frame(X, n_views, [[0.001, 0, 0]])
    assert s.reconstructable == 0
    assert s.found == 1 and s.found_reconstructable == 0
    assert s.missed == 0  # the unmatched marker at x=1 is not reconstructable: not missed
    assert s.ghosts == 0
    s2 = score_frame(X, n_views, [[0.001, 0, 0]], min_rays=1)
    assert (s2.reconstructable, s2.found_reconstructable, s2.missed) == (2, 1, 1)


def test_empty_frames():
    E = np.zeros((0, 3))
    s = score_frame(E, np.zeros(0, int), E)
    assert (s.truth, s.found, s.missed, s.ghosts) == (0, 0, 0, 0) and math.isnan(s.rms_mm)
    s = score_frame(grid(3), [3, 3, 0], E)
    assert (s.truth, s.reconstructable, s.found, s.missed, s.ghosts) == (3, 2, 0, 2, 0)
    s = score_frame(E, np.zeros(0, int), grid(4))
    assert (s.truth, s.found, s.missed, s.ghosts) == (0, 0, 0, 4)


def test_optimal_beats_greedy():
    # Greedy nearest matching pairs t0 with r0 (6 mm), leaving t1 and r1 without partner (1 match).
    # The optimal assignment is t0-r1 (10 mm) and t1-r0 (8 mm): 2 matches.
    truth = np.array([[0, 0, 0], [0.014, 0, 0]], dtype=float)
    recon = np.array([[0.006, 0, 0], [-0.010, 0, 0]], dtype=float)
    # greedy reference
    d = np.linalg.norm(truth[:, None] - recon[None], axis=2)
    used_t, used_r, greedy = set(), set(), 0
    for k in np.argsort(d, axis=None):
        i, j = np.unravel_index(k, d.shape)
        if d[i, j] <= TOL and i not in used_t and j not in used_r:
            used_t.add(i), used_r.add(j)
            greedy += 1
    assert greedy == 1
    s = score_frame(truth, [3, 3], recon)
    assert (s.found, s.missed, s.ghosts) == (2, 0, 0)
    assert sorted(zip(s.truth_index.tolist(), s.recon_index.tolist())) == [(0, 1), (1, 0)]
    assert s.rms_mm == pytest.approx(math.sqrt((10.0 ** 2 + 8.0 ** 2) / 2))


def test_assignment_minimises_distance_among_maximum_matchings():
    # Both assignments match 2; the solver must take the cheaper one.
    truth = np.array([[0, 0, 0], [0.010, 0, 0]], dtype=float)
    recon = np.array([[0.001, 0, 0], [0.011, 0, 0]], dtype=float)
    s = score_frame(truth, [3, 3], recon)
    assert sorted(zip(s.truth_index.tolist(), s.recon_index.tolist())) == [(0, 0), (1, 1)]
    assert s.rms_mm == pytest.approx(1.0)


def test_rms_exact():
    truth = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    recon = truth + np.array([[0.003, 0, 0], [0, 0.004, 0], [0, 0, 0.012]])
    s = score_frame(truth, [3, 3, 3], recon)
    assert s.found == 3
    assert s.rms_mm == pytest.approx(math.sqrt((9 + 16 + 144) / 3), rel=1e-9)
    assert s.max_error_mm == pytest.approx(12.0)


def test_match_points_matches_brute_force():
    # Optimality against exhaustive search on small dense clusters.
    from itertools import permutations

    rng = np.random.default_rng(11)
    for _ in range(30):
        A = rng.uniform(0, 0.03, (4, 3))
        B = rng.uniform(0, 0.03, (3, 3))
        ia, ib, dist = match_points(A, B, TOL)
        d = np.linalg.norm(A[:, None] - B[None], axis=2)
        best = (0, 0.0)
        for p in permutations(range(4), 3):
            ok = [(p[j], j) for j in range(3) if d[p[j], j] <= TOL]
            key = (len(ok), -sum(d[i, j] for i, j in ok))
            best = max(best, key)
        assert len(ia) == best[0]
        assert -dist.sum() == pytest.approx(best[1])
        assert len(set(ia.tolist())) == len(ia) and len(set(ib.tolist())) == len(ib)
        np.testing.assert_allclose(dist, d[ia, ib])
        assert np.all(dist <= TOL)


def test_evaluate_totals_and_rows(tmp_path):
    X = grid(10)
    truth = [T(0, X), T(1, X), T(2, X)]
    recon = [R(0, X), R(1, np.vstack([X[1:], [[9, 9, 9]]])), R(2, X + [0.003, 0, 0])]
    ev = evaluate(truth, recon)
    d = ev.to_dict()
    assert d["frames"] == 3
    assert (d["truth"], d["reconstructable"], d["found"], d["missed"], d["ghosts"]) == \
        (30, 30, 29, 1, 1)
    assert d["found_reconstructable"] == 29
    assert d["rms_mm"] == pytest.approx(math.sqrt(10 * 9 / 29))
    assert d["max_error_mm"] == pytest.approx(3.0)
    assert d["tolerance_mm"] == pytest.approx(15.0) and d["min_rays"] == 3
    json.dumps(d, allow_nan=False)
    assert [r.frame for r in ev.rows] == [0, 1, 2]
    assert ev.rows[1].missed == 1 and ev.rows[1].ghosts == 1

    table = ev.summary_table()
    assert "missed" in table and "ghosts" in table and "29" in table

    out = tmp_path / "per_frame.csv"
    ev.write_per_frame_csv(out)
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0].keys())[:7] == ["frame", "truth", "reconstructable", "found",
                                        "found_reconstructable", "missed", "ghosts"]
    assert [int(r["found"]) for r in rows] == [10, 9, 10]
    assert float(rows[2]["rms_mm"]) == pytest.approx(3.0)


def test_frames_on_one_side_only():
    X = grid(4)
    truth = [T(0, X), T(2, X), T(5, X)]
    recon = [R(1, X), R(2, X), R(6, X[:2])]
    ev = evaluate(truth, recon)
    rows = {r.frame: r for r in ev.rows}
    assert sorted(rows) == [0, 1, 2, 5, 6]
    assert (rows[0].truth, rows[0].missed, rows[0].ghosts) == (4, 4, 0)
    assert (rows[1].truth, rows[1].found, rows[1].ghosts) == (0, 0, 4)
    assert (rows[2].found, rows[2].missed, rows[2].ghosts) == (4, 0, 0)
    assert (rows[5].missed, rows[6].ghosts) == (4, 2)
    d = ev.to_dict()
    assert (d["truth"], d["found"], d["missed"], d["ghosts"]) == (12, 4, 8, 6)


def test_no_matches_gives_null_rms():
    ev = evaluate([T(0, grid(2))], [])
    d = ev.to_dict()
    assert d["rms_mm"] is None and d["max_error_mm"] is None and d["missed"] == 2
    json.dumps(d, allow_nan=False)
    empty = evaluate([], [])
    assert empty.to_dict()["frames"] == 0


def test_streaming_accepts_generators():
    X = grid(3)
    ev = evaluate((T(f, X) for f in range(50)), (R(f, X) for f in range(0, 50, 2)))
    assert ev.frames == 50 and ev.found == 75 and ev.missed == 75


@pytest.mark.parametrize("side", ["truth", "recon"])
def test_out_of_order_frames_raise(side):
    X = grid(2)
    truth = [T(0, X), T(3, X), T(2, X)] if side == "truth" else [T(0, X)]
    recon = [R(0, X), R(4, X), R(4, X)] if side == "recon" else [R(0, X)]
    with pytest.raises(FormatError) as e:
        evaluate(truth, recon, truth_name="truth.csv", recon_name="out.csv")
    msg = str(e.value)
    assert "\n" not in msg
    if side == "truth":
        assert msg.startswith("truth.csv") and "frame 2" in msg
    else:
        assert msg.startswith("out.csv") and "frame 4" in msg


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_coordinates_raise_format_error(bad):
    X = grid(3)
    Y = X.copy()
    Y[1, 2] = bad
    with pytest.raises(FormatError) as e:
        evaluate([T(7, X)], [R(7, Y)], recon_name="out.csv")
    assert e.value.frame == 7 and str(e.value).startswith("out.csv, frame 7")
    with pytest.raises(FormatError) as e:
        evaluate([T(8, Y)], [R(8, X)], truth_name="truth.csv")
    assert e.value.frame == 8 and str(e.value).startswith("truth.csv, frame 8")
    with pytest.raises(ValueError, match="non-finite"):
        score_frame(X, [3, 3, 3], Y)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"truth_X must be \(N, 3\)"):
        score_frame(np.zeros((3, 2)), [3, 3, 3], np.zeros((0, 3)))
    with pytest.raises(ValueError, match="truth_n_views"):
        score_frame(np.zeros((3, 3)), [3, 3], np.zeros((0, 3)))
    with pytest.raises(ValueError, match="tolerance_m"):
        score_frame(np.zeros((1, 3)), [3], np.zeros((1, 3)), tolerance_m=0.0)
    with pytest.raises(FormatError):
        evaluate([T(0, grid(2))], [SimpleNamespace(frame=0, X=np.zeros((2, 2)))])
    with pytest.raises(ValueError, match="min_rays"):
        evaluate([], [], min_rays=-1)


def test_inputs_not_modified():
    X = grid(5)
    Y = X + 0.001
    X0, Y0 = X.copy(), Y.copy()
    score_frame(X, np.full(5, 3), Y)
    np.testing.assert_array_equal(X, X0)
    np.testing.assert_array_equal(Y, Y0)


def test_speed_846_markers():
    rng = np.random.default_rng(0)
    M = 846
    truth = rng.uniform([-2, -2, 0], [2, 2, 2], (M, 3))
    recon = np.vstack([truth[:840] + rng.normal(0, 0.002, (840, 3)),
                       rng.uniform([-2, -2, 0], [2, 2, 2], (10, 3))])
    n_views = np.full(M, 4)
    s = score_frame(truth, n_views, recon)
    assert s.found >= 835 and s.ghosts <= 15
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        score_frame(truth, n_views, recon)
        times.append(time.perf_counter() - t0)
    # target is well under 5 ms per frame; loose bound for a shared CI box
    assert np.median(times) < 0.025


def test_evaluate_csv_files(tmp_path):
    # The real frame types from the CSV readers go through the merge-join unchanged.
    from distmocap.io.recon import ReconFrame, ReconWriter, iter_recon
    from distmocap.io.truth import TruthFrame, TruthWriter, iter_truth

    X = grid(6)
    with TruthWriter(tmp_path / "truth.csv") as w:
        for f in range(3):
            w.write(TruthFrame(f, [f"m{i}" for i in range(6)], X, [3, 3, 3, 3, 2, 1]))
    with ReconWriter(tmp_path / "recon.csv") as w:
        w.write(ReconFrame(0, X[:5] + 0.002, np.full(5, 3), np.zeros(5)))
        w.write(ReconFrame(2, np.vstack([X, [[3, 3, 3]]]), np.full(7, 3), np.zeros(7)))
    ev = evaluate(iter_truth(tmp_path / "truth.csv"), iter_recon(tmp_path / "recon.csv"))
    d = ev.to_dict()
    assert (d["frames"], d["truth"], d["reconstructable"]) == (3, 18, 12)
    assert (d["found"], d["found_reconstructable"], d["missed"], d["ghosts"]) == (11, 8, 4, 1)
    assert d["rms_mm"] == pytest.approx(math.sqrt(5 * 12 / 11))


def _reference_assignment(rows, cols, cost, n_rows, n_cols):
    """Per connected component (scipy), the Hungarian method on the dense gated matrix."""
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    E = len(rows)
    graph = coo_matrix((np.ones(E), (rows, cols + n_rows)), shape=(n_rows + n_cols,) * 2)
    _, label = connected_components(graph, directed=False)
    chosen = []
    for g in np.unique(label[rows]):
        sel = np.flatnonzero(label[rows] == g)
        ur, ri = np.unique(rows[sel], return_inverse=True)
        uc, ci = np.unique(cols[sel], return_inverse=True)
        gate = (float(cost[sel].max()) + 1.0) * (min(ur.size, uc.size) + 1) * 2.0
        dense = np.full((ur.size, uc.size), gate)
        edge_at = np.full((ur.size, uc.size), -1)
        srt = np.argsort(-cost[sel], kind="stable")
        dense[ri[srt], ci[srt]] = cost[sel][srt]
        edge_at[ri[srt], ci[srt]] = sel[srt]
        r, c = linear_sum_assignment(dense)
        chosen += edge_at[r, c][dense[r, c] < gate].tolist()
    return sorted(chosen)


@pytest.mark.parametrize("seed", range(6))
def test_sparse_assignment_equals_per_component_hungarian(seed):
    """Same edges as the Hungarian method on each connected component (scipy's components),
    repeated edges and equal costs included; one-to-one; refuses out-of-range nodes."""
    from distmocap.assignment import sparse_assignment

    rng = np.random.default_rng(seed)
    n_rows, n_cols, E = 60, 50, 120
    rows = rng.integers(0, n_rows, E)
    cols = rng.integers(0, n_cols, E)
    cost = rng.integers(0, 4, E).astype(float)  # many equal costs
    rows[:10], cols[:10] = rows[10:20], cols[10:20]  # repeated edges
    chosen = sparse_assignment(rows, cols, cost, n_rows, n_cols)
    assert chosen.tolist() == _reference_assignment(rows, cols, cost, n_rows, n_cols)
    assert len(set(rows[chosen])) == len(chosen) == len(set(cols[chosen]))
    with pytest.raises(ValueError):
        sparse_assignment(np.array([n_rows]), np.array([0]), np.array([1.0]), n_rows, n_cols)


@pytest.mark.parametrize("seed", range(8))
def test_sparse_assignment_of_many_small_components_equals_the_hungarian_method(seed):
    """Sparse graphs of mostly one-row, one-column and 2 x 2 components (the settling's: a
    point with two centroids in its gate, two points at one centroid), equal costs and repeated
    edges included: the same edges as the Hungarian method per component."""
    from distmocap.assignment import sparse_assignment

    rng = np.random.default_rng(100 + seed)
    n_rows, n_cols, E = 300, 280, 260
    rows = rng.integers(0, n_rows, E)
    cols = rng.integers(0, n_cols, E)
    cost = rng.integers(0, 3, E).astype(float) if seed % 2 else rng.uniform(0, 9, E)
    rows[:30], cols[:30] = rows[30:60], cols[30:60]  # repeated edges
    chosen = sparse_assignment(rows, cols, cost, n_rows, n_cols)
    assert chosen.tolist() == _reference_assignment(rows, cols, cost, n_rows, n_cols)
