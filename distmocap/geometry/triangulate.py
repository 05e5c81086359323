"""Multi-view linear triangulation of many points at once, each from its own set of rays.

The rays of H points come as CSR arrays: the rays of point ``h`` are ``ray_ptr[h]:ray_ptr[h+1]``
of ``ray_cam`` (camera index into ``P``) and ``ray_uv`` (ideal pixels).

Method (a conditioned DLT). A ray ``(u, v)`` of camera ``P`` gives the two DLT equations
``(u p3 - p1) . X = 0`` and ``(v p3 - p2) . X = 0``: two planes through the camera centre that
contain the ray. Their normals span the plane orthogonal to the ray direction ``d``; with the two
rows orthonormalised in that span, the sum of their squared residuals is the squared perpendicular
distance of ``X`` from the ray, ``|(I - d d^T)(X - c)|^2`` (metres: the metric conditioning, which
makes the solution independent of pixel scales and of the scale of ``P``). The inhomogeneous least
squares solution solves, per point, the 3x3 normal equations::

    sum_i w_i (I - d_i d_i^T) X = sum_i w_i (I - d_i d_i^T) c_i

built for all points at once with `numpy.bincount` and solved in closed form. The first pass
uses ``w_i = 1``; each of the ``refine`` passes that follow sets ``w_i = (f_i / z_i)**2`` with
``z_i`` the depth of the current estimate in camera ``i`` and ``f_i`` its focal length in pixels,
i.e. divides each ray's equations by its depth, so that the cost approximates the sum of squared
reprojection errors in pixels.

A point gets NaN coordinates and NaN residuals when it has fewer than two rays, when a ray is not
finite, when its rays are near-parallel (the unweighted normal matrix is ill-conditioned: smallest
over largest eigenvalue below ``sin(min_angle / 2)**2``, which for two rays means an angle between
them below ``min_angle_deg``) or when the solution is not in front of every camera of its rays.

Shape letters: C cameras, H points (hypotheses), R rays, N point pairs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["triangulate", "triangulate_pairs", "rms_residual"]

MIN_ANGLE_DEG = 1.0
"""Default smallest angle between two rays (degrees) for a point to be triangulated."""


def _as_index(x, name, shape_text):
    x = np.asarray(x)
    if x.ndim != 1:
        raise ValueError(f"{name} must be {shape_text}, got {x.shape}")
    if x.size and not np.issubdtype(x.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {x.dtype}")
    return x.astype(np.intp, copy=False)


def _check_P(P, name="P"):
    P = np.asarray(P, dtype=float)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"{name} must be (C, 3, 4), got {P.shape}")
    return P


def _camera_table(P):
    """Per-camera quantities packed component-major, ``(28, C)``.

    Rows: ``0:9`` inverse of ``M = P[:, :3]`` (row-major), ``9:12`` centre (metres), ``12:15``
    unit forward optical axis, ``15`` geometric-mean focal length (pixels), ``16:28`` ``P``
    (row-major). The inverse is closed-form (cross products of the rows of ``M``), so a singular
    camera gives non-finite values (and NaN points) instead of raising.
    """
    table = np.empty((28, len(P)))
    table[16:28] = P.reshape(-1, 12).T
    m1, m2, m3 = table[16:19], table[20:23], table[24:27]
    p4 = table[[19, 23, 27]]

    def cross(a, b):
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    cols = (cross(m2, m3), cross(m3, m1), cross(m1, m2))  # columns of adj(M)
    det = m1[0] * cols[0][0] + m1[1] * cols[0][1] + m1[2] * cols[0][2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
        for i in range(3):
            for j in range(3):
                table[3 * i + j] = cols[j][i] * inv_det
        for i in range(3):
            table[9 + i] = -(table[3 * i] * p4[0] + table[3 * i + 1] * p4[1]
                             + table[3 * i + 2] * p4[2])
        n3 = np.sqrt(m3[0] * m3[0] + m3[1] * m3[1] + m3[2] * m3[2])
        table[12:15] = m3 * (np.sign(det) / n3)
        table[15] = np.sqrt(np.abs(det)) / n3 ** 1.5
    return table


def _segment_sum(values, point, H, blocked):
    """Sum ``values (k, R)`` over each point's rays -> (k, H); points without rays sum to 0.

    `point` (R,) is the point index of each ray. ``blocked`` marks the two-ray layout of
    `triangulate_pairs` (rays ``0:H`` are the first rays, ``H:2H`` the second ones). Both paths
    add a point's rays in ray order starting from 0, so they give identical results.
    """
    if blocked:
        return values[:, :H] + values[:, H:]
    out = np.empty((values.shape[0], H))
    for k, row in enumerate(values):
        out[k] = np.bincount(point, weights=row, minlength=H)
    return out


def _sym_eig_extremes(a00, a01, a02, a11, a12, a22):
    """Largest and smallest eigenvalues of symmetric 3x3 matrices (closed form, trigonometric)."""
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        detb = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
                + a02 * (a01 * a12 - b11 * a02))
        r = np.where(p > 0, detb / (2.0 * p ** 3), 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return lam_max, lam_min


def _solve_sym(S):
    """Solve the symmetric 3x3 systems packed in ``S (9+, H)`` = (a00 a01 a02 a11 a12 a22 b0 b1 b2).

    Closed form (adjugate / determinant); singular systems give non-finite values. Returns (3, H).
    """
    a00, a01, a02, a11, a12, a22, b0, b1, b2 = S[:9]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    X = np.empty((3, S.shape[1]))
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(c00 * b0 + c01 * b1 + c02 * b2, det, out=X[0])
        np.divide(c01 * b0 + c11 * b1 + c12 * b2, det, out=X[1])
        np.divide(c02 * b0 + c12 * b1 + c22 * b2, det, out=X[2])
    return X


def _normal_terms(d, offset, w=None, flag=None):
    """Packed per-ray terms ``w (I - d d^T)``, ``w (I - d d^T) offset`` and `flag`.

    Parameters
    ----------
    d, offset : (3, R) ndarray, unit ray directions and ray origins relative to the point's
        reference
    w : (R,) ndarray or None, weights
    flag : (R,) ndarray or None, summed unweighted into row 9

    Returns
    -------
    terms : (10, R) ndarray
    """
    out = np.empty((10, d.shape[1]))
    dx, dy, dz = d
    np.multiply(dx, dx, out=out[0])
    np.multiply(dx, dy, out=out[1])
    np.multiply(dx, dz, out=out[2])
    np.multiply(dy, dy, out=out[3])
    np.multiply(dy, dz, out=out[4])
    np.multiply(dz, dz, out=out[5])
    np.negative(out[:6], out=out[:6])
    out[[0, 3, 5]] += 1.0
    # (I - d d^T) offset = offset - d (d . offset)
    proj = dx * offset[0] + dy * offset[1] + dz * offset[2]
    np.multiply(d, proj, out=out[6:9])
    np.subtract(offset, out[6:9], out=out[6:9])
    if w is not None:
        out[:9] *= w
    out[9] = 0.0 if flag is None else flag
    return out


def _triangulate_rays(G, ray_uv, point, first, counts, blocked, refine, min_angle_deg):
    """Core shared by `triangulate` and `triangulate_pairs`.

    Parameters
    ----------
    G : (28, R) ndarray, camera table (`_camera_table`) of each ray's camera
    ray_uv : (R, 2) ndarray, ideal pixels
    point : (R,) int ndarray, point index of each ray
    first : (H,) int ndarray, index of a ray of each point (any valid index for rayless points)
    counts : (H,) int ndarray, rays per point
    blocked : bool, the two-ray layout of `triangulate_pairs` (see `_segment_sum`)
    """
    R = len(ray_uv)
    H = len(counts)
    if H == 0:
        return np.zeros((0, 3)), np.full(R, np.nan)
    u, v = ray_uv[:, 0], ray_uv[:, 1]
    d = G[0:9:3] * u + G[1:9:3] * v + G[2:9:3]
    with np.errstate(invalid="ignore", divide="ignore"):
        d /= np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    axis, focal = G[12:15], G[15]
    ray_ok = np.isfinite(d.sum(axis=0) + G[9:12].sum(axis=0) + focal)
    d[:, ~ray_ok] = 0.0
    c = np.where(ray_ok, G[9:12], 0.0)
    # reference point per point (centre of its first ray) keeps the right-hand side small
    ref = np.take(c, first, axis=1) if R else np.zeros((3, H))
    offset = c - np.take(ref, point, axis=1)

    S = _segment_sum(_normal_terms(d, offset, flag=~ray_ok), point, H, blocked)
    valid = (counts >= 2) & (S[9] == 0)
    lam_max, lam_min = _sym_eig_extremes(*S[:6])
    rcond = np.sin(np.radians(min_angle_deg) / 2.0) ** 2
    with np.errstate(invalid="ignore"):
        valid &= lam_min > rcond * lam_max
    identity = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 1.0])[:, None]
    S[:6, ~valid] = identity
    X = _solve_sym(S)
    for _ in range(refine):
        Xp = np.take(X, point, axis=1) - offset
        depth = (Xp * axis).sum(axis=0)
        front = ray_ok & (depth > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(front, (focal / np.where(front, depth, 1.0)) ** 2, 0.0)
        Sw = _segment_sum(_normal_terms(d, offset, w=w), point, H, blocked)
        Sw[:6, ~valid] = identity
        X_new = _solve_sym(Sw)
        # a point some of whose rays are behind (weight 0) keeps its estimate (rejected below)
        X = np.where(np.isfinite(X_new), X_new, X)
    X += ref
    X[:, ~valid] = np.nan

    Xr = np.take(X, point, axis=1)
    Pr = G[16:28]
    h = [Pr[4 * k] * Xr[0] + Pr[4 * k + 1] * Xr[1] + Pr[4 * k + 2] * Xr[2] + Pr[4 * k + 3]
         for k in range(3)]
    depth = ((Xr - c) * axis).sum(axis=0)
    behind = (~(depth > 0)).astype(float)[None]
    front = _segment_sum(behind, point, H, blocked)[0] == 0
    X[:, ~front] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        residual = np.hypot(h[0] / h[2] - u, h[1] / h[2] - v)
    residual[~np.take(front, point)] = np.nan
    return np.ascontiguousarray(X.T), residual


def triangulate(P, ray_ptr, ray_cam, ray_uv, refine=1, min_angle_deg=MIN_ANGLE_DEG):
    """Triangulate H points, each from its own rays (CSR), in one vectorized pass.

    Parameters
    ----------
    P : (C, 3, 4) ndarray, projection matrices for ideal pixels (``rig.P``)
    ray_ptr : (H + 1,) int ndarray, rays of point ``h`` are ``ray_ptr[h]:ray_ptr[h + 1]``;
        ``ray_ptr[0] == 0``, non-decreasing, ``ray_ptr[-1] == R``
    ray_cam : (R,) int ndarray, camera index of each ray
    ray_uv : (R, 2) ndarray, ideal pixels of each ray
    refine : int >= 0, reweighting passes (each divides a ray's equations by its depth)
    min_angle_deg : float, near-parallel rays below this angle (two-ray equivalent) give NaN

    Returns
    -------
    X : (H, 3) ndarray, metres; NaN rows for points that cannot be triangulated (fewer than two
        rays, non-finite rays, near-parallel rays, behind a camera)
    residual_px : (R,) ndarray, reprojection error of each ray, ideal pixels; NaN for the rays of
        NaN points
    """
    P = _check_P(P)
    ray_ptr = _as_index(ray_ptr, "ray_ptr", "(H + 1,)")
    ray_cam = _as_index(ray_cam, "ray_cam", "(R,)")
    ray_uv = np.asarray(ray_uv, dtype=float)
    R = len(ray_cam)
    if ray_uv.shape != (R, 2):
        raise ValueError(f"ray_uv must be ({R}, 2), got {ray_uv.shape}")
    if len(ray_ptr) < 1 or ray_ptr[0] != 0 or ray_ptr[-1] != R or np.any(np.diff(ray_ptr) < 0):
        raise ValueError(f"ray_ptr must be non-decreasing from 0 to {R} (number of rays), "
                         f"got {ray_ptr[:1]}..{ray_ptr[-1:]}")
    if R and (ray_cam.min() < 0 or ray_cam.max() >= len(P)):
        raise ValueError(f"ray_cam must index cameras 0..{len(P) - 1}, "
                         f"got {ray_cam.min()}..{ray_cam.max()}")
    refine = _check_refine(refine)
    counts = np.diff(ray_ptr)
    G = np.take(_camera_table(P), ray_cam, axis=1)
    point = np.repeat(np.arange(len(counts)), counts)
    first = np.minimum(ray_ptr[:-1], max(R - 1, 0))
    return _triangulate_rays(G, ray_uv, point, first, counts, False, refine, min_angle_deg)


def _check_refine(refine):
    if int(refine) != refine or refine < 0:
        raise ValueError(f"refine must be an integer >= 0, got {refine!r}")
    return int(refine)


def triangulate_pairs(P_a, uv_a, P_b, uv_b, refine=1, min_angle_deg=MIN_ANGLE_DEG):
    """Triangulate N points from two rays each (same method and results as `triangulate`).

    Parameters
    ----------
    P_a, P_b : (N, 3, 4) ndarray, projection matrices (ideal pixels) of the two rays of each point
    uv_a, uv_b : (N, 2) ndarray, ideal pixels
    refine, min_angle_deg : see `triangulate`

    Returns
    -------
    X : (N, 3) ndarray, metres; NaN rows for near-parallel rays, non-finite input or points behind
        either camera
    """
    P_a = _check_P(P_a, "P_a")
    N = len(P_a)
    P_b = _check_P(P_b, "P_b")
    if P_b.shape != P_a.shape:
        raise ValueError(f"P_b must be {P_a.shape}, got {P_b.shape}")
    uv_a = np.asarray(uv_a, dtype=float)
    uv_b = np.asarray(uv_b, dtype=float)
    if uv_a.shape != (N, 2):
        raise ValueError(f"uv_a must be ({N}, 2), got {uv_a.shape}")
    if uv_b.shape != (N, 2):
        raise ValueError(f"uv_b must be ({N}, 2), got {uv_b.shape}")
    refine = _check_refine(refine)
    G = _camera_table(np.concatenate([P_a, P_b]))
    uv = np.concatenate([uv_a, uv_b])
    index = np.arange(N)
    X, _ = _triangulate_rays(G, uv, np.concatenate([index, index]), index, np.full(N, 2), True,
                             refine, min_angle_deg)
    return X


def rms_residual(residual_px, ray_ptr):
    """Root-mean-square reprojection error of each point over its rays.

    Parameters
    ----------
    residual_px : (R,) ndarray, per-ray residuals (see `triangulate`)
    ray_ptr : (H + 1,) int ndarray

    Returns
    -------
    rms_px : (H,) ndarray, px; NaN for points without rays or with NaN residuals
    """
    residual_px = np.asarray(residual_px, dtype=float)
    ray_ptr = _as_index(ray_ptr, "ray_ptr", "(H + 1,)")
    if residual_px.ndim != 1:
        raise ValueError(f"residual_px must be (R,), got {residual_px.shape}")
    R = len(residual_px)
    if len(ray_ptr) < 1 or ray_ptr[0] != 0 or ray_ptr[-1] != R or np.any(np.diff(ray_ptr) < 0):
        raise ValueError(f"ray_ptr must be non-decreasing from 0 to {R} (number of residuals), "
                         f"got {ray_ptr[:1]}..{ray_ptr[-1:]}")
    counts = np.diff(ray_ptr)
    point = np.repeat(np.arange(len(counts)), counts)
    total = np.bincount(point, weights=residual_px ** 2, minlength=len(counts))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.sqrt(total / counts), np.nan)
