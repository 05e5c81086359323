"""Frame slots: the frames of a batch numbered 0..B-1, kept apart in every index.

A table may hold the centroids or hypotheses of several frames; a *virtual camera*
``frame_slot * C + cam`` keeps them apart in 2D indices, and points offset by
``frame_slot * FRAME_SEPARATION_M`` in z keep them apart in 3D ones.
"""

from __future__ import annotations

import numpy as np

from .. import intsets

__all__ = ["FRAME_SEPARATION_M", "frame_slots", "owned"]

FRAME_SEPARATION_M = 1.0e6
"""Offset between frames of a batch in 3D KD-trees (far beyond any capture volume)."""


def owned(a, dtype):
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


def _frame_offset_points(X, frame):
    """(H, 3) float: points `X` (H, 3) metres, each frame of the batch `frame` (H,) offset by
    its slot times `FRAME_SEPARATION_M` in z, so that one 3D index keeps the frames apart."""
    _, (slot,) = frame_slots(frame)
    Y = np.array(X, dtype=float)
    Y[:, 2] += slot * FRAME_SEPARATION_M
    return Y

