"""Back-projection: hypotheses projected into the cameras that may see them, the centroids
near their projections found in a `CentroidIndex`."""

from __future__ import annotations

import numpy as np
from numba import njit

from ..frame import Centroids, Hypotheses
from .csr import concat_ranges
from .index import CentroidIndex, project_search
from .slots import owned

__all__ = ["gather_rays", "carry_hits"]


def gather_rays(hyp: Hypotheses, cent: Centroids, rig, radius_px, grid=None, cameras=None,
                skip_held=True, nearest=True, index=None, only=None):
    """Back-project hypotheses and find, per camera, the free centroids within a radius.

    A hypothesis is projected into every camera that may see it: the visibility grid's cameras
    of its voxel (or all cameras), where it lies in front and within the camera's visibility
    range ``d_min..d_max``; except those that already hold one of its rays (`skip_held`), and
    restricted to `cameras` when given (the tree's 3D+2D: only the other child's cameras).

    Parameters
    ----------
    hyp : Hypotheses
    cent : Centroids, the centroids to search
    rig : Rig (projection matrices, camera centres and visibility ranges)
    radius_px : float, largest distance between projection and centroid, pixels
    grid : VisibilityGrid or None
    cameras : (C,) bool mask of cameras to search, or None for all
    skip_held : bool, skip the cameras that already hold a ray of the hypothesis (False:
        search them too, e.g. to find a better centroid than the one it holds)
    nearest : bool, only the nearest centroid per (hypothesis, camera); False: all within radius
    index : CentroidIndex of `cent`, or None to build it here
    only : (H,) bool or None, back-project only the flagged hypotheses (None: all)

    Returns
    -------
    owner : (Q,) int64, hypothesis index
    rows : (Q,) int64, row of `cent` of the centroid found
    dist_px : (Q,) float64
    """
    C = len(rig)
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(hyp) == 0 or len(cent) == 0:
        return none
    if grid is not None:
        lo, voxel_m, shape = grid.lo, float(grid.voxel_m), np.asarray(grid.shape, np.int64)
        indptr, indices = grid.sees.indptr, grid.sees.indices
    else:  # one voxel seen by every camera
        lo, voxel_m, shape = np.zeros(3), 1.0, np.ones(3, np.int64)
        indptr, indices = np.array([0, C], np.int64), np.arange(C, dtype=np.int64)
    cam_ok = np.ones(C, dtype=bool) if cameras is None else np.asarray(cameras, dtype=bool)
    index = index if index is not None else CentroidIndex(cent, C)
    hslot = np.searchsorted(index.frames, hyp.frame)
    hslot = np.minimum(hslot, max(len(index.frames) - 1, 0))
    active = np.ones(len(hyp), dtype=bool) if only is None else np.asarray(only, dtype=bool)
    if active.shape != (len(hyp),):
        raise ValueError(f"only must be ({len(hyp)},), got {active.shape}")
    owner, row, dist = project_search(
        np.ascontiguousarray(hyp.X), active, hslot, hyp.ray_ptr, hyp.ray_cam, bool(skip_held),
        cam_ok, np.asarray(lo, dtype=float), voxel_m, shape, indptr, indices,
        owned(rig.P, np.float64), owned(rig.centers, np.float64), owned(rig.d_min, np.float64),
        owned(rig.d_max, np.float64), C, index.uv, index.box, index.dims, index.cell_ptr,
        index.cell_row, index.cell_uv, float(radius_px), bool(nearest))
    # a hypothesis frame the centroids do not hold maps onto a neighbouring slot: reject
    same = cent.frame[row] == hyp.frame[owner]
    return (owner, row, dist) if same.all() else (owner[same], row[same], dist[same])


@njit(cache=True, nogil=True)
def _nearest_hits(owner, cam, dist):  # pragma: no cover
    """Indices of the nearest hit per (hypothesis, camera) of an all-hits `gather_rays` output
    (each query's hits consecutive, in (u, row) order): what ``nearest=True`` finds, the last
    one among equal distances (compared in pixels as returned: two squared distances one
    rounding step apart may tie here)."""
    Q = len(owner)
    pick = np.empty(Q, np.int64)
    n = 0
    q = 0
    while q < Q:
        best = q
        e = q + 1
        while e < Q and owner[e] == owner[q] and cam[e] == cam[q]:
            if dist[e] <= dist[best]:
                best = e
            e += 1
        pick[n] = best
        n += 1
        q = e
    return pick[:n]


def carry_hits(hits, before: Hypotheses, after: Hypotheses, source, hits_of):
    """The all-hits `gather_rays` output for `after`, reusing the hits of `before`.

    A point of `after` at exactly the position (and frame) of its source point in `before`
    (``before[source[j]]``) has the same hits; the others are searched again by
    ``hits_of(only)`` (a `gather_rays` over `after` restricted to the flagged points).

    Parameters
    ----------
    hits : (owner, rows, dist_px) of `before`, ordered by owner
    before, after : Hypotheses
    source : (len(after),) int64 index into `before`
    hits_of : callable (H,) bool -> (owner, rows, dist_px) of `after`

    Returns
    -------
    (owner, rows, dist_px) of `after`, by point, then as `gather_rays` orders them
    """
    owner, rows, dist = hits
    source = np.asarray(source, dtype=np.int64)
    same = (np.all(after.X == before.X[source], axis=1)
            & (after.frame == before.frame[source]))
    if same.all() and len(after) == len(before) and np.array_equal(source, np.arange(len(after))):
        return hits
    fresh_owner, fresh_rows, fresh_dist = hits_of(~same) if not same.all() else (
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    ptr = np.searchsorted(owner, np.arange(len(before) + 1))
    take = np.flatnonzero(same)
    start, count = ptr[source[take]], np.diff(ptr)[source[take]]
    idx = concat_ranges(start, count)
    o = np.concatenate([np.repeat(take, count), fresh_owner])
    r = np.concatenate([rows[idx], fresh_rows])
    d = np.concatenate([dist[idx], fresh_dist])
    order = np.argsort(o, kind="stable")
    return o[order], r[order], d[order]


