"""The centralized reconstructor: Vicon's routine (thesis chapter 2, functions C.1 and C.2).

Per frame:

1. Every centroid is undistorted to ideal pixels (`frame.centroids_from_frame`).
2. C.1 — camera pairs are taken in order of how much capture volume they share (pairs that
   share none are never tried). For each pair, the free centroid pairs whose Sampson error is
   under ``sampson_px`` are triangulated; each two-ray point is back-projected into every other
   camera that may see it, takes the nearest free centroid within ``distance2d3d_px``, and is
   re-triangulated from all its rays (dropping a ray whose residual stays above
   ``distance2d3d_px``). A point with at least ``min_rays`` rays is BIG and claims its rays, so
   they are not tried again. Score = rays, then RMS residual.
3. C.2 — points are taken best score first: a BIG point is accepted; a smaller one is accepted
   only if none of its rays is claimed by an accepted point, otherwise it loses those rays, is
   re-triangulated and re-queued, or deleted below two rays.
4. Beyond the thesis, the end of the frame (`stages.finish_frame`, shared with the tree's
   root): settling and a recovery pass; strong points take back their marker's centroids that
   fell outside the gate and made fragments (`stages.take_fragments`); a marker whose centroid a
   stronger point took (a camera that does not see the stronger marker) borrows it back when
   that point keeps ``min_rays`` without it (`stages.borrow`); a point placed from a narrow
   baseline takes its marker's free centroids seen from elsewhere, searched within its own
   position uncertainty projected into each camera (`stages.take_along_depth`).
5. Output: points with at least ``min_rays_out`` rays.

Vectorized, not a Python loop over centroid pairs: camera pairs are processed in *rounds*, the
next pairs in volume order up to ``pair_budget`` centroid combinations with the centroids still
free; a round runs C.1 for all its pairs at once, and the claims of its BIG points (resolved
best score first, exactly as C.2 would) take effect before the next round. Early rounds, over the
best pairs, claim most centroids, so later rounds cover thousands of pairs cheaply. Two-ray
candidates of one round that describe the same point (closer than ``distance3d_m``) are reduced
to the one with the smallest Sampson error before back-projection. At the end, BIG points closer
than ``distance3d_m`` whose rays agree with one point (a marker split in two) are merged (with
the camera error raised to the measured one when the configured one is lower:
`ReconstructionParams.settling`). A marker seen by 30-50 cameras has some centroids outside its
point's gate (3 camera errors) in most frames; they made fragments 15-80 mm from it, which
the chi-square test on the increase refuses to merge (each fragment's rays were chosen for
agreeing with each other, so the separate fits are too good): `take_fragments` gives them back
to the marker's point at a 4.3-error gate. A marker seen by 3-8 cameras whose rays span
under 15 degrees is placed well across its rays but 15-50 mm off along them (a ring rig's
marker on the far side of a subject); its centroid in a camera that looks from elsewhere lies
outside every isotropic gate, so `take_along_depth` searches, for such elongated points, with
the point's covariance projected into the camera (a Mahalanobis gate), and the point refits
with the whole-fit test. What stays on ring rigs (docs/results.md, "Ring rigs"): a point may
keep one ray of a nearby marker that lies within ``distance2d3d_px`` (it is not split or
rejected), and a marker whose every centroid lies within a narrow cone stays placed off by
that baseline (at 1 px on ring-64, the oracle's 0.85 %).
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.camera import Rig
from ..geometry.epipolar import fundamental_matrices
from ..geometry.volume import CaptureVolume, VisibilityGrid, visibility_grid
from .frame import Centroids, FrameResult, Hypotheses, concat_hypotheses
from .kernels import resolve
from .params import ReconstructionParams
from .stages import finish_frame, round_candidates

__all__ = ["CentralizedReconstructor", "pair_order"]


def pair_order(grid: VisibilityGrid, cameras=None) -> np.ndarray:
    """Camera pairs that share volume, in *layers* of best partners.

    Pairs are ranked by the number of voxels they share. Layer 1 is the greedy matching of the
    ranked pairs (the best pair, then the best pair of two cameras not yet used, ...), as in the
    first level of the thesis's affinity plan; layer 2 the greedy matching of the pairs left, and
    so on. Pairs come layer by layer, best first within a layer: every camera is tried with its
    best partner before any camera is tried with its second best, so the first round of C.1
    reaches every marker and claims most centroids.

    Parameters
    ----------
    grid : VisibilityGrid
    cameras : (C',) int or None, restrict to pairs within these cameras

    Returns
    -------
    pairs : (P, 2) int64, ``a < b``
    """
    shared = grid.shared
    C = len(shared)
    a, b = np.triu_indices(C, 1)
    if cameras is not None:
        mask = np.zeros(C, dtype=bool)
        mask[np.asarray(cameras)] = True
        keep = mask[a] & mask[b]
        a, b = a[keep], b[keep]
    s = shared[a, b]
    keep = s > 0
    a, b, s = a[keep], b[keep], s[keep]
    order = np.lexsort((b, a, -s))
    a, b = a[order], b[order]
    layer = np.empty(len(a), np.int64)
    used = [set() for _ in range(C)]  # layers in which each camera already has a partner
    for k, (i, j) in enumerate(zip(a.tolist(), b.tolist())):
        L = 0
        while L in used[i] or L in used[j]:
            L += 1
        used[i].add(L)
        used[j].add(L)
        layer[k] = L
    order = np.argsort(layer, kind="stable")
    return np.stack([a[order], b[order]], axis=1).astype(np.int64)


class CentralizedReconstructor:
    """Thesis functions C.1 and C.2 over a rig; set up once, then `reconstruct` frame by frame.

    Parameters
    ----------
    rig : Rig
    params : ReconstructionParams, resolved (a camera error in pixels, not ``"auto"``: see
        `camera_error.resolve_camera_error`)
    grid : VisibilityGrid or None (built from the rig and ``params.volume``)
    """

    def __init__(self, rig: Rig, params: ReconstructionParams | None = None,
                 grid: VisibilityGrid | None = None):
        self.rig = rig
        self.params = (params or ReconstructionParams()).require_resolved()
        p = self.params
        if grid is None:
            volume = CaptureVolume(tuple(p.volume[:3]), tuple(p.volume[3:])) if p.volume else None
            grid = visibility_grid(rig, volume, p.voxel_m)
        self.grid = grid
        self.pairs = pair_order(grid)
        self._pair_a, self._pair_b = (np.ascontiguousarray(self.pairs[:, 0]),
                                      np.ascontiguousarray(self.pairs[:, 1]))
        self.F = fundamental_matrices(rig, self.pairs) if len(self.pairs) else np.zeros((0, 3, 3))
        self.P = rig.P

    def reconstruct(self, cent: Centroids) -> FrameResult:
        """Reconstruct one frame (a centroid table; gids unique)."""
        t0 = time.perf_counter()
        p = self.params
        K = len(cent)
        frame = int(cent.frame[0]) if K else -1
        stats = {"rounds": 0, "pairs_tried": 0, "candidates": 0, "merged": 0}
        row_of_gid = _row_lookup(cent.gid)
        # C.1 over all camera pairs, then the end of the frame (settle, C.1 again over what the
        # settling set free and settle once more, fragments, borrowing, C.2)
        points, small, _ = self._c1(cent, np.ones(K, dtype=bool), stats)

        def recover(free: Centroids):
            return self._c1(cent, np.isin(cent.gid, free.gid), stats)

        points, _, done = finish_frame(points, cent, self.rig, p, self.pairs, self.F, recover,
                                       self.grid, small)
        stats["merged"] += done["merged"]
        stats.update(fragments_taken=done["fragments_taken"], borrowed=done["borrowed"])
        free = np.ones(K, dtype=bool)
        free[row_of_gid(points.ray_gid)] = False
        stats.update(points=len(points), free_centroids=int(free.sum()),
                     compute_s=time.perf_counter() - t0)
        return FrameResult(frame, points, K, stats)

    def _c1(self, cent: Centroids, alive, stats):
        """Thesis function C.1 in rounds of camera pairs over the centroids flagged `alive`.

        Returns the BIG points accepted (claims resolved), when two-ray output is wanted the
        smaller ones for C.2, and the candidates of the round when one round covered every
        pair (`round_candidates` of the alive centroids over all pairs; else None).
        """
        p = self.params
        C = len(self.rig)
        alive = alive.copy()
        row_of_gid = _row_lookup(cent.gid)
        claimed = cent.gid[~alive]
        accepted, small = [], []
        whole = None
        start = 0
        cam_counts = np.bincount(cent.cam[alive], minlength=C)
        while start < len(self.pairs):
            combos = cam_counts[self._pair_a[start:]] * cam_counts[self._pair_b[start:]]
            csum = np.cumsum(combos)
            if csum[-1] == 0:
                break
            end = start + max(1, int(np.searchsorted(csum, p.pair_budget, side="right")))
            sel = slice(start, end)
            stats["pairs_tried"] += end - start
            start = end
            stats["rounds"] += 1
            sub = cent.take(np.flatnonzero(alive))
            hyp, n_candidates = round_candidates(sub, self.rig, p, self.pairs[sel], self.F[sel],
                                                 self.grid)
            if sel.start == 0 and sel.stop == len(self.pairs):
                whole = hyp
            stats["candidates"] += n_candidates
            if len(hyp) == 0:
                continue
            big = hyp.n_rays >= p.min_rays
            acc, demoted, claimed = resolve(hyp.take(big), self.P, p.min_rays, claimed)
            accepted.append(acc)
            if p.rays_out < p.min_rays:
                small.append(hyp.take(~big))
                small.append(demoted)
            if len(acc):
                alive[row_of_gid(acc.ray_gid)] = False
                cam_counts = np.bincount(cent.cam[alive], minlength=C)
        return concat_hypotheses(accepted), small, whole


def _row_lookup(gid):
    """A function mapping centroid gids to their rows in a table with these `gid` (K,)."""
    K = len(gid)
    if K == 0 or (gid[0] == 0 and gid[-1] == K - 1 and np.array_equal(gid, np.arange(K))):
        return lambda g: np.asarray(g, dtype=np.int64)
    order = np.argsort(gid)
    sorted_gid = gid[order]
    return lambda g: order[np.searchsorted(sorted_gid, g)]
