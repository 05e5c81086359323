"""The reconstruction kernels every mode shares (centralized, in-process tree, process tree).

All functions are pure; they work on whole tables (no Python loop over centroids or
hypotheses): numpy where an operation is a few array expressions, a compiled numba body
(``_name``, ``@njit(cache=True, nogil=True)``) where the work is a loop per point, per ray or per
pass (back-projection search, CSR gathers, clustering, the passes of `resolve`), which spares the
temporaries and the per-call overhead of many small numpy calls. Tables may hold a batch of
several frames: centroids and hypotheses of different frames never combine (a *virtual camera*
``frame_slot * C + cam`` keeps them apart in every index).

Kernels
-------
- `match_pairs`: epipolar candidates (Sampson error) between the centroids of camera pairs.
- `pair_hypotheses`: two-ray hypotheses from candidate pairs (triangulated).
- `dedupe_close`: one representative of hypotheses closer than a radius (same frame).
- `gather_rays`: back-project hypotheses into cameras, add the nearest free centroid in each.
- `refine`: re-triangulate, dropping the worst ray while it is an outlier.
- `resolve`: claim rays best-score first so that no centroid belongs to two hypotheses (C.2).
- `merge_close`: merge hypotheses closer than a radius (3D + 3D), re-triangulated from the union.

Shape letters: C cameras, K centroids, H hypotheses, R rays, P camera pairs.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit
from scipy.spatial import cKDTree
from scipy.stats import chi2

from ..assignment import sparse_assignment, union
from ..geometry.triangulate import (MIN_ANGLE_DEG, ray_lines, rcond_for_angle, camera_table_of, rms_csr,
                                    solve_point, triangulate_csr, rms_residual, triangulate,
                                    triangulate_dropping)
from ..plan.volume import voxel_index
from . import intsets
from .frame import Centroids, Hypotheses, concat_hypotheses

__all__ = [
    "frame_slots",
    "match_pairs",
    "pair_hypotheses",
    "dedupe_close",
    "gather_rays",
    "add_rays",
    "CentroidIndex",
    "absorb",
    "reassociate",
    "refine",
    "resolve",
    "merge_close",
    "drop_rays",
    "score_order",
]

FIT_QUANTILE = 0.999
"""Quantile of the chi-square test on a point's whole fit (see `refine`)."""

MERGE_CHI2_3DOF = 25.9
"""99.999 % quantile of the chi-square distribution with 3 degrees of freedom: keeping two
fragments of one marker apart is a certain ghost, so the test rejects a true merge only once in
100,000."""

FRAME_SEPARATION_M = 1.0e6
"""Offset between frames of a batch in 3D KD-trees (far beyond any capture volume)."""


@njit(cache=True, nogil=True)
def _epipolar_candidates(uv, order, start, counts, va, vb, vpair, F, max_err):  # pragma: no cover
    """Compiled body of `match_pairs`: every centroid pair of every virtual camera pair.

    For virtual pair v the candidates are the centroids ``order[start[va[v]] + i]`` of camera a
    and ``order[start[vb[v]] + j]`` of camera b whose Sampson error under ``F[vpair[v]]`` is below
    `max_err`. numba: one pass, no temporaries per combination (measured ~20x the numpy version).
    """
    total = 0
    for v in range(len(va)):
        total += counts[va[v]] * counts[vb[v]]
    out_a = np.empty(total, np.int64)
    out_b = np.empty(total, np.int64)
    out_p = np.empty(total, np.int64)
    out_e = np.empty(total, np.float64)
    lt0 = np.empty(0, np.float64)
    lt1 = np.empty(0, np.float64)
    n = 0
    lim2 = max_err * max_err
    for v in range(len(va)):
        f = F[vpair[v]]
        sa, na = start[va[v]], counts[va[v]]
        sb, nb = start[vb[v]], counts[vb[v]]
        if len(lt0) < nb:
            lt0 = np.empty(nb, np.float64)
            lt1 = np.empty(nb, np.float64)
        for j in range(nb):
            rb = order[sb + j]
            ub, wb = uv[rb, 0], uv[rb, 1]
            lt0[j] = f[0, 0] * ub + f[1, 0] * wb + f[2, 0]
            lt1[j] = f[0, 1] * ub + f[1, 1] * wb + f[2, 1]
        for i in range(na):
            ra = order[sa + i]
            ua, wa = uv[ra, 0], uv[ra, 1]
            l0 = f[0, 0] * ua + f[0, 1] * wa + f[0, 2]
            l1 = f[1, 0] * ua + f[1, 1] * wa + f[1, 2]
            l2 = f[2, 0] * ua + f[2, 1] * wa + f[2, 2]
            ll = l0 * l0 + l1 * l1
            for j in range(nb):
                rb = order[sb + j]
                num = uv[rb, 0] * l0 + uv[rb, 1] * l1 + l2
                den = ll + lt0[j] * lt0[j] + lt1[j] * lt1[j]
                if num * num < lim2 * den:
                    out_a[n] = ra
                    out_b[n] = rb
                    out_p[n] = vpair[v]
                    out_e[n] = abs(num) / np.sqrt(den)
                    n += 1
    return out_a[:n], out_b[:n], out_p[:n], out_e[:n]


CELLS_PER_CENTROID = 4.0
"""Cells of a camera's search grid per centroid it holds (measured on thesis-256: 2-8 equally
fast, about half the time of the binary search in a u-sorted strip it replaced)."""


@njit(cache=True, nogil=True)
def _cell_grid(vcam, uv, n_virtual, cells_per_centroid):  # pragma: no cover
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
    """The three hit buffers of `_project_search`, twice as long (contents kept)."""
    n = len(out_q)
    return (np.concatenate((out_q, np.empty(n, np.int64))),
            np.concatenate((out_r, np.empty(n, np.int64))),
            np.concatenate((out_d, np.empty(n, np.float64))))


@njit(cache=True, nogil=True)
def _project_search(X, active, hslot, ray_ptr, ray_cam, skip_held, cam_ok, lo, voxel_m, shape,
                    indptr, indices, P, centers, d_min, d_max, n_cameras, uv, box, dims, cell_ptr,
                    cell_row, cell_uv, radius, nearest):  # pragma: no cover
    """Compiled body of `gather_rays`: project every hypothesis ``h`` with ``active[h]`` into
    each camera ``c`` of its voxel's row of the visibility grid (``indices[indptr[v]:indptr[v +
    1]]``, v = `voxel_index`) with ``cam_ok[c]``, skipping the cameras of its rays (CSR `ray_ptr`,
    `ray_cam`) when `skip_held`; if it is in front and within the camera's range, search that
    camera's centroids (frame slot ``hslot[h]``; the `_cell_grid` of `CentroidIndex`) within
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
    (`_cell_grid`); build once per table and pass to `gather_rays` for every search in it."""

    def __init__(self, cent: Centroids, n_cameras: int):
        self.frames, (slot,) = frame_slots(cent.frame)
        C = int(n_cameras)
        B = max(len(self.frames), 1)
        vcam = (slot * C + cent.cam).astype(np.int64)
        self.uv = np.ascontiguousarray(cent.uv)
        self.box, self.dims, self.cell_ptr, self.cell_row, self.cell_uv = _cell_grid(
            vcam, self.uv, B * C, CELLS_PER_CENTROID)


def _own(a, dtype):
    """`a` as a writable C-contiguous array of `dtype` (a copy only where it is not one): the
    compiled calls then see one array type whatever made their inputs (a read-only view
    decoded from the wire is another type to numba, compiled apart, in every node process)."""
    a = np.asarray(a, dtype=dtype)
    return a if a.flags.writeable and a.flags.c_contiguous else np.array(a, dtype=dtype)


def frame_slots(*frame_arrays):
    """Map frame numbers to slots 0..B-1 consistently across several arrays.

    Returns
    -------
    frames : (B,) int64 sorted unique frame numbers
    slots : list of arrays, the slot of every element of each input array
    """
    arrays = [np.asarray(f, dtype=np.int64) for f in frame_arrays]
    allf = np.concatenate(arrays) if arrays else np.zeros(0, np.int64)
    if len(allf) and allf.min() == allf.max():  # one frame (the common case)
        return allf[:1].copy(), [np.zeros(len(f), np.int64) for f in arrays]
    frames = intsets.unique(allf)
    return frames, [np.searchsorted(frames, f) for f in arrays]


def _segments(keys, n_keys):
    """Sort order, start and count of each key 0..n_keys-1."""
    order = np.argsort(keys, kind="stable")
    counts = np.bincount(keys, minlength=n_keys)
    start = np.zeros(n_keys, np.int64)
    np.cumsum(counts[:-1], out=start[1:])
    return order, start, counts


def match_pairs(cent: Centroids, F, pairs, sampson_px, n_cameras, only=None):
    """Epipolar candidates between the centroids of camera pairs, every frame of the batch.

    For every camera pair ``(a, b)`` and every frame, all combinations of a centroid of ``a``
    and one of ``b`` whose Sampson error is below `sampson_px` (thesis function C.1 / 2D+2D).

    Parameters
    ----------
    cent : Centroids, the free centroids (ideal pixels)
    F : (P, 3, 3) ndarray, fundamental matrices, ``x_b^T F x_a = 0`` in ideal pixels
    pairs : (P, 2) int ndarray, camera indices (a, b)
    sampson_px : float, gate on the Sampson error, pixels
    n_cameras : int, C
    only : (P',) int or None, match only these pairs (indices into `pairs`; None: all)

    Returns
    -------
    ia, ib : (N,) int64, rows of `cent` in cameras a and b
    pair : (N,) int64, index into `pairs`
    error_px : (N,) float64, Sampson error, pixels
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    F = np.asarray(F, dtype=float).reshape(-1, 3, 3)
    if len(F) != len(pairs):
        raise ValueError(f"F must be ({len(pairs)}, 3, 3), got {F.shape}")
    empty = (np.zeros(0, np.int64),) * 3 + (np.zeros(0),)
    index = np.arange(len(pairs)) if only is None else np.asarray(only, dtype=np.int64)
    if len(index) and (index.min() < 0 or index.max() >= len(pairs)):
        raise ValueError(f"only must index pairs 0..{len(pairs) - 1}")
    if len(cent) == 0 or len(index) == 0:
        return empty
    C = int(n_cameras)
    frames, (slot,) = frame_slots(cent.frame)
    B = len(frames)
    order, start, counts = _segments(slot * C + cent.cam, B * C)
    # virtual pairs: every pair in every frame slot, kept where both cameras hold centroids
    va = (np.arange(B)[:, None] * C + pairs[index, 0][None, :]).ravel()
    vb = (np.arange(B)[:, None] * C + pairs[index, 1][None, :]).ravel()
    vpair = np.tile(index, B)
    keep = (counts[va] > 0) & (counts[vb] > 0)
    va, vb, vpair = va[keep], vb[keep], vpair[keep]
    if len(va) == 0:
        return empty
    return _epipolar_candidates(cent.uv, order.astype(np.int64), start, counts, va, vb,
                                vpair.astype(np.int64), F, float(sampson_px))


def pair_hypotheses(cent: Centroids, ia, ib, P, refine_passes=1, with_rms=False):
    """Two-ray hypotheses from candidate centroid pairs (rows of `cent`).

    Parameters
    ----------
    cent : Centroids
    ia, ib : (N,) int, rows of `cent`
    P : (C, 3, 4) ndarray, projection matrices (ideal pixels)
    with_rms : bool, give each hypothesis the RMS reprojection residual of its two rays (what
        `refine` gives it: a two-ray point drops no ray)

    Returns
    -------
    hyp : Hypotheses, one per candidate that could be triangulated (in front of both cameras,
        rays not near-parallel); rms_px is 0 unless `with_rms` (two rays meet exactly in the
        linear solution's sense only after refinement)
    kept : (H,) int64, index of each hypothesis's candidate pair
    """
    ia = np.asarray(ia, dtype=np.int64)
    ib = np.asarray(ib, dtype=np.int64)
    if len(ia) == 0:
        return Hypotheses.empty(), np.zeros(0, np.int64)
    rows = np.stack([ia, ib], axis=1).ravel()
    cam, uv = cent.cam[rows], cent.uv[rows]
    X, res = triangulate(P, np.arange(0, 2 * len(ia) + 1, 2), cam, uv, refine=refine_passes)
    ok = np.all(np.isfinite(X), axis=1)
    kept = np.flatnonzero(ok)
    if len(kept) < len(ia):
        ia, X = ia[kept], X[kept]
        ray_ok = np.repeat(ok, 2)
        rows, cam, uv, res = rows[ray_ok], cam[ray_ok], uv[ray_ok], res[ray_ok]
    H = len(ia)
    ptr = np.arange(0, 2 * H + 1, 2)
    rms = rms_residual(res, ptr) if with_rms else np.zeros(H)
    hyp = Hypotheses._raw(cent.frame[ia], X, rms, ptr, cent.gid[rows], cam, uv)
    return hyp, kept


def _frame_offset_points(X, frame):
    _, (slot,) = frame_slots(frame)
    Y = np.array(X, dtype=float)
    Y[:, 2] += slot * FRAME_SEPARATION_M
    return Y


@njit(cache=True, nogil=True)
def _close_components(Y, order, slot, radius, priority):  # pragma: no cover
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
    keep = _close_components(Y, order, slot, float(radius_m),
                             np.ascontiguousarray(priority, dtype=float))
    return np.flatnonzero(keep)


@njit(cache=True, nogil=True)
def _add_rays_csr(ray_ptr, ray_gid, ray_cam, ray_uv, owner, rows, gid, cam,
                  uv):  # pragma: no cover
    """Compiled body of `add_rays`: per hypothesis its rays, then the new ones (centroid rows
    `rows` of the table ``gid, cam, uv``) in the order they come."""
    H = len(ray_ptr) - 1
    ptr = np.zeros(H + 1, np.int64)
    for h in range(H):
        ptr[h + 1] = ray_ptr[h + 1] - ray_ptr[h]
    for i in range(len(owner)):
        ptr[owner[i] + 1] += 1
    for h in range(H):
        ptr[h + 1] += ptr[h]
    R = ptr[H]
    out_gid = np.empty(R, np.int64)
    out_cam = np.empty(R, np.int32)
    out_uv = np.empty((R, 2))
    fill = np.empty(H, np.int64)
    for h in range(H):
        k = ptr[h]
        for r in range(ray_ptr[h], ray_ptr[h + 1]):
            out_gid[k], out_cam[k] = ray_gid[r], ray_cam[r]
            out_uv[k, 0], out_uv[k, 1] = ray_uv[r, 0], ray_uv[r, 1]
            k += 1
        fill[h] = k
    for i in range(len(owner)):
        k = fill[owner[i]]
        r = rows[i]
        out_gid[k], out_cam[k] = gid[r], cam[r]
        out_uv[k, 0], out_uv[k, 1] = uv[r, 0], uv[r, 1]
        fill[owner[i]] = k + 1
    return ptr, out_gid, out_cam, out_uv


def add_rays(hyp: Hypotheses, owner, cent: Centroids, rows) -> Hypotheses:
    """Hypotheses with extra rays: centroid ``rows[i]`` of `cent` joins hypothesis ``owner[i]``
    (after the hypothesis' own rays, in the order given)."""
    owner = np.asarray(owner, dtype=np.int64)
    rows = np.asarray(rows, dtype=np.int64)
    if len(owner) == 0:
        return hyp
    ptr, gid, cam, uv = _add_rays_csr(hyp.ray_ptr, hyp.ray_gid, hyp.ray_cam, hyp.ray_uv, owner,
                                      rows, cent.gid, cent.cam, cent.uv)
    return Hypotheses._raw(hyp.frame, hyp.X, hyp.rms_px, ptr, gid, cam, uv)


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
    first = np.cumsum(count) - count  # where each reused block starts in the output
    idx = np.repeat(start - first, count) + np.arange(count.sum())
    o = np.concatenate([np.repeat(take, count), fresh_owner])
    r = np.concatenate([rows[idx], fresh_rows])
    d = np.concatenate([dist[idx], fresh_dist])
    order = np.argsort(o, kind="stable")
    return o[order], r[order], d[order]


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
    empty = Hypotheses._raw(hyp.frame, hyp.X, hyp.rms_px, np.zeros(len(hyp) + 1, np.int64),
                       np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 2)))
    hyp = add_rays(empty, owner[chosen], cent, rows[chosen])
    hyp = refine(hyp.take(hyp.n_rays >= 2), rig.P, radius_px, max_drop=max_outlier_drops,
                 refine_passes=refine_passes, sigma_px=sigma_px)
    return hyp.take(hyp.n_rays >= min_rays)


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
    owner, row, dist = _project_search(
        np.ascontiguousarray(hyp.X), active, hslot, hyp.ray_ptr, hyp.ray_cam, bool(skip_held),
        cam_ok, np.asarray(lo, dtype=float), voxel_m, shape, indptr, indices, rig.P, rig.centers,
        rig.d_min, rig.d_max, C, index.uv, index.box, index.dims, index.cell_ptr,
        index.cell_row, index.cell_uv, float(radius_px), bool(nearest))
    # a hypothesis frame the centroids do not hold maps onto a neighbouring slot: reject
    same = cent.frame[row] == hyp.frame[owner]
    return (owner, row, dist) if same.all() else (owner[same], row[same], dist[same])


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
def _keep_rays(ray_ptr, keep, ray_gid, ray_cam, ray_uv):  # pragma: no cover
    """Compiled body of `drop_rays`: the CSR of the rays flagged in `keep` (R,) bool."""
    H = len(ray_ptr) - 1
    ptr = np.zeros(H + 1, np.int64)
    for h in range(H):
        n = 0
        for r in range(ray_ptr[h], ray_ptr[h + 1]):
            n += keep[r]
        ptr[h + 1] = ptr[h] + n
    R = ptr[-1]
    gid = np.empty(R, np.int64)
    cam = np.empty(R, np.int32)
    uv = np.empty((R, 2))
    k = 0
    for r in range(len(keep)):
        if keep[r]:
            gid[k], cam[k] = ray_gid[r], ray_cam[r]
            uv[k, 0], uv[k, 1] = ray_uv[r, 0], ray_uv[r, 1]
            k += 1
    return ptr, gid, cam, uv


def drop_rays(hyp: Hypotheses, drop) -> Hypotheses:
    """Hypotheses without the rays flagged in `drop` (R,) bool (positions not re-triangulated)."""
    drop = np.asarray(drop, dtype=bool)
    if not drop.any():
        return hyp
    ptr, gid, cam, uv = _keep_rays(hyp.ray_ptr, ~drop, hyp.ray_gid, hyp.ray_cam, hyp.ray_uv)
    return Hypotheses._raw(hyp.frame, hyp.X, hyp.rms_px, ptr, gid, cam, uv)


def refine(hyp: Hypotheses, P, outlier_px, max_drop=2, refine_passes=1, sigma_px=None,
           fit_quantile=FIT_QUANTILE, only=None, return_kept=False):
    """Re-triangulate every hypothesis from all its rays, dropping outlier rays.

    While a hypothesis has more than two rays and its worst ray's reprojection error exceeds
    `outlier_px`, that ray is dropped and the point re-triangulated (at most `max_drop` times).
    When `sigma_px` (the centroid error) is given, the whole fit is tested too: a point whose
    sum of squared residuals exceeds the `fit_quantile` quantile of sigma_px**2 times a
    chi-square with 2n - 3 degrees of freedom (n rays) is not one marker seen n times; it drops
    its worst ray the same way (a neighbour's centroid taken within the radius, typically).
    Hypotheses that cannot be triangulated are removed.

    `only` ((H,) bool) restricts the work to the flagged hypotheses; the others must be refined
    already (X, rms_px and rays as this function would leave them) and are kept as they are,
    in place: the result is that of refining all of them.

    Returns
    -------
    Hypotheses with updated X and rms_px, in input order; with `return_kept` also kept, (H,)
    bool: which input hypotheses they are
    """
    out = _refine_kept(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile, only)
    ok = np.all(np.isfinite(out.X), axis=1)
    if not ok.all():
        out = out.take(ok)
    return (out, ok) if return_kept else out


def _refine_kept(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile, only):
    """`refine` without the removal of the points that cannot be triangulated (NaN rows)."""
    if len(hyp) == 0:
        return hyp
    if only is None or np.all(only):
        return _refine_all(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile)
    idx = np.flatnonzero(only)
    if len(idx) == 0:
        return hyp
    part = hyp.take(idx)
    done = _refine_all(part, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile)
    if done.ray_ptr[-1] == part.ray_ptr[-1]:  # no ray dropped: same CSR, new positions
        X, rms = hyp.X.copy(), hyp.rms_px.copy()
        X[idx], rms[idx] = done.X, done.rms_px
        return Hypotheses._raw(hyp.frame, X, rms, hyp.ray_ptr, hyp.ray_gid, hyp.ray_cam,
                               hyp.ray_uv)
    rest = np.flatnonzero(~np.asarray(only, dtype=bool))
    return concat_hypotheses([hyp.take(rest), done]).take(
        np.argsort(np.concatenate([rest, idx]), kind="stable"))


def _refine_all(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile):
    """`_refine_kept` of every hypothesis."""
    fit_limit = None
    if sigma_px is not None:
        fit_limit = _fit_limit(float(sigma_px), float(fit_quantile), int(hyp.n_rays.max()))
    X, res, keep = triangulate_dropping(P, hyp.ray_ptr, hyp.ray_cam, hyp.ray_uv, outlier_px,
                                        max_drop, fit_limit, refine=refine_passes)
    if not keep.all():
        hyp = drop_rays(hyp, ~keep)
        res = res[keep]
    rms = rms_residual(res, hyp.ray_ptr)
    return Hypotheses._raw(hyp.frame, X, rms, hyp.ray_ptr, hyp.ray_gid, hyp.ray_cam, hyp.ray_uv)


@functools.lru_cache(maxsize=64)
def _fit_limit(sigma_px, fit_quantile, max_rays):
    """Largest sum of squared residuals (px**2) of one marker seen by n = 0..max_rays rays:
    the `fit_quantile` quantile of sigma_px**2 times a chi-square with 2n - 3 degrees of
    freedom. Cached (the quantiles cost about 75 us a call): callers must not modify it."""
    n = np.arange(max_rays + 1)
    return sigma_px ** 2 * chi2.ppf(fit_quantile, np.maximum(2 * n - 3, 1))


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
def _score_before(a, b, n, rms):  # pragma: no cover
    """Hypothesis `a` ranks before `b`: more rays, then smaller RMS (non-finite as infinite),
    then the lower index."""
    if n[a] != n[b]:
        return n[a] > n[b]
    ra = rms[a] if np.isfinite(rms[a]) else np.inf
    rb = rms[b] if np.isfinite(rms[b]) else np.inf
    if ra != rb:
        return ra < rb
    return a < b


@njit(cache=True, nogil=True)
def _score_order(q, n, rms):  # pragma: no cover
    """Positions 0..len(q)-1 of the hypotheses `q` best first (`_score_before`; a total order),
    by a bottom-up merge sort."""
    m = len(q)
    order = np.arange(m)
    tmp = np.empty(m, np.int64)
    width = 1
    while width < m:
        for lo in range(0, m, 2 * width):
            mid, hi = min(lo + width, m), min(lo + 2 * width, m)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if _score_before(q[order[j]], q[order[i]], n, rms):
                    tmp[k] = order[j]
                    j += 1
                else:
                    tmp[k] = order[i]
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
def _resolve_passes(table, rcond, refine, ray_ptr, gid, ray_cam, ray_uv, X, rms, taken, min_rays,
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
        order = _score_order(q, n, rms)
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


@njit(cache=True, nogil=True)
def _segment_rays(ids, ray_ptr, n, rix, ray_gid, ray_cam, ray_uv):  # pragma: no cover
    """CSR of the hypotheses `ids` (their rays ``rix[ray_ptr[h]:ray_ptr[h] + n[h]]``, indices
    into the input rays): pointers, gids, cameras and pixels of their rays."""
    ptr = np.zeros(len(ids) + 1, np.int64)
    for i in range(len(ids)):
        ptr[i + 1] = ptr[i] + n[ids[i]]
    R = ptr[-1]
    gid = np.empty(R, np.int64)
    cam = np.empty(R, np.int32)
    uv = np.empty((R, 2))
    for i in range(len(ids)):
        s = ray_ptr[ids[i]]
        for k in range(n[ids[i]]):
            r = rix[s + k]
            j = ptr[i] + k
            gid[j], cam[j] = ray_gid[r], ray_cam[r]
            uv[j, 0], uv[j, 1] = ray_uv[r, 0], ray_uv[r, 1]
    return ptr, gid, cam, uv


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

    The sequential rule is evaluated in passes (compiled, `_resolve_passes`): in each pass every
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
    span = intsets._range(hyp.ray_gid, claimed_in, slack=_RESOLVE_SLACK, floor=_RESOLVE_FLOOR)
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
    acc_ids, dem_ids, X, rms, n, rix = _resolve_passes(
        camera_table_of(P), rcond_for_angle(MIN_ANGLE_DEG), int(refine_passes), hyp.ray_ptr,
        local, hyp.ray_cam.astype(np.int64), hyp.ray_uv, hyp.X, hyp.rms_px,
        taken, int(min_rays), int(max_passes))

    def pick(ids):
        if len(ids) == 0:
            return Hypotheses.empty()
        ptr, gid, cam, uv = _segment_rays(ids, hyp.ray_ptr, n, rix, hyp.ray_gid, hyp.ray_cam,
                                          hyp.ray_uv)
        return Hypotheses._raw(hyp.frame[ids], X[ids], rms[ids], ptr, gid, cam, uv)

    claimed = np.flatnonzero(taken) + lo if all_gids is None else all_gids[taken]
    if return_ids:
        return pick(acc_ids), pick(dem_ids), claimed, np.asarray(acc_ids, dtype=np.int64)
    return pick(acc_ids), pick(dem_ids), claimed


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


def merge_close(hyp: Hypotheses, P, radius_m, side=None, max_residual_px=np.inf,
                refine_passes=1, max_rounds=4, neighbours=8, sigma_px=None,
                chi2_max=MERGE_CHI2_3DOF, max_conflicts=1):
    """Merge hypotheses of one frame closer than `radius_m` (3D + 3D), re-triangulating.

    Two hypotheses merge when each is the other's nearest neighbour within the radius (from the
    other side when `side` is given: the tree's two children) and their united rays agree with
    one point: at most `max_conflicts` cameras hold two different centroids of the union (a marker
    makes one centroid per camera; one conflict is a ray a fragment took from a neighbour, and the
    ray nearer the merged point stays), and re-triangulated from the union no ray's reprojection
    error may exceed `max_residual_px`, and, when `sigma_px` (the centroid error) is given, the
    fit may not
    get worse than one point explains: the increase of the sum of squared residuals from the two
    separate fits to the united one, in units of ``sigma_px**2``, is chi-square with 3 degrees of
    freedom for one marker and must stay below `chi2_max` (default: its 99.999 % quantile). Two
    distinct markers a few centimetres apart fail that test even where every ray stays within
    `max_residual_px`. Merging repeats (up to `max_rounds`) so that a marker split in three comes
    together; across sides one round is made.

    Parameters
    ----------
    hyp : Hypotheses
    P : (C, 3, 4) projection matrices
    radius_m : float
    side : (H,) int or None
    max_residual_px : float, consistency limit of a merge, pixels

    Returns
    -------
    merged : Hypotheses, unmerged hypotheses first (in their order), then the merged ones
    n_merged : int, number of hypotheses that were merged away
    """
    H0 = len(hyp)
    side = None if side is None else np.asarray(side)
    rounds = 1 if side is not None else max_rounds
    if H0 > 1 and np.isfinite(radius_m) and radius_m > 0 and np.isfinite(hyp.X).all():
        # the same rounds in one compiled call (positions finite: the neighbour sweep)
        out = _merge_rounds(
            _own(hyp.frame, np.int64), _own(hyp.X, np.float64), _own(hyp.rms_px, np.float64),
            _own(hyp.ray_ptr, np.int64), _own(hyp.ray_gid, np.int64),
            _own(hyp.ray_cam, np.int32), _own(hyp.ray_uv, np.float64),
            _own(np.zeros(H0) if side is None else side, np.int64), side is not None,
            camera_table_of(_own(P, np.float64)), rcond_for_angle(MIN_ANGLE_DEG), float(radius_m),
            float(max_residual_px), int(refine_passes), int(rounds), int(neighbours + 1),
            sigma_px is not None, float(chi2_max * sigma_px ** 2) if sigma_px is not None else 0.0,
            int(max_conflicts))
        merged = Hypotheses._raw(*out)
        return merged, H0 - len(merged)
    return _merge_close_rounds(hyp, P, radius_m, side, max_residual_px, refine_passes, rounds,
                               neighbours, sigma_px, chi2_max, max_conflicts)


def _merge_close_rounds(hyp, P, radius_m, side, max_residual_px, refine_passes, rounds,
                        neighbours, sigma_px, chi2_max, max_conflicts):
    """`merge_close` as a chain of numpy and compiled calls (any positions: non-finite ones go
    through a KD-tree); `_merge_rounds` is the same for finite positions in one call."""
    H0 = len(hyp)
    for _ in range(rounds):
        H = len(hyp)
        if H <= 1:
            break
        nn = _nearest_neighbours(hyp, radius_m, min(H, neighbours + 1), side)
        i = np.flatnonzero(nn >= 0)
        mutual = i[(nn[nn[i]] == i) & (i < nn[i])]
        if len(mutual) == 0:
            break
        a, b = mutual, nn[mutual]
        pair = hyp.take(np.stack([a, b], axis=1).ravel())
        # regroup the two members' rays into one hypothesis per pair
        owner = pair.ray_owner // 2
        order = np.argsort(owner, kind="stable")
        ptr = np.zeros(len(a) + 1, np.int64)
        np.cumsum(np.bincount(owner, minlength=len(a)), out=ptr[1:])
        union = Hypotheses._raw(hyp.frame[a], 0.5 * (hyp.X[a] + hyp.X[b]), np.zeros(len(a)), ptr,
                           pair.ray_gid[order], pair.ray_cam[order], pair.ray_uv[order])
        union = _unique_rays(union)
        n_union = union.n_rays
        union = _one_ray_per_camera(union, P, refine_passes)
        X, res = triangulate(P, union.ray_ptr, union.ray_cam, union.ray_uv, refine=refine_passes)
        _, worst = _worst_ray(res, union.ray_ptr)
        # one marker leaves one centroid per camera: two points with different centroids in
        # several cameras are two markers (the tree's children never share cameras)
        ok = np.all(np.isfinite(X), axis=1) & (worst <= max_residual_px) & \
            (n_union - union.n_rays <= max_conflicts)
        if sigma_px is not None:
            sse_parts = hyp.rms_px[a] ** 2 * hyp.n_rays[a] + hyp.rms_px[b] ** 2 * hyp.n_rays[b]
            rms_union = rms_residual(res, union.ray_ptr)
            d_sse = rms_union ** 2 * union.n_rays - sse_parts
            ok &= d_sse <= chi2_max * sigma_px ** 2
        if not ok.any():
            break
        merged = Hypotheses._raw(union.frame, X, rms_residual(res, union.ray_ptr), union.ray_ptr,
                            union.ray_gid, union.ray_cam, union.ray_uv).take(ok)
        gone = np.zeros(H, dtype=bool)
        gone[a[ok]] = gone[b[ok]] = True
        if side is not None:
            side = np.concatenate([side[~gone], np.full(int(ok.sum()), -1)])
        hyp = concat_hypotheses([hyp.take(~gone), merged])
    return hyp, H0 - len(hyp)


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


@njit(cache=True, nogil=True)
def _merge_rounds(frame, X, rms, ptr, gid, cam, uv, side, use_side, table, rcond, radius,
                  max_residual, refine, rounds, k_max, use_chi2, chi2_limit,
                  max_conflicts):  # pragma: no cover
    """Compiled body of `merge_close` for finite positions: the same rounds (mutual nearest
    neighbours, the union of their rays without repeated centroids and with one ray per camera,
    re-triangulated, the consistency tests), each round's unmerged hypotheses first, then the
    merged ones. Returns the set (frame, X, rms, ptr, gid, cam, uv)."""
    for _ in range(rounds):
        H = len(frame)
        if H <= 1:
            break
        # _nearest_neighbours: frame slots, frame-offset points, sorted by slot then x
        frames = np.unique(frame)
        slot = np.searchsorted(frames, frame)
        Y = X.copy()
        for h in range(H):
            Y[h, 2] += slot[h] * FRAME_SEPARATION_M
        order = _slot_x_sort(slot, Y[:, 0].copy())
        nn = _sweep_nearest(Y, order, slot, side, use_side, radius, min(H, k_max))
        A = 0
        for i in range(H):
            j = nn[i]
            if j >= 0 and nn[j] == i and i < j:
                A += 1
        if A == 0:
            break
        a = np.empty(A, np.int64)
        b = np.empty(A, np.int64)
        t = 0
        for i in range(H):
            j = nn[i]
            if j >= 0 and nn[j] == i and i < j:
                a[t], b[t] = i, j
                t += 1
        # the union of each pair's rays (a's, then b's), repeated centroids dropped
        u_ptr = np.zeros(A + 1, np.int64)
        for t in range(A):
            u_ptr[t + 1] = u_ptr[t] + (ptr[a[t] + 1] - ptr[a[t]]) + (ptr[b[t] + 1] - ptr[b[t]])
        R = u_ptr[A]
        u_gid = np.empty(R, np.int64)
        u_cam = np.empty(R, np.int32)
        u_uv = np.empty((R, 2))
        for t in range(A):
            m = u_ptr[t]
            for h in (a[t], b[t]):
                for r in range(ptr[h], ptr[h + 1]):
                    u_gid[m], u_cam[m] = gid[r], cam[r]
                    u_uv[m, 0], u_uv[m, 1] = uv[r, 0], uv[r, 1]
                    m += 1
        rep = _repeated_rays(u_ptr, u_gid)
        u_ptr, u_gid, u_cam, u_uv = _keep_rays(u_ptr, ~rep, u_gid, u_cam, u_uv)
        n_union = u_ptr[1:] - u_ptr[:-1]
        # one ray per camera: where two share one, the one nearer the point stays
        if _shares_camera(u_ptr, u_cam):
            _, res0 = triangulate_csr(table, u_ptr, u_cam.astype(np.int64), u_uv, refine, rcond)
            drop = _farther_rays(u_ptr, u_cam, res0)
            if drop.any():
                u_ptr, u_gid, u_cam, u_uv = _keep_rays(u_ptr, ~drop, u_gid, u_cam, u_uv)
        n_after = u_ptr[1:] - u_ptr[:-1]
        Xu, res = triangulate_csr(table, u_ptr, u_cam.astype(np.int64), u_uv, refine, rcond)
        _, worst = _worst_ray(res, u_ptr)
        rms_u = rms_csr(res, u_ptr)
        n_rays = ptr[1:] - ptr[:-1]
        ok = np.empty(A, np.bool_)
        for t in range(A):
            ok[t] = (np.isfinite(Xu[t, 0]) and np.isfinite(Xu[t, 1]) and np.isfinite(Xu[t, 2])
                     and worst[t] <= max_residual and n_union[t] - n_after[t] <= max_conflicts)
            if use_chi2:
                ra, rb = rms[a[t]], rms[b[t]]
                sse_parts = ra * ra * n_rays[a[t]] + rb * rb * n_rays[b[t]]
                d_sse = rms_u[t] * rms_u[t] * n_after[t] - sse_parts
                ok[t] = ok[t] and d_sse <= chi2_limit
        if not ok.any():
            break
        gone = np.zeros(H, np.bool_)
        for t in range(A):
            if ok[t]:
                gone[a[t]] = True
                gone[b[t]] = True
        stay = np.flatnonzero(~gone)
        good = np.flatnonzero(ok)
        s_set = _take_csr(stay, frame, X, rms, ptr, gid, cam, uv)
        u_frame = np.empty(A, np.int64)
        for t in range(A):
            u_frame[t] = frame[a[t]]
        m_set = _take_csr(good, u_frame, Xu, rms_u, u_ptr, u_gid, u_cam, u_uv)
        frame, X, rms, ptr, gid, cam, uv = _concat_csr(s_set, m_set)
        if use_side:
            side2 = np.full(len(stay) + len(good), -1, np.int64)
            for i in range(len(stay)):
                side2[i] = side[stay[i]]
            side = side2
    return frame, X, rms, ptr, gid, cam, uv


@njit(cache=True, nogil=True)
def _slot_x_sort(slot, x):  # pragma: no cover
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
                p, q = order[i], order[j]
                if slot[q] < slot[p] or (slot[q] == slot[p] and x[q] < x[p]):
                    tmp[k] = q
                    j += 1
                else:
                    tmp[k] = p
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
def _take_csr(idx, frame, X, rms, ptr, gid, cam, uv):  # pragma: no cover
    """Hypotheses `idx` of a CSR set (`Hypotheses.take`)."""
    H = len(idx)
    o_ptr = np.zeros(H + 1, np.int64)
    for i in range(H):
        o_ptr[i + 1] = o_ptr[i] + ptr[idx[i] + 1] - ptr[idx[i]]
    R = o_ptr[H]
    o_gid = np.empty(R, np.int64)
    o_cam = np.empty(R, np.int32)
    o_uv = np.empty((R, 2))
    o_frame = np.empty(H, np.int64)
    o_X = np.empty((H, 3))
    o_rms = np.empty(H)
    for i in range(H):
        h = idx[i]
        o_frame[i] = frame[h]
        o_X[i, 0], o_X[i, 1], o_X[i, 2] = X[h, 0], X[h, 1], X[h, 2]
        o_rms[i] = rms[h]
        k = o_ptr[i]
        for r in range(ptr[h], ptr[h + 1]):
            o_gid[k], o_cam[k] = gid[r], cam[r]
            o_uv[k, 0], o_uv[k, 1] = uv[r, 0], uv[r, 1]
            k += 1
    return o_frame, o_X, o_rms, o_ptr, o_gid, o_cam, o_uv


@njit(cache=True, nogil=True)
def _concat_csr(a, b):  # pragma: no cover
    """`concat_hypotheses` of two CSR sets (frame, X, rms, ptr, gid, cam, uv)."""
    Ha = len(a[0])
    o_ptr = np.empty(Ha + len(b[0]) + 1, np.int64)
    o_ptr[:Ha + 1] = a[3]
    o_ptr[Ha + 1:] = b[3][1:] + a[3][Ha]
    return (np.concatenate((a[0], b[0])), np.concatenate((a[1], b[1])),
            np.concatenate((a[2], b[2])), o_ptr, np.concatenate((a[4], b[4])),
            np.concatenate((a[5], b[5])), np.concatenate((a[6], b[6])))
