"""One round of C.1 (2D+2D) over camera pairs, compiled whole (one call instead of many small ones).

`round_candidates` (`stages`) is the round both modes run: every centralized round and
recovery pass, every tree node's 2D+2D. As a chain of numpy and compiled calls it cost about
0.4-0.6 ms a call whatever its data (thesis-256, single frames; a frame runs it about 70 times
in the tree); `compiled_round` is the same chain in one compiled call over the CSR arrays,
with the same compiled bodies (`epipolar_candidates`, `triangulate_csr`, `cell_grid`,
`project_search`, `add_rays_csr`, `drop_worst_csr`, `rank_by_score`, `close_components`)
in the same order, so that its output is the same, array for array (tests/test_reconstruct.py
compares it with that chain of calls).

The round, for the centroids `cent` and the camera pairs ``pairs``:

1. the pairs whose cameras both hold centroids, in groups of at most ``pair_budget`` centroid
   combinations (`match_pairs` per group: every frame slot, every pair of the group);
2. each candidate triangulated from its two rays (one refinement pass), the finite ones kept
   with their RMS residual (`pair_hypotheses`);
3. ``GATHER_PASSES`` passes (when more than two cameras hold centroids): back-projection into
   every camera that may see the point and holds none of its rays (`gather_rays`, radius
   ``first_radius`` then ``radius``) of the candidates that moved since the last pass, the
   nearest centroid per camera joins; the candidates that gained rays (and those whose last
   refinement ran out of drops) re-triangulated dropping outliers (`refine`), the ones that
   cannot be triangulated removed; after the first pass, candidates closer than
   ``dedupe_radius`` reduced to the best-scored (`dedupe_close`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..geometry.triangulate import (MIN_ANGLE_DEG, drop_worst_csr, rcond_for_angle, camera_table_of,
                                    rms_csr, triangulate_csr)
from .frame import Centroids, Hypotheses
from .kernels import (CELLS_PER_CENTROID, FRAME_SEPARATION_M, add_rays_csr, cell_grid,
                      close_components, concat_csr, epipolar_candidates, owned,
                      project_search, resolve_passes, rank_by_score, segment_rays,
                      slot_x_order, take_csr)

__all__ = ["compiled_association", "compiled_claims", "compiled_round"]


def _hyp_arrays(hyp: Hypotheses) -> tuple:
    return (owned(hyp.frame, np.int64), owned(hyp.X, np.float64), owned(hyp.rms_px, np.float64),
            owned(hyp.ray_ptr, np.int64), owned(hyp.ray_gid, np.int64),
            owned(hyp.ray_cam, np.int32), owned(hyp.ray_uv, np.float64))


def _cent_arrays(cent: Centroids) -> tuple:
    return (owned(cent.frame, np.int64), owned(cent.cam, np.int32), owned(cent.uv, np.float64),
            owned(cent.gid, np.int64))


def _scene_arrays(rig, grid) -> tuple:
    """(camera table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr, indices) of
    a rig and its visibility grid (None: one voxel every camera sees)."""
    C = len(rig)
    if grid is not None:
        lo, voxel_m, shape = grid.lo, float(grid.voxel_m), grid.shape
        indptr, indices = grid.sees.indptr, grid.sees.indices
        itype = indptr.dtype
    else:
        lo, voxel_m, shape = np.zeros(3), 1.0, (1, 1, 1)
        itype = np.int32  # scipy's index type: one compiled version for both
        indptr, indices = np.array([0, C]), np.arange(C)
    P = owned(rig.P, np.float64)
    return (camera_table_of(P), rcond_for_angle(MIN_ANGLE_DEG), P, owned(rig.centers, np.float64),
            owned(rig.d_min, np.float64), owned(rig.d_max, np.float64), owned(lo, np.float64),
            voxel_m, owned(shape, np.int64), owned(indptr, itype), owned(indices, itype))


def compiled_round(cent: Centroids, rig, pairs, F, grid, sampson_px: float, pair_budget: int,
                   first_radius_px: float, radius_px: float, max_drop: int,
                   dedupe_radius_m: float, gather_passes: int):
    """One round of C.1 over `pairs` (see the module's docstring).

    Parameters
    ----------
    cent : Centroids, the free centroids (one frame or a batch)
    rig : Rig
    pairs : (P, 2) int64 camera pairs; F : (P, 3, 3) their fundamental matrices
    grid : VisibilityGrid or None (None: every camera may see every point)
    sampson_px : float, epipolar gate
    pair_budget : int, most centroid combinations matched in one group of pairs
    first_radius_px, radius_px : float, back-projection radius of the first and later passes
    max_drop : int, most outlier rays a refinement drops (also the outlier threshold is
        `radius_px`)
    dedupe_radius_m : float
    gather_passes : int

    Returns
    -------
    hyp : Hypotheses
    n_candidates : int, epipolar candidates
    """
    table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr, indices = \
        _scene_arrays(rig, grid)
    (frame, X, rms, ptr, gid, cam, uv), n = _round(
        *_cent_arrays(cent), owned(pairs, np.int64).reshape(-1, 2),
        owned(F, np.float64).reshape(-1, 3, 3), len(rig), float(sampson_px), int(pair_budget),
        table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr, indices,
        float(first_radius_px), float(radius_px), int(max_drop), float(dedupe_radius_m),
        int(gather_passes))
    return Hypotheses.unchecked(frame, X, rms, ptr, gid, cam, uv), int(n)


@njit(cache=True, nogil=True)
def _slots(frame):  # pragma: no cover
    """`frame_slots` of one array: (sorted distinct frames (B,), slot of each element)."""
    frames = np.unique(frame)
    return frames, np.searchsorted(frames, frame)


@njit(cache=True, nogil=True)
def _refine_flagged(redo, frame, X, rms, ptr, gid, cam, uv, table, rcond, outlier_px,
                    max_drop):  # pragma: no cover
    """`refine(..., only=redo, return_kept=True)` without a chi-square test on the whole fit:
    the flagged hypotheses re-triangulated dropping outliers (`drop_worst_csr` on them), the
    others as they are; then those that cannot be triangulated removed. Returns the set
    (frame, X, rms, ptr, gid, cam, uv) and kept (H,) bool."""
    H = len(frame)
    idx = np.flatnonzero(redo)
    S = len(idx)
    s_ptr = np.zeros(S + 1, np.int64)
    for i in range(S):
        s_ptr[i + 1] = s_ptr[i] + ptr[idx[i] + 1] - ptr[idx[i]]
    s_cam = np.empty(s_ptr[S], np.int64)
    s_uv = np.empty((s_ptr[S], 2))
    for i in range(S):
        k = s_ptr[i]
        for r in range(ptr[idx[i]], ptr[idx[i] + 1]):
            s_cam[k] = cam[r]
            s_uv[k, 0], s_uv[k, 1] = uv[r, 0], uv[r, 1]
            k += 1
    sX, sres, skeep = drop_worst_csr(table, s_ptr, s_cam, s_uv, np.int64(1), rcond, outlier_px,
                                     max_drop, np.zeros(0))
    # per hypothesis its new ray count, position and residual
    n_new = ptr[1:] - ptr[:-1]
    X2 = X.copy()
    rms2 = rms.copy()
    for i in range(S):
        h = idx[i]
        m, total = 0, 0.0
        for k in range(s_ptr[i], s_ptr[i + 1]):
            if skeep[k]:
                m += 1
                total += sres[k] * sres[k]
        n_new[h] = m
        X2[h, 0], X2[h, 1], X2[h, 2] = sX[i, 0], sX[i, 1], sX[i, 2]
        rms2[h] = np.sqrt(total / m) if m > 0 else np.nan
    kept = np.empty(H, np.bool_)
    H2 = 0
    R2 = 0
    for h in range(H):
        kept[h] = np.isfinite(X2[h, 0]) and np.isfinite(X2[h, 1]) and np.isfinite(X2[h, 2])
        if kept[h]:
            H2 += 1
            R2 += n_new[h]
    o_ptr = np.zeros(H2 + 1, np.int64)
    o_gid = np.empty(R2, np.int64)
    o_cam = np.empty(R2, np.int32)
    o_uv = np.empty((R2, 2))
    o_frame = np.empty(H2, np.int64)
    o_X = np.empty((H2, 3))
    o_rms = np.empty(H2)
    j = 0
    i = 0  # position of h among the flagged ones
    for h in range(H):
        flagged = redo[h]
        if kept[h]:
            o_frame[j] = frame[h]
            o_X[j, 0], o_X[j, 1], o_X[j, 2] = X2[h, 0], X2[h, 1], X2[h, 2]
            o_rms[j] = rms2[h]
            k = o_ptr[j]
            for t in range(ptr[h + 1] - ptr[h]):
                if flagged and not skeep[s_ptr[i] + t]:
                    continue
                r = ptr[h] + t
                o_gid[k], o_cam[k] = gid[r], cam[r]
                o_uv[k, 0], o_uv[k, 1] = uv[r, 0], uv[r, 1]
                k += 1
            o_ptr[j + 1] = k
            j += 1
        if flagged:
            i += 1
    return (o_frame, o_X, o_rms, o_ptr, o_gid, o_cam, o_uv), kept


@njit(cache=True, nogil=True)
def _round(frame, cam, uv, gid, pairs, F, n_cameras, max_err, budget, table, rcond, P, centers,
           d_min, d_max, lo, voxel_m, shape, indptr, indices, first_radius, radius, max_drop,
           dedupe_radius, gather_passes):  # pragma: no cover
    """Compiled body of `compiled_round`. Returns ((frame, X, rms, ptr, gid, cam, uv), number
    of epipolar candidates)."""
    C = n_cameras
    K = len(cam)
    none = (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(1, np.int64),
            np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 2)))
    if len(pairs) == 0 or K < 2:
        return none, 0
    per_cam = np.zeros(C, np.int64)
    for k in range(K):
        per_cam[cam[k]] += 1
    combos = np.empty(len(pairs), np.int64)
    for q in range(len(pairs)):
        combos[q] = per_cam[pairs[q, 0]] * per_cam[pairs[q, 1]]
    use = np.flatnonzero(combos)
    U = len(use)
    if U == 0:
        return none, 0
    # match_pairs, groups of pairs of at most `budget` combinations
    csum = np.zeros(U + 1, np.int64)
    for i in range(U):
        csum[i + 1] = csum[i] + combos[use[i]]
    frames, slot = _slots(frame)
    B = len(frames)
    keys = slot * C + cam
    counts = np.zeros(B * C, np.int64)
    for k in range(K):
        counts[keys[k]] += 1
    start = np.zeros(B * C, np.int64)
    for v in range(1, B * C):
        start[v] = start[v - 1] + counts[v - 1]
    order = np.empty(K, np.int64)  # stable: table order within a key
    fill = start.copy()
    for k in range(K):
        order[fill[keys[k]]] = k
        fill[keys[k]] += 1
    ia = np.empty(0, np.int64)
    ib = np.empty(0, np.int64)
    s0 = 0
    while s0 < U:
        e0 = max(s0 + 1, np.searchsorted(csum, csum[s0] + budget, side="right") - 1)
        G = e0 - s0
        va = np.empty(B * G, np.int64)
        vb = np.empty(B * G, np.int64)
        vp = np.empty(B * G, np.int64)
        nv = 0
        for b in range(B):
            for g in range(G):
                q = use[s0 + g]
                a_, b_ = b * C + pairs[q, 0], b * C + pairs[q, 1]
                if counts[a_] > 0 and counts[b_] > 0:
                    va[nv], vb[nv], vp[nv] = a_, b_, q
                    nv += 1
        if nv:
            a, bb, _, _ = epipolar_candidates(uv, order, start, counts, va[:nv], vb[:nv],
                                              vp[:nv], F, max_err)
            ia = np.concatenate((ia, a))
            ib = np.concatenate((ib, bb))
        s0 = e0
    N = len(ia)
    if N == 0:
        return none, 0
    # pair_hypotheses (one refinement pass), with their RMS residual
    ptr0 = np.arange(0, 2 * N + 1, 2)
    rcam = np.empty(2 * N, np.int64)
    ruv = np.empty((2 * N, 2))
    for k in range(N):
        rcam[2 * k], rcam[2 * k + 1] = cam[ia[k]], cam[ib[k]]
        ruv[2 * k, 0], ruv[2 * k, 1] = uv[ia[k], 0], uv[ia[k], 1]
        ruv[2 * k + 1, 0], ruv[2 * k + 1, 1] = uv[ib[k], 0], uv[ib[k], 1]
    X0, res0 = triangulate_csr(table, ptr0, rcam, ruv, np.int64(1), rcond)
    H = 0
    for k in range(N):
        if np.isfinite(X0[k, 0]) and np.isfinite(X0[k, 1]) and np.isfinite(X0[k, 2]):
            H += 1
    h_frame = np.empty(H, np.int64)
    h_X = np.empty((H, 3))
    h_ptr = np.arange(0, 2 * H + 1, 2)
    h_gid = np.empty(2 * H, np.int64)
    h_cam = np.empty(2 * H, np.int32)
    h_uv = np.empty((2 * H, 2))
    h_res = np.empty(2 * H)
    h = 0
    for k in range(N):
        if not (np.isfinite(X0[k, 0]) and np.isfinite(X0[k, 1]) and np.isfinite(X0[k, 2])):
            continue
        h_frame[h] = frame[ia[k]]
        h_X[h, 0], h_X[h, 1], h_X[h, 2] = X0[k, 0], X0[k, 1], X0[k, 2]
        for t in range(2):
            r = ia[k] if t == 0 else ib[k]
            h_gid[2 * h + t], h_cam[2 * h + t] = gid[r], cam[r]
            h_uv[2 * h + t, 0], h_uv[2 * h + t, 1] = uv[r, 0], uv[r, 1]
            h_res[2 * h + t] = res0[2 * k + t]
        h += 1
    h_rms = rms_csr(h_res, h_ptr)
    hyp = (h_frame, h_X, h_rms, h_ptr, h_gid, h_cam, h_uv)
    # back-projection passes (only when a third camera holds centroids)
    n_cams = 0
    for c in range(C):
        if per_cam[c] > 0:
            n_cams += 1
    search = n_cams > 2
    if search:
        box, dims, cell_ptr, cell_row, cell_uv = cell_grid(keys, uv, B * C,
                                                           CELLS_PER_CENTROID)
    else:
        box, dims = np.zeros((0, 5)), np.zeros((0, 3), np.int64)
        cell_ptr, cell_row, cell_uv = np.zeros(1, np.int64), np.zeros(0, np.int64), \
            np.zeros((0, 2))
    cam_ok = np.ones(C, np.bool_)
    H = len(hyp[0])
    moved = np.ones(H, np.bool_)
    unfinished = np.zeros(H, np.bool_)
    for gather_pass in range(gather_passes):
        rad = first_radius if gather_pass == 0 else radius
        f_, X_, rms_, ptr_, gid_, cam_, uv_ = hyp
        owner = np.zeros(0, np.int64)
        rows = np.zeros(0, np.int64)
        if search and H:
            hslot = np.minimum(np.searchsorted(frames, f_), max(B - 1, 0))
            o, r, _ = project_search(X_, moved, hslot, ptr_, cam_, np.bool_(True), cam_ok, lo,
                                     voxel_m, shape, indptr, indices, P, centers, d_min, d_max,
                                     C, uv, box, dims, cell_ptr, cell_row, cell_uv, rad,
                                     np.bool_(True))
            same = np.empty(len(o), np.bool_)
            for i in range(len(o)):
                same[i] = frame[r[i]] == f_[o[i]]
            owner, rows = o[same], r[same]
        if len(owner):
            ptr_, gid_, cam_, uv_ = add_rays_csr(ptr_, gid_, cam_, uv_, owner, rows, gid, cam,
                                                 uv)
        redo = unfinished.copy()
        for i in range(len(owner)):
            redo[owner[i]] = True
        n_before = ptr_[1:] - ptr_[:-1]
        if H:
            hyp, kept = _refine_flagged(redo, f_, X_, rms_, ptr_, gid_, cam_, uv_, table, rcond,
                                        radius, max_drop)
        else:
            hyp, kept = (f_, X_, rms_, ptr_, gid_, cam_, uv_), np.ones(H, np.bool_)
        n_after = hyp[3][1:] - hyp[3][:-1]
        moved = redo[kept]
        unfinished = moved & (n_before[kept] - n_after >= max(max_drop, 1))
        H = len(hyp[0])
        if gather_pass == 0 and H > 1:
            f_, X_, rms_ = hyp[0], hyp[1], hyp[2]
            order_s = rank_by_score(np.arange(H), n_after, rms_)
            rank = np.empty(H)
            for i in range(H):
                rank[order_s[i]] = i
            _, hs = _slots(f_)
            Y = X_.copy()
            for i in range(H):
                Y[i, 2] += hs[i] * FRAME_SEPARATION_M
            keep = np.flatnonzero(close_components(Y, slot_x_order(hs, Y[:, 0].copy()), hs,
                                                   dedupe_radius, rank))
            hyp = take_csr(keep, hyp[0], hyp[1], hyp[2], hyp[3], hyp[4], hyp[5], hyp[6])
            moved, unfinished = moved[keep], unfinished[keep]
            H = len(keep)
    return hyp, N


def compiled_association(hyp: Hypotheses, alive: Centroids, rig, grid, groups, cameras,
                         radius_px: float, outlier_px: float, max_drop: int):
    """A node's 3D+2D in one compiled call: hypotheses take the nearest alive centroid of the
    cameras of their group, and those that gained rays (or must be refined anyway) are
    re-triangulated.

    The same as, in `node_step`: per group g (in order) with members and cameras, `gather_rays`
    of its members into ``cameras[g]`` (nearest, cameras holding one of their rays skipped, the
    node's `CentroidIndex`), `add_rays` of every hit; then, if some group was searched, the
    hypotheses that gained a ray or are flagged in ``groups == 2`` re-triangulated dropping
    outliers (`refine`), after the others: ``concat(unchanged, refine(changed))``.

    Parameters
    ----------
    hyp : Hypotheses; alive : Centroids (not empty)
    rig : Rig; grid : VisibilityGrid or None
    groups : (H,) int64, the group of each hypothesis (0, 1 or 2; group 2 is refined whenever
        a group was searched, as merged hypotheses are)
    cameras : (3, C) bool, the cameras each group searches
    radius_px : float, search radius; outlier_px : float; max_drop : int

    Returns
    -------
    hyp : Hypotheses
    associated : int, rays added
    """
    table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr, indices = \
        _scene_arrays(rig, grid)
    (frame, X, rms, ptr, gid, cam, uv), n = _associate(
        *_hyp_arrays(hyp), *_cent_arrays(alive), owned(groups, np.int64),
        owned(cameras, np.bool_), len(rig), table, rcond, P, centers, d_min, d_max, lo, voxel_m,
        shape, indptr, indices, float(radius_px), float(outlier_px), int(max_drop))
    return Hypotheses.unchecked(frame, X, rms, ptr, gid, cam, uv), int(n)


@njit(cache=True, nogil=True)
def _associate(h_frame, h_X, h_rms, h_ptr, h_gid, h_cam, h_uv, frame, cam, uv, gid, groups,
               cameras, n_cameras, table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape,
               indptr, indices, radius, outlier_px, max_drop):  # pragma: no cover
    """Compiled body of `compiled_association`."""
    C = n_cameras
    frames, slot = _slots(frame)
    B = len(frames)
    box, dims, cell_ptr, cell_row, cell_uv = cell_grid(slot * C + cam, uv, B * C,
                                                       CELLS_PER_CENTROID)
    hslot = np.minimum(np.searchsorted(frames, h_frame), max(B - 1, 0))
    owner = np.zeros(0, np.int64)
    rows = np.zeros(0, np.int64)
    searched = False
    for g in range(3):
        active = groups == g
        if not active.any() or not cameras[g].any():
            continue
        searched = True
        o, r, _ = project_search(h_X, active, hslot, h_ptr, h_cam, np.bool_(True), cameras[g], lo,
                                 voxel_m, shape, indptr, indices, P, centers, d_min, d_max, C,
                                 uv, box, dims, cell_ptr, cell_row, cell_uv, radius, np.bool_(True))
        same = np.empty(len(o), np.bool_)
        for i in range(len(o)):
            same[i] = frame[r[i]] == h_frame[o[i]]
        owner = np.concatenate((owner, o[same]))
        rows = np.concatenate((rows, r[same]))
    if not searched:
        return (h_frame, h_X, h_rms, h_ptr, h_gid, h_cam, h_uv), 0
    ptr, rgid, rcam, ruv = h_ptr, h_gid, h_cam, h_uv
    if len(owner):
        ptr, rgid, rcam, ruv = add_rays_csr(h_ptr, h_gid, h_cam, h_uv, owner, rows, gid, cam,
                                            uv)
    changed = groups == 2
    for i in range(len(owner)):
        changed[owner[i]] = True
    same_ = np.flatnonzero(~changed)
    moved = np.flatnonzero(changed)
    a = take_csr(same_, h_frame, h_X, h_rms, ptr, rgid, rcam, ruv)
    b = take_csr(moved, h_frame, h_X, h_rms, ptr, rgid, rcam, ruv)
    b, _ = _refine_flagged(np.ones(len(moved), np.bool_), b[0], b[1], b[2], b[3], b[4], b[5],
                           b[6], table, rcond, outlier_px, max_drop)
    return concat_csr(a, b), len(owner)  # the unchanged ones, then the refined


def compiled_claims(hyp: Hypotheses, alive: Centroids, rig, grid, pairs, F, p):
    """A node's claims, 2D+2D and claims again in one compiled call.

    The same as, in `node_step`: ``big1, small, claimed = resolve(hyp, P, min_rays)``; the
    alive centroids without the claimed ones; ``cand = round_candidates(...)`` over `pairs`;
    ``big2, small, claimed = resolve(cand + small, P, min_rays, claimed)``; ``small =
    resolve(small, P, 2, claimed)[0]`` (SMALL hypotheses one-to-one too).

    Parameters
    ----------
    hyp : Hypotheses, after 3D+3D and 3D+2D; alive : Centroids, the node's alive centroids
    rig : Rig; grid : VisibilityGrid or None
    pairs : (P, 2) int64, F : (P, 3, 3), the camera pairs across the children
    p : ReconstructionParams

    Returns
    -------
    big : Hypotheses, ``big1`` then ``big2``
    small : Hypotheses
    n_candidates : int, epipolar candidates of the 2D+2D
    """
    from .stages import DEDUPE_RADIUS_M, FIRST_GATHER_FACTOR, GATHER_PASSES

    table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr, indices = \
        _scene_arrays(rig, grid)
    big, small, n = _claims(
        _hyp_arrays(hyp), *_cent_arrays(alive), owned(pairs, np.int64).reshape(-1, 2),
        owned(F, np.float64).reshape(-1, 3, 3), len(rig), float(p.sampson_tol_px),
        int(p.pair_budget), table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr,
        indices, float(FIRST_GATHER_FACTOR * p.distance2d3d_tol_px), float(p.distance2d3d_tol_px),
        int(p.max_outlier_drops), float(min(p.distance3d_tol_m, DEDUPE_RADIUS_M)),
        int(GATHER_PASSES), int(p.min_rays))
    return Hypotheses.unchecked(*big), Hypotheses.unchecked(*small), int(n)


_RESOLVE_SLACK, _RESOLVE_FLOOR = 64, 65536
"""As `resolve`: the claim mask is indexed by gid minus the smallest gid when the gids span at
most ``_RESOLVE_SLACK * n + _RESOLVE_FLOOR`` values, else by the rank of the gid (only their
equality matters to the claims)."""


@njit(cache=True, nogil=True)
def _resolve_csr(h, claimed_in, table, rcond, min_rays):  # pragma: no cover
    """`resolve(hyp, P, min_rays, claimed_in)` of a CSR set `h`: (accepted, demoted, claimed
    (sorted distinct gids, `claimed_in`'s included))."""
    frame, X, rms, ptr, gid, cam, uv = h
    R, Q = len(gid), len(claimed_in)
    if R + Q == 0:
        return h, h, np.zeros(0, np.int64)
    lo = np.iinfo(np.int64).max
    hi = np.iinfo(np.int64).min
    for i in range(R):
        lo, hi = min(lo, gid[i]), max(hi, gid[i])
    for i in range(Q):
        lo, hi = min(lo, claimed_in[i]), max(hi, claimed_in[i])
    if hi - lo + 1 <= _RESOLVE_SLACK * (R + Q) + _RESOLVE_FLOOR:
        local = gid - lo
        taken = np.zeros(hi - lo + 1, np.bool_)
        for i in range(Q):
            taken[claimed_in[i] - lo] = True
        values = np.zeros(0, np.int64)
    else:
        both = np.concatenate((gid, claimed_in))
        values = np.unique(both)
        rank = np.searchsorted(values, both)
        local = rank[:R]
        taken = np.zeros(len(values), np.bool_)
        for i in range(Q):
            taken[rank[R + i]] = True
    acc, dem, X2, rms2, n, rix = resolve_passes(table, rcond, np.int64(1), ptr, local,
                                                cam.astype(np.int64), uv, X, rms, taken,
                                                min_rays, np.int64(64))
    out = []
    for ids in (acc, dem):
        o_ptr, o_gid, o_cam, o_uv = segment_rays(ids, ptr, n, rix, gid, cam, uv)
        o_frame = np.empty(len(ids), np.int64)
        o_X = np.empty((len(ids), 3))
        o_rms = np.empty(len(ids))
        for i in range(len(ids)):
            k = ids[i]
            o_frame[i] = frame[k]
            o_X[i, 0], o_X[i, 1], o_X[i, 2] = X2[k, 0], X2[k, 1], X2[k, 2]
            o_rms[i] = rms2[k]
        out.append((o_frame, o_X, o_rms, o_ptr, o_gid, o_cam, o_uv))
    held = np.flatnonzero(taken)
    claimed = held + lo if len(values) == 0 else values[held]
    return out[0], out[1], claimed


@njit(cache=True, nogil=True)
def _claims(h, frame, cam, uv, gid, pairs, F, n_cameras, max_err, budget, table, rcond, P,
            centers, d_min, d_max, lo, voxel_m, shape, indptr, indices, first_radius, radius,
            max_drop, dedupe_radius, gather_passes, min_rays):  # pragma: no cover
    """Compiled body of `compiled_claims`. Returns (big, small, candidates)."""
    big1, small, claimed = _resolve_csr(h, np.zeros(0, np.int64), table, rcond, min_rays)
    # the alive centroids no BIG hypothesis claimed (claimed is sorted)
    keep = np.empty(len(gid), np.bool_)
    for k in range(len(gid)):
        i = np.searchsorted(claimed, gid[k])
        keep[k] = not (i < len(claimed) and claimed[i] == gid[k])
    rows = np.flatnonzero(keep)
    cand, N = _round(frame[rows], cam[rows], uv[rows], gid[rows], pairs, F, n_cameras, max_err,
                     budget, table, rcond, P, centers, d_min, d_max, lo, voxel_m, shape, indptr,
                     indices, first_radius, radius, max_drop, dedupe_radius, gather_passes)
    big2, small, claimed = _resolve_csr(concat_csr(cand, small), claimed, table, rcond, min_rays)
    small, _, _ = _resolve_csr(small, claimed, table, rcond, np.int64(2))
    return concat_csr(big1, big2), small, N
