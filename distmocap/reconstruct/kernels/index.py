"""The spatial index of the back-projection search: centroids in a 2D cell grid per (frame
slot, camera), and the compiled search of every hypothesis' projections in it."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...geometry.volume import voxel_index
from ..frame import Centroids
from .slots import frame_slots

__all__ = ["CELLS_PER_CENTROID", "CentroidIndex", "cell_grid", "project_search"]

CELLS_PER_CENTROID = 4.0
"""Cells of a camera's search grid per centroid it holds (thesis-256: 2-8 are equally fast, and
about twice as fast as a binary search in a strip of centroids sorted by u)."""


@njit(cache=True, nogil=True)
def cell_grid(vcam, uv, n_virtual, cells_per_centroid):  # pragma: no cover
    """Compiled body of `CentroidIndex`: a 2D cell grid over each virtual camera's centroids.

    Each virtual camera ``v`` (frame slot * C + camera) gets a grid over the bounding box of its
    finite centroids, ``box[v] = (u_min, v_min, u_max, v_max, 1 / cell_px)``, of ``dims[v] =
    (nu, nv, first cell)`` square cells, about `cells_per_centroid` cells per centroid (at most
    ``4 n + 1`` along a side). Cell ``dims[v, 2] + iv * nu + iu`` holds the centroids
    ``cell_row[cell_ptr[cell]:cell_ptr[cell + 1]]`` (rows of the table, their pixels in
    `cell_uv`); a virtual camera without centroids has an empty box (``u_min = inf``).
    """
    K = len(vcam)
    V = n_virtual
    box = np.empty((V, 5))
    box[:, 0] = box[:, 1] = np.inf
    box[:, 2] = box[:, 3] = -np.inf
    box[:, 4] = 0.0
    dims = np.zeros((V, 3), np.int64)
    n = np.zeros(V, np.int64)
    for k in range(K):
        u, w = uv[k, 0], uv[k, 1]
        if np.isfinite(u) and np.isfinite(w):
            c = vcam[k]
            n[c] += 1
            box[c, 0] = min(box[c, 0], u)
            box[c, 1] = min(box[c, 1], w)
            box[c, 2] = max(box[c, 2], u)
            box[c, 3] = max(box[c, 3], w)
    n_cells = 0
    for c in range(V):
        dims[c, 2] = n_cells
        if n[c] == 0:
            continue
        wu, wv = box[c, 2] - box[c, 0], box[c, 3] - box[c, 1]
        inv = 1.0 / np.sqrt(max(wu, 1.0) * max(wv, 1.0) / (cells_per_centroid * n[c]))
        box[c, 4] = inv
        dims[c, 0] = min(int(wu * inv) + 1, 4 * n[c] + 1)
        dims[c, 1] = min(int(wv * inv) + 1, 4 * n[c] + 1)
        n_cells += dims[c, 0] * dims[c, 1]
    cell = np.full(K, -1, np.int64)
    cell_ptr = np.zeros(n_cells + 1, np.int64)
    for k in range(K):
        u, w = uv[k, 0], uv[k, 1]
        if np.isfinite(u) and np.isfinite(w):
            c = vcam[k]
            iu = min(int((u - box[c, 0]) * box[c, 4]), dims[c, 0] - 1)
            iv = min(int((w - box[c, 1]) * box[c, 4]), dims[c, 1] - 1)
            cell[k] = dims[c, 2] + iv * dims[c, 0] + iu
            cell_ptr[cell[k] + 1] += 1
    for i in range(n_cells):
        cell_ptr[i + 1] += cell_ptr[i]
    fill = cell_ptr[:-1].copy()
    cell_row = np.empty(cell_ptr[-1], np.int64)
    cell_uv = np.empty((cell_ptr[-1], 2))
    for k in range(K):
        if cell[k] >= 0:
            j = fill[cell[k]]
            cell_row[j] = k
            cell_uv[j, 0], cell_uv[j, 1] = uv[k, 0], uv[k, 1]
            fill[cell[k]] += 1
    return box, dims, cell_ptr, cell_row, cell_uv


@njit(cache=True, nogil=True)
def _cell_range(a, b, lo, inv, n):  # pragma: no cover
    """Cells ``i0..i1`` (clamped to 0..n-1) of a grid axis that cover the interval a..b."""
    i0 = min(max(int(np.floor((a - lo) * inv)), 0), n - 1)
    i1 = max(min(int(np.floor((b - lo) * inv)), n - 1), 0)
    return i0, i1


@njit(cache=True, nogil=True)
def _grow(out_q, out_r, out_d):  # pragma: no cover
    """The three hit buffers of `project_search`, twice as long (contents kept)."""
    n = len(out_q)
    return (np.concatenate((out_q, np.empty(n, np.int64))),
            np.concatenate((out_r, np.empty(n, np.int64))),
            np.concatenate((out_d, np.empty(n, np.float64))))


@njit(cache=True, nogil=True)
def project_search(X, active, hslot, ray_ptr, ray_cam, skip_held, cam_ok, lo, voxel_m, shape,
                   indptr, indices, P, centers, d_min, d_max, n_cameras, uv, box, dims, cell_ptr,
                   cell_row, cell_uv, radius, nearest):  # pragma: no cover
    """Compiled body of `gather_rays`: project every hypothesis ``h`` with ``active[h]`` into
    each camera ``c`` of its voxel's row of the visibility grid (``indices[indptr[v]:indptr[v +
    1]]``, v = `voxel_index`) with ``cam_ok[c]``, skipping the cameras of its rays (CSR `ray_ptr`,
    `ray_cam`) when `skip_held`; if it is in front and within the camera's range, search that
    camera's centroids (frame slot ``hslot[h]``; the `cell_grid` of `CentroidIndex`) within
    `radius` — the nearest one, or all (`nearest` False).

    A centroid ``(cu, cv)`` is within the radius of the projection ``(u, v)`` when
    ``u - radius <= cu <= u + radius`` and ``(cu - u)**2 + (cv - v)**2 <= radius**2``; the cells
    searched cover that window with a margin. Among centroids at the same distance the nearest is
    the one last in (u, row) order; all hits of a query come in (u, row) order.

    Returns hypothesis, centroid row and distance (pixels) of every hit, by hypothesis, then
    camera in the grid row's order.
    """
    H = len(X)
    vox_of = np.empty(H, np.int64)
    rows_total = 0
    for h in range(H):
        if active[h]:
            vox_of[h] = voxel_index(X, h, lo, voxel_m, shape)
            rows_total += indptr[vox_of[h] + 1] - indptr[vox_of[h]]
    # nearest: at most one hit per camera of a voxel row, so the buffers never grow
    size = rows_total if nearest else 4 * H + 16
    out_q = np.empty(size, np.int64)
    out_r = np.empty(size, np.int64)
    out_d = np.empty(size, np.float64)
    held = np.zeros(len(cam_ok), np.bool_)
    n = 0
    r2 = radius * radius
    for h in range(H):
        if not active[h]:
            continue
        if skip_held:
            for k in range(ray_ptr[h], ray_ptr[h + 1]):
                held[ray_cam[k]] = True
        vox = vox_of[h]
        x, y, z = X[h, 0], X[h, 1], X[h, 2]
        for jc in range(indptr[vox], indptr[vox + 1]):
            c = indices[jc]
            if not cam_ok[c] or held[c]:
                continue
            vc = hslot[h] * n_cameras + c
            bu0, bv0, bu1, bv1 = box[vc, 0], box[vc, 1], box[vc, 2], box[vc, 3]
            if not bu0 <= bu1:  # no centroid of this camera in this frame
                continue
            dx, dy, dz = x - centers[c, 0], y - centers[c, 1], z - centers[c, 2]
            rng = np.sqrt(dx * dx + dy * dy + dz * dz)
            if rng < d_min[c] or rng > d_max[c]:
                continue
            w = P[c, 2, 0] * x + P[c, 2, 1] * y + P[c, 2, 2] * z + P[c, 2, 3]
            if not w > 0:
                continue
            u = (P[c, 0, 0] * x + P[c, 0, 1] * y + P[c, 0, 2] * z + P[c, 0, 3]) / w
            v = (P[c, 1, 0] * x + P[c, 1, 1] * y + P[c, 1, 2] * z + P[c, 1, 3]) / w
            margin = 1e-6 * (1.0 + abs(u) + abs(v) + radius)  # far above rounding, below a cell
            ua, ub = u - radius - margin, u + radius + margin
            va, vb = v - radius - margin, v + radius + margin
            if not (ub >= bu0 and ua <= bu1 and vb >= bv0 and va <= bv1):
                continue
            nu, inv = dims[vc, 0], box[vc, 4]
            iu0, iu1 = _cell_range(ua, ub, bu0, inv, nu)
            iv0, iv1 = _cell_range(va, vb, bv0, inv, dims[vc, 1])
            lo_u, hi_u = u - radius, u + radius
            best_d = r2
            best_r = -1
            best_u = 0.0
            first = n
            for iv in range(iv0, iv1 + 1):
                row_cells = dims[vc, 2] + iv * nu  # cells iu0..iu1 of a row: one run of rows
                for j in range(cell_ptr[row_cells + iu0], cell_ptr[row_cells + iu1 + 1]):
                    cu = cell_uv[j, 0]
                    if cu < lo_u or cu > hi_u:
                        continue
                    du = cu - u
                    dv = cell_uv[j, 1] - v
                    d2 = du * du + dv * dv
                    if not d2 <= r2:
                        continue
                    row = cell_row[j]
                    if nearest:
                        if d2 < best_d or (d2 == best_d and (best_r < 0 or cu > best_u or (
                                cu == best_u and row > best_r))):
                            best_d, best_r, best_u = d2, row, cu
                        continue
                    if n == len(out_q):
                        out_q, out_r, out_d = _grow(out_q, out_r, out_d)
                    t = n  # insert in (u, row) order among this query's hits
                    while t > first and (uv[out_r[t - 1], 0] > cu or (
                            uv[out_r[t - 1], 0] == cu and out_r[t - 1] > row)):
                        out_r[t] = out_r[t - 1]
                        out_d[t] = out_d[t - 1]
                        t -= 1
                    out_q[n] = h
                    out_r[t] = row
                    out_d[t] = np.sqrt(d2)
                    n += 1
            if nearest and best_r >= 0:
                out_q[n] = h
                out_r[n] = best_r
                out_d[n] = np.sqrt(best_d)
                n += 1
        if skip_held:
            for k in range(ray_ptr[h], ray_ptr[h + 1]):
                held[ray_cam[k]] = False
    return out_q[:n], out_r[:n], out_d[:n]


class CentroidIndex:
    """Centroids in a 2D cell grid per (frame slot, camera) for the back-projection search
    (`cell_grid`); build once per table and pass to `gather_rays` for every search in it."""

    def __init__(self, cent: Centroids, n_cameras: int):
        self.frames, (slot,) = frame_slots(cent.frame)
        C = int(n_cameras)
        B = max(len(self.frames), 1)
        vcam = (slot * C + cent.cam).astype(np.int64)
        self.uv = np.ascontiguousarray(cent.uv)
        self.box, self.dims, self.cell_ptr, self.cell_row, self.cell_uv = cell_grid(
            vcam, self.uv, B * C, CELLS_PER_CENTROID)

