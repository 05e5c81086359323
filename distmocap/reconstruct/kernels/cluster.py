"""Points of one frame closer than a radius: the connected components of the "closer than"
graph (`dedupe_close`) and each point's nearest neighbour (`nearest_neighbours`, for
`merge_close`)."""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from ...assignment import union
from ..frame import Hypotheses
from .slots import _frame_offset_points, frame_slots

__all__ = ["dedupe_close", "close_components"]


@njit(cache=True, nogil=True)
def close_components(Y, order, slot, radius, priority):  # pragma: no cover
    """Compiled body of `dedupe_close`: per connected component of the graph "distance of
    ``Y[i]`` and ``Y[j]`` at most `radius`" (the pairs of ``cKDTree.query_pairs``), its member of
    lowest `priority` (NaN last, ties to the lower index). A sweep in x over `order` (points by
    slot, then x) finds the pairs; a union-find joins them.

    Returns keep : (H,) bool.
    """
    H = len(Y)
    parent = np.arange(H)
    r2 = radius * radius
    reach = radius * (1.0 + 1e-9) + 1e-300  # the sweep may only be wider than the test
    for a in range(H):
        i = order[a]
        for b in range(a + 1, H):
            j = order[b]
            if slot[j] != slot[i] or Y[j, 0] - Y[i, 0] > reach:
                break
            dx, dy, dz = Y[i, 0] - Y[j, 0], Y[i, 1] - Y[j, 1], Y[i, 2] - Y[j, 2]
            if dx * dx + dy * dy + dz * dz <= r2:
                union(parent, i, j)
    best = np.full(H, -1, np.int64)
    for i in range(H):
        r = i
        while parent[r] != r:
            r = parent[r]
        k = best[r]
        if k < 0:
            best[r] = i
            continue
        pi, pk = priority[i], priority[k]
        if (np.isnan(pk) and not np.isnan(pi)) or pi < pk:  # equal: the lower index stays
            best[r] = i
    keep = np.zeros(H, np.bool_)
    for r in range(H):
        if best[r] >= 0:
            keep[best[r]] = True
    return keep


def dedupe_close(hyp: Hypotheses, radius_m, priority) -> np.ndarray:
    """Indices of one representative per cluster of hypotheses closer than `radius_m`.

    Clusters are connected components of the "at most radius apart, same frame" graph; each keeps
    its member with the lowest `priority` value (the lower index among equals).

    Parameters
    ----------
    hyp : Hypotheses
    radius_m : float
    priority : (H,) float, lower is better (e.g. Sampson error)

    Returns
    -------
    keep : (H',) int64, sorted indices into `hyp`
    """
    H = len(hyp)
    if H <= 1:
        return np.arange(H, dtype=np.int64)
    _, (slot,) = frame_slots(hyp.frame)
    Y = _frame_offset_points(hyp.X, hyp.frame)
    order = np.lexsort((Y[:, 0], slot))
    keep = close_components(Y, order, slot, float(radius_m),
                            np.ascontiguousarray(priority, dtype=float))
    return np.flatnonzero(keep)


def _nearest_neighbours(hyp: Hypotheses, radius_m, k, side=None) -> np.ndarray:
    """(H,) int64: per hypothesis the nearest other one of its frame (of the other side when
    `side` is given) closer than `radius_m`, if it is among its `k` nearest points (itself
    included, as a KD-tree query for k neighbours finds them); -1 where none.

    A sweep in x over the frame-offset points (`_frame_offset_points`, the KD-tree's input);
    among neighbours at equal distance the lower index is nearer (a KD-tree leaves that order
    open). Non-finite positions: a KD-tree query.
    """
    H = len(hyp)
    Y = _frame_offset_points(hyp.X, hyp.frame)
    use_side = side is not None
    side = np.zeros(H, np.int64) if side is None else np.asarray(side, np.int64)
    if not np.isfinite(Y).all() or not np.isfinite(radius_m) or radius_m <= 0:
        d, j = cKDTree(Y).query(Y, k=k, distance_upper_bound=radius_m)
        d, j = d.reshape(H, -1), j.reshape(H, -1)
        valid = np.isfinite(d) & (j != np.arange(H)[:, None])
        jj = np.where(valid, j, 0)
        valid &= side[jj] != side[:, None]
        has = valid.any(axis=1)
        return np.where(has, j[np.arange(H), np.argmax(valid, axis=1)], -1)
    _, (slot,) = frame_slots(hyp.frame)
    order = np.lexsort((Y[:, 0], slot))
    return _sweep_nearest(Y, order, slot, side, use_side, float(radius_m), int(k))


@njit(cache=True, nogil=True)
def _sweep_nearest(Y, order, slot, side, use_side, radius, k):  # pragma: no cover
    """Compiled body of `_nearest_neighbours`: `order` sorts the points by frame `slot`, then
    x; neighbours are the points of the frame at squared distance below ``radius**2`` (the
    frames lie far apart in `Y`)."""
    H = len(Y)
    nn = np.full(H, -1, np.int64)
    r2 = radius * radius
    reach = radius * (1.0 + 1e-9) + 1e-300  # the sweep may only be wider than the test
    for a in range(H):
        i = order[a]
        # the window: positions lo..hi-1 of `order` in i's frame within `reach` of it in x
        lo = a
        while lo > 0 and slot[order[lo - 1]] == slot[i] and \
                abs(Y[order[lo - 1], 0] - Y[i, 0]) <= reach:
            lo -= 1
        hi = a + 1
        while hi < H and slot[order[hi]] == slot[i] and abs(Y[order[hi], 0] - Y[i, 0]) <= reach:
            hi += 1
        best_j, best_d = -1, np.inf
        for b in range(lo, hi):
            j = order[b]
            if b == a or (use_side and side[j] == side[i]):
                continue
            dx, dy, dz = Y[i, 0] - Y[j, 0], Y[i, 1] - Y[j, 1], Y[i, 2] - Y[j, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < r2 and (d2 < best_d or (d2 == best_d and j < best_j)):
                best_j, best_d = j, d2
        if best_j < 0:
            continue
        if k - 1 < H - 1:  # is it among the k nearest? count the points nearer than it
            nearer = 0
            for b in range(lo, hi):
                j = order[b]
                if b == a:
                    continue
                dx, dy, dz = Y[i, 0] - Y[j, 0], Y[i, 1] - Y[j, 1], Y[i, 2] - Y[j, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best_d or (d2 == best_d and j < best_j):
                    nearer += 1
            if nearer + 1 >= k:  # itself and `nearer` points fill the k
                continue
        nn[i] = best_j
    return nn

