"""The node step of a node over two cameras, compiled whole (issue 15: per-call cost).

Half the nodes of a plan join two cameras (level 1). Such a node receives no hypotheses, and
its three phases reduce to one round of 2D+2D over its one camera pair: epipolar candidates
(`match_pairs`), two-ray points (`pair_hypotheses`, with their RMS residual), no
back-projection (no third camera holds a centroid), candidates of one point reduced to one
(`dedupe_close`, best score first), nothing BIG to claim (``min_rays > 2``), and the SMALL
points made one-to-one (`resolve` with ``min_rays = 2``). `node_step` runs that chain as a
chain of numpy and compiled calls at about 0.4 ms a node whatever its data (measured on
thesis-256, single frames); `pair_round` runs it as one compiled call over the CSR arrays,
with the same compiled bodies in the same order, so that its output is the same, array for
array (tests/test_tree.py compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..geometry.triangulate import (MIN_ANGLE_DEG, _rcond, _rig_table, _rms_csr,
                                    _triangulate_csr)
from .frame import Centroids, Hypotheses
from .kernels import (FRAME_SEPARATION_M, _close_components, _resolve_passes, _score_order,
                      _segment_rays)

__all__ = ["pair_round"]

_RESOLVE_SLACK, _RESOLVE_FLOOR = 64, 65536
"""As `resolve`: the claim mask is indexed by gid minus the smallest gid when the gids span at
most ``_RESOLVE_SLACK * n + _RESOLVE_FLOOR`` values, else by the rank of the gid."""


def pair_round(cent: Centroids, pair, F, P, sampson_px: float, dedupe_radius_m: float):
    """The SMALL points of a node over camera pair ``(a, b)``: one 2D+2D round, one-to-one.

    The same as, in `node_step` of a node whose children hand up no hypotheses and whose one
    camera pair across the children is `pair` (with ``min_rays > 2``): `round_candidates` over
    that pair, then `resolve` of its output with ``min_rays = 2``.

    Parameters
    ----------
    cent : Centroids, the node's alive centroids (one frame or a batch), in the node's order
        (the first child's, then the second's)
    pair : (2,) int, cameras (a, b), a of the first child
    F : (3, 3) fundamental matrix of the pair, ``x_b^T F x_a = 0`` in ideal pixels
    P : (C, 3, 4) projection matrices (ideal pixels), the rig's
    sampson_px : float, gate on the Sampson error, pixels
    dedupe_radius_m : float, candidates closer than this are one point

    Returns
    -------
    small : Hypotheses, two-ray points, no centroid in two, in `resolve`'s output order
    n_candidates : int, epipolar candidates
    """
    P = np.asarray(P, dtype=float)
    ptr, gid, cam, uv, frame, X, rms, n_cand = _pair_round(
        cent.frame, cent.cam, cent.uv, cent.gid, int(pair[0]), int(pair[1]),
        np.asarray(F, dtype=float), _rig_table(P), _rcond(MIN_ANGLE_DEG), float(sampson_px),
        float(dedupe_radius_m))
    return Hypotheses._raw(frame, X, rms, ptr, gid, cam, uv), int(n_cand)


@njit(cache=True, nogil=True)
def _rows_by_frame(frame, cam, c):  # pragma: no cover
    """Rows of camera `c`, by frame (a stable merge sort: table order within a frame)."""
    rows = np.flatnonzero(cam == c)
    m = len(rows)
    tmp = np.empty(m, np.int64)
    width = 1
    while width < m:
        for lo in range(0, m, 2 * width):
            mid, hi = min(lo + width, m), min(lo + 2 * width, m)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if frame[rows[j]] < frame[rows[i]]:
                    tmp[k] = rows[j]
                    j += 1
                else:
                    tmp[k] = rows[i]
                    i += 1
                k += 1
            while i < mid:
                tmp[k] = rows[i]
                i += 1
                k += 1
            while j < hi:
                tmp[k] = rows[j]
                j += 1
                k += 1
        rows, tmp = tmp, rows
        width *= 2
    return rows


@njit(cache=True, nogil=True)
def _slot_x_order(slot, x):  # pragma: no cover
    """``np.lexsort((x, slot))``: by slot, then x, then index (a stable bottom-up merge sort)."""
    m = len(x)
    order = np.arange(m)
    tmp = np.empty(m, np.int64)
    width = 1
    while width < m:
        for lo in range(0, m, 2 * width):
            mid, hi = min(lo + width, m), min(lo + 2 * width, m)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                a, b = order[i], order[j]
                if slot[b] < slot[a] or (slot[b] == slot[a] and x[b] < x[a]):
                    tmp[k] = b
                    j += 1
                else:
                    tmp[k] = a
                    i += 1
                k += 1
            while i < mid:
                tmp[k] = order[i]
                i += 1
                k += 1
            while j < hi:
                tmp[k] = order[j]
                j += 1
                k += 1
        order, tmp = tmp, order
        width *= 2
    return order


@njit(cache=True, nogil=True)
def _pair_round(frame, cam, uv, gid, a, b, F, table, rcond, max_err,
                radius):  # pragma: no cover
    """Compiled body of `pair_round`. Returns the SMALL points as (ptr, gid, cam, uv, frame,
    X, rms) and the number of epipolar candidates."""
    # match_pairs: frame by frame (ascending), every centroid of a with every one of b, in
    # table order, kept when the Sampson error is below max_err (`_epipolar_candidates`)
    rows_a = _rows_by_frame(frame, cam, a)
    rows_b = _rows_by_frame(frame, cam, b)
    na_all, nb_all = len(rows_a), len(rows_b)
    ia = np.empty(na_all * nb_all, np.int64)
    ib = np.empty(na_all * nb_all, np.int64)
    lt0 = np.empty(nb_all)
    lt1 = np.empty(nb_all)
    for j in range(nb_all):
        rb = rows_b[j]
        ub, wb = uv[rb, 0], uv[rb, 1]
        lt0[j] = F[0, 0] * ub + F[1, 0] * wb + F[2, 0]
        lt1[j] = F[0, 1] * ub + F[1, 1] * wb + F[2, 1]
    lim2 = max_err * max_err
    N = 0
    i0 = j0 = 0
    while i0 < na_all and j0 < nb_all:
        fa, fb = frame[rows_a[i0]], frame[rows_b[j0]]
        if fa < fb:
            i0 += 1
            continue
        if fb < fa:
            j0 += 1
            continue
        i1 = i0
        while i1 < na_all and frame[rows_a[i1]] == fa:
            i1 += 1
        j1 = j0
        while j1 < nb_all and frame[rows_b[j1]] == fa:
            j1 += 1
        for i in range(i0, i1):
            ra = rows_a[i]
            ua, wa = uv[ra, 0], uv[ra, 1]
            l0 = F[0, 0] * ua + F[0, 1] * wa + F[0, 2]
            l1 = F[1, 0] * ua + F[1, 1] * wa + F[1, 2]
            l2 = F[2, 0] * ua + F[2, 1] * wa + F[2, 2]
            ll = l0 * l0 + l1 * l1
            for j in range(j0, j1):
                rb = rows_b[j]
                num = uv[rb, 0] * l0 + uv[rb, 1] * l1 + l2
                den = ll + lt0[j] * lt0[j] + lt1[j] * lt1[j]
                if num * num < lim2 * den:
                    ia[N] = ra
                    ib[N] = rb
                    N += 1
        i0, j0 = i1, j1
    # pair_hypotheses: triangulated (one refinement pass), the finite ones kept with their RMS
    ptr = np.arange(0, 2 * N + 1, 2)
    rcam = np.empty(2 * N, np.int64)
    ruv = np.empty((2 * N, 2))
    for k in range(N):
        rcam[2 * k], rcam[2 * k + 1] = cam[ia[k]], cam[ib[k]]
        ruv[2 * k, 0], ruv[2 * k, 1] = uv[ia[k], 0], uv[ia[k], 1]
        ruv[2 * k + 1, 0], ruv[2 * k + 1, 1] = uv[ib[k], 0], uv[ib[k], 1]
    X, res = _triangulate_csr(table, ptr, rcam, ruv, 1, rcond)
    fin = np.empty(N, np.int64)
    H = 0
    for k in range(N):
        if np.isfinite(X[k, 0]) and np.isfinite(X[k, 1]) and np.isfinite(X[k, 2]):
            fin[H] = k
            H += 1
    fin = fin[:H]
    res_k = np.empty(2 * H)
    for h in range(H):
        res_k[2 * h], res_k[2 * h + 1] = res[2 * fin[h]], res[2 * fin[h] + 1]
    ptr_k = np.arange(0, 2 * H + 1, 2)
    rms = _rms_csr(res_k, ptr_k)
    Xk = np.empty((H, 3))
    for h in range(H):
        Xk[h, 0], Xk[h, 1], Xk[h, 2] = X[fin[h], 0], X[fin[h], 1], X[fin[h], 2]
    # dedupe_close, best score first (`score_order`: all have two rays, so by RMS)
    keep = np.arange(H)
    if H > 1:
        two = np.full(H, 2, np.int64)
        order = _score_order(np.arange(H), two, rms)
        rank = np.empty(H)
        for i in range(H):
            rank[order[i]] = i
        slot = np.zeros(H, np.int64)  # candidates come in frame order: slot = frame rank
        for h in range(1, H):
            f_prev, f_h = frame[ia[fin[h - 1]]], frame[ia[fin[h]]]
            slot[h] = slot[h - 1] + (1 if f_h != f_prev else 0)
        Y = Xk.copy()
        for h in range(H):
            Y[h, 2] += slot[h] * FRAME_SEPARATION_M
        keep_mask = _close_components(Y, _slot_x_order(slot, Y[:, 0].copy()), slot, radius,
                                      rank)
        keep = np.flatnonzero(keep_mask)
    M = len(keep)
    # resolve(min_rays=2): every centroid in at most one, best score first
    s_ptr = np.arange(0, 2 * M + 1, 2)
    s_gid = np.empty(2 * M, np.int64)
    s_cam = np.empty(2 * M, np.int32)
    s_cam64 = np.empty(2 * M, np.int64)
    s_uv = np.empty((2 * M, 2))
    s_X = np.empty((M, 3))
    s_rms = np.empty(M)
    for m in range(M):
        h = keep[m]
        k = fin[h]
        s_X[m, 0], s_X[m, 1], s_X[m, 2] = Xk[h, 0], Xk[h, 1], Xk[h, 2]
        s_rms[m] = rms[h]
        for t, r in ((0, ia[k]), (1, ib[k])):
            s_gid[2 * m + t] = gid[r]
            s_cam[2 * m + t] = cam[r]
            s_cam64[2 * m + t] = cam[r]
            s_uv[2 * m + t, 0], s_uv[2 * m + t, 1] = uv[r, 0], uv[r, 1]
    if M == 0:
        return (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32),
                np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), N)
    lo, hi = s_gid.min(), s_gid.max()
    if hi - lo + 1 <= _RESOLVE_SLACK * len(s_gid) + _RESOLVE_FLOOR:
        local = s_gid - lo
        taken = np.zeros(hi - lo + 1, np.bool_)
    else:  # compact: the rank of each gid (only equality matters to the claims)
        srt = np.argsort(s_gid)
        local = np.empty(len(s_gid), np.int64)
        G = 0
        for i in range(len(srt)):
            if i > 0 and s_gid[srt[i]] != s_gid[srt[i - 1]]:
                G += 1
            local[srt[i]] = G
        taken = np.zeros(G + 1, np.bool_)
    acc, _, Xr, rmsr, n, rix = _resolve_passes(table, rcond, 1, s_ptr, local, s_cam64, s_uv,
                                               s_X, s_rms, taken, 2, 64)
    o_ptr, o_gid, o_cam, o_uv = _segment_rays(acc, s_ptr, n, rix, s_gid, s_cam, s_uv)
    A = len(acc)
    o_frame = np.empty(A, np.int64)
    o_X = np.empty((A, 3))
    o_rms = np.empty(A)
    for i in range(A):
        h = acc[i]
        o_frame[i] = frame[ia[fin[keep[h]]]]
        o_X[i, 0], o_X[i, 1], o_X[i, 2] = Xr[h, 0], Xr[h, 1], Xr[h, 2]
        o_rms[i] = rmsr[h]
    return o_ptr, o_gid, o_cam, o_uv, o_frame, o_X, o_rms, N
