"""Composite stages shared by the centralized reconstructor and the tree's nodes.

Both modes make points the same way from the same inputs: `round_candidates` is one round of
C.1 over a set of camera pairs (the centralized rounds, a node's 2D+2D), and `settle` is the
settling of finished points over a frame's centroids (the end of a centralized frame, the tree's
root). The constants are the tuning both share.
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import Rig
from .frame import Centroids, Hypotheses
from .kernels import (CentroidIndex, absorb, add_rays, dedupe_close, gather_rays, match_pairs,
                      merge_close, pair_hypotheses, reassociate, refine, score_order)
from .params import ReconstructionParams

__all__ = ["GATHER_PASSES", "FIRST_GATHER_FACTOR", "DEDUPE_RADIUS_M", "RECOVERY_PASSES",
           "MERGE_RADIUS_FACTOR", "MERGE_RESIDUAL_FACTOR", "round_candidates", "settle"]

GATHER_PASSES = 2
"""Back-projection passes of a 2D+2D candidate: the second from the re-triangulated point."""
FIRST_GATHER_FACTOR = 1.5
"""Radius of the first back-projection of a two-ray candidate (and of a child's hypothesis into
the other child's cameras), in units of distance2d3d_px. Measured on thesis-256 at 1 px (seeds
1-3): with 1.0 instead the tree missed 13 markers where the centralized reconstructor missed 11;
with 1.5, 9."""
DEDUPE_RADIUS_M = 0.01
"""Largest radius within which candidates of one round are reduced to one."""
RECOVERY_PASSES = 2
"""Passes of the root's recovery: C.1 over the centroids that settling set free, then settle."""
MERGE_RADIUS_FACTOR = 3.0
"""Radius of the final merge of split markers, in units of distance3d_m."""
MERGE_RESIDUAL_FACTOR = 2.0
"""A merge may leave no ray further than this times distance2d3d_px (the chi-square test on the
whole fit decides first)."""



def round_candidates(alive: Centroids, rig: Rig, p: ReconstructionParams, pairs, F, grid):
    """2D+2D: candidates of the camera pairs across the children, gathered and refined.

    One round of the centralized C.1 over `pairs`: Sampson-gated centroid pairs, triangulated,
    back-projected into the node's cameras (the alive table holds no other) with a first radius
    of ``FIRST_GATHER_FACTOR * distance2d3d_px``, reduced to one per cluster of candidates of one
    point, back-projected again from the better position. Returns (Hypotheses, candidates).
    """
    C = len(rig)
    if len(pairs) == 0 or len(alive) < 2:
        return Hypotheses.empty(), 0
    counts = np.bincount(alive.cam, minlength=C)
    combos = counts[pairs[:, 0]] * counts[pairs[:, 1]]
    use = combos > 0
    if not use.any():
        return Hypotheses.empty(), 0
    pairs, F, combos = pairs[use], F[use], combos[use]
    # the candidate buffers hold every combination: bound them by pair_budget per call
    csum = np.concatenate([[0], np.cumsum(combos)])
    ia, ib = [], []
    start = 0
    while start < len(pairs):
        end = max(start + 1, int(np.searchsorted(csum, csum[start] + p.pair_budget,
                                                 side="right")) - 1)
        a, b, _, _ = match_pairs(alive, F[start:end], pairs[start:end], p.sampson, C)
        ia.append(a)
        ib.append(b)
        start = end
    ia, ib = np.concatenate(ia), np.concatenate(ib)
    if len(ia) == 0:
        return Hypotheses.empty(), 0
    hyp, _ = pair_hypotheses(alive, ia, ib, rig.P)
    index = CentroidIndex(alive, C)
    for gather_pass in range(GATHER_PASSES):
        radius = p.distance2d3d * (FIRST_GATHER_FACTOR if gather_pass == 0 else 1.0)
        owner, rows, _ = gather_rays(hyp, alive, rig, radius, grid, index=index)
        hyp = add_rays(hyp, owner, alive, rows)
        hyp = refine(hyp, rig.P, p.distance2d3d, max_drop=p.max_outlier_drops)
        if gather_pass == 0:
            rank = np.empty(len(hyp))
            rank[score_order(hyp)] = np.arange(len(hyp))
            hyp = hyp.take(dedupe_close(hyp, min(p.distance3d, DEDUPE_RADIUS_M), rank))
    return hyp, len(ia)


def settle(points: Hypotheses, cent: Centroids, rig: Rig, params: ReconstructionParams,
           grid=None):
    """The centralized reconstructor's settling of finished points over a frame's centroids.

    Merge split markers (`merge_close`, chi-square test), let the strong points absorb
    centroids near their projections (`absorb`), assign centroids one-to-one (`reassociate`),
    and merge again (the one-to-one assignment can split a marker between two close points).

    Parameters
    ----------
    points : Hypotheses, BIG points (no centroid in two)
    cent : Centroids, every centroid of the frame(s)
    rig : Rig
    params : ReconstructionParams
    grid : VisibilityGrid or None

    Returns
    -------
    points : Hypotheses
    n_merged : int, merges made
    """
    p = params
    n_merged = 0
    if p.merge_duplicates:
        points, n = merge_close(points, rig.P, MERGE_RADIUS_FACTOR * p.distance3d,
                                max_residual_px=MERGE_RESIDUAL_FACTOR * p.distance2d3d,
                                sigma_px=p.camera_error_px)
        n_merged += n
    index = CentroidIndex(cent, len(rig))
    points = absorb(points, cent, rig, p.distance2d3d, p.min_rays, grid, p.max_outlier_drops,
                    index=index)
    points = reassociate(points, cent, rig, p.distance2d3d, p.min_rays, grid,
                         p.max_outlier_drops, index=index, sigma_px=p.camera_error_px)
    if p.merge_duplicates:
        points, n = merge_close(points, rig.P, MERGE_RADIUS_FACTOR * p.distance3d,
                                max_residual_px=MERGE_RESIDUAL_FACTOR * p.distance2d3d,
                                sigma_px=p.camera_error_px)
        n_merged += n
    return points, n_merged
