"""Epipolar matching (thesis C.1, 2D+2D): candidate centroid pairs of camera pairs by their
Sampson error, and the two-ray hypotheses triangulated from them."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...geometry.triangulate import rms_residual, triangulate
from ..frame import Centroids, Hypotheses
from .slots import frame_slots

__all__ = ["match_pairs", "pair_hypotheses", "epipolar_candidates"]


@njit(cache=True, nogil=True)
def epipolar_candidates(uv, order, start, counts, va, vb, vpair, F, max_err):  # pragma: no cover
    """Compiled body of `match_pairs`: every centroid pair of every virtual camera pair.

    For virtual pair v the candidates are the centroids ``order[start[va[v]] + i]`` of camera a
    and ``order[start[vb[v]] + j]`` of camera b whose Sampson error under ``F[vpair[v]]`` is below
    `max_err`. numba: one pass, no temporaries per combination (measured ~20x the numpy version).
    """
    total = 0
    for v in range(len(va)):
        total += counts[va[v]] * counts[vb[v]]
    out_a = np.empty(total, np.int64)
    out_b = np.empty(total, np.int64)
    out_p = np.empty(total, np.int64)
    out_e = np.empty(total, np.float64)
    lt0 = np.empty(0, np.float64)
    lt1 = np.empty(0, np.float64)
    n = 0
    lim2 = max_err * max_err
    for v in range(len(va)):
        f = F[vpair[v]]
        sa, na = start[va[v]], counts[va[v]]
        sb, nb = start[vb[v]], counts[vb[v]]
        if len(lt0) < nb:
            lt0 = np.empty(nb, np.float64)
            lt1 = np.empty(nb, np.float64)
        for j in range(nb):
            rb = order[sb + j]
            ub, wb = uv[rb, 0], uv[rb, 1]
            lt0[j] = f[0, 0] * ub + f[1, 0] * wb + f[2, 0]
            lt1[j] = f[0, 1] * ub + f[1, 1] * wb + f[2, 1]
        for i in range(na):
            ra = order[sa + i]
            ua, wa = uv[ra, 0], uv[ra, 1]
            l0 = f[0, 0] * ua + f[0, 1] * wa + f[0, 2]
            l1 = f[1, 0] * ua + f[1, 1] * wa + f[1, 2]
            l2 = f[2, 0] * ua + f[2, 1] * wa + f[2, 2]
            ll = l0 * l0 + l1 * l1
            for j in range(nb):
                rb = order[sb + j]
                num = uv[rb, 0] * l0 + uv[rb, 1] * l1 + l2
                den = ll + lt0[j] * lt0[j] + lt1[j] * lt1[j]
                if num * num < lim2 * den:
                    out_a[n] = ra
                    out_b[n] = rb
                    out_p[n] = vpair[v]
                    out_e[n] = abs(num) / np.sqrt(den)
                    n += 1
    return out_a[:n], out_b[:n], out_p[:n], out_e[:n]


def _segments(keys, n_keys):
    """Sort order, start and count of each key 0..n_keys-1."""
    order = np.argsort(keys, kind="stable")
    counts = np.bincount(keys, minlength=n_keys)
    start = np.zeros(n_keys, np.int64)
    np.cumsum(counts[:-1], out=start[1:])
    return order, start, counts


def match_pairs(cent: Centroids, F, pairs, sampson_px, n_cameras, only=None):
    """Epipolar candidates between the centroids of camera pairs, every frame of the batch.

    For every camera pair ``(a, b)`` and every frame, all combinations of a centroid of ``a``
    and one of ``b`` whose Sampson error is below `sampson_px` (thesis function C.1 / 2D+2D).

    Parameters
    ----------
    cent : Centroids, the free centroids (ideal pixels)
    F : (P, 3, 3) ndarray, fundamental matrices, ``x_b^T F x_a = 0`` in ideal pixels
    pairs : (P, 2) int ndarray, camera indices (a, b)
    sampson_px : float, gate on the Sampson error, pixels
    n_cameras : int, C
    only : (P',) int or None, match only these pairs (indices into `pairs`; None: all)

    Returns
    -------
    ia, ib : (N,) int64, rows of `cent` in cameras a and b
    pair : (N,) int64, index into `pairs`
    error_px : (N,) float64, Sampson error, pixels
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    F = np.asarray(F, dtype=float).reshape(-1, 3, 3)
    if len(F) != len(pairs):
        raise ValueError(f"F must be ({len(pairs)}, 3, 3), got {F.shape}")
    empty = (np.zeros(0, np.int64),) * 3 + (np.zeros(0),)
    index = np.arange(len(pairs)) if only is None else np.asarray(only, dtype=np.int64)
    if len(index) and (index.min() < 0 or index.max() >= len(pairs)):
        raise ValueError(f"only must index pairs 0..{len(pairs) - 1}")
    if len(cent) == 0 or len(index) == 0:
        return empty
    C = int(n_cameras)
    frames, (slot,) = frame_slots(cent.frame)
    B = len(frames)
    order, start, counts = _segments(slot * C + cent.cam, B * C)
    # virtual pairs: every pair in every frame slot, kept where both cameras hold centroids
    va = (np.arange(B)[:, None] * C + pairs[index, 0][None, :]).ravel()
    vb = (np.arange(B)[:, None] * C + pairs[index, 1][None, :]).ravel()
    vpair = np.tile(index, B)
    keep = (counts[va] > 0) & (counts[vb] > 0)
    va, vb, vpair = va[keep], vb[keep], vpair[keep]
    if len(va) == 0:
        return empty
    return epipolar_candidates(cent.uv, order.astype(np.int64), start, counts, va, vb,
                               vpair.astype(np.int64), F, float(sampson_px))


def pair_hypotheses(cent: Centroids, ia, ib, P, refine_passes=1, with_rms=False):
    """Two-ray hypotheses from candidate centroid pairs (rows of `cent`).

    Parameters
    ----------
    cent : Centroids
    ia, ib : (N,) int, rows of `cent`
    P : (C, 3, 4) ndarray, projection matrices (ideal pixels)
    with_rms : bool, give each hypothesis the RMS reprojection residual of its two rays (what
        `refine` gives it: a two-ray point drops no ray)

    Returns
    -------
    hyp : Hypotheses, one per candidate that could be triangulated (in front of both cameras,
        rays not near-parallel); rms_px is 0 unless `with_rms` (two rays meet exactly in the
        linear solution's sense only after refinement)
    kept : (H,) int64, index of each hypothesis's candidate pair
    """
    ia = np.asarray(ia, dtype=np.int64)
    ib = np.asarray(ib, dtype=np.int64)
    if len(ia) == 0:
        return Hypotheses.empty(), np.zeros(0, np.int64)
    rows = np.stack([ia, ib], axis=1).ravel()
    cam, uv = cent.cam[rows], cent.uv[rows]
    X, res = triangulate(P, np.arange(0, 2 * len(ia) + 1, 2), cam, uv, refine=refine_passes)
    ok = np.all(np.isfinite(X), axis=1)
    kept = np.flatnonzero(ok)
    if len(kept) < len(ia):
        ia, X = ia[kept], X[kept]
        ray_ok = np.repeat(ok, 2)
        rows, cam, uv, res = rows[ray_ok], cam[ray_ok], uv[ray_ok], res[ray_ok]
    H = len(ia)
    ptr = np.arange(0, 2 * H + 1, 2)
    rms = rms_residual(res, ptr) if with_rms else np.zeros(H)
    hyp = Hypotheses.unchecked(cent.frame[ia], X, rms, ptr, cent.gid[rows], cam, uv)
    return hyp, kept

