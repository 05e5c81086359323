"""What the cameras report: visibility of markers, pixel noise, dropouts and spurious centroids.

A marker yields a centroid in a camera when all of these hold:

1. it is in front of the camera (positive depth);
2. its Euclidean distance to the camera centre lies within the camera's ``d_min .. d_max``;
3. it is not hidden by the body it sits on: the direction from the marker to the camera makes at
   most the subject's occlusion angle with the marker's outward normal (``min_cos`` per marker);
4. it lies where the lens model is valid (the radial distortion is still increasing there, so
   distortion cannot fold far-off points back into the image);
5. its reported position - the distorted projection plus Gaussian noise of ``noise_px`` on each
   pixel axis, added to *distorted* pixels as a camera reports them - falls inside the image
   ``0 <= u < width, 0 <= v < height``; a centroid that noise pushes out of the image is lost;
6. it survives the dropout draw (probability ``dropout``).

Each camera also reports Poisson(``spurious_per_camera``) spurious centroids (reflections), uniform
over its image. Within each camera the centroids are shuffled (``shuffle``); cameras come in rig
order. All randomness goes through the `rng` argument.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from ..config import StrictModel
from ..geometry.camera import distort_normalized, normalized_to_pixels

__all__ = ["DetectionConfig", "Detections", "visible_detections", "detect"]

log = logging.getLogger(__name__)


class DetectionConfig(StrictModel):
    """``[detection]``: what degrades the cameras' reports."""

    noise_px: float = Field(0.25, ge=0, le=100,
                            description="Standard deviation of Gaussian noise on each distorted "
                                        "pixel coordinate, pixels (thesis: 1/8, 1/4, 1/2, 1, 2).")
    dropout: float = Field(0.0, ge=0, lt=1,
                           description="Probability that a visible marker's centroid is lost.")
    spurious_per_camera: float = Field(0.0, ge=0, le=10000,
                                       description="Mean number of spurious centroids "
                                                   "(reflections) per camera and frame, Poisson, "
                                                   "uniform over the image.")
    shuffle: bool = Field(True, description="Shuffle the centroids within each camera.")


@dataclass(frozen=True, eq=False)
class Detections:
    """The centroids of one frame.

    Attributes
    ----------
    cam : (K,) int32 ndarray, camera index (rig order), non-decreasing
    uv : (K, 2) ndarray, distorted pixels as reported
    marker : (K,) int ndarray, index of the marker in the frame's marker array, -1 for spurious
    n_views : (M,) int ndarray, centroids of each marker
    n_dropped : int, visible detections lost to dropout or to noise leaving the image
    n_spurious : int
    """

    cam: np.ndarray
    uv: np.ndarray
    marker: np.ndarray
    n_views: np.ndarray
    n_dropped: int
    n_spurious: int


def _check_points(X, normals, min_cos):
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must be (M, 3), got {X.shape}")
    M = len(X)
    normals = np.zeros((M, 3)) if normals is None else np.asarray(normals, dtype=float)
    if normals.shape != (M, 3):
        raise ValueError(f"normals must be ({M}, 3), got {normals.shape}")
    min_cos = np.full(M, -2.0) if min_cos is None else np.asarray(min_cos, dtype=float)
    if min_cos.shape != (M,):
        raise ValueError(f"min_cos must be ({M},), got {min_cos.shape}")
    return X, normals, min_cos


def visible_detections(rig, X, normals=None, min_cos=None):
    """Noise-free centroids of every (camera, marker) pair that passes rules 1-5.

    Vectorized over all pairs: distances are computed for every camera and marker, the rest only
    for the pairs within range.

    Parameters
    ----------
    rig : Rig
    X : (M, 3) ndarray, metres; rows with NaN are never visible
    normals : (M, 3) ndarray or None, unit outward normals (ignored where `min_cos` < -1)
    min_cos : (M,) ndarray or None, visible only where cos(normal, to-camera) >= min_cos;
        None disables the occlusion test for all markers

    Returns
    -------
    cam : (P,) int32 ndarray, camera index, sorted
    marker : (P,) int ndarray, marker index, sorted within each camera
    uv : (P, 2) ndarray, distorted pixels without noise (inside the image)
    """
    X, normals, min_cos = _check_points(X, normals, min_cos)
    centers = rig.centers
    d2 = (np.einsum("ci,ci->c", centers, centers)[:, None] + np.einsum("mi,mi->m", X, X)[None]
          - 2.0 * centers @ X.T)
    slack = 1e-6  # metres; the exact test below decides
    lo = np.maximum(rig.d_min - slack, 0.0) ** 2
    with np.errstate(invalid="ignore"):
        in_range = (d2 >= lo[:, None]) & (d2 <= ((rig.d_max + slack) ** 2)[:, None])
    cam, marker = np.nonzero(in_range)
    Xm = X[marker]
    Xc = np.einsum("pij,pj->pi", rig.R[cam], Xm) + rig.t[cam]
    to_cam = centers[cam] - Xm
    dist = np.linalg.norm(to_cam, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        # recheck the range exactly (the expanded form above loses digits far from the origin)
        ok = (Xc[:, 2] > 0) & (dist >= rig.d_min[cam]) & (dist <= rig.d_max[cam])
        facing = np.einsum("pi,pi->p", normals[marker], to_cam) >= min_cos[marker] * dist
        ok &= facing | (min_cos[marker] < -1.0)
    cam, marker, Xc = cam[ok], marker[ok], Xc[ok]
    xn = Xc[:, :2] / Xc[:, 2:3]
    dist_coef = rig.dist[cam]
    r2 = np.einsum("pi,pi->p", xn, xn)
    k1, k2, k3 = dist_coef[:, 0], dist_coef[:, 1], dist_coef[:, 4]
    monotone = 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + r2 * 7.0 * k3)) > 0.0
    uv = normalized_to_pixels(distort_normalized(xn, dist_coef), rig.K[cam])
    inside = monotone & _inside(uv, rig.size[cam])
    return cam[inside].astype(np.int32), marker[inside], uv[inside]


def _inside(uv, size):
    return ((uv[:, 0] >= 0) & (uv[:, 0] < size[:, 0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[:, 1]))


def detect(rig, X, normals, min_cos, params: DetectionConfig, rng) -> Detections:
    """Everything the cameras report for one frame (rules 1-6 plus spurious centroids).

    Parameters
    ----------
    rig : Rig
    X : (M, 3) ndarray, metres
    normals : (M, 3) ndarray or None
    min_cos : (M,) ndarray or None (see `visible_detections`)
    params : DetectionConfig
    rng : np.random.Generator

    Returns
    -------
    Detections
    """
    cam, marker, uv = visible_detections(rig, X, normals, min_cos)
    M = len(X)
    n_vis = len(cam)
    if params.noise_px > 0:
        uv = uv + rng.normal(0.0, params.noise_px, size=uv.shape)
    keep = _inside(uv, rig.size[cam])
    if params.dropout > 0:
        keep &= rng.random(n_vis) >= params.dropout
    cam, marker, uv = cam[keep], marker[keep], uv[keep]
    n_dropped = n_vis - len(cam)
    n_views = np.bincount(marker, minlength=M).astype(np.int64)
    n_spurious = 0
    if params.spurious_per_camera > 0:
        counts = rng.poisson(params.spurious_per_camera, size=len(rig))
        n_spurious = int(counts.sum())
        s_cam = np.repeat(np.arange(len(rig), dtype=np.int32), counts)
        s_uv = rng.random((n_spurious, 2)) * rig.size[s_cam]
        cam = np.concatenate([cam, s_cam])
        uv = np.concatenate([uv, s_uv])
        marker = np.concatenate([marker, np.full(n_spurious, -1, dtype=marker.dtype)])
    if params.shuffle:
        order = np.lexsort((rng.random(len(cam)), cam))
    else:
        order = np.argsort(cam, kind="stable")
    return Detections(cam[order].astype(np.int32), uv[order], marker[order].astype(np.int64),
                      n_views, int(n_dropped), n_spurious)
