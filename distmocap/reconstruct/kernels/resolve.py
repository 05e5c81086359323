"""Conflict resolution (thesis C.2): every centroid to at most one hypothesis, best score
first."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...geometry.triangulate import (MIN_ANGLE_DEG, camera_table_of, ray_lines, rcond_for_angle,
                                     solve_point)
from .. import intsets
from ..frame import Hypotheses
from .csr import segment_rays
from .sort import rank_by_score

__all__ = ["resolve", "score_order", "resolve_passes"]


def score_order(hyp: Hypotheses) -> np.ndarray:
    """Indices of hypotheses best first: more rays, then smaller RMS residual (thesis C.2)."""
    rms = np.where(np.isfinite(hyp.rms_px), hyp.rms_px, np.inf)
    return np.lexsort((rms, -hyp.n_rays))


@njit(cache=True, nogil=True)
def _triangulate_kept(table, rcond, refine, d, cen, ok, ray_cam, ray_uv, rix, s, m, res, X, rms,
                      h):  # pragma: no cover
    """Triangulate hypothesis `h` from its rays ``rix[s:s + m]`` into ``X[h]``, ``rms[h]``
    (as `triangulate` and `rms_residual`); returns whether the point is finite."""
    rays = rix[s:s + m]
    x0, x1, x2 = solve_point(table, d, cen, ok, ray_cam, ray_uv, rays, m, refine, rcond, res)
    X[h, 0], X[h, 1], X[h, 2] = x0, x1, x2
    total = 0.0
    for k in range(m):
        total += res[rays[k]] * res[rays[k]]
    rms[h] = np.sqrt(total / m) if m > 0 else np.nan
    return np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)


@njit(cache=True, nogil=True)
def resolve_passes(table, rcond, refine, ray_ptr, gid, ray_cam, ray_uv, X, rms, taken, min_rays,
                   max_passes):  # pragma: no cover
    """Compiled body of `resolve` (gids are local 0..G-1, `taken` (G,) the claimed ones, updated
    in place).

    Returns the accepted and the demoted hypotheses in output order (ids), their updated
    coordinates and residuals (X (H, 3), rms (H,)) and their rays: those of hypothesis h are
    ``rix[ray_ptr[h]:ray_ptr[h] + n[h]]`` (indices into the input rays, in order).
    """
    H = len(ray_ptr) - 1
    X = X.copy()
    rms = rms.copy()
    rix = np.arange(len(gid))
    n = ray_ptr[1:] - ray_ptr[:-1]
    d, cen, ok = ray_lines(table, ray_cam, ray_uv)
    res = np.empty(len(gid))
    acc = np.empty(H, np.int64)
    dem = np.empty(H, np.int64)
    n_acc = n_dem = 0
    queue = np.empty(H, np.int64)
    qn = 0
    for h in range(H):
        if n[h] < min_rays:
            if n[h] >= 2:
                dem[n_dem] = h
                n_dem += 1
        else:
            queue[qn] = h
            qn += 1
    changed = np.zeros(H, np.bool_)
    rank = np.empty(H, np.int64)
    best = np.empty(len(taken), np.int64)
    big = np.iinfo(np.int64).max
    npass = 0
    while qn > 0:
        # trim rays already claimed; re-triangulate what changed
        any_lost = False
        for i in range(qn):
            h = queue[i]
            s, m = ray_ptr[h], 0
            for k in range(s, s + n[h]):
                if taken[gid[rix[k]]]:
                    changed[h] = True
                else:
                    rix[s + m] = rix[k]
                    m += 1
            if changed[h]:
                any_lost = True
                n[h] = m
        if any_lost:
            kept = 0
            moved = np.empty(qn, np.int64)
            n_moved = 0
            for i in range(qn):
                h = queue[i]
                if not changed[h]:
                    queue[kept] = h
                    kept += 1
                elif n[h] < min_rays:  # leaves the queue: demoted from two rays on
                    if n[h] >= 2 and _triangulate_kept(table, rcond, refine, d, cen, ok, ray_cam,
                                                       ray_uv, rix, ray_ptr[h], n[h], res, X,
                                                       rms, h):
                        dem[n_dem] = h
                        n_dem += 1
                else:
                    moved[n_moved] = h
                    n_moved += 1
            for i in range(n_moved):  # re-triangulated ones go to the back of the queue
                h = moved[i]
                if _triangulate_kept(table, rcond, refine, d, cen, ok, ray_cam, ray_uv, rix,
                                     ray_ptr[h], n[h], res, X, rms, h):
                    queue[kept] = h
                    kept += 1
            for i in range(qn):
                changed[queue[i]] = False
            for i in range(n_moved):
                changed[moved[i]] = False
            qn = kept
            if qn == 0:
                break
        # rank: more rays, then smaller RMS (non-finite last), then input order
        q = queue[:qn]
        order = rank_by_score(q, n, rms)
        for i in range(qn):
            rank[q[order[i]]] = i
        for i in range(qn):
            h = q[i]
            for k in range(ray_ptr[h], ray_ptr[h] + n[h]):
                best[gid[rix[k]]] = big
        for i in range(qn):
            h = q[i]
            for k in range(ray_ptr[h], ray_ptr[h] + n[h]):
                g = gid[rix[k]]
                best[g] = min(best[g], rank[h])
        win = np.empty(qn, np.bool_)
        for i in range(qn):
            h = q[i]
            w = True
            for k in range(ray_ptr[h], ray_ptr[h] + n[h]):
                if best[gid[rix[k]]] != rank[h]:
                    w = False
            win[i] = w
        if npass >= max_passes:  # bound the passes: then one at a time
            for i in range(qn):
                win[i] = i == order[0]
        npass += 1
        lost_n = 0
        for i in range(qn):
            h = q[i]
            if win[i]:
                acc[n_acc] = h
                n_acc += 1
                for k in range(ray_ptr[h], ray_ptr[h] + n[h]):
                    taken[gid[rix[k]]] = True
            else:
                queue[lost_n] = h
                lost_n += 1
        qn = lost_n
    return acc[:n_acc], dem[:n_dem], X, rms, n, rix


_RESOLVE_SLACK, _RESOLVE_FLOOR = 64, 65536
"""`resolve` indexes its claim mask by gid minus the smallest gid when the gids span at most
``_RESOLVE_SLACK * n + _RESOLVE_FLOOR`` values (n gids; a batch's gids are dense): a mask of
that size costs less to clear and scan than compacting the gids."""


def resolve(hyp: Hypotheses, P, min_rays, claimed_gids=None, max_passes=64, refine_passes=1,
            return_ids=False):
    """Give every centroid to at most one hypothesis, best score first (thesis function C.2).

    Hypotheses are taken best score first. One whose rays are all free is accepted and claims
    them. One that lost rays to an accepted hypothesis (or to `claimed_gids`) drops those rays,
    is re-triangulated and re-queued with its new score; below `min_rays` rays it leaves the
    queue (returned as *demoted* when it still has two rays, deleted below two).

    The sequential rule is evaluated in passes (compiled, `resolve_passes`): in each pass every
    hypothesis that is the best-ranked among all queued hypotheses sharing any of its rays is
    accepted at once (exactly the hypotheses the sequential scan would accept next); then losers
    are trimmed.

    Parameters
    ----------
    hyp : Hypotheses
    P : (C, 3, 4) projection matrices (for re-triangulation)
    min_rays : int, fewest rays an accepted hypothesis may have
    claimed_gids : (G,) int64 array of centroid gids already taken, or None

    Returns
    -------
    accepted : Hypotheses
    demoted : Hypotheses (2 <= rays < min_rays after trimming)
    claimed : (G',) int64 sorted gids claimed, including `claimed_gids`
    accepted_ids : (A,) int64, with `return_ids`: the index in `hyp` of each accepted one
    """
    claimed_in = np.asarray(claimed_gids if claimed_gids is not None else [], np.int64)
    # one id space for every gid involved: masks instead of set operations per pass; the gids
    # offset by the smallest when their range is narrow (one batch), else compacted
    span = intsets.dense_span(hyp.ray_gid, claimed_in, slack=_RESOLVE_SLACK, floor=_RESOLVE_FLOOR)
    if span is not None:
        lo, width = span
        local, all_gids = hyp.ray_gid - lo, None
        taken = np.zeros(width, dtype=bool)
        taken[claimed_in - lo] = True
    else:
        all_gids, local = intsets.unique_inverse(np.concatenate([hyp.ray_gid, claimed_in]))
        taken = np.zeros(len(all_gids), dtype=bool)
        taken[local[len(hyp.ray_gid):]] = True
        local = local[:len(hyp.ray_gid)]
    P = np.asarray(P, dtype=float)
    acc_ids, dem_ids, X, rms, n, rix = resolve_passes(
        camera_table_of(P), rcond_for_angle(MIN_ANGLE_DEG), int(refine_passes), hyp.ray_ptr,
        local, hyp.ray_cam.astype(np.int64), hyp.ray_uv, hyp.X, hyp.rms_px,
        taken, int(min_rays), int(max_passes))

    def pick(ids):
        if len(ids) == 0:
            return Hypotheses.empty()
        ptr, gid, cam, uv = segment_rays(ids, hyp.ray_ptr, n, rix, hyp.ray_gid, hyp.ray_cam,
                                         hyp.ray_uv)
        return Hypotheses.unchecked(hyp.frame[ids], X[ids], rms[ids], ptr, gid, cam, uv)

    claimed = np.flatnonzero(taken) + lo if all_gids is None else all_gids[taken]
    if return_ids:
        return pick(acc_ids), pick(dem_ids), claimed, np.asarray(acc_ids, dtype=np.int64)
    return pick(acc_ids), pick(dem_ids), claimed


