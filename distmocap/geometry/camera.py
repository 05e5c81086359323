"""Pinhole cameras with OpenCV-order lens distortion, as arrays over a whole rig.

Conventions (used everywhere in distmocap):

- World frame in metres, z up. A camera maps world to camera coordinates with
  ``X_cam = R @ X_world + t``; the camera looks along its +z axis, image u to the right, v down.
- *Distorted pixels* are what a camera reports. *Normalized* coordinates are ``(x, y) = X_cam[:2] /
  X_cam[2]`` before distortion. *Ideal pixels* are normalized coordinates mapped through ``K``
  without distortion: ``K @ [x, y, 1]``. Inside the reconstructor every centroid lives in ideal
  pixels, so that epipolar and reprojection errors are in pixels and ``P = K [R | t]`` is linear.
- Distortion coefficients are OpenCV's ``(k1, k2, p1, p2, k3)``.

Shape letters: C cameras, N points, K centroids.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "Rig",
    "rotation_matrices",
    "rotation_vectors",
    "look_at",
    "distort_normalized",
    "undistort_normalized",
    "pixels_to_normalized",
    "normalized_to_pixels",
    "undistort_pixels",
    "project",
    "project_ideal",
    "rays",
]


def rotation_matrices(rvec):
    """Rodrigues vectors to rotation matrices.

    Parameters
    ----------
    rvec : (..., 3) ndarray, radians (axis * angle)

    Returns
    -------
    R : (..., 3, 3) ndarray
    """
    rvec = np.asarray(rvec, dtype=float)
    if rvec.shape[-1:] != (3,):
        raise ValueError(f"rvec must be (..., 3), got {rvec.shape}")
    flat = rvec.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(rvec.shape[:-1] + (3, 3))


def rotation_vectors(R):
    """Rotation matrices to Rodrigues vectors (inverse of `rotation_matrices`).

    Parameters
    ----------
    R : (..., 3, 3) ndarray, orthonormal with det +1

    Returns
    -------
    rvec : (..., 3) ndarray, radians
    """
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {R.shape}")
    flat = R.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(R.shape[:-2] + (3,))


def look_at(position, target, up=(0.0, 0.0, 1.0)):
    """World-to-camera rotation and translation of cameras at `position` looking at `target`.

    The image v axis points as much "down" (against `up`) as the viewing direction allows; a camera
    looking straight along `up` uses the world y axis to fix its roll.

    Parameters
    ----------
    position, target : (N, 3) ndarray, metres
    up : (3,) ndarray

    Returns
    -------
    R : (N, 3, 3) ndarray
    t : (N, 3) ndarray, metres
    """
    position = np.atleast_2d(np.asarray(position, dtype=float))
    target = np.atleast_2d(np.asarray(target, dtype=float))
    up = np.asarray(up, dtype=float)
    forward = target - position
    norm = np.linalg.norm(forward, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("look_at: target coincides with camera position")
    forward = forward / norm
    right = np.cross(forward, up)
    rn = np.linalg.norm(right, axis=1, keepdims=True)
    parallel = rn[:, 0] < 1e-9
    if np.any(parallel):
        right[parallel] = np.cross(forward[parallel], np.array([0.0, 1.0, 0.0]))
        rn = np.linalg.norm(right, axis=1, keepdims=True)
    right = right / rn
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=1)
    t = -np.einsum("nij,nj->ni", R, position)
    return R, t


def distort_normalized(xn, dist):
    """Apply OpenCV distortion to normalized image coordinates.

    Parameters
    ----------
    xn : (..., 2) ndarray, normalized (undistorted) coordinates
    dist : (..., 5) ndarray, (k1, k2, p1, p2, k3), broadcast against `xn`

    Returns
    -------
    xd : (..., 2) ndarray, distorted normalized coordinates
    """
    xn = np.asarray(xn, dtype=float)
    dist = np.asarray(dist, dtype=float)
    x, y = xn[..., 0], xn[..., 1]
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalized(xd, dist, iterations=30, tol=1e-15):
    """Invert `distort_normalized` by Newton's method.

    Starts from the distorted point and iterates until the largest update is below `tol`
    (normalized units; 1e-15 is ~1e-12 px for f = 1000 px). Converges wherever the distortion is
    locally invertible, which holds over the image of any sane lens. A point without a valid
    inverse (the distortion polynomial folds over before reaching it, as a barrel ``k1`` with no
    compensating ``k2`` does near the image corners) gives NaN rather than a wrong point: Newton
    did not converge (residual above 1e-9) or it converged onto a folded branch (Jacobian not
    orientation-preserving: ``det <= 0`` or ``trace <= 0``).

    Parameters
    ----------
    xd : (..., 2) ndarray, distorted normalized coordinates
    dist : (..., 5) ndarray, (k1, k2, p1, p2, k3), broadcast against `xd`

    Returns
    -------
    xn : (..., 2) ndarray, undistorted normalized coordinates
    """
    xd = np.asarray(xd, dtype=float)
    dist = np.broadcast_to(np.asarray(dist, dtype=float), xd.shape[:-1] + (5,))
    if not np.any(dist):
        return xd.copy()
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    x = xd[..., 0].copy()
    y = xd[..., 1].copy()

    def residual_and_jacobian(x, y):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd[..., 0]
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - xd[..., 1]
        j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        return fx, fy, j11, j12, j12, j22

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(iterations):
            fx, fy, j11, j12, j21, j22 = residual_and_jacobian(x, y)
            det = j11 * j22 - j12 * j21
            dx = (j22 * fx - j12 * fy) / det
            dy = (j11 * fy - j21 * fx) / det
            x -= dx
            y -= dy
            if (np.nanmax(np.abs(dx), initial=0.0) < tol
                    and np.nanmax(np.abs(dy), initial=0.0) < tol):
                break
        fx, fy, j11, j12, j21, j22 = residual_and_jacobian(x, y)
        ok = ((np.abs(fx) <= 1e-9) & (np.abs(fy) <= 1e-9)
              & (j11 * j22 - j12 * j21 > 0) & (j11 + j22 > 0))
    x = np.where(ok, x, np.nan)
    y = np.where(ok, y, np.nan)
    return np.stack([x, y], axis=-1)


def pixels_to_normalized(uv, K):
    """Pixels to normalized coordinates through the inverse of ``K`` (no distortion involved).

    Parameters
    ----------
    uv : (..., 2) ndarray, pixels
    K : (..., 3, 3) ndarray, upper-triangular intrinsics, broadcast against `uv`

    Returns
    -------
    xn : (..., 2) ndarray
    """
    uv = np.asarray(uv, dtype=float)
    K = np.asarray(K, dtype=float)
    fx, fy, s = K[..., 0, 0], K[..., 1, 1], K[..., 0, 1]
    cx, cy = K[..., 0, 2], K[..., 1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return np.stack([x, y], axis=-1)


def normalized_to_pixels(xn, K):
    """Normalized coordinates to pixels: ``K @ [x, y, 1]``.

    Parameters
    ----------
    xn : (..., 2) ndarray
    K : (..., 3, 3) ndarray, broadcast against `xn`

    Returns
    -------
    uv : (..., 2) ndarray, pixels
    """
    xn = np.asarray(xn, dtype=float)
    K = np.asarray(K, dtype=float)
    u = K[..., 0, 0] * xn[..., 0] + K[..., 0, 1] * xn[..., 1] + K[..., 0, 2]
    v = K[..., 1, 1] * xn[..., 1] + K[..., 1, 2]
    return np.stack([u, v], axis=-1)


def undistort_pixels(uv, K, dist):
    """Distorted pixels (what a camera reports) to ideal pixels (pinhole, no distortion).

    Parameters
    ----------
    uv : (..., 2) ndarray, distorted pixels
    K : (..., 3, 3) ndarray
    dist : (..., 5) ndarray

    Returns
    -------
    uv_ideal : (..., 2) ndarray, ideal pixels
    """
    return normalized_to_pixels(undistort_normalized(pixels_to_normalized(uv, K), dist), K)


def project(X, R, t, K, dist=None):
    """Project world points into cameras.

    `X` broadcasts against the camera arrays: pass ``X (N, 3)`` with one camera (``R (3, 3)``),
    ``X (N, 3)`` with per-point cameras (``R (N, 3, 3)``), or ``X[None]`` against ``R[:, None]``
    for every point in every camera.

    Parameters
    ----------
    X : (..., 3) ndarray, metres
    R : (..., 3, 3), t : (..., 3), K : (..., 3, 3), dist : (..., 5) or None
        Camera parameters; ``dist=None`` gives ideal pixels.

    Returns
    -------
    uv : (..., 2) ndarray, pixels (distorted unless ``dist`` is None); NaN behind the camera
    depth : (...,) ndarray, metres along the optical axis (negative behind the camera)
    """
    X = np.asarray(X, dtype=float)
    if X.shape[-1:] != (3,):
        raise ValueError(f"X must be (..., 3), got {X.shape}")
    Xc = np.einsum("...ij,...j->...i", R, X) + t
    depth = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Xc[..., :2] / np.where(depth > 0, depth, np.nan)[..., None]
    if dist is not None:
        xn = distort_normalized(xn, dist)
    return normalized_to_pixels(xn, K), depth


def project_ideal(X, P):
    """Project world points with 3x4 projection matrices (ideal pixels).

    Parameters
    ----------
    X : (..., 3) ndarray, metres
    P : (..., 3, 4) ndarray, ``K [R | t]``, broadcast against `X`

    Returns
    -------
    uv : (..., 2) ndarray, ideal pixels; NaN where the point is not in front of the camera
    """
    X = np.asarray(X, dtype=float)
    h = np.einsum("...ij,...j->...i", P[..., :3], X) + P[..., 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(h[..., 2] > 0, h[..., 2], np.nan)
        return h[..., :2] / w[..., None]


def rays(rig, cam, uv_ideal):
    """World rays through centroids.

    Parameters
    ----------
    rig : Rig
    cam : (K,) int ndarray, camera index of each centroid
    uv_ideal : (K, 2) ndarray, ideal pixels (see `undistort_pixels`)

    Returns
    -------
    origin : (K, 3) ndarray, camera centres, metres
    direction : (K, 3) ndarray, unit vectors in the world frame
    """
    cam = np.asarray(cam, dtype=np.intp)
    xn = pixels_to_normalized(uv_ideal, rig.K[cam])
    d_cam = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
    d = np.einsum("kji,kj->ki", rig.R[cam], d_cam)  # R^T @ d_cam
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return rig.centers[cam], d


@dataclass(frozen=True, eq=False)
class Rig:
    """A calibrated camera system as arrays (static; every process holds a copy).

    Attributes
    ----------
    names : tuple of C str, unique camera ids
    size : (C, 2) int ndarray, image width and height in pixels
    K : (C, 3, 3) ndarray, intrinsics in pixels
    dist : (C, 5) ndarray, OpenCV (k1, k2, p1, p2, k3)
    R : (C, 3, 3) ndarray, world -> camera rotation
    t : (C, 3) ndarray, world -> camera translation, metres
    d_min, d_max : (C,) ndarray, visibility range in metres (0 and inf when unknown)
    image_error : (C,) ndarray, each camera's centroid error as its calibration states it
        (standard deviation, pixels; NaN when the calibration does not say)
    """

    names: tuple
    size: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    d_min: np.ndarray = field(default=None)
    d_max: np.ndarray = field(default=None)
    image_error: np.ndarray = field(default=None)

    def __post_init__(self):
        C = len(self.names)
        conv = {
            "size": (np.asarray(self.size, dtype=np.int64), (C, 2)),
            "K": (np.asarray(self.K, dtype=float), (C, 3, 3)),
            "dist": (np.asarray(self.dist, dtype=float), (C, 5)),
            "R": (np.asarray(self.R, dtype=float), (C, 3, 3)),
            "t": (np.asarray(self.t, dtype=float), (C, 3)),
            "d_min": (np.zeros(C) if self.d_min is None else np.asarray(self.d_min, float), (C,)),
            "d_max": (np.full(C, np.inf) if self.d_max is None else np.asarray(self.d_max, float),
                      (C,)),
            "image_error": (np.full(C, np.nan) if self.image_error is None
                            else np.asarray(self.image_error, float), (C,)),
        }
        for key, (value, shape) in conv.items():
            if value.shape != shape:
                raise ValueError(f"Rig.{key} must be {shape}, got {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, key, value)
        object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        if len(set(self.names)) != C:
            raise ValueError("Rig camera names must be unique")

    @classmethod
    def from_poses(cls, names, size, K, dist, rvec, t, d_min=None, d_max=None, image_error=None):
        """Build a rig from Rodrigues vectors (the calibration file's form)."""
        return cls(names, size, K, dist, rotation_matrices(rvec), t, d_min, d_max, image_error)

    def __len__(self):
        return len(self.names)

    @property
    def n_cameras(self) -> int:
        return len(self.names)

    @cached_property
    def index(self) -> dict:
        """Camera name -> camera index."""
        return {n: i for i, n in enumerate(self.names)}

    @cached_property
    def rvec(self) -> np.ndarray:
        """(C, 3) Rodrigues vectors of `R`."""
        return rotation_vectors(self.R)

    @cached_property
    def centers(self) -> np.ndarray:
        """(C, 3) camera centres in the world, metres: ``-R^T t``."""
        return -np.einsum("cji,cj->ci", self.R, self.t)

    @cached_property
    def axes(self) -> np.ndarray:
        """(C, 3) optical axes (unit viewing directions) in the world frame."""
        return self.R[:, 2, :].copy()

    @cached_property
    def P(self) -> np.ndarray:
        """(C, 3, 4) projection matrices ``K [R | t]`` for ideal pixels."""
        Rt = np.concatenate([self.R, self.t[:, :, None]], axis=2)
        P = np.einsum("cij,cjk->cik", self.K, Rt)
        P.setflags(write=False)
        return P

    @cached_property
    def focal_px(self) -> np.ndarray:
        """(C,) mean focal length in pixels."""
        return 0.5 * (self.K[:, 0, 0] + self.K[:, 1, 1])

    def subset(self, cams) -> "Rig":
        """The rig of cameras `cams` (indices), in that order."""
        cams = np.asarray(cams, dtype=np.intp)
        return Rig(tuple(self.names[i] for i in cams), self.size[cams], self.K[cams],
                   self.dist[cams], self.R[cams], self.t[cams], self.d_min[cams],
                   self.d_max[cams], self.image_error[cams])

    def project(self, X, cams=None, distorted=True):
        """Project world points into every camera (or cameras `cams`).

        Parameters
        ----------
        X : (N, 3) ndarray, metres
        cams : (C',) int ndarray or None for all cameras
        distorted : bool, distorted pixels (True) or ideal pixels

        Returns
        -------
        uv : (C', N, 2) ndarray, pixels, NaN behind the camera
        depth : (C', N) ndarray, metres along each optical axis
        """
        sel = slice(None) if cams is None else np.asarray(cams, dtype=np.intp)
        X = np.asarray(X, dtype=float)
        return project(X[None], self.R[sel][:, None], self.t[sel][:, None],
                       self.K[sel][:, None], self.dist[sel][:, None] if distorted else None)

    def undistort(self, cam, uv):
        """Distorted pixels of centroids of cameras `cam` (K,) to ideal pixels (K, 2)."""
        cam = np.asarray(cam, dtype=np.intp)
        return undistort_pixels(uv, self.K[cam], self.dist[cam])

    def distort(self, cam, uv_ideal):
        """Ideal pixels (K, 2) of cameras `cam` (K,) to distorted pixels (K, 2)."""
        cam = np.asarray(cam, dtype=np.intp)
        K = self.K[cam]
        return normalized_to_pixels(distort_normalized(pixels_to_normalized(uv_ideal, K),
                                                       self.dist[cam]), K)
