"""Which cameras can see which part of the capture volume.

The capture volume is cut into cubic voxels. A camera *may see* a voxel when some point of the
voxel can be in front of it, inside its image and within its visibility range ``d_min..d_max``
(the voxel's centre is tested with a margin of the voxel's half diagonal). The result is a sparse
voxel x camera matrix. From it:

- the shared volume of two cameras (thesis eq. 4.4): the number of voxels both may see, used to
  order camera pairs in the centralized reconstructor and as the volume cost of the affinity plan;
- the cameras that may see a 3D point (the row of its voxel), used to back-project hypotheses only
  into cameras that can hold one of their rays.

Shape letters: C cameras, V voxels, N points.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numba import njit

from .camera import Rig

__all__ = ["CaptureVolume", "VisibilityGrid", "default_volume", "visibility_grid"]


@dataclass(frozen=True)
class CaptureVolume:
    """An axis-aligned box in the world, metres: ``lo`` (3,) and ``hi`` (3,)."""

    lo: tuple
    hi: tuple

    def __post_init__(self):
        lo = np.asarray(self.lo, float)
        hi = np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) \
                or not np.all(np.isfinite(hi)) or np.any(hi <= lo):
            raise ValueError(f"capture volume must have finite lo < hi, got {self.lo}..{self.hi}")
        object.__setattr__(self, "lo", tuple(float(v) for v in lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in hi))


def default_volume(rig: Rig) -> CaptureVolume:
    """The capture volume a rig implies when none is configured.

    The horizontal extent of the camera centres (at least 1 m each way around their mean) and
    heights from the floor (z = 0, or the lowest camera if it is below 0) to the highest camera.
    For ceiling grids and wall rings this is the room.
    """
    c = rig.centers
    lo = c.min(axis=0)
    hi = c.max(axis=0)
    mid = 0.5 * (lo + hi)
    lo = np.minimum(lo, mid - 1.0)
    hi = np.maximum(hi, mid + 1.0)
    lo[2] = min(0.0, c[:, 2].min())
    hi[2] = max(c[:, 2].max(), lo[2] + 1.0)
    return CaptureVolume(tuple(lo), tuple(hi))


@dataclass(frozen=True, eq=False)
class VisibilityGrid:
    """Voxel x camera visibility of a rig over a capture volume.

    Attributes
    ----------
    lo : (3,) ndarray, metres, corner of voxel (0, 0, 0)
    voxel_m : float, voxel edge
    shape : (3,) int, voxels along x, y, z
    sees : (V, C) scipy.sparse.csr_matrix of bool; row v lists the cameras that may see voxel v
        (voxels in C order: index = (ix * ny + iy) * nz + iz)
    """

    lo: np.ndarray
    voxel_m: float
    shape: tuple
    sees: sp.csr_matrix

    @property
    def n_cameras(self) -> int:
        return self.sees.shape[1]

    @cached_property
    def shared(self) -> np.ndarray:
        """(C, C) int64 number of voxels both cameras may see (diagonal: voxels each sees)."""
        m = self.sees.astype(np.int64)
        return np.asarray((m.T @ m).todense())


@njit(cache=True, nogil=True)
def voxel_index(X, n, lo, voxel_m, shape):  # pragma: no cover
    """Compiled: voxel of point ``X[n]`` (N, 3) metres in a grid of `shape` voxels of edge
    `voxel_m` from corner `lo` (3,); outside the grid, the nearest voxel (a non-finite coordinate
    counts as voxel 0 on its axis)."""
    v = 0
    for i in range(3):
        k = int(np.floor((X[n, i] - lo[i]) / voxel_m)) if np.isfinite(X[n, i]) else 0
        k = min(max(k, 0), shape[i] - 1)
        v = v * shape[i] + k
    return v


@njit(cache=True, nogil=True)
def _visible_voxels(lo, voxel_m, shape, R, t, centers, K, dist, size, d_min,
                    d_max):  # pragma: no cover
    """Compiled body of `visibility_grid`: (voxel, camera) pairs where the camera may see the
    voxel. Each camera tests only the voxels of the box its range reaches."""
    half_diag = 0.5 * np.sqrt(3.0) * voxel_m
    cap = 1 << 16
    rows = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int32)
    n = 0
    for c in range(len(R)):
        reach = d_max[c] + half_diag
        a = np.zeros(3, np.int64)
        b = shape.copy()
        if np.isfinite(reach):
            for i in range(3):
                a[i] = min(max(int(np.floor((centers[c, i] - reach - lo[i]) / voxel_m)), 0),
                           shape[i])
                b[i] = min(max(int(np.ceil((centers[c, i] + reach - lo[i]) / voxel_m)), 0),
                           shape[i])
        k1, k2, p1, p2, k3 = dist[c, 0], dist[c, 1], dist[c, 2], dist[c, 3], dist[c, 4]
        focal = 0.5 * (K[c, 0, 0] + K[c, 1, 1])
        for ix in range(a[0], b[0]):
            x = lo[0] + (ix + 0.5) * voxel_m
            for iy in range(a[1], b[1]):
                y = lo[1] + (iy + 0.5) * voxel_m
                for iz in range(a[2], b[2]):
                    z = lo[2] + (iz + 0.5) * voxel_m
                    xc = R[c, 0, 0] * x + R[c, 0, 1] * y + R[c, 0, 2] * z + t[c, 0]
                    yc = R[c, 1, 0] * x + R[c, 1, 1] * y + R[c, 1, 2] * z + t[c, 1]
                    zc = R[c, 2, 0] * x + R[c, 2, 1] * y + R[c, 2, 2] * z + t[c, 2]
                    rng = np.sqrt(xc * xc + yc * yc + zc * zc)
                    if zc <= -half_diag or rng < d_min[c] - half_diag or \
                            rng > d_max[c] + half_diag:
                        continue
                    if rng >= half_diag:
                        # in the image, with a margin of the voxel's half diagonal
                        zz = max(zc, 1e-3)
                        xn, yn = xc / zz, yc / zz
                        r2 = xn * xn + yn * yn
                        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                        xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
                        yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
                        u = K[c, 0, 0] * xd + K[c, 0, 1] * yd + K[c, 0, 2]
                        v = K[c, 1, 1] * yd + K[c, 1, 2]
                        margin = focal * half_diag / zz
                        if not (u > -margin and u < size[c, 0] + margin and v > -margin
                                and v < size[c, 1] + margin):
                            continue
                    if n == cap:
                        cap *= 2
                        rows = np.concatenate((rows, np.empty(cap - n, np.int64)))
                        cols = np.concatenate((cols, np.empty(cap - n, np.int32)))
                    rows[n] = (ix * shape[1] + iy) * shape[2] + iz
                    cols[n] = c
                    n += 1
    return rows[:n], cols[:n]


def visibility_grid(rig: Rig, volume: CaptureVolume | None = None, voxel_m: float = 0.5,
                    max_voxels: int = 4_000_000) -> VisibilityGrid:
    """Voxelize the capture volume and test every voxel against every camera.

    Parameters
    ----------
    rig : Rig
    volume : CaptureVolume or None for `default_volume(rig)`
    voxel_m : float, voxel edge in metres
    max_voxels : int, refuse grids larger than this (memory guard)

    Returns
    -------
    VisibilityGrid
    """
    if not (voxel_m > 0):
        raise ValueError(f"voxel_m must be > 0, got {voxel_m}")
    volume = volume or default_volume(rig)
    lo = np.asarray(volume.lo)
    hi = np.asarray(volume.hi)
    shape = np.maximum(np.ceil((hi - lo) / voxel_m).astype(np.int64), 1)
    n_vox = int(np.prod(shape))
    if n_vox > max_voxels:
        raise ValueError(f"capture volume of {n_vox} voxels of {voxel_m} m is too large "
                         f"(limit {max_voxels}); use larger voxels")
    rows, cols = _visible_voxels(lo, float(voxel_m), shape.astype(np.int64), rig.R, rig.t,
                                 rig.centers, rig.K, rig.dist, rig.size.astype(np.float64),
                                 rig.d_min, rig.d_max)
    sees = sp.csr_matrix((np.ones(len(rows), dtype=bool), (rows, cols)),
                         shape=(n_vox, len(rig)))
    sees.sort_indices()
    return VisibilityGrid(lo=lo, voxel_m=float(voxel_m), shape=tuple(int(s) for s in shape),
                          sees=sees)
