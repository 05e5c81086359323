"""The tree reconstruction in one process: node operations, invariants, tree = centralized."""

from __future__ import annotations

import numpy as np
import pytest

from distmocap.evaluate import score_frame
from distmocap.geometry.triangulate import triangulate
from distmocap.plan.affinity import make_plan
from distmocap.plan.tree import Plan, PlanNode
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import centroids_from_frame
from distmocap.reconstruct.frame import (Centroids, Hypotheses, concat_centroids,
                                         concat_hypotheses)
from distmocap.reconstruct.node import NodeOutput, NodeStats, cross_pairs, node_step
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.reconstruct.tree import (LEVEL_KEYS, TreeReconstructor, level_table,
                                        markers_by_level)
from distmocap.scene.scenarios import generate_scene, parse_scene_config

from conftest import observe, ring_rig, spread_points


# ------------------------------------------------------------------------------------------
# helpers


def plan_of(n_cameras, children):
    """A Plan from the children of each node (``("camera", c)`` / ``("node", id)``), in id order."""
    nodes = []
    for i, kids in enumerate(children):
        level = 1 + max([nodes[r].level for k, r in kids if k == "node"], default=0)
        cams = []
        for k, r in kids:
            cams.extend([r] if k == "camera" else nodes[r].cameras)
        nodes.append(PlanNode(i, level, tuple(kids), tuple(cams), 0.0))
    return Plan(tuple(f"cam_{i:03d}" for i in range(n_cameras)), tuple(nodes), "affinity")


def index_plan(n_cameras):
    """Cameras paired in index order, an odd group carried up to the next level."""
    groups = [("camera", c) for c in range(n_cameras)]
    children = []
    while len(groups) > 1 or not children:
        nxt = []
        for i in range(0, len(groups) - 1, 2):
            children.append((groups[i], groups[i + 1]))
            nxt.append(("node", len(children) - 1))
        if len(groups) % 2:
            if len(groups) == 1:  # one camera: one node with one child
                children.append((groups[0],))
                nxt.append(("node", len(children) - 1))
            else:
                nxt.append(groups[-1])
        groups = nxt
    return plan_of(n_cameras, children)


def frame_of(rig, X, sigma_px=0.0, rng=None):
    cam, uv, marker, n_views = observe(rig, X, sigma_px, rng)
    return centroids_from_frame(0, cam, uv, rig), marker, n_views


def hypotheses(cent, groups, P):
    """Hypotheses of centroid rows `groups` (list of row lists), triangulated."""
    rows = np.concatenate([np.asarray(g, np.int64) for g in groups])
    ptr = np.concatenate([[0], np.cumsum([len(g) for g in groups])]).astype(np.int64)
    X, res = triangulate(P, ptr, cent.cam[rows], cent.uv[rows])
    rms = np.sqrt(np.add.reduceat(res ** 2, ptr[:-1]) / np.diff(ptr))
    return Hypotheses(cent.frame[rows[ptr[:-1]]], X, rms, ptr, cent.gid[rows], cent.cam[rows],
                      cent.uv[rows])


def side(cent, cams):
    return cent.take(np.isin(cent.cam, cams))


def step(rig, params, left, right, cams_left, cams_right, is_root=False):
    pairs = cross_pairs(rig, cams_left, cams_right)
    return node_step(left, right, rig, params, np.asarray(cams_left), np.asarray(cams_right),
                     pairs, None, is_root)


def ray_sets(hyp):
    return sorted(tuple(sorted(hyp.ray_gid[hyp.ray_ptr[i]:hyp.ray_ptr[i + 1]].tolist()))
                  for i in range(len(hyp)))


def by_rays(hyp):
    return {tuple(sorted(hyp.ray_gid[hyp.ray_ptr[i]:hyp.ray_ptr[i + 1]].tolist())): hyp.X[i]
            for i in range(len(hyp))}


def rows_of(marker, m, cams, cent):
    return np.flatnonzero((marker == m) & np.isin(cent.cam, cams))


# ------------------------------------------------------------------------------------------
# node operations on hand-built cases


def test_3d3d_merges_duplicates_of_the_two_children(rng):
    rig = ring_rig(8)
    X = spread_points(rng, 6, [-0.8, -0.8, 0.3], [0.8, 0.8, 1.7], min_sep=0.2)
    cent, marker, _ = frame_of(rig, X)
    L, R = [0, 1, 2, 3], [4, 5, 6, 7]
    params = ReconstructionParams(camera_error_px=0.05)
    # both children reconstructed every marker (BIG, their centroids deleted)
    left = NodeOutput(Centroids.empty(),
                      hypotheses(cent, [rows_of(marker, m, L, cent) for m in range(6)], rig.P))
    right = NodeOutput(Centroids.empty(),
                       hypotheses(cent, [rows_of(marker, m, R, cent) for m in range(6)], rig.P))
    out, st = step(rig, params, left, right, L, R)
    assert st.merged == 6 and len(out.hyp) == 6 and len(out.cent) == 0
    assert ray_sets(out.hyp) == sorted(tuple(sorted(cent.gid[marker == m].tolist()))
                                       for m in range(6))
    got = by_rays(out.hyp)
    for m in range(6):
        assert np.linalg.norm(got[tuple(sorted(cent.gid[marker == m].tolist()))] - X[m]) < 1e-6


def test_3d3d_small_plus_small_makes_big_and_claims_its_centroids(rng):
    rig = ring_rig(8)
    X = np.array([[0.1, 0.2, 1.0]])
    cent, marker, _ = frame_of(rig, X)
    L, R = [0, 2], [4, 6]
    params = ReconstructionParams(camera_error_px=0.05)
    # SMALL (two-ray) hypotheses: their centroids are still alive on both sides
    left = NodeOutput(side(cent, L), hypotheses(cent, [rows_of(marker, 0, L, cent)], rig.P))
    right = NodeOutput(side(cent, R), hypotheses(cent, [rows_of(marker, 0, R, cent)], rig.P))
    out, st = step(rig, params, left, right, L, R)
    assert st.merged == 1 and (st.n3d_big, st.n3d_small) == (1, 0)
    assert ray_sets(out.hyp) == [tuple(sorted(cent.gid[np.isin(cent.cam, L + R)].tolist()))]
    assert len(out.cent) == 0 and st.n2d_in == 4 and st.n2d_deleted == 4
    assert np.array_equal(st.claimed_gids, np.sort(cent.gid[np.isin(cent.cam, L + R)]))


def test_3d3d_keeps_two_markers_a_centimetre_apart_apart(rng):
    # 8 mm apart: closer than distance3d_m, but the united rays fail the chi-square test
    rig = ring_rig(8)
    X = np.array([[0.0, 0.0, 1.0], [0.008, 0.0, 1.0]])
    cent, marker, _ = frame_of(rig, X)
    L, R = [0, 1, 2, 3], [4, 5, 6, 7]
    params = ReconstructionParams(camera_error_px=0.05, distance3d_m=0.01)
    left = NodeOutput(Centroids.empty(), hypotheses(cent, [rows_of(marker, 0, L, cent)], rig.P))
    right = NodeOutput(Centroids.empty(), hypotheses(cent, [rows_of(marker, 1, R, cent)], rig.P))
    out, st = step(rig, params, left, right, L, R)
    assert st.merged == 0 and len(out.hyp) == 2


def test_3d2d_associates_the_missing_ray_and_improves_the_position(rng):
    # a node over cameras 0 and 1 (45 degrees apart: poor depth) joined with camera 3 (a camera
    # paired with a node); the left side's two-ray hypotheses gain camera 3's centroid
    rig = ring_rig(8)
    X = spread_points(rng, 40, [-0.8, -0.8, 0.3], [0.8, 0.8, 1.7], min_sep=0.05)
    cent, marker, _ = frame_of(rig, X, sigma_px=0.2, rng=rng)
    L, R = [0, 1], [3]
    # a two-ray point predicts the third ray to about 1 px at 0.2 px noise
    params = ReconstructionParams(camera_error_px=0.25, distance2d3d_px=1.5)
    hyp = hypotheses(cent, [rows_of(marker, m, L, cent) for m in range(40)], rig.P)
    left = NodeOutput(side(cent, L), hyp)
    right = NodeOutput.leaf(side(cent, R))
    out, st = step(rig, params, left, right, L, R)
    assert st.associated == 40 and st.n3d_big == 40 and st.n3d_small == 0
    assert len(out.cent) == 0 and st.n2d_deleted == 120
    keys = [tuple(sorted(cent.gid[(marker == m) & np.isin(cent.cam, L + R)].tolist()))
            for m in range(40)]
    assert ray_sets(out.hyp) == sorted(keys)
    # re-triangulated from three rays: closer to the truth than from two
    got = by_rays(out.hyp)
    before = np.linalg.norm(hyp.X - X, axis=1)
    after = np.array([np.linalg.norm(got[k] - X[m]) for m, k in enumerate(keys)])
    assert after.mean() < 0.7 * before.mean()


def test_3d2d_takes_only_the_other_sides_cameras():
    rig = ring_rig(8)
    X = np.array([[0.0, 0.0, 1.0]])
    cent, marker, _ = frame_of(rig, X)
    L, R = [0, 1, 2, 3], [4, 5]
    params = ReconstructionParams(camera_error_px=0.05)
    # the left hypothesis holds cameras 0-2; camera 3's centroid is alive on the left: a node
    # does not search its own side again (the child did), only the right side's cameras
    left = NodeOutput(side(cent, [3]), hypotheses(cent, [rows_of(marker, 0, [0, 1, 2], cent)],
                                                  rig.P))
    right = NodeOutput.leaf(side(cent, R))
    out, st = step(rig, params, left, right, L, R)
    assert st.associated == 2
    assert ray_sets(out.hyp) == [tuple(sorted(cent.gid[np.isin(cent.cam, [0, 1, 2, 4, 5])]
                                              .tolist()))]
    assert out.cent.gid.tolist() == cent.gid[cent.cam == 3].tolist()


def test_2d2d_makes_small_hypotheses_from_one_centroid_of_each_side(rng):
    rig = ring_rig(8)
    X = spread_points(rng, 10, [-0.8, -0.8, 0.3], [0.8, 0.8, 1.7], min_sep=0.2)
    cent, marker, _ = frame_of(rig, X)
    params = ReconstructionParams(camera_error_px=0.05)
    left, right = NodeOutput.leaf(side(cent, [0])), NodeOutput.leaf(side(cent, [2]))
    out, st = step(rig, params, left, right, [0], [2])
    assert (st.n3d_big, st.n3d_small) == (0, 10)
    assert ray_sets(out.hyp) == sorted(tuple(sorted(cent.gid[(marker == m) &
                                                             np.isin(cent.cam, [0, 2])].tolist()))
                                       for m in range(10))
    # SMALL hypotheses claim nothing: every centroid goes up alive
    assert st.n2d_deleted == 0 and sorted(out.cent.gid.tolist()) == sorted(
        cent.gid[np.isin(cent.cam, [0, 2])].tolist())
    got = by_rays(out.hyp)
    for m in range(10):
        key = tuple(sorted(cent.gid[(marker == m) & np.isin(cent.cam, [0, 2])].tolist()))
        assert np.linalg.norm(got[key] - X[m]) < 1e-6
    # with two rays BIG the same hypotheses claim their centroids
    out2, st2 = step(rig, ReconstructionParams(camera_error_px=0.05, min_rays=2), left, right,
                     [0], [2])
    assert st2.n3d_big == 10 and len(out2.cent) == 0 and st2.n2d_deleted == 20


def test_2d2d_pair_gathers_the_rest_of_the_node_and_claims(rng):
    # the left child's cameras 0 and 1 share no hypothesis (as if they shared no volume); with
    # camera 4 every marker is one centroid of each side plus one more left one
    rig = ring_rig(8)
    X = spread_points(rng, 12, [-0.8, -0.8, 0.3], [0.8, 0.8, 1.7], min_sep=0.2)
    cent, marker, _ = frame_of(rig, X)
    params = ReconstructionParams(camera_error_px=0.05)
    L, R = [0, 1], [4]
    out, st = step(rig, params, NodeOutput.leaf(side(cent, L)), NodeOutput.leaf(side(cent, R)),
                   L, R)
    assert (st.n3d_big, st.n3d_small) == (12, 0)
    assert ray_sets(out.hyp) == sorted(tuple(sorted(cent.gid[(marker == m) &
                                                             np.isin(cent.cam, L + R)].tolist()))
                                       for m in range(12))
    assert len(out.cent) == 0 and st.n2d_deleted == 36


def test_big_claims_delete_centroids_and_no_centroid_is_claimed_twice(rng):
    # a dense noisy cloud through two levels (SMALL pairs below, merges, gathers and new pairs
    # above): after every node each centroid is in at most one hypothesis, a BIG hypothesis's
    # centroids are gone from the alive table, a SMALL one's are still there
    rig = ring_rig(8)
    X = spread_points(rng, 30, [-0.6, -0.6, 0.5], [0.6, 0.6, 1.5], min_sep=0.04)
    cent, _, _ = frame_of(rig, X, sigma_px=0.3, rng=rng)
    params = ReconstructionParams(camera_error_px=0.3)
    L, R = [0, 1, 2, 3], [4, 5, 6, 7]
    lo, _ = step(rig, params, NodeOutput.leaf(side(cent, [0, 1])),
                 NodeOutput.leaf(side(cent, [2, 3])), [0, 1], [2, 3])
    ro, _ = step(rig, params, NodeOutput.leaf(side(cent, [4, 5])),
                 NodeOutput.leaf(side(cent, [6, 7])), [4, 5], [6, 7])
    out, st = step(rig, params, lo, ro, L, R)
    for o in (lo, ro, out):
        assert len(np.unique(o.hyp.ray_gid)) == len(o.hyp.ray_gid)
        big = o.hyp.take(o.hyp.n_rays >= params.min_rays)
        small = o.hyp.take(o.hyp.n_rays < params.min_rays)
        assert not np.isin(o.cent.gid, big.ray_gid).any()
        assert np.isin(small.ray_gid, o.cent.gid).all()
    # conservation: every centroid that came in is alive or a ray of one BIG hypothesis
    big = out.hyp.take(out.hyp.n_rays >= params.min_rays)
    assert sorted(np.concatenate([out.cent.gid, big.ray_gid]).tolist()) == sorted(
        cent.gid.tolist())
    assert st.n2d_deleted == len(np.intersect1d(np.concatenate([lo.cent.gid, ro.cent.gid]),
                                                big.ray_gid))


def test_root_settles_a_wrong_claim_of_a_child():
    # markers A and B 8 mm apart; the left child's BIG point of A took B's centroid in camera 3
    # (within its generous 3 px radius) and left A's own free. The root's final pass (absorb,
    # one-to-one re-association over the whole frame) gives each marker its own centroid.
    rig = ring_rig(8)
    X = np.array([[0.0, 0.0, 1.0], [0.008, 0.0, 1.0]])
    cent, marker, _ = frame_of(rig, X)
    L, R = [0, 1, 2, 3], [4, 5, 6, 7]
    params = ReconstructionParams(camera_error_px=0.05, distance2d3d_px=3.0)
    a_rows = np.concatenate([rows_of(marker, 0, [0, 1, 2], cent), rows_of(marker, 1, [3], cent)])
    b_rows = rows_of(marker, 1, [0, 1, 2, 4, 5, 6, 7], cent)
    left_hyp = hypotheses(cent, [a_rows], rig.P)
    right_hyp = hypotheses(cent, [rows_of(marker, 0, R, cent), rows_of(marker, 1, R, cent)],
                           rig.P)
    # the left child also holds B's rays of cameras 0-2 as a BIG point
    left_hyp = concat_hypotheses([left_hyp, hypotheses(cent, [b_rows[:3]], rig.P)])
    left = NodeOutput(side(cent, [3]).take(marker[side(cent, [3]).gid] == 0), left_hyp)
    right = NodeOutput(Centroids.empty(), right_hyp)
    want = sorted(tuple(sorted(cent.gid[marker == m].tolist())) for m in range(2))
    out, _ = step(rig, params, left, right, L, R, is_root=True)
    assert ray_sets(out.hyp) == want and len(out.cent) == 0
    got = by_rays(out.hyp)
    assert all(np.linalg.norm(got[k] - X[m]) < 1e-6 for m, k in enumerate(
        tuple(sorted(cent.gid[marker == m].tolist())) for m in range(2)))
    # an inner node does not settle: A keeps B's centroid
    inner, _ = step(rig, params, left, right, L, R)
    assert ray_sets(inner.hyp) != want


def test_root_recovery_pass_pairs_centroids_within_one_side():
    # every centroid of the marker is alive in the left child (as if its nodes had missed it):
    # the root's own 2D+2D pairs only across the children, its recovery pass (C.1 over every
    # camera pair, as the centralized reconstructor ends) finds it
    rig = ring_rig(8)
    X = np.array([[0.2, -0.1, 1.2]])
    cent, marker, _ = frame_of(rig, X)
    L, R = [0, 1, 2, 3], [4, 5, 6, 7]
    params = ReconstructionParams(camera_error_px=0.05)
    left = NodeOutput(side(cent, L), Hypotheses.empty())
    out, st = step(rig, params, left, NodeOutput.empty(), L, R, is_root=True)
    assert ray_sets(out.hyp) == [tuple(sorted(cent.gid[np.isin(cent.cam, L)].tolist()))]
    assert np.linalg.norm(out.hyp.X[0] - X[0]) < 1e-6 and len(out.cent) == 0
    inner, _ = step(rig, params, left, NodeOutput.empty(), L, R)
    assert len(inner.hyp) == 0


def test_root_two_ray_output_through_c2(rng):
    # markers 0-4 seen only by cameras 0 and 5 (they meet at the root), 5-9 only by 0 and 1
    # (a level-1 pair), the others by all eight cameras
    rig = ring_rig(8)
    X = spread_points(rng, 20, [-0.8, -0.8, 0.3], [0.8, 0.8, 1.7], min_sep=0.1)
    cam, uv, marker, _ = observe(rig, X)
    keep = ((marker >= 10) | ((marker < 5) & np.isin(cam, [0, 5]))
            | ((marker >= 5) & (marker < 10) & np.isin(cam, [0, 1])))
    cent = centroids_from_frame(0, cam[keep], uv[keep], rig)
    marker = marker[keep]
    plan = index_plan(8)
    for rays_out, n_points in ((3, 10), (2, 20)):
        params = ReconstructionParams(camera_error_px=0.05, min_rays_out=rays_out)
        c, t = reconstruct_both(rig, plan, cent, params)
        assert len(t.points) == n_points
        assert_same_points(c, t)
    assert sorted(t.points.n_rays.tolist()) == [2] * 10 + [8] * 10
    assert len(np.unique(t.points.ray_gid)) == len(t.points.ray_gid)


# ------------------------------------------------------------------------------------------
# the whole tree


def assert_invariants(tree, cent):
    outputs, stats = tree.run_nodes(cent)
    p = tree.params
    for setup, o, st in zip(tree.setups, outputs, stats):
        assert len(np.unique(o.hyp.ray_gid)) == len(o.hyp.ray_gid), f"node {setup.node}"
        under = np.flatnonzero(setup.cameras_left | setup.cameras_right)
        big = o.hyp.take(o.hyp.n_rays >= p.min_rays)
        assert not np.isin(o.cent.gid, big.ray_gid).any()
        # every centroid of the node's cameras is alive or in exactly one BIG hypothesis
        want = cent.gid[np.isin(cent.cam, under)]
        if not setup.is_root:
            assert sorted(np.concatenate([o.cent.gid, big.ray_gid]).tolist()) == \
                sorted(want.tolist())
            assert np.isin(o.hyp.take(o.hyp.n_rays < p.min_rays).ray_gid, o.cent.gid).all()
        else:
            assert sorted(np.concatenate([o.cent.gid, o.hyp.ray_gid]).tolist()) == \
                sorted(want.tolist())
            assert np.all(o.hyp.n_rays >= p.rays_out)
        assert st.n2d_out == len(o.cent) and st.n3d_big == len(big)
        assert np.array_equal(np.sort(st.big_ray_gid), np.sort(big.ray_gid))
    return outputs, stats


def test_no_double_claim_and_conservation_at_every_node(rng):
    rig = ring_rig(10)
    X = spread_points(rng, 80, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.02)
    cent, _, _ = frame_of(rig, X, sigma_px=0.4, rng=rng)
    # a few spurious centroids too
    extra = Centroids(np.zeros(20, np.int64), rng.integers(0, 10, 20).astype(np.int32),
                      rng.uniform(200, 1800, (20, 2)), np.arange(len(cent), len(cent) + 20))
    cent = Centroids(np.concatenate([cent.frame, extra.frame]),
                     np.concatenate([cent.cam, extra.cam]), np.concatenate([cent.uv, extra.uv]),
                     np.concatenate([cent.gid, extra.gid]))
    params = ReconstructionParams(camera_error_px=0.4)
    for plan in (index_plan(10), make_plan(rig)):
        assert_invariants(TreeReconstructor(rig, plan, params), cent)
    assert_invariants(TreeReconstructor(rig, index_plan(10), params.model_copy(
        update={"min_rays_out": 2})), cent)


def reconstruct_both(rig, plan, cent, params):
    c = CentralizedReconstructor(rig, params).reconstruct(cent)
    t = TreeReconstructor(rig, plan, params).reconstruct(cent)
    return c, t


def assert_same_points(c, t, tol=1e-6):
    assert ray_sets(c.points) == ray_sets(t.points)
    a, b = by_rays(c.points), by_rays(t.points)
    for key in a:
        assert np.linalg.norm(a[key] - b[key]) < tol


@pytest.mark.parametrize("plan_kind", ["index", "affinity"])
def test_tree_equals_centralized_noise_free_ring(rng, plan_kind):
    rig = ring_rig(8)
    X = spread_points(rng, 60, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
    cent, marker, _ = frame_of(rig, X)
    plan = index_plan(8) if plan_kind == "index" else make_plan(rig)
    params = ReconstructionParams(camera_error_px=0.05)
    c, t = reconstruct_both(rig, plan, cent, params)
    assert len(t.points) == len(X)
    assert_same_points(c, t)
    assert np.all(marker[t.points.ray_gid] == np.repeat(
        [np.bincount(marker[t.points.ray_gid[s:e]]).argmax()
         for s, e in zip(t.points.ray_ptr[:-1], t.points.ray_ptr[1:])], t.points.n_rays))


@pytest.mark.parametrize("children", [
    # 3 cameras: a camera paired with a node
    [(("camera", 0), ("camera", 1)), (("node", 0), ("camera", 2))],
    # 5 cameras: pairs, a camera carried up two levels
    None,
    # a node with one child below a root, and a root over a single child
    [(("camera", 0), ("camera", 1)), (("camera", 2),), (("node", 0), ("node", 1)),
     (("node", 2), ("camera", 3)), (("node", 3),)],
])
def test_odd_plans_equal_centralized(rng, children):
    n = 5 if children is None else 1 + max(r for kids in children for k, r in kids
                                           if k == "camera")
    plan = index_plan(n) if children is None else plan_of(n, children)
    rig = ring_rig(n, radius=3.5)
    X = spread_points(rng, 25, [-0.7, -0.7, 0.4], [0.7, 0.7, 1.6], min_sep=0.04)
    cent, _, n_views = frame_of(rig, X)
    params = ReconstructionParams(camera_error_px=0.05)
    c, t = reconstruct_both(rig, plan, cent, params)
    assert len(t.points) == int((n_views >= 3).sum()) == len(X)
    assert_same_points(c, t)
    assert_invariants(TreeReconstructor(rig, plan, params), cent)


def test_nodes_with_nothing_to_join_pass_their_centroids_up_as_the_phases_would(rng,
                                                                                 monkeypatch):
    # cameras that see nothing (here 0-3 and 6, their centroids removed) make nodes with at
    # most one child holding centroids and no hypotheses: they skip the phases, with the
    # output and the counts the phases give them
    import distmocap.reconstruct.node as node_mod

    rig = ring_rig(12)
    X = spread_points(rng, 40, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
    cent, _, _ = frame_of(rig, X, sigma_px=0.3, rng=rng)
    cent = cent.take(~np.isin(cent.cam, [0, 1, 2, 3, 6]))
    params = ReconstructionParams(camera_error_px=0.3)
    tree = TreeReconstructor(rig, index_plan(12), params)
    taken = []
    check = node_mod._nothing_to_join
    monkeypatch.setattr(node_mod, "_nothing_to_join",
                        lambda l, r: taken.append(check(l, r)) or taken[-1])
    fast_out, fast_stats = tree.run_nodes(cent)
    assert sum(taken) >= 3  # nodes (0, 1), (2, 3), (6, 7) and the one above (0..3)
    monkeypatch.setattr(node_mod, "_nothing_to_join", lambda l, r: False)
    full_out, full_stats = tree.run_nodes(cent)
    for f, g in zip(fast_out, full_out):
        assert np.array_equal(f.cent.gid, g.cent.gid) and np.array_equal(f.cent.uv, g.cent.uv)
        assert ray_sets(f.hyp) == ray_sets(g.hyp)
        assert np.array_equal(f.hyp.X, g.hyp.X)
    for f, g in zip(fast_stats, full_stats):
        assert {k: v for k, v in f.to_dict().items() if k != "compute_s"} == \
            {k: v for k, v in g.to_dict().items() if k != "compute_s"}
        assert np.array_equal(f.claimed_gids, g.claimed_gids)
        assert np.array_equal(f.big_ray_ptr, g.big_ray_ptr)
        assert np.array_equal(f.big_ray_gid, g.big_ray_gid)


@pytest.mark.parametrize("gid_scale", [1, 10 ** 7])  # dense gids, and gids too sparse to offset
def test_camera_pair_nodes_in_one_compiled_call_equal_the_phases(rng, monkeypatch, gid_scale):
    # a node over two cameras with no hypotheses in (level 1) runs as one compiled call
    # (`pair_round`); every node's output and counts are those of the three phases, array for
    # array, on single frames and on a batch
    import distmocap.reconstruct.node as node_mod
    from distmocap.reconstruct.frame import stack_frames

    rig = ring_rig(12)
    params = ReconstructionParams(camera_error_px=0.5)
    tables = []
    for f in range(3):
        X = spread_points(rng, 30, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
        cent, _, _ = frame_of(rig, X, sigma_px=0.5, rng=rng)
        split = np.flatnonzero(rng.random(len(cent)) < 0.3)  # split blobs: candidates of one
        uv = np.concatenate([cent.uv, cent.uv[split] + 0.4])  # point (dedupe) and centroids
        cam = np.concatenate([cent.cam, cent.cam[split]])      # shared by two (one-to-one)
        gid = np.arange(len(cam)) * gid_scale
        tables.append(Centroids(np.full(len(cam), f), cam, uv, gid))
    batch, _ = stack_frames(tables)
    tree = TreeReconstructor(rig, index_plan(12), params)
    taken = []
    check = node_mod._is_camera_pair
    for cent in tables[:1] + [batch]:
        monkeypatch.setattr(node_mod, "_is_camera_pair",
                            lambda *a: taken.append(check(*a)) or taken[-1])
        fast_out, fast_stats = tree.run_nodes(cent)
        monkeypatch.setattr(node_mod, "_is_camera_pair", lambda *a: False)
        full_out, full_stats = tree.run_nodes(cent)
        for f, g in zip(fast_out, full_out):
            assert np.array_equal(f.cent.gid, g.cent.gid) and np.array_equal(f.cent.uv, g.cent.uv)
            assert_same_hypotheses(f.hyp, g.hyp)
        for f, g in zip(fast_stats, full_stats):
            assert {k: v for k, v in f.to_dict().items() if k != "compute_s"} == \
                {k: v for k, v in g.to_dict().items() if k != "compute_s"}
            assert np.array_equal(f.claimed_gids, g.claimed_gids)
        assert sum(s.n3d_small for s in fast_stats[:6]) > 0  # level 1 made two-ray points
    assert sum(taken) == 12  # the six level-1 nodes, twice


def association_chain(hyp, alive, rig, grid, groups, cameras, radius_px, outlier_px,
                      max_drop):
    """A node's 3D+2D as the chain of kernel calls it was before it became one compiled call
    (`candidates.compiled_association`): the specification the compiled one must equal."""
    from distmocap.reconstruct.kernels import CentroidIndex, add_rays, gather_rays, refine

    index = CentroidIndex(alive, len(rig))
    owners, rows = [], []
    for g in range(3):
        idx = np.flatnonzero(groups == g)
        if len(idx) == 0 or not cameras[g].any():
            continue
        o, r, _ = gather_rays(hyp.take(idx), alive, rig, radius_px, grid, cameras=cameras[g],
                              index=index)
        owners.append(idx[o])
        rows.append(r)
    if not owners:
        return hyp, 0
    owner, row = np.concatenate(owners), np.concatenate(rows)
    hyp = add_rays(hyp, owner, alive, row)
    changed = groups == 2
    changed[owner] = True
    return concat_hypotheses([hyp.take(~changed), refine(hyp.take(changed), rig.P, outlier_px,
                                                         max_drop=max_drop)]), len(owner)


@pytest.mark.parametrize("batch", [False, True])
def test_compiled_association_equals_the_chain_of_kernel_calls(rng, monkeypatch, batch):
    # every node's 3D+2D (groups: each side into the other's cameras, merged ones into all)
    import distmocap.reconstruct.node as node_mod
    from distmocap.reconstruct.frame import stack_frames

    rig = ring_rig(12)
    params = ReconstructionParams(camera_error_px=0.5)
    tables = []
    for f in range(2 if batch else 1):
        X = spread_points(rng, 40, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
        cent, _, _ = frame_of(rig, X, sigma_px=0.5, rng=rng)
        tables.append(Centroids(np.full(len(cent), f), cent.cam, cent.uv, cent.gid))
    cent = stack_frames(tables)[0]
    calls = []
    compiled = node_mod.compiled_association

    def recorded(*args):
        calls.append(args)
        return compiled(*args)

    monkeypatch.setattr(node_mod, "compiled_association", recorded)
    tree = TreeReconstructor(rig, make_plan(rig, "affinity", seed=0), params)
    tree.run_nodes(cent)
    assert len(calls) >= 3
    gained = 0
    for args in calls:
        got, n_got = compiled(*args)
        want, n_want = association_chain(*args)
        assert n_got == n_want
        assert_same_hypotheses(got, want)
        gained += n_got
    assert gained > 0


def claims_chain(hyp, alive, rig, grid, pairs, F, p):
    """A node's claims, 2D+2D and claims as the chain of calls it was before it became one
    compiled call (`candidates.compiled_claims`): the specification the compiled one must
    equal."""
    from distmocap.reconstruct.kernels import resolve
    from distmocap.reconstruct.stages import round_candidates

    big1, small, claimed = resolve(hyp, rig.P, p.min_rays, None)
    alive = alive.take(~np.isin(alive.gid, claimed))
    cand, n_candidates = round_candidates(alive, rig, p, pairs, F, grid)
    big2, small, claimed = resolve(concat_hypotheses([cand, small]), rig.P, p.min_rays, claimed)
    small, _, _ = resolve(small, rig.P, 2, claimed)
    return concat_hypotheses([big1, big2]), small, n_candidates


@pytest.mark.parametrize("batch, gid_scale", [(False, 1), (True, 1), (True, 10 ** 7)])
def test_compiled_claims_equal_the_chain_of_calls(rng, monkeypatch, batch, gid_scale):
    # every node's claims and 2D+2D, dense gids and gids too sparse to offset
    import distmocap.reconstruct.node as node_mod
    from distmocap.reconstruct.frame import stack_frames

    rig = ring_rig(12)
    params = ReconstructionParams(camera_error_px=0.5)
    tables = []
    for f in range(2 if batch else 1):
        X = spread_points(rng, 40, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
        cent, _, _ = frame_of(rig, X, sigma_px=0.5, rng=rng)
        tables.append(Centroids(np.full(len(cent), f), cent.cam, cent.uv, cent.gid * gid_scale))
    cent = stack_frames(tables)[0]
    calls = []
    compiled = node_mod.compiled_claims

    def recorded(*args):
        calls.append(args)
        return compiled(*args)

    monkeypatch.setattr(node_mod, "compiled_claims", recorded)
    tree = TreeReconstructor(rig, make_plan(rig, "affinity", seed=0), params)
    tree.run_nodes(cent)
    assert len(calls) >= 3
    n_big = 0
    for args in calls:
        got, want = compiled(*args), claims_chain(*args)
        assert got[2] == want[2]
        assert_same_hypotheses(got[0], want[0])
        assert_same_hypotheses(got[1], want[1])
        n_big += len(got[0])
    assert n_big > 0


def assert_same_hypotheses(a, b):
    for f in ("frame", "X", "rms_px", "ray_ptr", "ray_gid", "ray_cam", "ray_uv"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_node_resolve_shortcut_equals_resolve_when_nothing_can_be_big(rng):
    # a level-1 node's candidates have two rays: with min_rays = 3 resolve accepts nothing and
    # demotes them untouched, even those holding a claimed centroid; the shortcut must agree
    from distmocap.reconstruct.kernels import resolve
    from distmocap.reconstruct.node import _resolve

    rig = ring_rig(6)
    X = spread_points(rng, 12, [-0.8, -0.8, 0.3], [0.8, 0.8, 1.7], min_sep=0.2)
    cent, marker, _ = frame_of(rig, X, sigma_px=0.2, rng=rng)
    groups = [rows_of(marker, m, [m % 6, (m + 1) % 6], cent) for m in range(12)]
    groups = [g for g in groups if len(g) == 2]
    groups.append(np.concatenate([groups[0][:1], groups[1][:1]]))  # shares a centroid each
    two = hypotheses(cent, groups, rig.P)
    three = hypotheses(cent, [rows_of(marker, 0, [0, 1, 2], cent)], rig.P)
    claimed = np.array([cent.gid[groups[2][0]], cent.gid[groups[2][0]], 10 ** 6], np.int64)
    for hyp, min_rays, clm in [(two, 3, None), (two, 3, claimed), (two, 2, claimed),
                               (concat_hypotheses([two, three]), 3, claimed),
                               (Hypotheses.empty(), 3, claimed)]:
        got, want = _resolve(hyp, rig.P, min_rays, clm), resolve(hyp, rig.P, min_rays, clm)
        for g, w in zip(got[:2], want[:2]):
            assert_same_hypotheses(g, w)
        assert np.array_equal(got[2], want[2])
    assert len(resolve(two, rig.P, 3, claimed)[1]) == len(two)  # demoted, none accepted


def test_one_camera_plan_gives_nothing_and_keeps_every_centroid(rng):
    rig = ring_rig(1)
    cent, _, _ = frame_of(rig, spread_points(rng, 5, [-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]))
    tree = TreeReconstructor(rig, index_plan(1), ReconstructionParams(camera_error_px=0.25))
    res = tree.reconstruct(cent)
    assert len(res.points) == 0 and res.stats["free_centroids"] == 5
    assert res.stats["levels"][0]["n2d_in"] == 5


def test_a_batch_of_frames_gives_each_frame_its_own_points(rng):
    # the process tree sends several frames per message: the nodes run on the batch at once
    rig = ring_rig(8)
    parts, offset = [], 0
    for f in range(3):
        X = spread_points(rng, 30, [-1, -1, 0.2], [1, 1, 1.8])
        cam, uv, _, _ = observe(rig, X, 0.3, rng)
        parts.append(centroids_from_frame(10 + f, cam, uv, rig, gid_offset=offset))
        offset += len(parts[-1])
    params = ReconstructionParams(camera_error_px=0.3)
    tree = TreeReconstructor(rig, index_plan(8), params)
    outputs, _ = tree.run_nodes(concat_centroids(parts))
    batch = outputs[-1].hyp
    alone = [tree.reconstruct(c).points for c in parts]
    assert [len(a) for a in alone] == [30, 30, 30]
    assert ray_sets(batch) == ray_sets(concat_hypotheses(alone))
    for f, a in zip((10, 11, 12), alone):
        assert np.all(a.frame == f)
        assert np.allclose(sorted(map(tuple, batch.X[batch.frame == f])), sorted(map(tuple, a.X)),
                           atol=1e-9)


def test_a_large_batch_runs_in_groups_of_frames_with_each_frames_result(rng, monkeypatch):
    # above CHUNK_CENTROIDS a node step runs on groups of frames (the caches): every node's
    # output and counts are those of the whole batch at once
    import distmocap.reconstruct.node as node_mod

    rig = ring_rig(8)
    parts, offset = [], 0
    for f in range(4):
        X = spread_points(rng, 25, [-1, -1, 0.2], [1, 1, 1.8], min_sep=0.03)
        cam, uv, _, _ = observe(rig, X, 0.3, rng)
        parts.append(centroids_from_frame(20 + f, cam, uv, rig, gid_offset=offset))
        offset += len(parts[-1])
    cent = concat_centroids(parts)
    tree = TreeReconstructor(rig, index_plan(8), ReconstructionParams(camera_error_px=0.3))
    whole_out, whole_stats = tree.run_nodes(cent)
    groups = []
    chunks = node_mod._frame_chunks
    monkeypatch.setattr(node_mod, "CHUNK_CENTROIDS", 120)
    monkeypatch.setattr(node_mod, "_frame_chunks",
                        lambda l, r: groups.append(chunks(l, r)) or groups[-1])
    split_out, split_stats = tree.run_nodes(cent)
    assert sum(g is not None for g in groups) >= 4  # the root and the nodes below it
    assert max(int(g[1].max()) for g in groups if g is not None) >= 1
    for w, s in zip(whole_out, split_out):
        assert ray_sets(w.hyp) == ray_sets(s.hyp)
        assert sorted(w.cent.gid.tolist()) == sorted(s.cent.gid.tolist())
        a, b = by_rays(w.hyp), by_rays(s.hyp)
        assert all(np.allclose(a[k], b[k], atol=1e-9) for k in a)
    for w, s in zip(whole_stats, split_stats):
        for k in NodeStats.NUMBERS[3:]:
            assert getattr(w, k) == getattr(s, k), k
        assert np.array_equal(w.claimed_gids, s.claimed_gids)
        assert csr_sets(w.big_ray_ptr, w.big_ray_gid) == csr_sets(s.big_ray_ptr, s.big_ray_gid)


def csr_sets(ptr, gid):
    return sorted(tuple(sorted(gid[a:b].tolist())) for a, b in zip(ptr[:-1], ptr[1:]))


def small_scene(noise_px, seed=2, people=1):
    return generate_scene(parse_scene_config({
        "seed": seed, "frames": 1, "rate_hz": 100.0,
        "room": {"size": [4.0, 4.0, 3.0]},
        "cameras": {"focal_px": 800.0, "resolution": [1280, 1024], "d_min": 0.3, "d_max": 8.0},
        "rigs": [{"kind": "ceiling_grid", "nx": 2, "ny": 2, "height": 2.9, "tilt_deg": 15.0},
                 {"kind": "wall_ring", "count": 12, "height": 2.2, "aim": [0.0, 0.0, 1.0]}],
        "subjects": [{"kind": "people", "count": people, "groups": 1, "group_radius_m": 0.6,
                      "motion": {"kind": "sway"}}],
        "detection": {"noise_px": noise_px},
    }))


def test_tree_equals_centralized_on_a_noise_free_generated_scene():
    scene = small_scene(0.0, seed=3, people=3)
    rig, fr = scene.rig, scene.frame(0)
    cent = centroids_from_frame(0, fr.cam, fr.uv, rig)
    params = ReconstructionParams(camera_error_px=0.05)
    c, t = reconstruct_both(rig, make_plan(rig), cent, params)
    s = score_frame(fr.X, fr.n_views, t.points.X)
    assert (s.missed, s.ghosts) == (0, 0) and s.found_reconstructable == s.reconstructable
    assert_same_points(c, t)


def test_tree_matches_centralized_on_a_noisy_scene():
    scene = small_scene(0.4, seed=5, people=3)
    rig, fr = scene.rig, scene.frame(0)
    cent = centroids_from_frame(0, fr.cam, fr.uv, rig)
    params = ReconstructionParams(camera_error_px=0.4)
    c, t = reconstruct_both(rig, make_plan(rig), cent, params)
    sc = score_frame(fr.X, fr.n_views, c.points.X)
    st = score_frame(fr.X, fr.n_views, t.points.X)
    assert sc.reconstructable > 120
    assert st.missed <= sc.missed + 1 and st.ghosts <= sc.ghosts + 1
    assert st.rms_mm < 1.2 * sc.rms_mm


# ------------------------------------------------------------------------------------------
# per-level statistics


def test_level_stats_table_and_markers_by_level(rng):
    rig = ring_rig(8)
    X = spread_points(rng, 30, [-1, -1, 0.2], [1, 1, 1.8])
    cam, uv, marker, _ = observe(rig, X)
    # one spurious centroid in camera 0
    cam = np.concatenate([cam, [0]]).astype(np.int32)
    uv = np.concatenate([uv, [[5.0, 5.0]]])
    marker = np.concatenate([marker, [-1]])
    cent = centroids_from_frame(0, cam, uv, rig)
    params = ReconstructionParams(camera_error_px=0.05)
    tree = TreeReconstructor(rig, index_plan(8), params)
    res = tree.reconstruct(cent)
    levels = res.stats["levels"]
    assert [lv["level"] for lv in levels] == [1, 2, 3] and [lv["nodes"] for lv in levels] == \
        [4, 2, 1]
    assert all(set(lv) == set(LEVEL_KEYS) for lv in levels)
    # level 1: two cameras per node, nothing BIG, every centroid enters and goes up
    assert levels[0]["n2d_in"] == len(cent) and levels[0]["n2d_deleted"] == 0
    assert levels[0]["n3d_big"] == 0 and levels[0]["n3d_small"] == 4 * 30
    # level 2: four cameras see every marker: each half reconstructs all 30
    assert levels[1]["n3d_big"] == 60 and levels[1]["n2d_deleted"] == len(cent) - 1
    assert levels[2]["n3d_big"] == 30 and levels[2]["n2d_in"] == 1
    assert res.stats["eq31_s"] == pytest.approx(sum(lv["max_s"] for lv in levels))
    assert res.stats["nodes_s"] >= res.stats["eq31_s"] > 0

    class Truth:  # the two SceneFrame fields markers_by_level reads
        marker_of_centroid = marker
    Truth.X = X
    first, remaining = markers_by_level([res, res], [Truth, Truth], params.min_rays)
    assert first.tolist() == [0, 60, 0] and remaining.tolist() == [60, 0, 0]

    table = level_table([res.stats, res.stats], (first, remaining))
    lines = table.splitlines()
    assert len(lines) == 1 + 3 + 1
    assert lines[0].split()[:2] == ["Level", "Nodes"]
    row2 = lines[2].split()
    assert row2[0] == "2" and row2[1] == "2" and row2[4] == f"{len(cent):.1f}"
    assert row2[-2:] == ["30.0", "0.0"]
    assert f"{res.stats['eq31_s']:.4f}" in lines[-1]
    with pytest.raises(ValueError):
        level_table([])


def test_markers_by_level_counts_only_big_hypotheses_with_enough_rays_of_the_marker():
    from distmocap.reconstruct.frame import FrameResult
    # level 1: a BIG hypothesis with 2 rays of marker 0 and one of marker 1 (a ghost): nothing;
    # level 2: one with 3 rays of marker 0 (found), level 3: marker 1 found
    big_rays = [(np.array([0, 3]), np.array([0, 1, 3])),
                (np.array([0, 3]), np.array([0, 1, 2])),
                (np.array([0, 4]), np.array([3, 4, 5, 6]))]
    res = FrameResult(0, Hypotheses.empty(), 7, {"level_big_rays": big_rays})

    class Truth:
        marker_of_centroid = np.array([0, 0, 0, 1, 1, 1, -1])
        X = np.zeros((3, 3))  # marker 2 is never seen
    first, remaining = markers_by_level([res], [Truth])
    assert first.tolist() == [0, 1, 1] and remaining.tolist() == [3, 2, 1]
    bad = FrameResult(0, Hypotheses.empty(), 7, {"level_big_rays": [(np.array([0, 1]),
                                                                     np.array([9]))]})
    with pytest.raises(ValueError):
        markers_by_level([bad], [Truth])


def test_node_setup_pairs_share_volume_and_cross_the_children():
    # two rings 100 m apart: a node joining them has no camera pair to try
    a = ring_rig(4)
    from conftest import make_rig
    pos = np.concatenate([a.centers, a.centers + [100.0, 0, 0]])
    tgt = np.concatenate([np.tile([0, 0, 1.0], (4, 1)), np.tile([100.0, 0, 1.0], (4, 1))])
    rig = make_rig(pos, tgt, d_max=np.full(8, 8.0), d_min=np.zeros(8))
    params = ReconstructionParams(camera_error_px=0.25, volume=[-6, -6, 0, 106, 6, 3])
    tree = TreeReconstructor(rig, index_plan(8), params)
    root = tree.setups[-1]
    assert len(root.pairs) == 0
    s4 = tree.setups[4]  # cameras 0,1 + 2,3
    assert sorted(map(tuple, s4.pairs.tolist())) == [(0, 2), (0, 3), (1, 2), (1, 3)]
    assert s4.F.shape == (4, 3, 3)
    assert np.all(s4.cameras_left == np.isin(np.arange(8), [0, 1]))
