"""Edits of the hypotheses' rays, a CSR table (``ray_ptr`` and per ray gid, camera, pixel):
rays added, kept or dropped, hypotheses taken or concatenated inside compiled code."""

from __future__ import annotations

import numpy as np
from numba import njit

from ..frame import Centroids, Hypotheses
from .slots import owned

__all__ = ["add_rays", "drop_rays", "add_rays_csr", "concat_csr", "concat_ranges", "segment_rays",
           "take_csr"]


@njit(cache=True, nogil=True)
def add_rays_csr(ray_ptr, ray_gid, ray_cam, ray_uv, owner, rows, gid, cam,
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


def concat_ranges(start, count) -> np.ndarray:
    """The index ranges ``start[i] .. start[i] + count[i] - 1`` of every i, concatenated in
    order: (sum(count),) int64 (the rows of CSR segments, or of sorted runs, taken together)."""
    start = np.asarray(start, dtype=np.int64)
    count = np.asarray(count, dtype=np.int64)
    first = np.cumsum(count) - count  # where each range starts in the output
    return np.repeat(start - first, count) + np.arange(int(count.sum()))


def add_rays(hyp: Hypotheses, owner, cent: Centroids, rows) -> Hypotheses:
    """Hypotheses with extra rays: centroid ``rows[i]`` of `cent` joins hypothesis ``owner[i]``
    (after the hypothesis' own rays, in the order given)."""
    owner = np.asarray(owner, dtype=np.int64)
    rows = np.asarray(rows, dtype=np.int64)
    if len(owner) == 0:
        return hyp
    ptr, gid, cam, uv = add_rays_csr(owned(hyp.ray_ptr, np.int64), owned(hyp.ray_gid, np.int64),
                                     owned(hyp.ray_cam, np.int32), owned(hyp.ray_uv, np.float64),
                                     owner, rows, owned(cent.gid, np.int64),
                                     owned(cent.cam, np.int32), owned(cent.uv, np.float64))
    return Hypotheses.unchecked(hyp.frame, hyp.X, hyp.rms_px, ptr, gid, cam, uv)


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
    return Hypotheses.unchecked(hyp.frame, hyp.X, hyp.rms_px, ptr, gid, cam, uv)


@njit(cache=True, nogil=True)
def segment_rays(ids, ray_ptr, n, rix, ray_gid, ray_cam, ray_uv):  # pragma: no cover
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


@njit(cache=True, nogil=True)
def take_csr(idx, frame, X, rms, ptr, gid, cam, uv):  # pragma: no cover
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
def concat_csr(a, b):  # pragma: no cover
    """`concat_hypotheses` of two CSR sets (frame, X, rms, ptr, gid, cam, uv)."""
    Ha = len(a[0])
    o_ptr = np.empty(Ha + len(b[0]) + 1, np.int64)
    o_ptr[:Ha + 1] = a[3]
    o_ptr[Ha + 1:] = b[3][1:] + a[3][Ha]
    return (np.concatenate((a[0], b[0])), np.concatenate((a[1], b[1])),
            np.concatenate((a[2], b[2])), o_ptr, np.concatenate((a[4], b[4])),
            np.concatenate((a[5], b[5])), np.concatenate((a[6], b[6])))
