"""Centralized reconstructor (thesis C.1 + C.2) and the kernels it shares with the tree."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from distmocap.geometry.epipolar import fundamental_matrices, sampson_px
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.frame import (Centroids, Hypotheses, concat_hypotheses,
                                         stack_frames)
from distmocap.reconstruct.kernels import (gather_rays, match_pairs, merge_close, refine,
                                           resolve, score_order)
from distmocap.reconstruct.params import ReconstructionParams

from conftest import make_rig, observe, ring_rig, spread_points


def score(points, X, n_views, tol=0.015, min_rays=3):
    """found, missed (reconstructable), ghosts, one-to-one by nearest within tol."""
    if len(points) == 0:
        return 0, int((n_views >= min_rays).sum()), 0
    d, j = cKDTree(X).query(points)
    match = {}
    ghosts = 0
    for i in np.argsort(d):
        if d[i] < tol and j[i] not in match:
            match[j[i]] = i
        else:
            ghosts += 1
    found = np.zeros(len(X), bool)
    found[list(match)] = True
    return int(found.sum()), int(((n_views >= min_rays) & ~found).sum()), ghosts


def run_centralized(rig, cam, uv, **params):
    rec = CentralizedReconstructor(rig, ReconstructionParams(**{"camera_error_px": 0.25, **params}))
    return rec.reconstruct(centroids_from_frame(0, cam, uv, rig))


def test_noise_free_exact_recovery(rng):
    rig = ring_rig(8)
    X = spread_points(rng, 60, [-1, -1, 0.2], [1, 1, 1.8])
    cam, uv, marker, n_views = observe(rig, X)
    res = run_centralized(rig, cam, uv, camera_error_px=0.05)
    pts = res.points
    assert len(pts) == len(X)
    d, j = cKDTree(X).query(pts.X)
    assert d.max() < 1e-6
    assert len(np.unique(j)) == len(X)
    # every ray of a point is a centroid of that marker, and every view was used
    assert np.all(marker[pts.ray_gid] == np.repeat(j, pts.n_rays))
    assert np.array_equal(np.sort(pts.n_rays), np.sort(n_views))
    assert np.all(pts.rms_px < 1e-6)


def test_noisy_recovery_no_ghosts(rng):
    rig = ring_rig(10)
    X = spread_points(rng, 80, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.05)
    cam, uv, marker, n_views = observe(rig, X, sigma_px=0.5, rng=rng)
    res = run_centralized(rig, cam, uv, camera_error_px=0.5)
    found, missed, ghosts = score(res.points.X, X, n_views)
    assert (missed, ghosts) == (0, 0)
    assert res.points.rms_px.max() < 3 * 0.5


def test_markers_on_common_epipolar_plane_give_no_ghosts(rng):
    # cameras A and B lie in the plane y = 0; so do all the markers (none on the baseline z = 2.5):
    # in A and B every marker is
    # on the same epipolar line and every centroid pair of A x B passes the Sampson test
    # (M^2 candidates for M markers). Cameras C and D, off the plane, must sort them out.
    pos = np.array([[-3.0, 0.0, 2.5], [3.0, 0.0, 2.5], [0.5, -3.5, 2.5], [-0.5, 3.5, 2.8]])
    rig = make_rig(pos, np.zeros((4, 3)) + [0, 0, 1.0])
    xs = np.linspace(-0.8, 0.8, 5)
    zs = np.array([0.5, 1.0, 1.6])
    X = np.array([[x, 0.0, z] for x in xs for z in zs])
    cam, uv, marker, n_views = observe(rig, X)
    assert np.all(n_views == 4)
    # the trap is real: all A-B pairs are epipolar-consistent
    F = fundamental_matrices(rig, np.array([[0, 1]]))[0]
    ua = rig.undistort(cam[cam == 0], uv[cam == 0])
    ub = rig.undistort(cam[cam == 1], uv[cam == 1])
    assert (sampson_px(F, ua, ub) < 0.1).all()
    res = run_centralized(rig, cam, uv, camera_error_px=0.1)
    found, missed, ghosts = score(res.points.X, X, n_views)
    assert (found, missed, ghosts) == (len(X), 0, 0)
    assert np.all(res.points.n_rays == 4)


def test_two_cameras_cannot_make_big_points(rng):
    rig = ring_rig(2)
    X = spread_points(rng, 10, [-0.5, -0.5, 0.5], [0.5, 0.5, 1.5])
    cam, uv, _, _ = observe(rig, X)
    assert len(run_centralized(rig, cam, uv, camera_error_px=0.1).points) == 0
    res = run_centralized(rig, cam, uv, camera_error_px=0.1, min_rays_out=2)
    # with two-ray output allowed, C.2 keeps at most one point per centroid
    assert len(np.unique(res.points.ray_gid)) == len(res.points.ray_gid)


def test_empty_and_single_camera_frames():
    rig = ring_rig(4)
    empty = centroids_from_frame(5, np.zeros(0, int), np.zeros((0, 2)), rig)
    rec = CentralizedReconstructor(rig, ReconstructionParams(camera_error_px=0.25))
    assert len(rec.reconstruct(empty).points) == 0
    one = centroids_from_frame(5, np.zeros(3, int), np.full((3, 2), 1000.0), rig)
    assert len(rec.reconstruct(one).points) == 0


def test_pair_order_is_layered_and_skips_disjoint_pairs():
    # two rooms far apart: cameras of different rooms share no volume
    a = ring_rig(4)
    pos = np.concatenate([a.centers, a.centers + [100.0, 0, 0]])
    tgt = np.concatenate([np.tile([0, 0, 1.0], (4, 1)), np.tile([100.0, 0, 1.0], (4, 1))])
    rig = make_rig(pos, tgt, d_max=np.full(8, 10.0))
    rec = CentralizedReconstructor(rig, ReconstructionParams(camera_error_px=0.25, volume=[-6, -6, 0, 106, 6, 3]))
    pairs = rec.pairs
    assert not np.any((pairs[:, 0] < 4) != (pairs[:, 1] < 4))
    # first layer: every camera exactly once
    first = pairs[:4].ravel()
    assert sorted(first) == list(range(8))
    assert len(pairs) == 12


# ---- kernels -----------------------------------------------------------------------------


def test_match_pairs_equals_brute_force_sampson(rng):
    rig = ring_rig(5)
    X = rng.uniform([-1, -1, 0], [1, 1, 2], (40, 3))
    cam, uv, _, _ = observe(rig, X, sigma_px=1.0, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    pairs = np.array([[0, 1], [1, 3], [2, 4]])
    F = fundamental_matrices(rig, pairs)
    ia, ib, pair, err = match_pairs(cent, F, pairs, 2.0, len(rig))
    got = set(zip(ia.tolist(), ib.tolist()))
    want = set()
    for p, (a, b) in enumerate(pairs):
        ra, rb = np.flatnonzero(cent.cam == a), np.flatnonzero(cent.cam == b)
        d = sampson_px(F[p], cent.uv[ra], cent.uv[rb])
        for i, j in zip(*np.nonzero(d < 2.0)):
            want.add((ra[i], rb[j]))
    assert got == want and len(got) > 40
    np.testing.assert_allclose(
        err, [sampson_px(F[p], cent.uv[[i]], cent.uv[[j]])[0, 0] for i, j, p in zip(ia, ib, pair)])
    # only=: the candidates of those pairs, pair indices into the whole list
    ia2, ib2, pair2, _ = match_pairs(cent, F, pairs, 2.0, len(rig), only=[2, 0])
    sel = np.isin(pair, [0, 2])
    assert len(ia2) < len(ia) and set(zip(ia2.tolist(), ib2.tolist(), pair2.tolist())) == \
        set(zip(ia[sel].tolist(), ib[sel].tolist(), pair[sel].tolist()))
    with pytest.raises(ValueError, match="only"):
        match_pairs(cent, F, pairs, 2.0, len(rig), only=[3])


def test_match_pairs_never_crosses_frames(rng):
    rig = ring_rig(3)
    X = rng.uniform([-1, -1, 0], [1, 1, 2], (10, 3))
    cam, uv, _, _ = observe(rig, X)
    f0 = centroids_from_frame(0, cam, uv, rig)
    f1 = centroids_from_frame(1, cam, uv, rig, gid_offset=len(cam))
    batch = Centroids(np.r_[f0.frame, f1.frame], np.r_[f0.cam, f1.cam], np.r_[f0.uv, f1.uv],
                      np.r_[f0.gid, f1.gid])
    pairs = np.array([[0, 1]])
    ia, ib, _, _ = match_pairs(batch, fundamental_matrices(rig, pairs), pairs, 0.5, 3)
    assert np.all(batch.frame[ia] == batch.frame[ib])
    single = match_pairs(f0, fundamental_matrices(rig, pairs), pairs, 0.5, 3)[0]
    assert len(ia) == 2 * len(single)


def hyp_from(rig, X_list, ray_sets, cent):
    """Hypotheses with rays = rows of `cent` per hypothesis, triangulated (X_list is ignored
    unless a hypothesis cannot be triangulated)."""
    ptr = np.r_[0, np.cumsum([len(r) for r in ray_sets])]
    rows = np.concatenate([np.asarray(r, int) for r in ray_sets])
    h = Hypotheses(np.zeros(len(X_list), np.int64), np.asarray(X_list, float),
                   np.zeros(len(X_list)), ptr, cent.gid[rows], cent.cam[rows], cent.uv[rows])
    return refine(h, rig.P, np.inf, max_drop=0)


def test_gather_rays_takes_nearest_free_centroid_within_radius():
    rig = ring_rig(4)
    X = np.array([[0.0, 0.0, 1.0]])
    cam, uv, _, _ = observe(rig, X)
    cent = centroids_from_frame(0, cam, uv, rig)
    # a decoy 3 px away in camera 2 and a far one in camera 3
    decoy = Centroids(np.zeros(2, np.int64), np.array([2, 3], np.int32),
                      cent.uv[[2, 3]] + [[3.0, 0.0], [50.0, 0.0]], np.array([10, 11]))
    table = Centroids(np.r_[cent.frame, decoy.frame], np.r_[cent.cam, decoy.cam],
                      np.r_[cent.uv, decoy.uv], np.r_[cent.gid, decoy.gid])
    hyp = hyp_from(rig, X, [[0, 1]], table)
    owner, rows, dist = gather_rays(hyp, table, rig, radius_px=1.0)
    assert sorted(table.gid[rows]) == [2, 3]
    assert dist.max() < 1e-6
    # centroid of camera 2 already taken: the decoy is too far at radius 1 px, near enough at 4
    free = table.take(np.array([0, 1, 3, 4, 5]))
    owner, rows, _ = gather_rays(hyp, free, rig, radius_px=1.0)
    assert sorted(free.gid[rows]) == [3]
    owner, rows, _ = gather_rays(hyp, free, rig, radius_px=4.0)
    assert sorted(free.gid[rows]) == [3, 10]
    # restricted to other cameras
    owner, rows, _ = gather_rays(hyp, table, rig, 1.0, cameras=np.array([0, 0, 0, 1], bool))
    assert sorted(table.gid[rows]) == [3]


def reference_resolve(rig, cent, hyps, min_rays):
    """Sequential C.2, one hypothesis at a time: best (rays, RMS residual, index) first; a
    hypothesis that lost rays is re-triangulated from the rest and re-queued."""
    from distmocap.geometry.triangulate import rms_residual, triangulate

    def rms(rows):
        rows = np.asarray(sorted(rows))
        _, res = triangulate(rig.P, np.array([0, len(rows)]), cent.cam[rows], cent.uv[rows])
        return float(rms_residual(res, np.array([0, len(rows)]))[0])

    queue = [(set(r), rms(r), i) for i, r in enumerate(hyps) if len(r) >= min_rays]
    claimed, accepted = set(), []
    while queue:
        queue = [(r - claimed, e if not (r & claimed) else None, i) for r, e, i in queue]
        queue = [(r, rms(r) if e is None else e, i) for r, e, i in queue if len(r) >= min_rays]
        if not queue:
            break
        queue.sort(key=lambda q: (-len(q[0]), q[1], q[2]))
        r, _, i = queue.pop(0)
        accepted.append(frozenset(r))
        claimed |= r
    return accepted


def test_resolve_follows_c2_rules(rng):
    rig = ring_rig(6)
    X = spread_points(rng, 3, [-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], min_sep=0.3)
    cam, uv, marker, _ = observe(rig, X)
    cent = centroids_from_frame(0, cam, uv, rig)
    m0, m1, m2 = (np.flatnonzero(marker == k) for k in range(3))
    # h0: BIG with all of marker 0 (6 rays); h1: marker 1 with one stolen ray of marker 0;
    # h2: marker 2 with two of marker 1's rays: after h1 takes them h2 drops to its own rays
    h = hyp_from(rig, [X[0], X[1], X[2]],
                 [m0, np.r_[m1[:4], m0[:1]], np.r_[m2[:2], m1[:2]]], cent)
    acc, dem, claimed = resolve(h, rig.P, min_rays=3)
    sets = [set(acc.ray_gid[acc.ray_ptr[i]:acc.ray_ptr[i + 1]]) for i in range(len(acc))]
    assert set(cent.gid[m0]) in sets                 # BIG accepted as it was
    assert set(cent.gid[m1[:4]]) in sets             # lost the stolen ray, re-triangulated
    assert len(acc) == 2                             # h2 fell below 3 rays
    assert len(dem) == 1 and set(dem.ray_gid) == set(cent.gid[m2[:2]])
    # re-triangulated position of h1 is exact again without the wrong ray
    i1 = [k for k, s in enumerate(sets) if s == set(cent.gid[m1[:4]])][0]
    np.testing.assert_allclose(acc.X[i1], X[1], atol=1e-6)
    # with two-ray points allowed h2 is accepted too; below two rays a point is deleted
    acc2, _, _ = resolve(h, rig.P, min_rays=2)
    assert len(acc2) == 3
    all_gids = acc2.ray_gid
    assert len(np.unique(all_gids)) == len(all_gids)
    h_one = hyp_from(rig, [X[1], X[1]], [m1, np.r_[m1[:5], m2[:1]]], cent)
    acc3, dem3, _ = resolve(h_one, rig.P, min_rays=2)
    assert len(acc3) == 1 and len(dem3) == 0


@pytest.mark.parametrize("seed", range(6))
def test_resolve_matches_sequential_reference(seed):
    rng = np.random.default_rng(seed)
    rig = ring_rig(8)
    X = spread_points(rng, 12, [-1, -1, 0.3], [1, 1, 1.7], min_sep=0.1)
    cam, uv, marker, _ = observe(rig, X, sigma_px=0.3, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    # random hypotheses over random ray subsets of one marker each
    hyps, pts = [], []
    for _ in range(25):
        m = rng.integers(len(X))
        rows = np.flatnonzero(marker == m)
        k = rng.integers(2, len(rows) + 1)
        hyps.append(np.sort(rng.choice(rows, k, replace=False)))
        pts.append(X[m])
    h = hyp_from(rig, pts, hyps, cent)
    want = {frozenset(cent.gid[sorted(r)].tolist()) for r in reference_resolve(rig, cent, hyps, 3)}
    for max_passes in (64, 1, 0):  # 0: one hypothesis at a time from the start
        acc, dem, claimed = resolve(h, rig.P, min_rays=3, max_passes=max_passes)
        got = {frozenset(acc.ray_gid[acc.ray_ptr[i]:acc.ray_ptr[i + 1]].tolist())
               for i in range(len(acc))}
        assert got == want
        assert sorted(claimed.tolist()) == sorted(acc.ray_gid.tolist())
        assert (dem.n_rays >= 2).all() and (dem.n_rays < 3).all()


def test_merge_close_merges_split_marker_and_keeps_neighbours(rng):
    rig = ring_rig(8)
    X = np.array([[0.0, 0.0, 1.0], [0.008, 0.0, 1.0], [0.3, 0.0, 1.0]])
    cam, uv, marker, _ = observe(rig, X)
    cent = centroids_from_frame(0, cam, uv, rig)
    m0 = np.flatnonzero(marker == 0)
    m1 = np.flatnonzero(marker == 1)
    m2 = np.flatnonzero(marker == 2)
    # marker 0 split in two halves; marker 1 is 8 mm away (closer than the 1 cm radius)
    h = hyp_from(rig, [X[0], X[0], X[1], X[2]], [m0[:4], m0[4:], m1, m2], cent)
    merged, n = merge_close(h, rig.P, 0.01, max_residual_px=0.5)
    assert n == 1
    assert len(merged) == 3
    counts = sorted(merged.n_rays.tolist())
    assert counts == [8, 8, 8]
    i0 = np.argmin(np.linalg.norm(merged.X - X[0], axis=1))
    assert set(merged.ray_gid[merged.ray_ptr[i0]:merged.ray_ptr[i0 + 1]]) == set(cent.gid[m0])
    # even without a residual limit markers 0 and 1 stay apart: they hold different centroids
    # of the same cameras, which one marker cannot
    merged_blind, n_blind = merge_close(h, rig.P, 0.01)
    assert n_blind == 1 and len(merged_blind) == 3


def test_merge_close_chi2_rejects_distinct_markers_with_disjoint_cameras():
    rig = ring_rig(8)
    X = np.array([[0.0, 0.0, 1.0], [0.006, 0.0, 1.0]])
    cam, uv, marker, _ = observe(rig, X)
    cent = centroids_from_frame(0, cam, uv, rig)
    m0 = np.flatnonzero(marker == 0)
    m1 = np.flatnonzero(marker == 1)
    # marker 0 seen by the first four cameras only, marker 1 by the last four: no camera
    # conflict; 6 mm apart at ~4 m is about 1.5 px, within a 3 px residual limit
    h = hyp_from(rig, [X[0], X[1]], [m0[:4], m1[4:]], cent)
    _, n_loose = merge_close(h, rig.P, 0.02, max_residual_px=3.0)
    assert n_loose == 1
    # the chi-square test with the true centroid error (0.1 px) sees two points
    _, n = merge_close(h, rig.P, 0.02, max_residual_px=3.0, sigma_px=0.1)
    assert n == 0


def test_merge_close_sides_only_across():
    rig = ring_rig(8)
    X = np.array([[0.0, 0.0, 1.0]])
    cam, uv, _, _ = observe(rig, X)
    cent = centroids_from_frame(0, cam, uv, rig)
    h = hyp_from(rig, [X[0]] * 3, [[0, 1], [2, 3], [4, 5]], cent)
    merged, n = merge_close(h, rig.P, 0.01, side=np.array([0, 0, 0]))
    assert n == 0
    merged, n = merge_close(h, rig.P, 0.01, side=np.array([0, 0, 1]))
    # one-to-one across the sides: one left hypothesis takes the right one, the other stays
    assert n == 1 and sorted(merged.n_rays.tolist()) == [2, 4]


def test_score_order_rays_then_residual():
    h = Hypotheses(np.zeros(3, np.int64), np.zeros((3, 3)), np.array([0.5, 0.1, 0.2]),
                   np.array([0, 3, 6, 10]), np.arange(10), np.arange(10, dtype=np.int32) % 4,
                   np.zeros((10, 2)))
    assert score_order(h).tolist() == [2, 1, 0]


@pytest.mark.parametrize("n", [0, 1, 2, 7, 64, 333])
def test_compiled_sorts_are_stable_and_give_the_numpy_orders(n):
    # one merge sort per comparator (kernels.sort.merge_sort_by): ties keep their positions
    from distmocap.reconstruct.kernels import rank_by_score, slot_x_order

    rng = np.random.default_rng(n)
    slot = rng.integers(0, 3, n).astype(np.int64)
    x = rng.integers(0, 5, n).astype(float)  # many ties
    np.testing.assert_array_equal(slot_x_order(slot, x), np.lexsort((x, slot)))
    H = 2 * n + 1
    rays = rng.integers(2, 6, H).astype(np.int64)
    rms = rng.choice([0.1, 0.2, np.nan, np.inf], H)
    q = rng.permutation(H)[:n].astype(np.int64)
    key = np.where(np.isfinite(rms), rms, np.inf)
    want = np.lexsort((q, key[q], -rays[q]))  # more rays, smaller rms, lower index
    np.testing.assert_array_equal(rank_by_score(q, rays, rms), want)


def test_stack_frames_keeps_every_gid_apart_and_says_by_how_much():
    a = Centroids(np.full(3, 7), np.array([0, 1, 2], np.int32), np.zeros((3, 2)), [0, 5, 2])
    empty = Centroids.empty()
    b = Centroids(np.full(2, 9), np.array([1, 1], np.int32), np.ones((2, 2)), [0, 1])
    cent, offsets = stack_frames([a, empty, b])
    assert offsets == [0, 6, 6]  # an empty frame shifts nothing
    assert cent.frame.tolist() == [7, 7, 7, 9, 9] and cent.gid.tolist() == [0, 5, 2, 6, 7]
    assert np.array_equal(cent.uv[3:], b.uv)
    assert stack_frames([])[1] == [] and len(stack_frames([empty])[0]) == 0


def test_concat_and_take_keep_rays_with_their_points():
    h = Hypotheses(np.array([1, 1, 2]), np.eye(3), np.zeros(3), np.array([0, 2, 5, 6]),
                   np.arange(6), np.arange(6, dtype=np.int32), np.arange(12.0).reshape(6, 2))
    t = h.take(np.array([2, 0]))
    assert t.ray_gid.tolist() == [5, 0, 1] and t.ray_ptr.tolist() == [0, 1, 3]
    c = concat_hypotheses([t, h])
    assert c.ray_ptr.tolist() == [0, 1, 3, 5, 8, 9] and len(c) == 5


def test_by_frame_groups_a_batch_by_frame_keeping_each_frames_order():
    from distmocap.reconstruct.frame import by_frame

    h = Hypotheses(np.array([3, 1, 3, 1, 2]), np.arange(15.0).reshape(5, 3), np.arange(5.0),
                   np.array([0, 2, 3, 5, 6, 8]), np.arange(8), np.arange(8, dtype=np.int32),
                   np.arange(16.0).reshape(8, 2))
    side = np.array([0, 0, 1, 1, 1])
    s, sd = by_frame(h, side)
    assert s.frame.tolist() == [1, 1, 2, 3, 3] and s.rms_px.tolist() == [1, 3, 4, 0, 2]
    assert sd.tolist() == [0, 1, 1, 0, 1]
    assert s.ray_gid.tolist() == [2, 5, 6, 7, 0, 1, 3, 4]  # rays travel with their points
    one = h.take(np.array([1, 3]))
    assert by_frame(one)[0] is one  # in frame order already: untouched


def test_refine_fit_test_drops_a_wrong_ray_inside_the_residual_gate(rng):
    rig = ring_rig(10)
    X = np.array([[0.0, 0.0, 1.0], [0.02, 0.01, 1.0]])
    cam, uv, marker, _ = observe(rig, X, sigma_px=0.2, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    m0 = np.flatnonzero(marker == 0)
    m1 = np.flatnonzero(marker == 1)
    # marker 0 with its own rays but one camera's centroid taken from marker 1 (~4 px away)
    rows = np.r_[m0[:-1], m1[-1:]]
    h = Hypotheses(np.zeros(1, np.int64), X[:1], np.zeros(1), np.array([0, len(rows)]),
                   cent.gid[rows], cent.cam[rows], cent.uv[rows])
    loose = refine(h, rig.P, outlier_px=10.0)
    assert loose.n_rays[0] == len(rows)          # every residual is inside a 10 px gate
    tested = refine(h, rig.P, outlier_px=10.0, sigma_px=0.2)
    assert tested.n_rays[0] == len(rows) - 1     # the fit is not one marker: the stolen ray goes
    assert set(tested.ray_gid) == set(cent.gid[m0[:-1]])
    assert np.linalg.norm(tested.X[0] - X[0]) < np.linalg.norm(loose.X[0] - X[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refine_only_flagged_equals_refine_of_all(seed):
    """refine(only=mask) re-triangulates the flagged hypotheses and keeps the others (refined
    already) in place: exactly refine of all, also when flagged ones drop rays or vanish."""
    rng = np.random.default_rng(seed)
    rig = ring_rig(8)
    X = spread_points(rng, 30, [-1.0, -1.0, 0.2], [1.0, 1.0, 1.8])
    cam, uv, marker, _ = observe(rig, X, sigma_px=0.3, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    sets, flagged = [], []
    for m in range(len(X)):
        own = rng.permutation(np.flatnonzero(marker == m))
        if len(own) < 3:
            continue
        sets.append(own[:2])                     # a two-ray point, refined below
        flagged.append(False)
        rays = own[:1 if rng.random() < 0.2 else int(rng.integers(2, len(own)))]
        other = np.flatnonzero((marker != m) & ~np.isin(cent.cam, cent.cam[rays]))
        if len(rays) > 1 and len(other) and rng.random() < 0.5:  # a wrong ray to drop
            rays = np.r_[rays, rng.choice(other)]
        sets.append(rays)                        # raw: one ray (vanishes) or several
        flagged.append(True)
    ptr = np.r_[0, np.cumsum([len(r) for r in sets])]
    rows = np.concatenate(sets)
    H = len(sets)
    h = Hypotheses(np.zeros(H, np.int64), np.zeros((H, 3)), np.zeros(H), ptr, cent.gid[rows],
                   cent.cam[rows], cent.uv[rows])
    flagged = np.array(flagged)
    done = refine(h.take(~flagged), rig.P, 5.0)
    assert len(done) == (~flagged).sum()
    order = rng.permutation(H)
    h = concat_hypotheses([done, h.take(flagged)]).take(order)
    flagged = np.r_[np.zeros(len(done), bool), np.ones(flagged.sum(), bool)][order]
    ref = refine(h, rig.P, 5.0, max_drop=2)
    assert len(ref) < H and ref.ray_ptr[-1] < h.ray_ptr[-1] - (H - len(ref))  # drops, removals
    for mask in (flagged, np.ones(H, bool), flagged | (rng.random(H) < 0.5)):
        got = refine(h, rig.P, 5.0, max_drop=2, only=mask)
        for name in ("frame", "X", "rms_px", "ray_ptr", "ray_gid", "ray_cam", "ray_uv"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
        # return_kept names the input hypotheses that the output holds, in order: the ones
        # that refined alone do not vanish, each keeping a subset of its own rays
        got, kept = refine(h, rig.P, 5.0, max_drop=2, only=mask, return_kept=True)
        alone = np.array([len(refine(h.take([k]), rig.P, 5.0, max_drop=2)) for k in range(H)])
        np.testing.assert_array_equal(kept, alone == 1)
        for i, k in enumerate(np.flatnonzero(kept)):
            assert set(got.ray_gid[got.ray_ptr[i]:got.ray_ptr[i + 1]]) <= \
                set(h.ray_gid[h.ray_ptr[k]:h.ray_ptr[k + 1]])
    assert refine(done, rig.P, 5.0, only=np.zeros(len(done), bool)) is done


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_nearest_neighbours_equal_kdtree_query(seed):
    """merge_close's neighbour sweep finds what a KD-tree query for k neighbours finds: the
    nearest other point (of the other side) within the radius, if among the k nearest."""
    from distmocap.reconstruct.kernels.cluster import _nearest_neighbours
    from distmocap.reconstruct.kernels.slots import _frame_offset_points
    rng = np.random.default_rng(seed)
    H = 400
    centres = rng.uniform(-1, 1, (40, 3))
    X = centres[rng.integers(0, 40, H)] + rng.normal(0, 0.01, (H, 3))  # clusters: k binds
    frame = rng.integers(0, 3, H) * 5
    hyp = Hypotheses(frame, X, np.zeros(H), np.zeros(H + 1, np.int64), np.zeros(0, np.int64),
                     np.zeros(0, np.int32), np.zeros((0, 2)))
    side = rng.integers(0, 2, H)
    Y = _frame_offset_points(X, frame)
    for radius, k, sd in ((0.02, 9, side), (0.02, 3, None), (0.05, 9, None), (0.005, 2, side)):
        d, j = cKDTree(Y).query(Y, k=k, distance_upper_bound=radius)
        valid = np.isfinite(d) & (j != np.arange(H)[:, None])
        if sd is not None:
            valid &= sd[np.where(valid, j, 0)] != sd[:, None]
        has = valid.any(axis=1)
        ref = np.where(has, j[np.arange(H), np.argmax(valid, axis=1)], -1)
        got = _nearest_neighbours(hyp, radius, k, sd)
        assert 0 < (ref >= 0).sum() < H
        np.testing.assert_array_equal(got, ref)


# --- integer sets (distmocap.reconstruct.intsets) -----------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from distmocap.reconstruct import intsets  # noqa: E402

_ids = st.one_of(
    st.lists(st.integers(0, 50), max_size=60),                      # dense: the table path
    st.lists(st.integers(-3, 10 ** 12), max_size=30),               # sparse: numpy's path
    st.lists(st.integers(10 ** 6, 10 ** 6 + 200000), max_size=40),  # offset range
)


@settings(max_examples=300, deadline=None)
@given(_ids, _ids)
def test_intsets_equal_numpy(a, b):
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    np.testing.assert_array_equal(intsets.isin(a, b), np.isin(a, b))
    np.testing.assert_array_equal(intsets.unique(a), np.unique(a))
    values, inverse = intsets.unique_inverse(a)
    want_values, want_inverse = np.unique(a, return_inverse=True)
    np.testing.assert_array_equal(values, want_values)
    np.testing.assert_array_equal(inverse, want_inverse.ravel())
    assert intsets.has_duplicates(a) == (len(np.unique(a)) != len(a))
    assert intsets.unique(a).dtype == a.dtype


@settings(max_examples=300, deadline=None)
@given(_ids, _ids)
def test_intsets_lookup_finds_each_querys_key(keys, queries):
    keys = np.unique(np.asarray(keys, dtype=np.int64))[::-1].copy()  # distinct, not sorted
    queries = np.asarray(queries, dtype=np.int64)
    values = np.arange(len(keys), dtype=np.int64) * 7 + 3
    where = {k: v for k, v in zip(keys.tolist(), values.tolist())}
    want = np.array([where.get(q, -1) for q in queries.tolist()], dtype=np.int64)
    got = intsets.lookup(keys, values, queries)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)


def test_intsets_refuse_floats():
    with pytest.raises(TypeError, match="integer ids"):
        intsets.isin(np.array([0.5]), np.array([1]))


# --------------------------------------------------------------------------------------------
# borrow: a marker whose centroid a stronger point took
# --------------------------------------------------------------------------------------------

from distmocap.geometry.camera import project_ideal, rays  # noqa: E402
from distmocap.reconstruct.stages import borrow  # noqa: E402


def _behind_on_ray(rig, cam, X, offset_px, back_m):
    """A point `back_m` nearer camera `cam` than X, projecting `offset_px` (u) away from X."""
    uv = project_ideal(X, rig.P[cam]) + [offset_px, 0.0]
    origin, direction = rays(rig, np.array([cam]), uv[None])
    depth = np.linalg.norm(X - rig.centers[cam])
    return origin[0] + direction[0] * (depth - back_m)


def _lending_scene(offset_px, b_cams, a_rays):
    """Marker A seen by cameras `a_rays`; marker B behind A's ray in camera 0, seen by `b_cams`.

    Camera 0 does not see A; B's centroid in camera 0 lies `offset_px` from A's projection and is
    held by A's point (as a greedy claim leaves it). Returns rig, centroid table, A's point
    (Hypotheses), the two markers and B's rows.
    """
    rig = ring_rig(8)
    A = np.array([0.0, 0.0, 1.0])
    B = _behind_on_ray(rig, 0, A, offset_px, 0.6)
    cam_a, uv_a, _, _ = observe(rig, A[None])
    cam_b, uv_b, _, _ = observe(rig, B[None])
    keep_a, keep_b = np.isin(cam_a, a_rays) & (cam_a != 0), np.isin(cam_b, b_cams)
    cam = np.r_[cam_a[keep_a], cam_b[keep_b]]
    uv = np.r_[uv_a[keep_a], uv_b[keep_b]]
    cent = centroids_from_frame(0, cam, uv, rig)
    n_a = int(keep_a.sum())
    b_rows = np.arange(n_a, len(cent))
    b_in_0 = b_rows[cent.cam[b_rows] == 0]
    point_a = hyp_from(rig, [A], [np.r_[np.arange(n_a), b_in_0]], cent)
    return rig, cent, point_a, A, B, b_rows


def _all_pairs(rig):
    a, b = np.triu_indices(len(rig), 1)
    pairs = np.stack([a, b], axis=1).astype(np.int64)
    return pairs, fundamental_matrices(rig, pairs)


def test_borrow_returns_a_centroid_the_stronger_point_took():
    params = ReconstructionParams(camera_error_px=0.5)
    # B's centroid in camera 0 is 1.4 px (2.8 sigma) from A's projection, inside A's 1.5 px gate
    rig, cent, point_a, A, B, b_rows = _lending_scene(1.4, [0, 3, 5], [1, 2, 3, 4, 5, 6, 7])
    assert point_a.n_rays[0] == 8
    pairs, F = _all_pairs(rig)
    out, n = borrow(point_a, cent, rig, params, pairs, F)
    assert n == 1 and len(out) == 2
    d, j = cKDTree(np.stack([A, B])).query(out.X)
    assert sorted(j) == [0, 1] and d.max() < 1e-6
    b_point = out.take(j == 1)
    assert sorted(b_point.ray_gid) == sorted(cent.gid[b_rows])
    # A lent the centroid: it keeps its own seven rays, and no centroid is in two points
    assert out.n_rays[j == 0][0] == 7
    assert len(np.unique(out.ray_gid)) == len(out.ray_gid)


@pytest.mark.parametrize("case", ["fits the lender", "lender too weak", "nothing free"])
def test_borrow_refuses(case):
    params = ReconstructionParams(camera_error_px=0.5)
    offset, a_rays, b_cams = 1.4, [1, 2, 3, 4, 5, 6, 7], [0, 3, 5]
    if case == "fits the lender":  # 0.5 px (1 sigma): as likely A's own centroid as B's
        offset = 0.5
    if case == "lender too weak":  # A holds exactly min_rays with the centroid
        a_rays = [2, 4]
    if case == "nothing free":
        b_cams = [0]
    rig, cent, point_a, A, B, b_rows = _lending_scene(offset, b_cams, a_rays)
    pairs, F = _all_pairs(rig)
    out, n = borrow(point_a, cent, rig, params, pairs, F)
    assert n == 0
    assert len(out) == 1 and sorted(out.ray_gid) == sorted(point_a.ray_gid)


def test_thesis_scene_marker_whose_centroid_a_neighbour_took():
    # thesis-256, seed 5, 0.25 px: marker 15 is seen by cameras 10, 145 and 168; camera 168
    # does not see marker 21, whose projection there falls within 0.75 px of marker 15's
    # centroid, so marker 21's point (seven rays) takes it and marker 15 stays with two free
    # centroids. `borrow` gives it back: every reconstructable marker is found, no ghost.
    # (With rounds of 200 000 centroid combinations, marker 21's point is accepted before marker
    # 15 is tried; with the smaller default rounds marker 15 is found first.)
    from pathlib import Path

    from distmocap.scene.scenarios import generate_scene, load_scene_config

    config = Path(__file__).resolve().parents[1] / "configs" / "thesis-256.toml"
    scene = generate_scene(load_scene_config(config, {"seed": 5, "frames": 1,
                                                      "detection": {"noise_px": 0.25}}))
    fr = scene.frame(0)
    assert fr.n_views[15] == 3
    res = run_centralized(scene.rig, fr.cam, fr.uv, camera_error_px=0.25, pair_budget=200_000)
    assert res.stats["borrowed"] >= 1
    found, missed, ghosts = score(res.points.X, fr.X, fr.n_views)
    assert (missed, ghosts) == (0, 0)


def reference_gather(hyp, cent, rig, radius, nearest, skip_held, cameras):
    """Brute force `gather_rays` (grid None): every (hypothesis, camera) in order, the centroids
    of that camera and frame within the radius in (u, row) order; nearest: the one at the
    smallest distance, the last in that order among equals."""
    out = []
    uv_all, depth = rig.project(hyp.X, distorted=False)
    for h in range(len(hyp)):
        for c in range(len(rig)):
            held = c in hyp.ray_cam[hyp.ray_ptr[h]:hyp.ray_ptr[h + 1]]
            if not cameras[c] or (skip_held and held):
                continue
            rng_m = np.linalg.norm(hyp.X[h] - rig.centers[c])
            if not depth[c, h] > 0 or rng_m < rig.d_min[c] or rng_m > rig.d_max[c]:
                continue
            u, v = uv_all[c, h]
            rows = np.flatnonzero((cent.cam == c) & (cent.frame == hyp.frame[h]))
            rows = rows[np.lexsort((rows, cent.uv[rows, 0]))]
            du, dv = cent.uv[rows, 0] - u, cent.uv[rows, 1] - v
            d2 = du * du + dv * dv
            hit = (cent.uv[rows, 0] >= u - radius) & (cent.uv[rows, 0] <= u + radius) & \
                (d2 <= radius * radius)
            rows, d2 = rows[hit], d2[hit]
            if nearest and len(rows):
                k = np.flatnonzero(d2 == d2.min())[-1]
                rows, d2 = rows[k:k + 1], d2[k:k + 1]
            out += [(h, int(r), float(np.sqrt(d))) for r, d in zip(rows, d2)]
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gather_rays_equals_brute_force(seed):
    """The cell-grid search finds exactly the brute-force hits, in the same order, ties (repeated
    centroids) included, never across frames, skipping held and masked cameras."""
    rng = np.random.default_rng(seed)
    rig = ring_rig(6)
    X = spread_points(rng, 40, [-1.0, -1.0, 0.2], [1.0, 1.0, 1.8])
    cam, uv, _, _ = observe(rig, X, sigma_px=0.3, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    # a second frame, repeated centroids (ties), and centroids scattered around the projections
    extra = rng.integers(0, len(cent), 30)
    jitter = rng.normal(0, 2.0, (30, 2)) * (rng.random((30, 1)) < 0.7)
    cam2 = np.r_[cent.cam, cent.cam[extra], cent.cam]
    uv2 = np.r_[cent.uv, cent.uv[extra] + jitter, cent.uv + 0.5]
    frame2 = np.r_[np.zeros(len(cent) + 30, np.int64), np.full(len(cent), 7)]
    table = Centroids(frame2, cam2, uv2, np.arange(len(cam2)))
    Xh = np.r_[X, X + rng.normal(0, 0.002, X.shape)]
    n_rays = rng.integers(0, 4, len(Xh))
    ray_cam = rng.integers(0, len(rig), n_rays.sum()).astype(np.int32)
    hyp = Hypotheses(np.r_[np.zeros(len(X), np.int64), np.full(len(X), 7)], Xh,
                     np.zeros(len(Xh)), np.r_[0, np.cumsum(n_rays)], np.zeros(len(ray_cam)),
                     ray_cam, np.zeros((len(ray_cam), 2)))
    cases = [(r, nearest, skip, cams) for r in (0.5, 3.0, 40.0) for nearest in (True, False)
             for skip, cams in ((False, None), (True, np.arange(6) != 2))]
    for radius, nearest, skip_held, cameras in cases:
        owner, rows, dist = gather_rays(hyp, table, rig, radius, skip_held=skip_held,
                                        nearest=nearest, cameras=cameras)
        ref = reference_gather(hyp, table, rig, radius, nearest, skip_held,
                               np.ones(6, bool) if cameras is None else cameras)
        assert len(ref) > 0
        assert list(zip(owner.tolist(), rows.tolist())) == [(h, r) for h, r, _ in ref]
        np.testing.assert_allclose(dist, [d for _, _, d in ref], rtol=1e-9, atol=1e-9)
        # `only`: the hits of the flagged hypotheses, nothing of the others
        only = rng.random(len(Xh)) < 0.5
        o2, r2, _ = gather_rays(hyp, table, rig, radius, skip_held=skip_held, nearest=nearest,
                                cameras=cameras, only=only)
        assert list(zip(o2.tolist(), r2.tolist())) == [(h, r) for h, r, _ in ref if only[h]]


@pytest.mark.parametrize("seed", [0, 1])
def test_nearest_and_carried_hits_equal_a_fresh_search(seed):
    """The nearest hits taken from an all-hits search are what nearest=True finds; hits carried
    over to moved, dropped and reordered points are what a new search finds."""
    from distmocap.reconstruct.kernels.gather import _nearest_hits, carry_hits

    rng = np.random.default_rng(seed)
    rig = ring_rig(6)
    X = spread_points(rng, 60, [-1.0, -1.0, 0.2], [1.0, 1.0, 1.8])
    cam, uv, _, _ = observe(rig, X, sigma_px=0.3, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    cent = Centroids(np.zeros(2 * len(cent), np.int64), np.r_[cent.cam, cent.cam],
                     np.r_[cent.uv, cent.uv + rng.normal(0, 1.0, cent.uv.shape)],
                     np.arange(2 * len(cent)))  # neighbours within the radius
    hyp = Hypotheses(np.zeros(len(X), np.int64), X, np.zeros(len(X)), np.zeros(len(X) + 1, int),
                     np.zeros(0), np.zeros(0, np.int32), np.zeros((0, 2)))
    radius = 3.0
    hits = gather_rays(hyp, cent, rig, radius, skip_held=False, nearest=False)
    near = gather_rays(hyp, cent, rig, radius, skip_held=False, nearest=True)
    pick = _nearest_hits(hits[0], cent.cam[hits[1]].astype(np.int64), hits[2])
    assert len(pick) < len(hits[0])  # some cameras hold several hits
    for a, b in zip(near, hits):
        np.testing.assert_array_equal(a, b[pick])
    # after: a permutation of most points, a few moved by 5 mm
    source = rng.permutation(len(X))[:50]
    moved = rng.random(50) < 0.3
    X_after = X[source] + np.where(moved[:, None], 0.005, 0.0)
    after = Hypotheses(np.zeros(50, np.int64), X_after, np.zeros(50), np.zeros(51, int),
                       np.zeros(0), np.zeros(0, np.int32), np.zeros((0, 2)))
    asked = []

    def hits_of(only):
        asked.append(only.copy())
        return gather_rays(after, cent, rig, radius, skip_held=False, nearest=False, only=only)

    got = carry_hits(hits, hyp, after, source, hits_of)
    np.testing.assert_array_equal(asked[0], moved)  # only the moved ones are searched again
    fresh = gather_rays(after, cent, rig, radius, skip_held=False, nearest=False)
    for a, b in zip(got, fresh):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_dedupe_close_equals_connected_components(seed):
    """One member per connected component of the "at most radius apart, same frame" graph (the
    lowest priority, the lower index among equal priorities), as scipy's components find them."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from distmocap.reconstruct.kernels import dedupe_close

    rng = np.random.default_rng(seed)
    centres = rng.uniform(-1, 1, (30, 3))
    X = centres[rng.integers(0, 30, 300)] + rng.normal(0, 0.006, (300, 3))
    X[:20] = X[20:40]  # coincident points
    frame = rng.integers(3, 6, 300)
    priority = rng.integers(0, 5, 300).astype(float)  # many ties
    priority[rng.random(300) < 0.05] = np.nan
    hyp = Hypotheses(frame, X, np.zeros(300), np.zeros(301, np.int64), np.zeros(0, np.int64),
                     np.zeros(0, np.int32), np.zeros((0, 2)))
    radius = 0.01
    d = np.linalg.norm(X[:, None] - X[None], axis=2)
    i, j = np.nonzero((d <= radius) & (frame[:, None] == frame[None]))
    _, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(300, 300)),
                                    directed=False)
    expect = [min(np.flatnonzero(label == g),
                  key=lambda k: (np.isnan(priority[k]), np.nan_to_num(priority[k]), k))
              for g in range(label.max() + 1)]
    assert label.max() + 1 < 200  # clusters did form
    assert dedupe_close(hyp, radius, priority).tolist() == sorted(expect)


def test_add_rays_appends_in_given_order():
    """Each hypothesis keeps its rays and gets the new ones after them, in the order given."""
    from distmocap.reconstruct.kernels import add_rays

    rng = np.random.default_rng(5)
    cent = Centroids(np.zeros(50, np.int64), rng.integers(0, 8, 50), rng.normal(0, 100, (50, 2)),
                     np.arange(100, 150))
    n_rays = rng.integers(0, 4, 12)
    old = rng.integers(0, 50, n_rays.sum())
    hyp = Hypotheses(np.zeros(12, np.int64), rng.normal(size=(12, 3)), np.zeros(12),
                     np.r_[0, np.cumsum(n_rays)], cent.gid[old], cent.cam[old], cent.uv[old])
    owner, rows = rng.integers(0, 12, 40), rng.integers(0, 50, 40)
    out = add_rays(hyp, owner, cent, rows)
    for h in range(12):
        want = list(old[hyp.ray_ptr[h]:hyp.ray_ptr[h + 1]]) + list(rows[owner == h])
        s, e = out.ray_ptr[h], out.ray_ptr[h + 1]
        assert out.ray_gid[s:e].tolist() == cent.gid[want].tolist()
        assert out.ray_cam[s:e].tolist() == cent.cam[want].tolist()
        np.testing.assert_array_equal(out.ray_uv[s:e], cent.uv[want])


def test_take_drop_and_unique_rays_keep_rays_with_their_points():
    """take (indices, repeats, masks), drop_rays and _unique_rays against per-hypothesis lists."""
    from distmocap.reconstruct.kernels import drop_rays
    from distmocap.reconstruct.kernels.rays import _unique_rays

    rng = np.random.default_rng(11)
    n_rays = rng.integers(0, 6, 20)
    R = int(n_rays.sum())
    hyp = Hypotheses(np.arange(20), rng.normal(size=(20, 3)), rng.random(20),
                     np.r_[0, np.cumsum(n_rays)], rng.integers(0, 8, R), rng.integers(0, 4, R),
                     rng.normal(size=(R, 2)))

    def rays(h, hh=hyp):
        s, e = hh.ray_ptr[h], hh.ray_ptr[h + 1]
        return list(zip(hh.ray_gid[s:e].tolist(), hh.ray_cam[s:e].tolist(),
                        map(tuple, hh.ray_uv[s:e].tolist())))

    for index in (np.array([3, 3, 0, 19, 7]), rng.random(20) < 0.5, np.zeros(0, np.int64)):
        sub = hyp.take(index)
        idx = np.flatnonzero(index) if index.dtype == bool else index
        assert sub.frame.tolist() == idx.tolist()
        assert [rays(i, sub) for i in range(len(sub))] == [rays(h) for h in idx]
    with pytest.raises(IndexError):
        hyp.take(np.array([20]))
    drop = rng.random(R) < 0.3
    out = drop_rays(hyp, drop)
    for h in range(20):
        flags = drop[hyp.ray_ptr[h]:hyp.ray_ptr[h + 1]]
        assert rays(h, out) == [r for r, d in zip(rays(h), flags) if not d]
    uniq = _unique_rays(hyp)
    for h in range(20):
        seen, want = set(), []
        for ray in rays(h):
            if ray[0] not in seen:
                seen.add(ray[0])
                want.append(ray)
        assert rays(h, uniq) == want
    assert len(uniq.ray_gid) < R  # some gids did repeat


def test_one_ray_per_camera_keeps_the_nearest_ray_of_each_camera():
    """Of two rays of one camera the one with the smaller residual stays (the first among equal
    residuals); hypotheses without a repeated camera are untouched."""
    from distmocap.geometry.triangulate import triangulate
    from distmocap.reconstruct.kernels.rays import _one_ray_per_camera

    rng = np.random.default_rng(3)
    rig = ring_rig(8)
    X = spread_points(rng, 10, [-1.0, -1.0, 0.5], [1.0, 1.0, 1.5])
    cam, uv, marker, _ = observe(rig, X, sigma_px=0.2, rng=rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    sets = [list(np.flatnonzero(marker == m)) for m in range(10)]
    for m in range(0, 10, 2):  # a second, farther centroid in one of its cameras
        sets[m].append(int(sets[m + 1][0]) if cent.cam[sets[m + 1][0]] in cent.cam[sets[m]]
                       else sets[m][0])
    hyp = hyp_from(rig, X, sets, cent)
    out = _one_ray_per_camera(hyp, rig.P)
    _, res = triangulate(rig.P, hyp.ray_ptr, hyp.ray_cam, hyp.ray_uv)
    for h in range(10):
        s, e = hyp.ray_ptr[h], hyp.ray_ptr[h + 1]
        want = []
        for r in range(s, e):
            same = [q for q in range(s, e) if hyp.ray_cam[q] == hyp.ray_cam[r]]
            if min(same, key=lambda q: (res[q], q)) == r:
                want.append(hyp.ray_gid[r])
        assert out.ray_gid[out.ray_ptr[h]:out.ray_ptr[h + 1]].tolist() == want
    assert len(out.ray_gid) < len(hyp.ray_gid)


def test_take_accepts_negative_indices_as_numpy_does():
    h = Hypotheses(np.zeros(3, np.int64), np.arange(9.0).reshape(3, 3), np.zeros(3),
                   np.array([0, 2, 3, 5]), np.arange(5), np.zeros(5, np.int32), np.zeros((5, 2)))
    t = h.take(np.array([-1, 0]))
    assert t.ray_ptr.tolist() == [0, 2, 4] and t.ray_gid.tolist() == [3, 4, 0, 1]
    assert t.X[:, 0].tolist() == [6.0, 0.0]
    with pytest.raises(IndexError):
        h.take(np.array([3]))


def round_candidates_chain(alive, rig, p, pairs, F, grid):
    """`round_candidates` as the chain of kernel calls it was before it became one compiled
    call (`candidates.compiled_round`): the specification the compiled round must equal."""
    from distmocap.reconstruct.kernels import (CentroidIndex, add_rays, dedupe_close,
                                               pair_hypotheses)
    from distmocap.reconstruct.stages import DEDUPE_RADIUS_M, FIRST_GATHER_FACTOR, GATHER_PASSES

    C = len(rig)
    if len(pairs) == 0 or len(alive) < 2:
        return Hypotheses.empty(), 0
    counts = np.bincount(alive.cam, minlength=C)
    combos = counts[pairs[:, 0]] * counts[pairs[:, 1]]
    use = np.flatnonzero(combos)
    if len(use) == 0:
        return Hypotheses.empty(), 0
    csum = np.concatenate([[0], np.cumsum(combos[use])])
    ia, ib = [], []
    start = 0
    while start < len(use):
        end = max(start + 1, int(np.searchsorted(csum, csum[start] + p.pair_budget,
                                                 side="right")) - 1)
        a, b, _, _ = match_pairs(alive, F, pairs, p.sampson_tol_px, C, only=use[start:end])
        ia.append(a)
        ib.append(b)
        start = end
    ia, ib = np.concatenate(ia), np.concatenate(ib)
    if len(ia) == 0:
        return Hypotheses.empty(), 0
    hyp, _ = pair_hypotheses(alive, ia, ib, rig.P, with_rms=True)
    search = np.count_nonzero(counts) > 2
    index = CentroidIndex(alive, C) if search else None
    moved = None
    unfinished = np.zeros(len(hyp), dtype=bool)
    for gather_pass in range(GATHER_PASSES):
        radius = p.distance2d3d_tol_px * (FIRST_GATHER_FACTOR if gather_pass == 0 else 1.0)
        if search:
            owner, rows, _ = gather_rays(hyp, alive, rig, radius, grid, index=index, only=moved)
        else:
            owner = rows = np.zeros(0, np.int64)
        hyp = add_rays(hyp, owner, alive, rows)
        redo = unfinished.copy()
        redo[owner] = True
        n_before = hyp.n_rays
        hyp, kept = refine(hyp, rig.P, p.distance2d3d_tol_px, max_drop=p.max_outlier_drops,
                           only=redo, return_kept=True)
        moved = redo[kept]
        unfinished = moved & (n_before[kept] - hyp.n_rays >= max(p.max_outlier_drops, 1))
        if gather_pass == 0:
            rank = np.empty(len(hyp))
            rank[score_order(hyp)] = np.arange(len(hyp))
            keep = dedupe_close(hyp, min(p.distance3d_tol_m, DEDUPE_RADIUS_M), rank)
            hyp, moved, unfinished = hyp.take(keep), moved[keep], unfinished[keep]
    return hyp, len(ia)


@pytest.mark.parametrize("with_grid, budget, max_drops", [(True, 100_000, 2), (False, 60, 1)])
def test_compiled_round_equals_the_chain_of_kernel_calls(rng, monkeypatch, with_grid, budget,
                                                         max_drops):
    # every round the centralized reconstructor and the tree's root run (rounds, recovery,
    # borrow), on a single frame and on a batch, with and without a visibility grid, with pair
    # groups of a few combinations: the same hypotheses, array for array (a node's 2D+2D runs
    # the same compiled round inside `compiled_claims`, tests/test_tree.py)
    import distmocap.reconstruct.centralized as central_mod
    import distmocap.reconstruct.node as node_mod
    import distmocap.reconstruct.stages as stages_mod
    from distmocap.plan.affinity import make_plan
    from distmocap.geometry.volume import visibility_grid
    from distmocap.reconstruct.tree import TreeReconstructor

    rig = ring_rig(10)
    params = ReconstructionParams(camera_error_px=0.5, pair_budget=budget,
                                  max_outlier_drops=max_drops)
    grid = visibility_grid(rig, None, params.voxel_m) if with_grid else None
    tables = []
    for f in range(2):
        X = spread_points(rng, 40, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
        cam, uv, _, _ = observe(rig, X, 0.5, rng)
        keep = rng.random(len(cam)) > 0.1  # occlusions: markers with few views
        spur = rng.uniform([0, 0], [1000, 1000], (15, 2))  # spurious centroids
        cam = np.concatenate([cam[keep], rng.integers(0, 10, 15)])
        uv = np.concatenate([uv[keep], spur])
        tables.append(centroids_from_frame(f, cam, uv, rig))
    batch, _ = stack_frames(tables)
    calls = []
    compiled = stages_mod.round_candidates

    def recorded(alive, rig_, p, pairs, F, grid_):
        calls.append((alive, pairs, F, grid_))
        return compiled(alive, rig_, p, pairs, F, grid_)

    for mod in (central_mod, node_mod, stages_mod):
        monkeypatch.setattr(mod, "round_candidates", recorded)
    central = CentralizedReconstructor(rig, params, grid=grid)
    tree = TreeReconstructor(rig, make_plan(rig, "affinity", seed=0, grid=grid), params, grid)
    for cent in (tables[0], batch):
        central.reconstruct(cent)
        tree.run_nodes(cent)
    assert len(calls) >= 6
    found = 0
    for alive, pairs, F, grid_ in calls:
        got, n_got = compiled(alive, rig, params, pairs, F, grid_)
        want, n_want = round_candidates_chain(alive, rig, params, pairs, F, grid_)
        assert n_got == n_want
        for f in ("frame", "X", "rms_px", "ray_ptr", "ray_gid", "ray_cam", "ray_uv"):
            g, w = getattr(got, f), getattr(want, f)
            assert g.dtype == w.dtype and np.array_equal(g, w), f
        found += int((got.n_rays > 2).sum())
    assert found > 0  # back-projection gathered rays


@pytest.mark.parametrize("with_side, sigma", [(True, 0.5), (False, 0.5), (False, None)])
def test_merge_close_compiled_equals_the_chain_of_calls(rng, with_side, sigma):
    # markers split into two fragments over two frames, some sharing a centroid, some holding
    # two centroids of one camera (a split blob): the compiled rounds give the chain's result,
    # array for array
    from distmocap.geometry.triangulate import rms_residual, triangulate
    from distmocap.reconstruct.kernels import MERGE_CHI2_3DOF
    from distmocap.reconstruct.kernels.merge import _merge_close_rounds

    rig = ring_rig(10)
    X = spread_points(rng, 30, [-1, -1, 0.3], [1, 1, 1.7], min_sep=0.05)
    cam, uv, marker, _ = observe(rig, X, 0.5, rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    rays, frames = [], []  # per fragment: (gid, cam, uv) rows, frame (3 or 7 by marker)
    extra = len(cent)
    for m in range(len(X)):
        rows = np.flatnonzero(marker == m)
        rng.shuffle(rows)
        if len(rows) < 6:
            if len(rows) >= 2:
                rays.append([(cent.gid[r], cent.cam[r], cent.uv[r]) for r in rows])
                frames.append(3 + 4 * (m % 2))
            continue
        cut = len(rows) // 2
        first = [(cent.gid[r], cent.cam[r], cent.uv[r]) for r in rows[:cut + (m % 3 == 0)]]
        second = [(cent.gid[r], cent.cam[r], cent.uv[r]) for r in rows[cut:]]
        if m % 4 == 1:  # the blob split in one camera: another centroid of first's camera
            g, c, u = first[0]
            second.append((extra, c, u + 0.6))
            extra += 1
        rays += [first, second]
        frames += [3 + 4 * (m % 2)] * 2
    ptr = np.concatenate([[0], np.cumsum([len(f) for f in rays])]).astype(np.int64)
    gid = np.array([g for f in rays for g, _, _ in f], np.int64)
    cams = np.array([c for f in rays for _, c, _ in f], np.int32)
    uvs = np.array([u for f in rays for _, _, u in f], float)
    Xh, res = triangulate(rig.P, ptr, cams, uvs)
    hyp = Hypotheses(np.array(frames), Xh, rms_residual(res, ptr), ptr, gid, cams, uvs)
    hyp = hyp.take(np.isfinite(hyp.X).all(axis=1))
    side = np.arange(len(hyp)) % 2 if with_side else None  # a marker's fragments: both sides
    got, n_got = merge_close(hyp, rig.P, 0.03, side=side, max_residual_px=2.0, sigma_px=sigma)
    want, n_want = _merge_close_rounds(hyp, rig.P, 0.03, side, 2.0, 1, 1 if with_side else 4, 8,
                                       sigma, MERGE_CHI2_3DOF, 1)
    assert n_got == n_want and n_got > 0
    for f in ("frame", "X", "rms_px", "ray_ptr", "ray_gid", "ray_cam", "ray_uv"):
        assert np.array_equal(getattr(got, f), getattr(want, f)), f


def _ray_set_list(hyp):
    return sorted(tuple(sorted(hyp.ray_gid[hyp.ray_ptr[i]:hyp.ray_ptr[i + 1]].tolist()))
                  for i in range(len(hyp)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_settle_of_the_contested_points_equals_settling_every_point(seed):
    # a frame's points with a few faults that settling repairs (a marker split in two
    # fragments, a point holding its neighbour's centroid, a ghost from three markers' rays)
    # among many uncontested ones: settling only the contested points and those they reach
    # gives the same ray sets as settling every point, and repairs every fault
    from distmocap.reconstruct.stages import settle

    rng = np.random.default_rng(seed)
    rig = ring_rig(12)
    X = spread_points(rng, 60, [-1, -1, 0.3], [1, 1, 1.7], min_sep=0.08)
    X[1] = X[0] + [0.006, 0.0, 0.0]  # a close pair: 0 may take 1's centroid
    cam, uv, marker, n_views = observe(rig, X, 0.2, rng)
    cent = centroids_from_frame(0, cam, uv, rig)
    rays = [np.flatnonzero(marker == m) for m in range(len(X))]
    split = rays[5]
    half = np.isin(cent.cam[split], np.arange(6))
    fault_free = [r for m, r in enumerate(rays) if m not in (0, 1, 5, 7, 8, 9)]
    r0, r1 = rays[0], rays[1]
    in_cam = cent.cam[r1] == cent.cam[r1][0]
    taken = np.concatenate([r0[cent.cam[r0] != cent.cam[r1][0]], r1[in_cam]])
    ghost = np.concatenate([rays[7][:1], rays[8][:1], rays[9][:1]])
    sets = fault_free + [taken, r1[~in_cam], split[half], split[~half], rays[7][1:],
                         rays[8][1:], rays[9][1:], ghost]
    points = hyp_from(rig, np.zeros((len(sets), 3)), sets, cent)
    points = points.take(np.all(np.isfinite(points.X), axis=1))
    params = ReconstructionParams(camera_error_px=0.2)
    every, _ = settle(points, cent, rig, params, every_point=True)
    contested, _ = settle(points, cent, rig, params)
    assert _ray_set_list(contested) == _ray_set_list(every)
    # the faults are repaired: the split marker whole, the close pair each with its own
    # centroids, the ghost gone; no point mixes two markers' centroids
    got = set(_ray_set_list(contested))
    for m in (0, 1, 5):
        assert tuple(sorted(cent.gid[rays[m]].tolist())) in got
    marker_of = dict(zip(cent.gid.tolist(), marker.tolist()))
    assert all(len({marker_of[g] for g in k}) == 1 for k in got)
    assert len(got) >= len(X) - 2


def test_settle_reaches_an_uncontested_point_that_holds_a_contested_ones_centroid():
    # marker B is hidden from camera c, where it lies on marker A's line of sight: B's point
    # holds A's centroid of camera c, the only centroid near its projection there, so B is
    # uncontested; A, without its ray of camera c, is contested (its projection there hits
    # the centroid B holds). Settling must take B along and give the centroid back to A.
    from distmocap.reconstruct.stages import settle

    rng = np.random.default_rng(3)
    rig = ring_rig(12)
    X = spread_points(rng, 40, [-1, -1, 0.3], [1, 1, 1.7], min_sep=0.1)
    c = 0
    sight = X[2] - rig.centers[c]
    X[3] = X[2] + 0.02 * sight / np.linalg.norm(sight)
    uv_c = rig.project(X[[2, 3]])[0][c]
    assert np.linalg.norm(uv_c[0] - uv_c[1]) < 0.1  # one pixel in camera c
    X[3] += rig.R[c][0] * 0.45 * np.linalg.norm(sight) / 1000.0  # 0.45 px apart there
    cam, uv, marker, _ = observe(rig, X)
    hidden = (marker == 3) & (cam == c)
    cent = centroids_from_frame(0, cam[~hidden], uv[~hidden], rig)
    marker = marker[~hidden]
    rays = [np.flatnonzero(marker == m) for m in range(len(X))]
    a_c = rays[2][cent.cam[rays[2]] == c]
    sets = [r for m, r in enumerate(rays) if m not in (2, 3)]
    sets += [rays[2][cent.cam[rays[2]] != c], np.concatenate([rays[3], a_c])]
    points = hyp_from(rig, np.zeros((len(sets), 3)), sets, cent)
    params = ReconstructionParams(camera_error_px=0.2)
    every, _ = settle(points, cent, rig, params, every_point=True)
    contested, _ = settle(points, cent, rig, params)
    assert tuple(sorted(cent.gid[rays[2]].tolist())) in set(_ray_set_list(every))
    assert _ray_set_list(contested) == _ray_set_list(every)


def test_settle_refits_the_uncontested_points_as_settling_every_point_does():
    # one marker's centroids are 0.45 px off in every camera, each within the 0.6 px radius of
    # its projection (the point is uncontested), but too far together for one marker seen at
    # 0.2 px: the whole-fit test drops rays of it whether or not it is settled
    from distmocap.reconstruct.stages import settle

    rng = np.random.default_rng(5)
    rig = ring_rig(12)
    X = spread_points(rng, 30, [-1, -1, 0.3], [1, 1, 1.7], min_sep=0.1)
    cam, uv, marker, _ = observe(rig, X)
    off = marker == 0
    angle = rng.uniform(0, 2 * np.pi, off.sum())
    uv[off] += 0.45 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    cent = centroids_from_frame(0, cam, uv, rig)
    points = hyp_from(rig, np.zeros((len(X), 3)), [np.flatnonzero(marker == m)
                                                   for m in range(len(X))], cent)
    params = ReconstructionParams(camera_error_px=0.2)
    every, _ = settle(points, cent, rig, params, every_point=True)
    contested, _ = settle(points, cent, rig, params)
    assert _ray_set_list(contested) == _ray_set_list(every)
    assert tuple(sorted(cent.gid[off].tolist())) not in set(_ray_set_list(every))


def _fragment_scene(rng, n_cameras=40):
    """A ring of cameras, marker 0 seen by all with 4 centroids 3.6 camera errors off (outside
    distance2d3d_px = 3 errors, inside take_fragments' 4.3), and a few more markers."""
    rig = ring_rig(n_cameras)
    X = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.1], [0.4, 0.3, 1.2], [-0.3, 0.4, 0.8]])
    cam, uv, marker, _ = observe(rig, X, 0.0)
    sigma = 0.5
    off = np.flatnonzero(marker == 0)[[3, 13, 23, 33]]
    angle = rng.uniform(0, 2 * np.pi, len(off))
    uv[off] += 3.6 * sigma * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    cent = centroids_from_frame(0, cam, uv, rig)
    return rig, X, cent, marker, off, sigma


def test_take_fragments_gives_a_marker_back_its_centroids_outside_the_gate(rng):
    from distmocap.reconstruct.stages import take_fragments

    rig, X, cent, marker, off, sigma = _fragment_scene(rng)
    main = np.setdiff1d(np.flatnonzero(marker == 0), off)
    sets = [main, off] + [np.flatnonzero(marker == m) for m in (1, 2, 3)]
    points = hyp_from(rig, np.zeros((len(sets), 3)), sets, cent)
    assert np.linalg.norm(points.X[1] - X[0]) > 0.001  # the fragment is off the marker
    params = ReconstructionParams(camera_error_px=sigma)
    out, n = take_fragments(points, cent, rig, params)
    assert n == len(off)
    want = sorted(tuple(sorted(cent.gid[marker == m].tolist())) for m in range(4))
    assert _ray_set_list(out) == want
    got = out.X[np.argmin(np.linalg.norm(out.X - X[0], axis=1))]
    assert np.linalg.norm(got - X[0]) < 1e-3


def test_point_information_is_the_projection_jacobians_product_and_flags_elongated_points(rng):
    from distmocap.geometry.triangulate import point_information

    rig = ring_rig(12)
    X = rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], (6, 3))
    # points 0-2 seen by 4 neighbouring cameras (a narrow baseline), 3-5 by every 3rd camera
    sets = [[0, 1], [0, 1, 2], [3, 4, 5, 6], [0, 3, 6], [1, 5, 9], [0, 2, 4, 6, 8, 10]]
    cam = np.concatenate(sets).astype(np.int64)
    ptr = np.r_[0, np.cumsum([len(c) for c in sets])].astype(np.int64)
    info, elongated = point_information(rig.P, ptr, cam, X)

    def project(P, x):
        y = P[:, :3] @ x + P[:, 3]
        return y[:2] / y[2]

    for h in range(len(X)):
        want = np.zeros((3, 3))
        for c in cam[ptr[h]:ptr[h + 1]]:
            J = np.stack([(project(rig.P[c], X[h] + e) - project(rig.P[c], X[h] - e)) / 2e-6
                          for e in 1e-6 * np.eye(3)], axis=1)
            want += J.T @ J
        np.testing.assert_allclose(info[h], want, rtol=1e-5)
        lam = np.linalg.eigvalsh(want)
        assert elongated[h] == (lam[2] > (ptr[h + 1] - ptr[h]) * lam[0])
    assert elongated[0] and not elongated[3] and not elongated[5]


def test_covariance_gate_is_the_mahalanobis_distance_of_the_projected_covariance(rng):
    from distmocap.geometry.triangulate import covariance_gate

    rig = ring_rig(8)
    X = rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], (3, 3))
    A = rng.normal(size=(3, 3, 3)) * 0.01
    cov = A @ A.transpose(0, 2, 1)
    point = np.array([0, 1, 2, 2])
    cam = np.array([0, 3, 5, 7])
    uv = rng.uniform(900, 1100, (4, 2))
    got = covariance_gate(rig.P, X, cov, 0.5, point, cam, uv)
    for n in range(4):
        P = rig.P[cam[n]]
        y = P[:, :3] @ X[point[n]] + P[:, 3]
        J = (P[:2, :3] - np.outer(y[:2] / y[2], P[2, :3])) / y[2]
        S = J @ cov[point[n]] @ J.T + 0.25 * np.eye(2)
        r = uv[n] - y[:2] / y[2]
        assert got[n] == pytest.approx(r @ np.linalg.solve(S, r), rel=1e-9)
    behind = covariance_gate(rig.P, np.array([[8.0, 0.0, 2.5]]), cov[:1], 0.5, [0], [0],
                             uv[:1])
    assert np.isinf(behind[0])  # camera 0 sits at (4, 0, 2.5) and looks away from x = 8


def _narrow_baseline_scene(shift_m=0.02):
    """Marker 0 seen by four cameras 8 degrees apart and by one camera looking across, its four
    close centroids those of a point `shift_m` further along their rays (a narrow baseline's
    error), the one across its true centroid; marker 1 seen by every camera, 60 cm away."""
    angles = np.radians([0.0, 2.7, 5.3, 8.0, 90.0])
    pos = np.stack([4 * np.cos(angles), 4 * np.sin(angles), np.ones(5)], axis=1)
    rig = make_rig(pos, np.tile([0.0, 0.0, 1.0], (5, 1)))
    X = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 1.2]])
    away = np.array([np.cos(np.radians(4.0)), np.sin(np.radians(4.0)), 0.0])
    cam, uv, marker, _ = observe(rig, X, 0.0)
    close = np.flatnonzero((marker == 0) & (cam < 4))
    uv_shifted, _ = rig.project((X[0] - shift_m * away)[None])
    uv[close] = uv_shifted[cam[close], 0]
    cent = centroids_from_frame(0, cam, uv, rig)
    return rig, X, cent, marker, close


def test_take_along_depth_gives_a_narrow_baseline_point_its_centroid_from_across():
    from distmocap.reconstruct.stages import take_along_depth, take_fragments

    rig, X, cent, marker, close = _narrow_baseline_scene()
    points = hyp_from(rig, np.zeros((2, 3)), [close, np.flatnonzero(marker == 1)], cent)
    assert np.linalg.norm(points.X[0] - X[0]) > 0.015  # placed 2 cm off along its rays
    params = ReconstructionParams(camera_error_px=0.5)
    # the centroid across lies 5 px (10 camera errors) from the point's projection: the
    # isotropic gate of take_fragments does not reach it
    same, n = take_fragments(points, cent, rig, params)
    assert n == 0
    out, n = take_along_depth(points, cent, rig, params)
    assert n == 1
    want = sorted(tuple(sorted(cent.gid[marker == m].tolist())) for m in (0, 1))
    assert _ray_set_list(out) == want
    got = out.X[np.argmin(np.linalg.norm(out.X - X[0], axis=1))]
    assert np.linalg.norm(got - X[0]) < 0.005


def test_take_along_depth_leaves_well_placed_points_and_centroids_beyond_the_gate():
    from distmocap.reconstruct.stages import take_along_depth

    params = ReconstructionParams(camera_error_px=0.5)
    # shifted 40 cm along its rays the point's centroid across is beyond its gate
    rig, X, cent, marker, close = _narrow_baseline_scene(shift_m=0.4)
    points = hyp_from(rig, np.zeros((2, 3)), [close, np.flatnonzero(marker == 1)], cent)
    out, n = take_along_depth(points, cent, rig, params)
    assert n == 0 and _ray_set_list(out) == _ray_set_list(points)
    # a point seen from all around is not elongated and does not search: a free centroid 4
    # errors off its projection, inside the gate, stays free (take_fragments' work)
    rig = ring_rig(12)
    Xr = np.array([[0.0, 0.0, 1.0]])
    cam, uv, marker, _ = observe(rig, Xr, 0.0)
    uv[5] += [4.0 * 0.5, 0.0]
    cent = centroids_from_frame(0, cam, uv, rig)
    points = hyp_from(rig, np.zeros((1, 3)), [np.setdiff1d(np.arange(len(cam)), [5])], cent)
    out, n = take_along_depth(points, cent, rig, params)
    assert n == 0


def test_take_fragments_leaves_centroids_of_other_markers_and_outside_the_gate():
    from distmocap.reconstruct.stages import take_fragments

    rig, X, cent, marker, off, sigma = _fragment_scene(np.random.default_rng(7))
    params = ReconstructionParams(camera_error_px=sigma)
    main = np.setdiff1d(np.flatnonzero(marker == 0), off)
    # the off centroids held by a point of a marker 40 cm away (not a fragment of marker 0):
    # it does not give them up
    far = np.concatenate([off, np.flatnonzero(marker == 2)])
    sets = [main, far, np.flatnonzero(marker == 1), np.flatnonzero(marker == 3)]
    points = hyp_from(rig, np.zeros((len(sets), 3)), sets, cent)
    assert np.linalg.norm(points.X[1] - X[0]) > 0.1
    out, n = take_fragments(points, cent, rig, params)
    assert n == 0 and _ray_set_list(out) == _ray_set_list(points)
    # a fragment's centroid outside the gate stays with it: of the four, one 6 errors off
    cam, uv, mk, _ = observe(rig, X, 0.0)
    uv[off] += [[6 * sigma, 0.0]] + [[3.6 * sigma, 0.0]] * 3
    wide = centroids_from_frame(0, cam, uv, rig)
    sets = [np.setdiff1d(np.flatnonzero(mk == 0), off), off] + [np.flatnonzero(mk == m)
                                                              for m in (1, 2, 3)]
    points = hyp_from(rig, np.zeros((5, 3)), sets, wide)
    out, n = take_fragments(points, wide, rig, params)
    assert n == 3
    first = int(wide.gid[sets[0][0]])
    host = out.take(np.array([int(out.ray_owner[np.flatnonzero(out.ray_gid == first)[0]])]))
    assert set(host.ray_gid.tolist()) == set(wide.gid[np.flatnonzero(mk == 0)].tolist()) - {
        int(wide.gid[off[0]])}


def test_concat_ranges_joins_the_index_ranges_in_order():
    from distmocap.reconstruct.kernels import concat_ranges
    start, count = np.array([5, 0, 9, 2]), np.array([2, 0, 3, 1])
    want = [i for s, c in zip(start, count) for i in range(s, s + c)]
    assert concat_ranges(start, count).tolist() == want == [5, 6, 9, 10, 11, 2]
    assert concat_ranges([], []).dtype == np.int64 and len(concat_ranges([], [])) == 0
