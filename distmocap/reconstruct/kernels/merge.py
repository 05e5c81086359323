"""3D + 3D: hypotheses of one frame closer than a radius merged when their united rays agree
with one point."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...geometry.triangulate import (MIN_ANGLE_DEG, camera_table_of, rcond_for_angle, rms_csr,
                                     rms_residual, triangulate, triangulate_csr)
from ..frame import Hypotheses, concat_hypotheses
from .cluster import _nearest_neighbours, _sweep_nearest
from .csr import _keep_rays, concat_csr, take_csr
from .rays import (_farther_rays, _one_ray_per_camera, _repeated_rays, _shares_camera, _unique_rays,
                   _worst_ray)
from .slots import FRAME_SEPARATION_M, owned
from .sort import slot_x_order

__all__ = ["MERGE_CHI2_3DOF", "merge_close"]

MERGE_CHI2_3DOF = 25.9
"""99.999 % quantile of the chi-square distribution with 3 degrees of freedom: keeping two
fragments of one marker apart is a certain ghost, so the test rejects a true merge only once in
100,000."""


def merge_close(hyp: Hypotheses, P, radius_m, side=None, max_residual_px=np.inf,
                refine_passes=1, max_rounds=4, neighbours=8, sigma_px=None,
                chi2_max=MERGE_CHI2_3DOF, max_conflicts=1):
    """Merge hypotheses of one frame closer than `radius_m` (3D + 3D), re-triangulating.

    Two hypotheses merge when each is the other's nearest neighbour within the radius (from the
    other side when `side` is given: the tree's two children) and their united rays agree with
    one point: at most `max_conflicts` cameras hold two different centroids of the union (a marker
    makes one centroid per camera; one conflict is a ray a fragment took from a neighbour, and the
    ray nearer the merged point stays), and re-triangulated from the union no ray's reprojection
    error may exceed `max_residual_px`, and, when `sigma_px` (the centroid error) is given, the
    fit may not
    get worse than one point explains: the increase of the sum of squared residuals from the two
    separate fits to the united one, in units of ``sigma_px**2``, is chi-square with 3 degrees of
    freedom for one marker and must stay below `chi2_max` (default: its 99.999 % quantile). Two
    distinct markers a few centimetres apart fail that test even where every ray stays within
    `max_residual_px`. Merging repeats (up to `max_rounds`) so that a marker split in three comes
    together; across sides one round is made.

    Parameters
    ----------
    hyp : Hypotheses
    P : (C, 3, 4) projection matrices
    radius_m : float
    side : (H,) int or None
    max_residual_px : float, consistency limit of a merge, pixels

    Returns
    -------
    merged : Hypotheses, unmerged hypotheses first (in their order), then the merged ones
    n_merged : int, number of hypotheses that were merged away
    """
    H0 = len(hyp)
    side = None if side is None else np.asarray(side)
    rounds = 1 if side is not None else max_rounds
    if H0 > 1 and np.isfinite(radius_m) and radius_m > 0 and np.isfinite(hyp.X).all():
        # the same rounds in one compiled call (positions finite: the neighbour sweep)
        out = _merge_rounds(
            owned(hyp.frame, np.int64), owned(hyp.X, np.float64), owned(hyp.rms_px, np.float64),
            owned(hyp.ray_ptr, np.int64), owned(hyp.ray_gid, np.int64),
            owned(hyp.ray_cam, np.int32), owned(hyp.ray_uv, np.float64),
            owned(np.zeros(H0) if side is None else side, np.int64), side is not None,
            camera_table_of(owned(P, np.float64)), rcond_for_angle(MIN_ANGLE_DEG), float(radius_m),
            float(max_residual_px), int(refine_passes), int(rounds), int(neighbours + 1),
            sigma_px is not None, float(chi2_max * sigma_px ** 2) if sigma_px is not None else 0.0,
            int(max_conflicts))
        merged = Hypotheses.unchecked(*out)
        return merged, H0 - len(merged)
    return _merge_close_rounds(hyp, P, radius_m, side, max_residual_px, refine_passes, rounds,
                               neighbours, sigma_px, chi2_max, max_conflicts)


def _merge_close_rounds(hyp, P, radius_m, side, max_residual_px, refine_passes, rounds,
                        neighbours, sigma_px, chi2_max, max_conflicts):
    """`merge_close` as a chain of numpy and compiled calls (any positions: non-finite ones go
    through a KD-tree); `_merge_rounds` is the same for finite positions in one call."""
    H0 = len(hyp)
    for _ in range(rounds):
        H = len(hyp)
        if H <= 1:
            break
        nn = _nearest_neighbours(hyp, radius_m, min(H, neighbours + 1), side)
        i = np.flatnonzero(nn >= 0)
        mutual = i[(nn[nn[i]] == i) & (i < nn[i])]
        if len(mutual) == 0:
            break
        a, b = mutual, nn[mutual]
        pair = hyp.take(np.stack([a, b], axis=1).ravel())
        # regroup the two members' rays into one hypothesis per pair
        owner = pair.ray_owner // 2
        order = np.argsort(owner, kind="stable")
        ptr = np.zeros(len(a) + 1, np.int64)
        np.cumsum(np.bincount(owner, minlength=len(a)), out=ptr[1:])
        union = Hypotheses.unchecked(hyp.frame[a], 0.5 * (hyp.X[a] + hyp.X[b]), np.zeros(len(a)),
                                     ptr, pair.ray_gid[order], pair.ray_cam[order],
                                     pair.ray_uv[order])
        union = _unique_rays(union)
        n_union = union.n_rays
        union = _one_ray_per_camera(union, P, refine_passes)
        X, res = triangulate(P, union.ray_ptr, union.ray_cam, union.ray_uv, refine=refine_passes)
        _, worst = _worst_ray(res, union.ray_ptr)
        # one marker leaves one centroid per camera: two points with different centroids in
        # several cameras are two markers (the tree's children never share cameras)
        ok = np.all(np.isfinite(X), axis=1) & (worst <= max_residual_px) & \
            (n_union - union.n_rays <= max_conflicts)
        if sigma_px is not None:
            sse_parts = hyp.rms_px[a] ** 2 * hyp.n_rays[a] + hyp.rms_px[b] ** 2 * hyp.n_rays[b]
            rms_union = rms_residual(res, union.ray_ptr)
            d_sse = rms_union ** 2 * union.n_rays - sse_parts
            ok &= d_sse <= chi2_max * sigma_px ** 2
        if not ok.any():
            break
        merged = Hypotheses.unchecked(union.frame, X, rms_residual(res, union.ray_ptr),
                                      union.ray_ptr, union.ray_gid, union.ray_cam,
                                      union.ray_uv).take(ok)
        gone = np.zeros(H, dtype=bool)
        gone[a[ok]] = gone[b[ok]] = True
        if side is not None:
            side = np.concatenate([side[~gone], np.full(int(ok.sum()), -1)])
        hyp = concat_hypotheses([hyp.take(~gone), merged])
    return hyp, H0 - len(hyp)


@njit(cache=True, nogil=True)
def _merge_rounds(frame, X, rms, ptr, gid, cam, uv, side, use_side, table, rcond, radius,
                  max_residual, refine, rounds, k_max, use_chi2, chi2_limit,
                  max_conflicts):  # pragma: no cover
    """Compiled body of `merge_close` for finite positions: the same rounds (mutual nearest
    neighbours, the union of their rays without repeated centroids and with one ray per camera,
    re-triangulated, the consistency tests), each round's unmerged hypotheses first, then the
    merged ones. Returns the set (frame, X, rms, ptr, gid, cam, uv)."""
    for _ in range(rounds):
        H = len(frame)
        if H <= 1:
            break
        # _nearest_neighbours: frame slots, frame-offset points, sorted by slot then x
        frames = np.unique(frame)
        slot = np.searchsorted(frames, frame)
        Y = X.copy()
        for h in range(H):
            Y[h, 2] += slot[h] * FRAME_SEPARATION_M
        order = slot_x_order(slot, Y[:, 0].copy())
        nn = _sweep_nearest(Y, order, slot, side, use_side, radius, min(H, k_max))
        A = 0
        for i in range(H):
            j = nn[i]
            if j >= 0 and nn[j] == i and i < j:
                A += 1
        if A == 0:
            break
        a = np.empty(A, np.int64)
        b = np.empty(A, np.int64)
        t = 0
        for i in range(H):
            j = nn[i]
            if j >= 0 and nn[j] == i and i < j:
                a[t], b[t] = i, j
                t += 1
        # the union of each pair's rays (a's, then b's), repeated centroids dropped
        u_ptr = np.zeros(A + 1, np.int64)
        for t in range(A):
            u_ptr[t + 1] = u_ptr[t] + (ptr[a[t] + 1] - ptr[a[t]]) + (ptr[b[t] + 1] - ptr[b[t]])
        R = u_ptr[A]
        u_gid = np.empty(R, np.int64)
        u_cam = np.empty(R, np.int32)
        u_uv = np.empty((R, 2))
        for t in range(A):
            m = u_ptr[t]
            for h in (a[t], b[t]):
                for r in range(ptr[h], ptr[h + 1]):
                    u_gid[m], u_cam[m] = gid[r], cam[r]
                    u_uv[m, 0], u_uv[m, 1] = uv[r, 0], uv[r, 1]
                    m += 1
        rep = _repeated_rays(u_ptr, u_gid)
        u_ptr, u_gid, u_cam, u_uv = _keep_rays(u_ptr, ~rep, u_gid, u_cam, u_uv)
        n_union = u_ptr[1:] - u_ptr[:-1]
        # one ray per camera: where two share one, the one nearer the point stays
        if _shares_camera(u_ptr, u_cam):
            _, res0 = triangulate_csr(table, u_ptr, u_cam.astype(np.int64), u_uv, refine, rcond)
            drop = _farther_rays(u_ptr, u_cam, res0)
            if drop.any():
                u_ptr, u_gid, u_cam, u_uv = _keep_rays(u_ptr, ~drop, u_gid, u_cam, u_uv)
        n_after = u_ptr[1:] - u_ptr[:-1]
        Xu, res = triangulate_csr(table, u_ptr, u_cam.astype(np.int64), u_uv, refine, rcond)
        _, worst = _worst_ray(res, u_ptr)
        rms_u = rms_csr(res, u_ptr)
        n_rays = ptr[1:] - ptr[:-1]
        ok = np.empty(A, np.bool_)
        for t in range(A):
            ok[t] = (np.isfinite(Xu[t, 0]) and np.isfinite(Xu[t, 1]) and np.isfinite(Xu[t, 2])
                     and worst[t] <= max_residual and n_union[t] - n_after[t] <= max_conflicts)
            if use_chi2:
                ra, rb = rms[a[t]], rms[b[t]]
                sse_parts = ra * ra * n_rays[a[t]] + rb * rb * n_rays[b[t]]
                d_sse = rms_u[t] * rms_u[t] * n_after[t] - sse_parts
                ok[t] = ok[t] and d_sse <= chi2_limit
        if not ok.any():
            break
        gone = np.zeros(H, np.bool_)
        for t in range(A):
            if ok[t]:
                gone[a[t]] = True
                gone[b[t]] = True
        stay = np.flatnonzero(~gone)
        good = np.flatnonzero(ok)
        s_set = take_csr(stay, frame, X, rms, ptr, gid, cam, uv)
        u_frame = np.empty(A, np.int64)
        for t in range(A):
            u_frame[t] = frame[a[t]]
        m_set = take_csr(good, u_frame, Xu, rms_u, u_ptr, u_gid, u_cam, u_uv)
        frame, X, rms, ptr, gid, cam, uv = concat_csr(s_set, m_set)
        if use_side:
            side2 = np.full(len(stay) + len(good), -1, np.int64)
            for i in range(len(stay)):
                side2[i] = side[stay[i]]
            side = side2
    return frame, X, rms, ptr, gid, cam, uv

