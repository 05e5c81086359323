"""The two structures every reconstruction mode shares: a centroid table and hypotheses.

Per frame everything is arrays (struct of arrays, never a Python object per point):

- `Centroids`: the 2D centroids a camera set reports for a frame, already undistorted to ideal
  pixels, each with a *global id* (`gid`): its row in the frame's full centroid table. A batch of
  several frames is the same table with a `frame` column (frame number per row); gids are unique
  within a batch.
- `Hypotheses`: 3D points, each with its rays as CSR (``ray_ptr``) over ray arrays. A ray carries its
  camera, its ideal-pixel coordinates and the gid of its centroid, so that a hypothesis can be
  re-triangulated anywhere (a tree node no longer holds the centroids its children deleted).

Claiming a centroid (the thesis's "marking") is dropping its gid from the alive table; merging two
hypotheses is concatenating their ray lists.

What enters and leaves every mode: `centroids_from_frame` makes a frame's table from the
centroids as the cameras report them (undistorted once), and a reconstructor returns a
`FrameResult` per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..geometry.camera import Rig

__all__ = ["Centroids", "FrameResult", "Hypotheses", "by_frame", "centroids_from_frame",
           "concat_hypotheses", "concat_centroids", "stack_frames", "unstack_frames"]

_I4, _I8, _F8 = np.dtype(np.int32), np.dtype(np.int64), np.dtype(np.float64)


def _check(name, arr, shape, dtype):
    arr = np.asarray(arr, dtype=dtype)
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        raise ValueError(f"{name} must be {shape}, got {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Centroids:
    """A centroid table (one frame, one node's share of it, or a batch of frames).

    Attributes
    ----------
    frame : (K,) int64, capture frame number of each centroid
    cam : (K,) int32, camera index into the rig
    uv : (K, 2) float64, ideal (undistorted) pixels
    gid : (K,) int64, global id, unique within the batch
    """

    frame: np.ndarray
    cam: np.ndarray
    uv: np.ndarray
    gid: np.ndarray

    def __post_init__(self):
        K = len(np.asarray(self.cam))
        object.__setattr__(self, "frame", _check("frame", self.frame, (K,), np.int64))
        object.__setattr__(self, "cam", _check("cam", self.cam, (K,), np.int32))
        object.__setattr__(self, "uv", _check("uv", self.uv, (K, 2), np.float64))
        object.__setattr__(self, "gid", _check("gid", self.gid, (K,), np.int64))

    def __len__(self):
        return len(self.cam)

    @classmethod
    def empty(cls):
        return cls.unchecked(np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 2)),
                             np.zeros(0, np.int64))

    @classmethod
    def unchecked(cls, frame, cam, uv, gid) -> "Centroids":
        """Build without the shape checks, from arrays consistent by construction (a decoder
        that checked them, a kernel that made them)."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "frame", np.asarray(frame, dtype=np.int64))
        object.__setattr__(obj, "cam", np.asarray(cam, dtype=np.int32))
        object.__setattr__(obj, "uv", np.asarray(uv, dtype=np.float64))
        object.__setattr__(obj, "gid", np.asarray(gid, dtype=np.int64))
        return obj

    def take(self, index) -> "Centroids":
        """Rows `index` (bool mask or integer indices)."""
        return Centroids.unchecked(self.frame[index], self.cam[index], self.uv[index],
                                   self.gid[index])


@dataclass(frozen=True, eq=False)
class Hypotheses:
    """3D point hypotheses with their rays (CSR).

    Attributes
    ----------
    frame : (H,) int64, capture frame number
    X : (H, 3) float64, metres
    rms_px : (H,) float64, RMS reprojection residual of the rays, ideal pixels
    ray_ptr : (H+1,) int64, rays of hypothesis h are ``ray_ptr[h]:ray_ptr[h+1]``
    ray_gid : (R,) int64, centroid global id of each ray
    ray_cam : (R,) int32, camera of each ray
    ray_uv : (R, 2) float64, ideal pixels of each ray
    """

    frame: np.ndarray
    X: np.ndarray
    rms_px: np.ndarray
    ray_ptr: np.ndarray
    ray_gid: np.ndarray
    ray_cam: np.ndarray
    ray_uv: np.ndarray

    def __post_init__(self):
        H = len(np.asarray(self.X))
        ptr = _check("ray_ptr", self.ray_ptr, (H + 1,), np.int64)
        R = int(ptr[-1]) if H else 0
        if H and (ptr[0] != 0 or np.any(np.diff(ptr) < 0)):
            raise ValueError("ray_ptr must start at 0 and be non-decreasing")
        object.__setattr__(self, "ray_ptr", ptr)
        object.__setattr__(self, "frame", _check("frame", self.frame, (H,), np.int64))
        object.__setattr__(self, "X", _check("X", self.X, (H, 3), np.float64))
        object.__setattr__(self, "rms_px", _check("rms_px", self.rms_px, (H,), np.float64))
        object.__setattr__(self, "ray_gid", _check("ray_gid", self.ray_gid, (R,), np.int64))
        object.__setattr__(self, "ray_cam", _check("ray_cam", self.ray_cam, (R,), np.int32))
        object.__setattr__(self, "ray_uv", _check("ray_uv", self.ray_uv, (R, 2), np.float64))

    def __len__(self):
        return len(self.X)

    @classmethod
    def unchecked(cls, frame, X, rms_px, ray_ptr, ray_gid, ray_cam, ray_uv) -> "Hypotheses":
        """Build without the shape checks, for arrays consistent by construction (a kernel's, a
        checked message's); dtypes are still enforced. The checks cost about ten times the work
        of a small set."""
        obj = object.__new__(cls)
        for name, value, dtype in (("frame", frame, _I8), ("X", X, _F8), ("rms_px", rms_px, _F8),
                                   ("ray_ptr", ray_ptr, _I8), ("ray_gid", ray_gid, _I8),
                                   ("ray_cam", ray_cam, _I4), ("ray_uv", ray_uv, _F8)):
            if not (type(value) is np.ndarray and value.dtype == dtype):
                value = np.asarray(value, dtype=dtype)
            object.__setattr__(obj, name, value)
        return obj

    @classmethod
    def empty(cls):
        return cls.unchecked(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0),
                             np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32),
                             np.zeros((0, 2)))

    @property
    def n_rays(self) -> np.ndarray:
        """(H,) int64 number of rays per hypothesis."""
        return self.ray_ptr[1:] - self.ray_ptr[:-1]

    @property
    def ray_owner(self) -> np.ndarray:
        """(R,) int64 hypothesis index of each ray."""
        return np.repeat(np.arange(len(self), dtype=np.int64), self.n_rays)

    def take(self, index) -> "Hypotheses":
        """Hypotheses `index` (bool mask or integer indices), rays carried along."""
        index = np.asarray(index)
        index = np.flatnonzero(index) if index.dtype == bool else \
            np.ascontiguousarray(index, dtype=np.int64)
        frame = self.frame[index]  # IndexError here, before the compiled part
        if len(index) and index.min() < 0:  # numpy's negative indices, for the compiled part
            index = np.where(index < 0, index + len(self), index)
        ptr, gid, cam, uv = _take_rays(self.ray_ptr, index, self.ray_gid, self.ray_cam,
                                       self.ray_uv)
        return Hypotheses.unchecked(frame, self.X[index], self.rms_px[index], ptr, gid, cam, uv)

    def cameras_of(self, h: int, names) -> tuple:
        """Camera names of hypothesis `h`'s rays (for output files)."""
        s, e = self.ray_ptr[h], self.ray_ptr[h + 1]
        return tuple(names[c] for c in self.ray_cam[s:e])


@njit(cache=True, nogil=True)
def _take_rays(ray_ptr, index, ray_gid, ray_cam, ray_uv):  # pragma: no cover
    """Compiled body of `Hypotheses.take`: the rays of CSR rows `index` (H',) of ``ray_ptr``,
    in that order; returns ptr (H'+1,), gid, cam, uv."""
    ptr = np.zeros(len(index) + 1, np.int64)
    for i in range(len(index)):
        ptr[i + 1] = ptr[i] + ray_ptr[index[i] + 1] - ray_ptr[index[i]]
    R = ptr[-1]
    gid = np.empty(R, np.int64)
    cam = np.empty(R, np.int32)
    uv = np.empty((R, 2))
    for i in range(len(index)):
        k = ptr[i]
        for r in range(ray_ptr[index[i]], ray_ptr[index[i] + 1]):
            gid[k], cam[k] = ray_gid[r], ray_cam[r]
            uv[k, 0], uv[k, 1] = ray_uv[r, 0], ray_uv[r, 1]
            k += 1
    return ptr, gid, cam, uv


def concat_hypotheses(parts) -> Hypotheses:
    """Concatenate hypothesis sets (ray pointers shifted)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return Hypotheses.empty()
    if len(parts) == 1:
        return parts[0]
    ptrs = [parts[0].ray_ptr]
    shift = parts[0].ray_ptr[-1]
    for p in parts[1:]:
        ptrs.append(p.ray_ptr[1:] + shift)
        shift += p.ray_ptr[-1]
    return Hypotheses.unchecked(np.concatenate([p.frame for p in parts]),
                                np.concatenate([p.X for p in parts]),
                                np.concatenate([p.rms_px for p in parts]),
                                np.concatenate(ptrs),
                                np.concatenate([p.ray_gid for p in parts]),
                                np.concatenate([p.ray_cam for p in parts]),
                                np.concatenate([p.ray_uv for p in parts]))


def by_frame(hyp: Hypotheses, *along):
    """`hyp` in frame order, each frame's hypotheses in their relative order (a stable sort: a
    no-op for one frame), and the per-hypothesis arrays `along` ((H, ...) each) permuted alike.

    A batch's hypotheses come interleaved across frames (one child's, then the other's; claims
    in score order), and the compiled searches then jump between the frames' centroid grids:
    on thesis-512 the back-projection search of the root's settling over a batch of 8 frames
    took 1.7x as long as over the same points in frame order. The kernels treat the frames of
    a batch apart and break ties by relative order, so each frame's result is the same in
    either order.

    Returns
    -------
    (hyp, *along), reordered (the inputs themselves when already in frame order)
    """
    if len(hyp) < 2 or not np.any(hyp.frame[1:] < hyp.frame[:-1]):
        return (hyp, *along)
    order = np.argsort(hyp.frame, kind="stable")
    return (hyp.take(order), *(np.asarray(a)[order] for a in along))


def concat_centroids(parts) -> Centroids:
    """Concatenate centroid tables."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return Centroids.empty()
    if len(parts) == 1:
        return parts[0]
    return Centroids.unchecked(np.concatenate([p.frame for p in parts]),
                               np.concatenate([p.cam for p in parts]),
                               np.concatenate([p.uv for p in parts]),
                               np.concatenate([p.gid for p in parts]))


def stack_frames(tables) -> tuple:
    """Several frames' centroid tables as one table (a batch), gids made unique across them.

    Each table's gids are shifted past those of the tables before it (by the running sum of
    ``max(gid) + 1`` of the non-empty ones), so that a batch keeps every centroid's identity
    and a consumer can shift them back.

    Parameters
    ----------
    tables : sequence of Centroids, one per frame, in batch order

    Returns
    -------
    cent : Centroids, the rows of every table in order
    offsets : list of int, per table the shift added to its gids
    """
    parts, offsets, offset = [], [], 0
    for cent in tables:
        offsets.append(offset)
        if len(cent):
            parts.append(Centroids(cent.frame, cent.cam, cent.uv, cent.gid + offset)
                         if offset else cent)
            offset += int(cent.gid.max()) + 1
    return concat_centroids(parts), offsets


def unstack_frames(cent: Centroids, hyp: Hypotheses, frames, offsets) -> list:
    """The inverse of `stack_frames`: a batch's centroids and hypotheses split per frame, each
    frame's gids shifted back by the offset `stack_frames` gave it.

    Parameters
    ----------
    cent : Centroids of the batch (rows of any of `frames`, in any order)
    hyp : Hypotheses of the batch
    frames : sequence of int, the batch's frames in batch order (increasing)
    offsets : sequence of int, per frame the gid shift `stack_frames` added

    Returns
    -------
    list of ``(Centroids, Hypotheses)``, one per frame of `frames`, rows in their batch order
    """
    if len(frames) == 1:
        parts = [(cent, hyp)]
    else:
        edges = np.array([frames[0]] + [f + 1 for f in frames])
        c_order = np.argsort(cent.frame, kind="stable")
        c_bounds = np.searchsorted(cent.frame[c_order], edges)
        h_order = np.argsort(hyp.frame, kind="stable")
        h_bounds = np.searchsorted(hyp.frame[h_order], edges)
        parts = [(cent.take(c_order[c_bounds[i]:c_bounds[i + 1]]),
                  hyp.take(h_order[h_bounds[i]:h_bounds[i + 1]])) for i in range(len(frames))]
    out = []
    for (c, h), offset in zip(parts, offsets):
        if offset:
            c = Centroids(c.frame, c.cam, c.uv, c.gid - offset)
            h = Hypotheses(h.frame, h.X, h.rms_px, h.ray_ptr, h.ray_gid - offset, h.ray_cam,
                           h.ray_uv)
        out.append((c, h))
    return out


def centroids_from_frame(frame: int, cam, uv_distorted, rig: Rig, gid_offset: int = 0) -> Centroids:
    """The centroid table of one frame as it enters the reconstructor (undistorted once).

    A centroid that cannot be undistorted (non-finite, or where the lens model folds over) is
    left out; the others keep their row as global id, so ``len(result) < len(cam)`` tells how many
    were dropped.

    Parameters
    ----------
    frame : int, capture frame number
    cam : (K,) int, camera index of each centroid
    uv_distorted : (K, 2) float, pixels as the cameras report them
    rig : Rig
    gid_offset : int, first global id (ids are ``gid_offset + row``)
    """
    cam = np.asarray(cam, dtype=np.int32)
    K = len(cam)
    uv = rig.undistort(cam, np.asarray(uv_distorted, dtype=float)) if K else np.zeros((0, 2))
    gid = np.arange(gid_offset, gid_offset + K, dtype=np.int64)
    ok = np.all(np.isfinite(uv), axis=1)
    if not ok.all():
        cam, uv, gid = cam[ok], uv[ok], gid[ok]
    return Centroids(np.full(len(cam), frame, np.int64), cam, uv, gid)


@dataclass
class FrameResult:
    """What the reconstructor made of one frame."""

    frame: int
    points: Hypotheses
    n_centroids: int
    stats: dict = field(default_factory=dict)
