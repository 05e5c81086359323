"""Settling finished points against all the centroids: the strongest points take back the
centroids near their projections (`absorb`), or every centroid goes to the point that
explains it best (`reassociate`)."""

from __future__ import annotations

import numpy as np

from ...assignment import sparse_assignment
from .. import intsets
from ..frame import Centroids, Hypotheses
from .csr import add_rays
from .gather import _nearest_hits, gather_rays
from .rays import _one_ray_per_camera, _unique_rays
from .refine import refine
from .resolve import resolve

__all__ = ["absorb", "reassociate"]


def absorb(hyp: Hypotheses, cent: Centroids, rig, radius_px, min_rays, grid=None,
           max_outlier_drops=2, refine_passes=1, index=None, hits=None, return_source=False):
    """Let the strongest points take back every centroid near their projections (C.2 again).

    Every point proposes, in every camera that may see it (its own cameras included), the
    nearest centroid within `radius_px`, held by another point or not; proposals are resolved
    best score first (`resolve`): a point with more rays keeps a contested centroid, the other
    loses it, is re-triangulated and disappears below `min_rays`. Fragments of a marker split
    into two points are absorbed by the larger one; a few-ray ghost loses its rays to the markers
    they belong to.

    `hits` (owner, rows, dist_px) may give every centroid within `radius_px` of each point's
    projections, as ``gather_rays(hyp, cent, ..., skip_held=False, nearest=False)`` finds them
    (a caller that needs them too); the nearest per camera are taken from them. With
    `return_source`, also returns (A,) int64: the index in `hyp` each output point came from.
    """
    if len(hyp) == 0:
        return (hyp, np.zeros(0, np.int64)) if return_source else hyp
    if hits is None:
        owner, rows, _ = gather_rays(hyp, cent, rig, radius_px, grid, skip_held=False,
                                     index=index)
    else:
        owner, rows, dist = hits
        pick = _nearest_hits(owner, cent.cam[rows].astype(np.int64), dist)
        owner, rows = owner[pick], rows[pick]
    hyp = add_rays(hyp, owner, cent, rows)
    hyp = _unique_rays(hyp)
    hyp = _one_ray_per_camera(hyp, rig.P, refine_passes)
    hyp, kept = refine(hyp, rig.P, radius_px, max_drop=max_outlier_drops,
                       refine_passes=refine_passes, return_kept=True)
    points, _, _, ids = resolve(hyp, rig.P, min_rays, refine_passes=refine_passes,
                                return_ids=True)
    return (points, np.flatnonzero(kept)[ids]) if return_source else points


def reassociate(hyp: Hypotheses, cent: Centroids, rig, radius_px, min_rays, grid=None,
                max_outlier_drops=2, refine_passes=1, index=None, sigma_px=None, hits=None):
    """Re-associate finished points with all centroids, each centroid to at most one point.

    Every point is back-projected into every camera that may see it, its own cameras included.
    All (point, camera) projections and all centroids within `radius_px` of them form a
    bipartite graph, and each camera's centroids are assigned to the projections one-to-one:
    as many pairs as possible, then the smallest summed squared distance
    (`distmocap.assignment.sparse_assignment`). A point takes the centroids assigned to it,
    is re-triangulated (dropping outlier rays) and disappears below `min_rays` rays.

    This undoes the greedy claims of the rounds: a centroid goes to the point that explains it
    best, so a point made from rays of several markers (a ghost) loses them to the real markers,
    a marker split into two points comes back together, and a point projected into a camera that
    does not see its marker (occlusion) does not keep a neighbour's centroid there.

    Parameters
    ----------
    hyp : Hypotheses, accepted points
    cent : Centroids, the whole centroid table of the frame(s)
    rig : Rig
    hits : (owner, rows, dist_px) or None, ``gather_rays(hyp, cent, ..., skip_held=False,
        nearest=False)`` when the caller has it (`carry_hits`)

    Returns
    -------
    points : Hypotheses
    """
    if len(hyp) == 0:
        return hyp
    if hits is None:
        hits = gather_rays(hyp, cent, rig, radius_px, grid, skip_held=False, nearest=False,
                           index=index)
    owner, rows, dist = hits
    node = owner * len(rig) + cent.cam[rows]
    unode, node_idx = intsets.unique_inverse(node)
    chosen = sparse_assignment(node_idx, rows, dist ** 2, len(unode), len(cent))
    empty = Hypotheses.unchecked(hyp.frame, hyp.X, hyp.rms_px, np.zeros(len(hyp) + 1, np.int64),
                                 np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 2)))
    hyp = add_rays(empty, owner[chosen], cent, rows[chosen])
    hyp = refine(hyp.take(hyp.n_rays >= 2), rig.P, radius_px, max_drop=max_outlier_drops,
                 refine_passes=refine_passes, sigma_px=sigma_px)
    return hyp.take(hyp.n_rays >= min_rays)


