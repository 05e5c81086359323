"""Lens models of other systems, and their conversion to OpenCV's.

distmocap's cameras use OpenCV's model (`camera.distort_normalized`): it maps *undistorted*
normalized coordinates to distorted ones, ``x_d = x_u (1 + k1 r^2 + k2 r^4 + k3 r^6) +
tangential(p1, p2)`` with ``r`` the radius of ``x_u`` in normalized units (pixels / focal).

Vicon's radial model (``VICON_RADIAL2`` in a ``.xcp`` file) goes the other way and in pixels: it
maps a *distorted* pixel ``p_d`` to its ideal pixel ::

    d   = (p_d - c) * (1, a)                 # square pixels, a = PIXEL_ASPECT_RATIO
    p_u = c + (p_d - c) * (1 + w1 r^2 + w2 r^4 + w3 r^6),   r = |d| in pixels

around a distortion centre ``c`` that need not be the principal point. Neither model is the other
one's inverse in closed form, so conversion is a fit: the coefficients of the target model are
the least-squares solution over a grid of pixels spanning the image (both models are linear in
their coefficients once the pairs of distorted and ideal points are known), and the worst
disagreement over the grid, in pixels, comes back with them so that a caller can say how
faithful the conversion is.

Shape letters: N points.
"""

from __future__ import annotations

import numpy as np

from .camera import pixels_to_normalized, undistort_pixels

__all__ = ["vicon_undistort", "vicon_to_opencv", "opencv_to_vicon", "image_grid",
           "fit_opencv"]

GRID_STEPS = 41
"""Grid points per image side on which a conversion is fitted and checked."""


def image_grid(size, steps: int = GRID_STEPS):
    """Pixels on a ``steps x steps`` grid spanning an image, corners included.

    Parameters
    ----------
    size : (2,) width, height in pixels

    Returns
    -------
    uv : (steps * steps, 2) ndarray, pixels from (0, 0) to (width - 1, height - 1)
    """
    w, h = float(size[0]), float(size[1])
    u, v = np.meshgrid(np.linspace(0.0, w - 1.0, steps), np.linspace(0.0, h - 1.0, steps))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def vicon_undistort(uv, center, w, aspect=1.0):
    """Vicon's radial model: distorted pixels to ideal pixels.

    Parameters
    ----------
    uv : (N, 2) ndarray, distorted pixels
    center : (2,) distortion centre, pixels
    w : (3,) radial coefficients w1, w2, w3 (pixels^-2, ^-4, ^-6)
    aspect : float, pixel aspect ratio (the v axis is scaled by it to square pixels)

    Returns
    -------
    uv_ideal : (N, 2) ndarray, pixels
    """
    uv = np.asarray(uv, dtype=float)
    c = np.asarray(center, dtype=float)
    w1, w2, w3 = (float(x) for x in w)
    d = uv - c
    r2 = d[:, 0] ** 2 + (aspect * d[:, 1]) ** 2
    scale = 1.0 + r2 * (w1 + r2 * (w2 + r2 * w3))
    return c + d * scale[:, None]


def fit_opencv(uv_distorted, uv_ideal, K):
    """OpenCV coefficients (k1, k2, p1, p2, k3) that map ideal pixels best onto distorted ones.

    Linear least squares in pixel units (each residual row weighted by its axis's focal length).

    Parameters
    ----------
    uv_distorted, uv_ideal : (N, 2) ndarray, pixels of the same points
    K : (3, 3) intrinsics

    Returns
    -------
    dist : (5,) ndarray
    """
    xu = pixels_to_normalized(uv_ideal, K)
    xd = pixels_to_normalized(uv_distorted, K)
    x, y = xu[:, 0], xu[:, 1]
    r2 = x * x + y * y
    # columns: k1, k2, p1, p2, k3
    ax = np.stack([x * r2, x * r2 ** 2, 2 * x * y, r2 + 2 * x * x, x * r2 ** 3], axis=1)
    ay = np.stack([y * r2, y * r2 ** 2, r2 + 2 * y * y, 2 * x * y, y * r2 ** 3], axis=1)
    A = np.concatenate([ax * K[0, 0], ay * K[1, 1]])
    b = np.concatenate([(xd[:, 0] - x) * K[0, 0], (xd[:, 1] - y) * K[1, 1]])
    ok = np.isfinite(A).all(axis=1) & np.isfinite(b)
    scale = np.linalg.norm(A[ok], axis=0)
    scale[scale == 0] = 1.0
    coef, *_ = np.linalg.lstsq(A[ok] / scale, b[ok], rcond=None)
    return coef / scale


def vicon_to_opencv(K, size, center, w, aspect=1.0, steps: int = GRID_STEPS):
    """OpenCV distortion equivalent to Vicon's radial model over an image.

    Fitted on a grid of distorted pixels spanning the image (their ideal pixels from Vicon's
    model), then checked on the same grid through the reconstructor's own path: every grid pixel
    undistorted with the fitted OpenCV model (`camera.undistort_pixels`) against Vicon's ideal
    pixel.

    Parameters
    ----------
    K : (3, 3) intrinsics (principal point and focal lengths in pixels)
    size : (2,) image width, height in pixels
    center, w, aspect : Vicon's model (see `vicon_undistort`)

    Returns
    -------
    dist : (5,) ndarray, OpenCV (k1, k2, p1, p2, k3)
    max_error_px : float, largest distance on the grid between the two models' ideal pixels
    """
    K = np.asarray(K, dtype=float)
    grid = image_grid(size, steps)
    ideal = vicon_undistort(grid, center, w, aspect)
    if not np.any(w):
        dist = np.zeros(5)
    else:
        dist = fit_opencv(grid, ideal, K)
    got = undistort_pixels(grid, K, dist)
    err = np.linalg.norm(got - ideal, axis=1)
    return dist, float(np.max(np.where(np.isfinite(err), err, np.inf)))


def opencv_to_vicon(K, dist, size, steps: int = GRID_STEPS):
    """Vicon radial coefficients equivalent to an OpenCV distortion over an image.

    The distortion centre is the principal point and the aspect ratio ``fx / fy``; tangential
    terms have no counterpart in Vicon's model and show in the returned error.

    Returns
    -------
    center : (2,) ndarray, pixels
    w : (3,) ndarray, w1, w2, w3
    aspect : float
    max_error_px : float, largest distance on the grid between the two models' ideal pixels
        (inf where the OpenCV model cannot be inverted somewhere on the grid)
    """
    K = np.asarray(K, dtype=float)
    dist = np.asarray(dist, dtype=float)
    center = K[:2, 2].copy()
    aspect = float(K[0, 0] / K[1, 1])
    grid = image_grid(size, steps)
    if not np.any(dist):
        return center, np.zeros(3), aspect, 0.0
    ideal = undistort_pixels(grid, K, dist)
    ok = np.all(np.isfinite(ideal), axis=1)
    d = grid[ok] - center
    r2 = d[:, 0] ** 2 + (aspect * d[:, 1]) ** 2
    f2 = K[0, 0] ** 2  # scale r^2 to normalized units for conditioning
    s = r2 / f2
    A = np.concatenate([d[:, :1] * np.stack([s, s ** 2, s ** 3], axis=1),
                        d[:, 1:] * np.stack([s, s ** 2, s ** 3], axis=1)])
    b = np.concatenate([ideal[ok, 0] - grid[ok, 0], ideal[ok, 1] - grid[ok, 1]])
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    w = coef / np.array([f2, f2 ** 2, f2 ** 3])
    err = np.linalg.norm(vicon_undistort(grid[ok], center, w, aspect) - ideal[ok], axis=1)
    max_error = float(err.max()) if ok.all() else float("inf")
    return center, w, aspect, max_error

