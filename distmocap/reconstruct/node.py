"""One node of the reconstruction tree: two children's centroids and hypotheses in, one out.

A node of the plan joins two children (thesis ch. 3.2, Figure 3.4): cameras at the bottom, nodes
above. What a child hands up is a `NodeOutput`: the centroids it left *alive* (not claimed by a
BIG hypothesis) and its hypotheses, BIG and SMALL. A camera is a child with its frame's centroids
and no hypotheses. `node_step` runs the thesis's three functions in the thesis's order, so that
BIG points claim centroids as early as possible and later phases see fewer of them:

1. **3D+3D** (§3.2.1) — hypotheses of the two sides closer than ``distance3d_m`` merge
  (`merge_close` with ``side=``: each with its nearest neighbour of the other side, through a
  KD-tree, not the thesis's quadratic scan), re-triangulated from the union of their rays, if
  the united fit passes the chi-square test at ``camera_error_px`` and leaves no ray further than
  twice ``distance2d3d_px``. A merged BIG point claims its rays at once.
2. **3D+2D** (§3.2.2) — every unmerged hypothesis is projected into the *other* side's cameras
  (a merged one into every camera of the node it holds no ray of) and takes the nearest alive
  centroid within ``FIRST_GATHER_FACTOR * distance2d3d_px`` (`gather_rays`, a sorted index per
  camera: the radius a fresh two-ray candidate gets, since a point made from a few cameras of
  one side is no better placed); hypotheses that gained rays are re-triangulated (`refine`,
  dropping rays whose residual stays above ``distance2d3d_px``: the thesis could not
  re-triangulate, every node here knows every calibration). Then the claims: `resolve` gives every centroid to at most one BIG hypothesis,
  best score first, and the claimed centroids leave the alive table.
3. **2D+2D** (§3.2.3) — epipolar matching (`match_pairs`) between every camera of one child and
  every camera of the other that shares volume with it, over the centroids still alive; each
  two-ray candidate is back-projected into the node's cameras, re-triangulated, and candidates
  that describe the same point reduced to one, exactly as one round of the centralized C.1.
  The new BIG points claim their centroids (`resolve`, after the claims of phase 2).

What goes up: the alive centroids (a BIG hypothesis's centroids are deleted, thesis §3.2
"Consideration about the deletion"), the BIG hypotheses, and the SMALL ones (two rays, or fewer
than ``min_rays``), which may still merge or gain rays higher up. SMALL hypotheses are made
one-to-one too (best residual first), so no centroid is in two hypotheses of any node's output;
their centroids stay alive. A ray a hypothesis drops (an outlier after re-triangulation) goes
back to the alive table: every centroid that enters a node leaves it, either alive or as a ray
of exactly one BIG hypothesis. So the root holds the whole frame's centroids.

The root then ends as the centralized reconstructor ends a frame (`stages.finish_frame`, the
same function): `settle` (merge split markers, let strong points absorb, one-to-one
re-association, merge again; over the contested points and those they reach), a recovery pass
(C.1 over every camera pair for the centroids the settling set free, then settle again),
`take_fragments` (strong points take back their centroids outside the gate), `borrow` (a marker
whose centroid a stronger point took gets it back when that point can spare it), C.2 for the
SMALL hypotheses when two-ray output is wanted; it outputs the points with at least
``min_rays_out`` rays.

Everything a node needs that does not depend on the frame (its cameras, its camera pairs across
the children and their fundamental matrices; at the root every camera pair for the recovery) is
computed once per plan in a `NodeSetup`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..geometry.camera import Rig
from ..geometry.epipolar import fundamental_matrices
from . import intsets
from .camera_pair import pair_round
from .candidates import compiled_association, compiled_claims
from .frame import Centroids, Hypotheses, by_frame, concat_centroids, concat_hypotheses
from .kernels import merge_close, resolve
from .params import ReconstructionParams
from .stages import (DEDUPE_RADIUS_M, FIRST_GATHER_FACTOR, MERGE_RESIDUAL_FACTOR,
                     finish_frame, round_candidates)

__all__ = ["NodeOutput", "NodeSetup", "NodeStats", "camera_pairs", "cross_pairs", "node_setups",
           "node_step"]

class NodeOutput(NamedTuple):
    """What a node (or a camera) hands up: alive centroids and hypotheses (one frame or a batch).

    Attributes
    ----------
    cent : Centroids, the centroids no BIG hypothesis holds (SMALL hypotheses' included)
    hyp : Hypotheses, BIG and SMALL; no centroid gid is a ray of two of them
    """

    cent: Centroids
    hyp: Hypotheses

    @classmethod
    def leaf(cls, cent: Centroids) -> NodeOutput:
        """A camera's input: its centroids, no hypotheses."""
        return cls(cent, Hypotheses.empty())

    @classmethod
    def empty(cls) -> NodeOutput:
        return cls(Centroids.empty(), Hypotheses.empty())


@dataclass(eq=False)
class NodeStats:
    """What one node did with one frame (or batch): the thesis's per-node table columns.

    Attributes
    ----------
    node, level : int, plan node id and level (-1, 0 outside a plan)
    compute_s : float, wall time of `node_step`, seconds
    n2d_in : int, alive centroids in (both children)
    n2d_deleted : int, of those, claimed here by BIG hypotheses (deleted before the output)
    n2d_out : int, alive centroids out
    n3d_in : int, hypotheses in (both children)
    n3d_big, n3d_small : int, hypotheses out with at least / fewer than ``min_rays`` rays
    merged : int, 3D+3D merges
    associated : int, rays that joined a hypothesis in 3D+2D
    candidates : int, 2D+2D epipolar candidates
    claimed_gids : (G,) int64, sorted gids of the centroids claimed here (newly deleted)
    big_ray_ptr : (B+1,) int64, CSR of the BIG output hypotheses' rays ...
    big_ray_gid : (R,) int64, ... by centroid gid (for "markers first reconstructed per level")
    """

    node: int
    level: int
    compute_s: float
    n2d_in: int
    n2d_deleted: int
    n2d_out: int
    n3d_in: int
    n3d_big: int
    n3d_small: int
    merged: int
    associated: int
    candidates: int
    claimed_gids: np.ndarray
    big_ray_ptr: np.ndarray
    big_ray_gid: np.ndarray

    NUMBERS = ("node", "level", "compute_s", "n2d_in", "n2d_deleted", "n2d_out", "n3d_in",
               "n3d_big", "n3d_small", "merged", "associated", "candidates")

    def to_dict(self) -> dict:
        """The numeric fields (JSON-ready)."""
        return {k: getattr(self, k) for k in self.NUMBERS}


def cross_pairs(rig: Rig, cameras_left, cameras_right, grid=None):
    """The camera pairs a node's 2D+2D tries: one camera of each child, sharing volume.

    Parameters
    ----------
    rig : Rig
    cameras_left, cameras_right : (C_l,), (C_r,) int, the cameras under each child
    grid : VisibilityGrid or None (None: every pair across the children)

    Returns
    -------
    pairs : (P, 2) int64, ``(left camera, right camera)``, most shared voxels first
    F : (P, 3, 3) fundamental matrices of the pairs (ideal pixels)
    """
    a = np.asarray(cameras_left, dtype=np.int64).ravel()
    b = np.asarray(cameras_right, dtype=np.int64).ravel()
    A, B = np.meshgrid(a, b, indexing="ij")
    return _sharing_pairs(rig, A.ravel(), B.ravel(), grid)


def camera_pairs(rig: Rig, cameras, grid=None):
    """Every pair of `cameras` that shares volume (the root's recovery pass: C.1 over them all).

    Returns
    -------
    pairs : (P, 2) int64, ``a < b``, most shared voxels first
    F : (P, 3, 3) fundamental matrices
    """
    cams = np.sort(np.asarray(cameras, dtype=np.int64).ravel())
    i, j = np.triu_indices(len(cams), 1)
    return _sharing_pairs(rig, cams[i], cams[j], grid)


def _sharing_pairs(rig: Rig, A, B, grid):
    """Pairs (A[k], B[k]) that share volume (all when no grid), most shared voxels first, with
    their fundamental matrices."""
    if grid is not None and len(A):
        shared = grid.shared[A, B]
        keep = shared > 0
        A, B, shared = A[keep], B[keep], shared[keep]
        order = np.lexsort((B, A, -shared))
        A, B = A[order], B[order]
    pairs = np.stack([A, B], axis=1).astype(np.int64)
    F = fundamental_matrices(rig, pairs) if len(pairs) else np.zeros((0, 3, 3))
    return pairs, F


@dataclass(frozen=True, eq=False)
class NodeSetup:
    """Per-plan precomputation of one node: run `step` for every frame.

    Attributes
    ----------
    node, level : int, plan node id and level
    children : tuple, the plan node's children (``("camera", c)`` or ``("node", id)``)
    is_root : bool
    cameras_left, cameras_right : (C,) bool, cameras under the first / second child (the second
        is all False for a node with one child)
    pairs : (P, 2) int64, camera pairs across the children that share volume
    F : (P, 3, 3) their fundamental matrices
    recovery : (pairs (P', 2), F (P', 3, 3)) or None, at the root every camera pair that shares
        volume (its recovery pass)
    """

    node: int
    level: int
    children: tuple
    is_root: bool
    cameras_left: np.ndarray
    cameras_right: np.ndarray
    pairs: np.ndarray
    F: np.ndarray
    recovery: tuple | None = None

    def step(self, left: NodeOutput, right: NodeOutput, rig: Rig, params: ReconstructionParams,
             grid=None):
        """`node_step` of this node. Returns (NodeOutput, NodeStats)."""
        out, stats = node_step(left, right, rig, params, self.cameras_left, self.cameras_right,
                               (self.pairs, self.F), grid, self.is_root, self.recovery)
        stats.node, stats.level = self.node, self.level
        return out, stats


def node_setups(plan, rig: Rig, grid=None) -> tuple:
    """A `NodeSetup` for every node of `plan` (index = node id).

    Parameters
    ----------
    plan : distmocap.plan.tree.Plan (nodes in topological order, the last the root)
    rig : Rig, the plan's cameras
    grid : VisibilityGrid or None, selects the camera pairs that share volume
    """
    C = len(rig)
    setups = []
    for n in plan.nodes:
        groups = []
        for kind, ref in n.children:
            groups.append(np.array([ref] if kind == "camera" else plan.node(ref).cameras,
                                   dtype=np.int64))
        while len(groups) < 2:
            groups.append(np.zeros(0, np.int64))
        masks = []
        for g in groups:
            m = np.zeros(C, dtype=bool)
            m[g] = True
            masks.append(m)
        pairs, F = cross_pairs(rig, groups[0], groups[1], grid)
        is_root = n.id == plan.root.id
        recovery = camera_pairs(rig, n.cameras, grid) if is_root else None
        setups.append(NodeSetup(n.id, n.level, tuple(n.children), is_root, masks[0], masks[1],
                                pairs, F, recovery))
    return tuple(setups)


def node_step(left: NodeOutput, right: NodeOutput, rig: Rig, params: ReconstructionParams,
              node_cameras_left, node_cameras_right, pair_data, grid=None, is_root=False,
              recovery_data=None):
    """One node of the tree: 3D+3D, 3D+2D, 2D+2D, claims (thesis §3.2); the root also settles.

    Parameters
    ----------
    left, right : NodeOutput of the two children (``NodeOutput.empty()`` for a missing second
        child); the children's cameras are disjoint
    rig : Rig
    params : ReconstructionParams
    node_cameras_left, node_cameras_right : (C,) bool masks (or index arrays) of the cameras
        under each child
    pair_data : (pairs (P, 2), F (P, 3, 3)), the camera pairs across the children (`cross_pairs`)
    grid : VisibilityGrid or None, the cameras that may see a point
    is_root : bool, end with the centralized reconstructor's final pass (`settle`, recovery,
        C.2)
    recovery_data : (pairs, F) of every camera pair under the root that shares volume
        (`camera_pairs`), for the root's recovery pass; None: every pair of the node's cameras

    Returns
    -------
    out : NodeOutput; at the root ``out.hyp`` are the output points (at least
        ``params.rays_out`` rays) and ``out.cent`` the centroids none of them holds
    stats : NodeStats
    """
    t0 = time.perf_counter()
    chunk_of = _frame_chunks(left, right)
    if chunk_of is not None:  # a large batch: frame by frame groups that fit the caches
        parts = [node_step(lk, rk, rig, params, node_cameras_left, node_cameras_right,
                           pair_data, grid, is_root, recovery_data)
                 for lk, rk in zip(_split_frames(left, chunk_of),
                                   _split_frames(right, chunk_of))]
        return _joined(parts, t0)
    p = params
    P = rig.P
    C = len(rig)
    mask_l = _camera_mask(node_cameras_left, C, "node_cameras_left")
    mask_r = _camera_mask(node_cameras_right, C, "node_cameras_right")
    pairs, F = pair_data
    alive_in = concat_centroids([left.cent, right.cent])
    if not is_root and _nothing_to_join(left, right):
        return _pass_through(alive_in, t0)
    if not is_root and _is_camera_pair(left, right, mask_l, mask_r, pairs, p):
        return _camera_pair_step(alive_in, rig, p, pairs, F, t0)
    hyp = concat_hypotheses([left.hyp, right.hyp])
    pool = _pool(alive_in, hyp)  # every centroid the node holds, alive or a ray
    n3d_in = len(hyp)

    # 3D+3D: merge across the two sides; a merged BIG point claims its rays
    side = np.concatenate([np.zeros(len(left.hyp), np.int64), np.ones(len(right.hyp), np.int64)])
    hyp, side = by_frame(hyp, side)  # locality of the searches over a batch
    merged_n = 0
    if len(left.hyp) and len(right.hyp):
        hyp, merged_n = merge_close(hyp, P, p.distance3d_tol_m, side=side,
                                    max_residual_px=MERGE_RESIDUAL_FACTOR * p.distance2d3d_tol_px,
                                    sigma_px=p.camera_error_px)
    H = len(hyp)
    is_merged = np.arange(H) >= H - merged_n
    merged_big = is_merged & (hyp.n_rays >= p.min_rays)
    alive = _without(alive_in, hyp.ray_gid[np.repeat(merged_big, hyp.n_rays)])

    # 3D+2D: unmerged hypotheses into the other side's cameras, merged ones into the node's
    associated = 0
    if H and len(alive):
        on_right = mask_r[hyp.ray_cam[hyp.ray_ptr[:-1]]]  # a side holds only its own cameras
        groups = np.where(is_merged, 2, np.where(on_right, 1, 0))
        hyp, associated = compiled_association(
            hyp, alive, rig, grid, groups, np.stack([mask_r, mask_l, mask_l | mask_r]),
            FIRST_GATHER_FACTOR * p.distance2d3d_tol_px, p.distance2d3d_tol_px, p.max_outlier_drops)
    # claims: every centroid to at most one BIG hypothesis, best first; then 2D+2D: epipolar
    # pairs across the children over the centroids still alive, and the claims of its BIG
    # points; SMALL hypotheses lose the rays BIG ones claimed and are made one-to-one too (best
    # residual first), their centroids stay alive
    big, small, n_candidates = compiled_claims(hyp, alive_in, rig, grid, pairs, F, p)

    if is_root:
        if recovery_data is None:
            recovery_data = camera_pairs(rig, np.flatnonzero(mask_l | mask_r), grid)
        points = _finish(big, small, pool, rig, p, grid, recovery_data)
        strong = points.n_rays >= p.min_rays
        out_hyp = points
        held = points.ray_gid
        n_big, n_small = int(strong.sum()), int((~strong).sum())
        big_out = points.take(strong)
    else:
        out_hyp = concat_hypotheses([big, small])
        held = big.ray_gid
        n_big, n_small = len(big), len(small)
        big_out = big
    alive_out = _without(pool, held)
    new = intsets.isin(alive_in.gid, held)
    stats = NodeStats(
        node=-1, level=0, compute_s=0.0, n2d_in=len(alive_in), n2d_deleted=int(new.sum()),
        n2d_out=len(alive_out), n3d_in=n3d_in, n3d_big=n_big, n3d_small=n_small,
        merged=int(merged_n), associated=int(associated), candidates=int(n_candidates),
        claimed_gids=np.sort(alive_in.gid[new]), big_ray_ptr=big_out.ray_ptr,
        big_ray_gid=big_out.ray_gid)
    stats.compute_s = time.perf_counter() - t0
    return NodeOutput(alive_out, out_hyp), stats


def _finish(big, small, pool, rig, p, grid, recovery_data):
    """The root's end of the frame: `stages.finish_frame` (the centralized reconstructor's),
    its recovery one round of C.1 over every camera pair under the root (`recovery_data`) for
    the centroids the settling set free, resolved. Returns the points (at least
    ``params.rays_out`` rays)."""
    pairs, F = recovery_data

    def recover(free: Centroids):
        more, _ = round_candidates(free, rig, p, pairs, F, grid)
        strong = more.n_rays >= p.min_rays
        acc, demoted, _ = _resolve(more.take(strong), rig.P, p.min_rays, None)
        return acc, [more.take(~strong), demoted], more

    points, _, _ = finish_frame(big, pool, rig, p, pairs, F, recover, grid, [small])
    return points


# ---------------------------------------------------------------------------------------------


CHUNK_CENTROIDS = 65536
"""A node step over a batch holding more centroids than this (alive ones and rays of its
hypotheses, both children) runs on groups of consecutive frames of at most this many, one
after the other (a frame more than this is a group alone). Each frame's result is the same
(frames are independent); the compiled kernels' working set stays in the caches. Measured on
this 2-core VM (batches of 8 frames, thread CPU time): the root of thesis-512 (about 15,000
centroids per frame) took 65-82 ms per frame over the whole batch, 47 ms in groups of 4 or
1 frames; the root of thesis-256 (7,600 per frame, about 61,000 per batch) 13.9 ms whole,
15.5-17.4 ms in groups of 4 to 1 (per-call costs), so it stays whole."""


def _frame_chunks(left: NodeOutput, right: NodeOutput):
    """None, or (frames (B,) sorted, group (B,) int64) when the children hand up more than
    `CHUNK_CENTROIDS` centroids and rays over several frames: consecutive frames grouped
    while a group holds at most that many."""
    if (len(left.cent) + len(right.cent) + len(left.hyp.ray_gid) + len(right.hyp.ray_gid)
            <= CHUNK_CENTROIDS):  # most nodes: nothing to build
        return None
    parts = (left.cent.frame, right.cent.frame, np.repeat(left.hyp.frame, left.hyp.n_rays),
             np.repeat(right.hyp.frame, right.hyp.n_rays))
    frames, count = np.unique(np.concatenate(parts), return_counts=True)
    if len(frames) < 2:
        return None
    group = np.zeros(len(frames), np.int64)
    held = 0
    for i, n in enumerate(count.tolist()):  # B frames: a short loop
        if held and held + n > CHUNK_CENTROIDS:
            group[i:] += 1
            held = 0
        held += n
    return (frames, group) if group[-1] > 0 else None


def _split_frames(out: NodeOutput, chunk_of) -> list:
    """A child's output split by the groups of frames of ``chunk_of = (frames, group)``: one
    NodeOutput per group, in group order."""
    frames, group = chunk_of
    cent_group = group[np.searchsorted(frames, out.cent.frame)]
    hyp_group = group[np.searchsorted(frames, out.hyp.frame)]
    return [NodeOutput(out.cent.take(cent_group == k), out.hyp.take(hyp_group == k))
            for k in range(int(group[-1]) + 1)]


def _joined(parts, t0: float):
    """One node step's output and stats from its steps over groups of frames."""
    outs, sts = zip(*parts)
    ptrs, gids, shift = [np.zeros(1, np.int64)], [], 0
    for st in sts:
        ptrs.append(st.big_ray_ptr[1:] + shift)
        gids.append(st.big_ray_gid)
        shift += len(st.big_ray_gid)
    sums = {k: int(sum(getattr(st, k) for st in sts)) for k in NodeStats.NUMBERS[3:]}
    stats = NodeStats(node=-1, level=0, compute_s=0.0, **sums,
                      claimed_gids=np.sort(np.concatenate([st.claimed_gids for st in sts])),
                      big_ray_ptr=np.concatenate(ptrs), big_ray_gid=np.concatenate(gids))
    out = NodeOutput(concat_centroids([o.cent for o in outs]),
                     concat_hypotheses([o.hyp for o in outs]))
    stats.compute_s = time.perf_counter() - t0
    return out, stats


def _is_camera_pair(left: NodeOutput, right: NodeOutput, mask_l, mask_r, pairs,
                    p: ReconstructionParams) -> bool:
    """True when `_camera_pair_step` gives a (non-root) node's result: a node over two cameras
    (at most one camera pair) whose children hand up no hypotheses, with ``min_rays > 2``."""
    return (len(left.hyp) == 0 and len(right.hyp) == 0 and len(pairs) <= 1 and p.min_rays > 2
            and np.count_nonzero(mask_l) + np.count_nonzero(mask_r) == 2)


def _camera_pair_step(alive: Centroids, rig: Rig, p: ReconstructionParams, pairs, F,
                      t0: float):
    """The output and stats of a node over two cameras whose children hand up no hypotheses
    (level 1), with ``min_rays > 2``: its three phases are one 2D+2D round over its camera pair
    (at most one) and SMALL points only, which `pair_round` computes in one compiled call, the
    same as the general path of `node_step`. Its centroids all go up alive."""
    none = np.zeros(0, np.int64)
    small, n_candidates = Hypotheses.empty(), 0
    if len(pairs) and len(alive) >= 2:
        small, n_candidates = pair_round(alive, pairs[0], F[0], rig.P, p.sampson_tol_px,
                                         min(p.distance3d_tol_m, DEDUPE_RADIUS_M))
    stats = NodeStats(
        node=-1, level=0, compute_s=0.0, n2d_in=len(alive), n2d_deleted=0, n2d_out=len(alive),
        n3d_in=0, n3d_big=0, n3d_small=len(small), merged=0, associated=0,
        candidates=n_candidates, claimed_gids=none, big_ray_ptr=np.zeros(1, np.int64),
        big_ray_gid=none)
    stats.compute_s = time.perf_counter() - t0
    return NodeOutput(alive, small), stats


def _nothing_to_join(left: NodeOutput, right: NodeOutput) -> bool:
    """True when a node's phases cannot make or change a hypothesis: no hypotheses come in and
    at most one child has centroids (no camera pair across the children has a centroid in both
    of its cameras). About half the nodes of thesis-256 (cameras that see no marker)."""
    return (len(left.hyp) == 0 and len(right.hyp) == 0
            and (len(left.cent) == 0 or len(right.cent) == 0))


def _pass_through(alive: Centroids, t0: float):
    """The output and stats of a node for which `_nothing_to_join` holds: its children's
    centroids go up alive, as the three phases would leave them (no candidates, no claims)."""
    none = np.zeros(0, np.int64)
    stats = NodeStats(
        node=-1, level=0, compute_s=0.0, n2d_in=len(alive), n2d_deleted=0, n2d_out=len(alive),
        n3d_in=0, n3d_big=0, n3d_small=0, merged=0, associated=0, candidates=0,
        claimed_gids=none, big_ray_ptr=np.zeros(1, np.int64), big_ray_gid=none)
    stats.compute_s = time.perf_counter() - t0
    return NodeOutput(alive, Hypotheses.empty()), stats


def _camera_mask(cameras, n_cameras, name):
    cams = np.asarray(cameras)
    if cams.dtype == bool:
        if cams.shape != (n_cameras,):
            raise ValueError(f"{name} must be ({n_cameras},) bool, got {cams.shape}")
        return cams
    mask = np.zeros(n_cameras, dtype=bool)
    mask[cams.astype(np.int64).ravel()] = True
    return mask


def _resolve(hyp, P, min_rays, claimed):
    """`resolve`, without its set-up cost where it has nothing to decide.

    With no hypotheses (most level-1 nodes), or none with `min_rays` rays (a level-1 node's
    two-ray candidates: nothing BIG can claim), `resolve` accepts nothing and returns every
    hypothesis of two rays or more as demoted, untouched and in input order (rays already
    claimed are trimmed only from queued, BIG candidates), and the claimed gids sorted once:
    the same result without its compiled pass.
    """
    if len(hyp) == 0 or int(hyp.n_rays.max()) < min_rays:
        done = intsets.unique(np.asarray(claimed if claimed is not None else [], np.int64))
        if len(hyp) == 0:
            return hyp, hyp, done
        n = hyp.n_rays
        return Hypotheses.empty(), (hyp if n.min() >= 2 else hyp.take(n >= 2)), done
    return resolve(hyp, P, min_rays, claimed)


def _pool(alive: Centroids, hyp: Hypotheses) -> Centroids:
    """Every centroid a node holds: the alive ones and its hypotheses' rays, once per gid."""
    rays = Centroids.unchecked(hyp.frame[hyp.ray_owner], hyp.ray_cam, hyp.ray_uv, hyp.ray_gid)
    if len(rays) == 0:
        return alive
    rays = rays.take(~intsets.isin(rays.gid, alive.gid))  # alive ones are listed once already
    if intsets.has_duplicates(rays.gid):  # a centroid held by several hypotheses: first one
        _, first = np.unique(rays.gid, return_index=True)
        rays = rays.take(np.sort(first))
    return concat_centroids([alive, rays])


def _without(cent: Centroids, gids) -> Centroids:
    """The rows of `cent` whose gid is not in `gids`."""
    if len(gids) == 0 or len(cent) == 0:
        return cent
    return cent.take(~intsets.isin(cent.gid, gids))


