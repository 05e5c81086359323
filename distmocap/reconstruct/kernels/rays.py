"""Predicates on the rays of each hypothesis (repeated centroids, two rays of one camera, the
worst ray) and the clean-ups built on them."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...geometry.triangulate import triangulate
from ..frame import Hypotheses
from .csr import drop_rays

__all__ = []  # used by merge and settle, inside this package


@njit(cache=True, nogil=True)
def _worst_ray(residual, ray_ptr):  # pragma: no cover
    """Per hypothesis (CSR `ray_ptr`): index of its largest-residual ray (a non-finite residual
    counts as the largest) and that residual; -1 and -inf for a hypothesis without rays."""
    H = len(ray_ptr) - 1
    idx = np.full(H, -1, np.int64)
    worst = np.full(H, -np.inf)
    for h in range(H):
        for r in range(ray_ptr[h], ray_ptr[h + 1]):
            v = residual[r] if np.isfinite(residual[r]) else np.inf
            if idx[h] < 0 or v > worst[h]:
                worst[h] = v
                idx[h] = r
    return idx, worst


@njit(cache=True, nogil=True)
def _repeated_rays(ray_ptr, ray_gid):  # pragma: no cover
    """(R,) bool: rays whose centroid gid an earlier ray of the same hypothesis has."""
    rep = np.zeros(len(ray_gid), np.bool_)
    for h in range(len(ray_ptr) - 1):
        for r in range(ray_ptr[h] + 1, ray_ptr[h + 1]):
            for q in range(ray_ptr[h], r):
                if ray_gid[q] == ray_gid[r]:
                    rep[r] = True
                    break
    return rep


def _unique_rays(hyp: Hypotheses) -> Hypotheses:
    """Drop repeated rays (same centroid gid) within each hypothesis; the first stays."""
    return drop_rays(hyp, _repeated_rays(hyp.ray_ptr, hyp.ray_gid))


@njit(cache=True, nogil=True)
def _shares_camera(ray_ptr, ray_cam):  # pragma: no cover
    """True when some hypothesis holds two rays of one camera."""
    for h in range(len(ray_ptr) - 1):
        for r in range(ray_ptr[h] + 1, ray_ptr[h + 1]):
            for q in range(ray_ptr[h], r):
                if ray_cam[q] == ray_cam[r]:
                    return True
    return False


@njit(cache=True, nogil=True)
def _farther_rays(ray_ptr, ray_cam, residual):  # pragma: no cover
    """(R,) bool: rays of a camera of which the hypothesis holds a ray with a smaller residual
    (non-finite counts as infinite; among equal residuals the first stays)."""
    drop = np.zeros(len(ray_cam), np.bool_)
    for h in range(len(ray_ptr) - 1):
        for r in range(ray_ptr[h], ray_ptr[h + 1]):
            vr = residual[r] if np.isfinite(residual[r]) else np.inf
            for q in range(ray_ptr[h], ray_ptr[h + 1]):
                if q == r or ray_cam[q] != ray_cam[r]:
                    continue
                vq = residual[q] if np.isfinite(residual[q]) else np.inf
                if vq < vr or (vq == vr and q < r):
                    drop[r] = True
                    break
    return drop


def _one_ray_per_camera(hyp: Hypotheses, P, refine_passes=1) -> Hypotheses:
    """Where a hypothesis holds two rays of one camera, keep the one closer to its point."""
    if not _shares_camera(hyp.ray_ptr, hyp.ray_cam):
        return hyp
    _, res = triangulate(P, hyp.ray_ptr, hyp.ray_cam, hyp.ray_uv, refine=refine_passes)
    return drop_rays(hyp, _farther_rays(hyp.ray_ptr, hyp.ray_cam, res))

