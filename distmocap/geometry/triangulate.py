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

accumulated and solved in closed form per point by one compiled (numba) loop over the rays
(`triangulate_csr`, per point `solve_point`; about 3x the vectorized numpy version it
replaced; `triangulate_dropping` adds the outlier drops of a refinement). The first pass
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

import weakref

import numpy as np
from numba import njit

__all__ = ["point_information", "covariance_gate", "triangulate", "triangulate_dropping",
           "triangulate_pairs", "rms_residual",
           # the compiled cores, for the reconstruction's own compiled kernels
           # (distmocap.reconstruct): one implementation of the DLT, its refinement, its
           # outlier drops and its residuals
           "camera_table_of", "ray_lines", "solve_point", "triangulate_csr", "drop_worst_csr",
           "rcond_for_angle", "rms_csr"]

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


_TABLES: dict = {}


def camera_table_of(P):
    """`_camera_table` of a read-only P (a rig's), computed once per array and kept while the
    array lives; a writable P is recomputed every call."""
    if P.flags.writeable:
        return _camera_table(P)
    key = id(P)
    hit = _TABLES.get(key)
    if hit is not None and hit[0]() is P:
        return hit[1]
    table = _camera_table(P)
    _TABLES[key] = (weakref.ref(P, lambda _, k=key: _TABLES.pop(k, None)), table)
    return table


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


@njit(cache=True, nogil=True)
def ray_lines(table, ray_cam, ray_uv):  # pragma: no cover
    """Per ray: unit direction ``d`` (R, 3), camera centre ``cen`` (R, 3) metres and whether
    both are finite ``ok`` (R,) (zeros where not)."""
    R = len(ray_cam)
    d = np.empty((R, 3))
    cen = np.empty((R, 3))
    ok = np.empty(R, np.bool_)
    for r in range(R):
        c = ray_cam[r]
        u, v = ray_uv[r, 0], ray_uv[r, 1]
        dx = table[0, c] * u + table[1, c] * v + table[2, c]
        dy = table[3, c] * u + table[4, c] * v + table[5, c]
        dz = table[6, c] * u + table[7, c] * v + table[8, c]
        n = np.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / n, dy / n, dz / n
        good = np.isfinite(dx + dy + dz + table[9, c] + table[10, c] + table[11, c] + table[15, c])
        ok[r] = good
        if good:
            d[r, 0], d[r, 1], d[r, 2] = dx, dy, dz
            cen[r, 0], cen[r, 1], cen[r, 2] = table[9, c], table[10, c], table[11, c]
        else:
            d[r, 0] = d[r, 1] = d[r, 2] = 0.0
            cen[r, 0] = cen[r, 1] = cen[r, 2] = 0.0
    return d, cen, ok


@njit(cache=True, nogil=True)
def solve_point(table, d, cen, ok, ray_cam, ray_uv, rays, m, refine, rcond,
                 res):  # pragma: no cover
    """Compiled: one point from its rays ``rays[:m]`` (indices into the ray arrays and the
    `ray_lines` output); returns its coordinates (NaN when it cannot be triangulated) and writes
    the reprojection error of each of its rays into `res` (NaN for a NaN point).

    The reference point is the centre of its first ray; validity, refinement and front tests as
    described in the module docstring.
    """
    for k in range(m):
        res[rays[k]] = np.nan
    if m < 2:
        return np.nan, np.nan, np.nan
    s0 = rays[0]
    rx, ry, rz = cen[s0, 0], cen[s0, 1], cen[s0, 2]
    a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
    bad = False
    for k in range(m):
        r = rays[k]
        if not ok[r]:
            bad = True
        dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
        ox, oy, oz = cen[r, 0] - rx, cen[r, 1] - ry, cen[r, 2] - rz
        m00, m01, m02 = 1.0 - dx * dx, -dx * dy, -dx * dz
        m11, m12, m22 = 1.0 - dy * dy, -dy * dz, 1.0 - dz * dz
        a00 += m00
        a01 += m01
        a02 += m02
        a11 += m11
        a12 += m12
        a22 += m22
        b0 += m00 * ox + m01 * oy + m02 * oz
        b1 += m01 * ox + m11 * oy + m12 * oz
        b2 += m02 * ox + m12 * oy + m22 * oz
    if bad:
        return np.nan, np.nan, np.nan
    if not _well_conditioned(a00, a01, a02, a11, a12, a22, rcond):
        return np.nan, np.nan, np.nan
    x0, x1, x2 = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2)
    for _ in range(refine):
        a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
        for k in range(m):
            r = rays[k]
            c = ray_cam[r]
            ox, oy, oz = cen[r, 0] - rx, cen[r, 1] - ry, cen[r, 2] - rz
            depth = ((x0 - ox) * table[12, c] + (x1 - oy) * table[13, c]
                     + (x2 - oz) * table[14, c])
            w = (table[15, c] / depth) ** 2 if depth > 0 else 0.0
            dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
            m00, m01, m02 = 1.0 - dx * dx, -dx * dy, -dx * dz
            m11, m12, m22 = 1.0 - dy * dy, -dy * dz, 1.0 - dz * dz
            a00 += w * m00
            a01 += w * m01
            a02 += w * m02
            a11 += w * m11
            a12 += w * m12
            a22 += w * m22
            b0 += w * (m00 * ox + m01 * oy + m02 * oz)
            b1 += w * (m01 * ox + m11 * oy + m12 * oz)
            b2 += w * (m02 * ox + m12 * oy + m22 * oz)
        y0, y1, y2 = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2)
        if np.isfinite(y0) and np.isfinite(y1) and np.isfinite(y2):
            x0, x1, x2 = y0, y1, y2
    x0, x1, x2 = x0 + rx, x1 + ry, x2 + rz
    for k in range(m):
        r = rays[k]
        c = ray_cam[r]
        depth = ((x0 - cen[r, 0]) * table[12, c] + (x1 - cen[r, 1]) * table[13, c]
                 + (x2 - cen[r, 2]) * table[14, c])
        if not depth > 0:
            for q in range(k):
                res[rays[q]] = np.nan
            return np.nan, np.nan, np.nan
        hx = table[16, c] * x0 + table[17, c] * x1 + table[18, c] * x2 + table[19, c]
        hy = table[20, c] * x0 + table[21, c] * x1 + table[22, c] * x2 + table[23, c]
        hw = table[24, c] * x0 + table[25, c] * x1 + table[26, c] * x2 + table[27, c]
        eu, ev = hx / hw - ray_uv[r, 0], hy / hw - ray_uv[r, 1]
        res[r] = np.sqrt(eu * eu + ev * ev)
    return x0, x1, x2


@njit(cache=True, nogil=True)
def triangulate_csr(table, ray_ptr, ray_cam, ray_uv, refine, rcond):  # pragma: no cover
    """Compiled core of `triangulate`: the conditioned DLT, one point at a time
    (`solve_point`). `table` is `_camera_table(P)` (28, C)."""
    H = len(ray_ptr) - 1
    X = np.empty((H, 3))
    res = np.empty(len(ray_cam))
    d, cen, ok = ray_lines(table, ray_cam, ray_uv)
    width = 0
    for h in range(H):
        width = max(width, ray_ptr[h + 1] - ray_ptr[h])
    rays = np.empty(width, np.int64)
    for h in range(H):
        s, e = ray_ptr[h], ray_ptr[h + 1]
        for k in range(e - s):
            rays[k] = s + k
        X[h, 0], X[h, 1], X[h, 2] = solve_point(table, d, cen, ok, ray_cam, ray_uv, rays, e - s,
                                                 refine, rcond, res)
    return X, res


@njit(cache=True, nogil=True)
def _well_conditioned(a00, a01, a02, a11, a12, a22, rcond):  # pragma: no cover
    """Conditioning test of a point's normal matrix (symmetric, positive semi-definite):
    smallest over largest eigenvalue above `rcond`, the extreme eigenvalues in closed form.

    Most points pass by far, and a bound decides them without the trigonometric closed form:
    for a 3x3 PSD matrix ``lam_max <= trace`` and ``lam_min >= 4 det / trace**2``, so
    ``4 det / trace**3 > 2 rcond`` means the ratio is at least twice `rcond` (the factor 2 is
    many orders of magnitude above the rounding of either computation: same outcome).
    """
    tr = a00 + a11 + a22
    det = (a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02)
           + a02 * (a01 * a12 - a11 * a02))
    if 4.0 * det > 2.0 * rcond * tr * tr * tr:
        return True
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    c00, c11, c22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((c00 * c00 + c11 * c11 + c22 * c22 + 2.0 * p1) / 6.0)
    if p > 0:
        detb = (c00 * (c11 * c22 - a12 * a12) - a01 * (a01 * c22 - a12 * a02)
                + a02 * (a01 * a12 - c11 * a02))
        rr = detb / (2.0 * p ** 3)
        rr = min(1.0, max(-1.0, rr))
    else:
        rr = 0.0
    phi = np.arccos(rr) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return lam_min > rcond * lam_max


@njit(cache=True, nogil=True)
def _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2):  # pragma: no cover
    """Solve a symmetric 3x3 system by its adjugate (non-finite when singular)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0:
        return np.nan, np.nan, np.nan
    return ((c00 * b0 + c01 * b1 + c02 * b2) / det, (c01 * b0 + c11 * b1 + c12 * b2) / det,
            (c02 * b0 + c12 * b1 + c22 * b2) / det)


def _check_rays(P, ray_ptr, ray_cam, ray_uv):
    """The arguments of `triangulate` checked and converted: (P, ray_ptr, ray_cam, ray_uv)."""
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
    return P, ray_ptr, ray_cam, ray_uv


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
    P, ray_ptr, ray_cam, ray_uv = _check_rays(P, ray_ptr, ray_cam, ray_uv)
    refine = _check_refine(refine)
    return triangulate_csr(camera_table_of(P), ray_ptr.astype(np.int64),
                            ray_cam.astype(np.int64), np.ascontiguousarray(ray_uv), refine,
                            rcond_for_angle(min_angle_deg))


@njit(cache=True, nogil=True)
def drop_worst_csr(table, ray_ptr, ray_cam, ray_uv, refine, rcond, outlier_px, max_drop,
                    fit_limit):  # pragma: no cover
    """Compiled body of `triangulate_dropping`, one point at a time."""
    H = len(ray_ptr) - 1
    X = np.empty((H, 3))
    res = np.empty(len(ray_cam))
    keep = np.ones(len(ray_cam), np.bool_)
    d, cen, ok = ray_lines(table, ray_cam, ray_uv)
    width = 0
    for h in range(H):
        width = max(width, ray_ptr[h + 1] - ray_ptr[h])
    rays = np.empty(width, np.int64)
    use_fit = len(fit_limit) > 0
    for h in range(H):
        s, e = ray_ptr[h], ray_ptr[h + 1]
        m = e - s
        for k in range(m):
            rays[k] = s + k
        x0, x1, x2 = solve_point(table, d, cen, ok, ray_cam, ray_uv, rays, m, refine, rcond, res)
        for _ in range(max_drop):
            worst_k, worst = -1, -np.inf
            total = 0.0
            for k in range(m):
                v = res[rays[k]]
                total += v * v
                v = v if np.isfinite(v) else np.inf
                if worst_k < 0 or v > worst:
                    worst_k, worst = k, v
            bad = worst > outlier_px and m > 2
            if use_fit and m > 3:
                rms = np.sqrt(total / m)
                bad = bad or rms * rms * m > fit_limit[m]
            if not bad:
                break
            keep[rays[worst_k]] = False
            for k in range(worst_k, m - 1):
                rays[k] = rays[k + 1]
            m -= 1
            x0, x1, x2 = solve_point(table, d, cen, ok, ray_cam, ray_uv, rays, m, refine, rcond,
                                      res)
        X[h, 0], X[h, 1], X[h, 2] = x0, x1, x2
    return X, res, keep


def triangulate_dropping(P, ray_ptr, ray_cam, ray_uv, outlier_px, max_drop, fit_limit=None,
                         refine=1, min_angle_deg=MIN_ANGLE_DEG):
    """`triangulate`, then per point: while it has more than two rays and its worst ray's
    reprojection error exceeds `outlier_px` (or, with `fit_limit`, it has more than three rays
    and their sum of squared errors exceeds ``fit_limit[n]`` for n rays), drop that ray and
    triangulate again, at most `max_drop` times.

    Parameters
    ----------
    P, ray_ptr, ray_cam, ray_uv, refine, min_angle_deg : see `triangulate`
    outlier_px : float, pixels (a non-finite residual counts as the worst)
    max_drop : int >= 0
    fit_limit : (N,) float or None, px**2, indexed by the point's number of rays (N above the
        largest)

    Returns
    -------
    X : (H, 3) ndarray, metres (NaN as in `triangulate`)
    residual_px : (R,) ndarray, reprojection errors of the last triangulation of each point;
        dropped rays keep the value they had when dropped
    keep : (R,) bool, False for the dropped rays
    """
    P, ray_ptr, ray_cam, ray_uv = _check_rays(P, ray_ptr, ray_cam, ray_uv)
    fit_limit = np.zeros(0) if fit_limit is None else np.asarray(fit_limit, dtype=float)
    if len(fit_limit) and len(ray_ptr) > 1 and np.diff(ray_ptr).max() >= len(fit_limit):
        raise ValueError(f"fit_limit must cover {np.diff(ray_ptr).max()} rays, "
                         f"got {len(fit_limit)} values")
    return drop_worst_csr(camera_table_of(P), ray_ptr.astype(np.int64), ray_cam.astype(np.int64),
                           np.ascontiguousarray(ray_uv), _check_refine(refine),
                           rcond_for_angle(min_angle_deg), float(outlier_px), int(max_drop), fit_limit)


def rcond_for_angle(min_angle_deg):
    """Smallest eigenvalue ratio of the normal matrix for rays at least `min_angle_deg` apart."""
    return float(np.sin(np.radians(min_angle_deg) / 2.0) ** 2)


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
    table = _camera_table(np.concatenate([P_a, P_b]))
    uv = np.empty((2 * N, 2))
    uv[0::2], uv[1::2] = uv_a, uv_b
    cams = np.empty(2 * N, np.int64)
    cams[0::2] = np.arange(N)
    cams[1::2] = np.arange(N, 2 * N)
    X, _ = triangulate_csr(table, np.arange(0, 2 * N + 1, 2, dtype=np.int64), cams, uv, refine,
                            rcond_for_angle(min_angle_deg))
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
    return rms_csr(residual_px, ray_ptr.astype(np.int64, copy=False))


@njit(cache=True, nogil=True)
def rms_csr(residual_px, ray_ptr):  # pragma: no cover
    """Compiled body of `rms_residual` (squares summed in ray order)."""
    H = len(ray_ptr) - 1
    rms = np.full(H, np.nan)
    for h in range(H):
        n = ray_ptr[h + 1] - ray_ptr[h]
        if n == 0:
            continue
        total = 0.0
        for r in range(ray_ptr[h], ray_ptr[h + 1]):
            total += residual_px[r] * residual_px[r]
        rms[h] = np.sqrt(total / n)
    return rms


def point_information(P, ray_ptr, ray_cam, X):
    """Each point's information matrix from its rays, and whether it is elongated.

    The information matrix is ``sum_k J_k^T J_k``, ``J_k`` the 2 x 3 Jacobian of ray k's
    pinhole projection at the point; for centroids of error ``sigma`` on each axis the point's
    position covariance is ``sigma^2`` times its inverse (the linearized least-squares
    covariance). A point is elongated when its longest axis of uncertainty exceeds ``sqrt(n)``
    times its shortest (n rays): the eigenvalues of the information, largest over smallest,
    exceed n.

    Parameters
    ----------
    P : (C, 3, 4) float64 projection matrices (undistorted pixels)
    ray_ptr : (H + 1,) int64 CSR offsets of the points' rays
    ray_cam : (R,) int64 camera of each ray
    X : (H, 3) float64 point positions, metres

    Returns
    -------
    info : (H, 3, 3) float64, square pixels per square metre
    elongated : (H,) bool (False where the information is singular)
    """
    P = np.ascontiguousarray(P, dtype=np.float64)
    return _point_information(P, np.asarray(ray_ptr, dtype=np.int64),
                              np.asarray(ray_cam, dtype=np.int64),
                              np.ascontiguousarray(X, dtype=np.float64))


@njit(cache=True, nogil=True)
def _projection_jacobian(Pc, X, h, J):  # pragma: no cover
    """Pinhole projection of point ``X[h]`` by camera matrix `Pc` (3, 4): returns (u, v, w),
    pixels and the depth term, and fills `J` (2, 3) with its Jacobian, pixels per metre
    (meaningless when w <= 0: behind the camera)."""
    x0 = Pc[0, 0] * X[h, 0] + Pc[0, 1] * X[h, 1] + Pc[0, 2] * X[h, 2] + Pc[0, 3]
    x1 = Pc[1, 0] * X[h, 0] + Pc[1, 1] * X[h, 1] + Pc[1, 2] * X[h, 2] + Pc[1, 3]
    w = Pc[2, 0] * X[h, 0] + Pc[2, 1] * X[h, 1] + Pc[2, 2] * X[h, 2] + Pc[2, 3]
    u = x0 / w
    v = x1 / w
    for i in range(3):
        J[0, i] = (Pc[0, i] - u * Pc[2, i]) / w
        J[1, i] = (Pc[1, i] - v * Pc[2, i]) / w
    return u, v, w


@njit(cache=True, nogil=True)
def _point_information(P, ray_ptr, ray_cam, X):  # pragma: no cover
    H = len(ray_ptr) - 1
    info = np.zeros((H, 3, 3))
    elongated = np.zeros(H, dtype=np.bool_)
    J = np.empty((2, 3))
    for h in range(H):
        a = info[h]
        for r in range(ray_ptr[h], ray_ptr[h + 1]):
            _projection_jacobian(P[ray_cam[r]], X, h, J)
            for i in range(3):
                for j in range(i, 3):
                    a[i, j] += J[0, i] * J[0, j] + J[1, i] * J[1, j]
        for i in range(3):
            for j in range(i):
                a[i, j] = a[j, i]
        lo, hi = _extreme_eigenvalues(a)
        elongated[h] = lo > 0.0 and hi > (ray_ptr[h + 1] - ray_ptr[h]) * lo
    return info, elongated


@njit(cache=True, nogil=True)
def _extreme_eigenvalues(a):  # pragma: no cover
    """Smallest and largest eigenvalue of a symmetric 3 x 3 matrix (the trigonometric solution
    of its characteristic cubic); (nan, nan) when it is not finite."""
    p1 = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
    q = (a[0, 0] + a[1, 1] + a[2, 2]) / 3.0
    if not np.isfinite(p1 + q):
        return np.nan, np.nan
    p2 = (a[0, 0] - q) ** 2 + (a[1, 1] - q) ** 2 + (a[2, 2] - q) ** 2 + 2.0 * p1
    if p2 <= 0.0:  # a multiple of the identity
        return q, q
    p = np.sqrt(p2 / 6.0)
    b00, b11, b22 = (a[0, 0] - q) / p, (a[1, 1] - q) / p, (a[2, 2] - q) / p
    b01, b02, b12 = a[0, 1] / p, a[0, 2] / p, a[1, 2] / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
               + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(min(1.0, max(-1.0, r))) / 3.0
    hi = q + 2.0 * p * np.cos(phi)
    lo = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return lo, hi


def covariance_gate(P, X, cov, sigma_px, point, cam, uv):
    """Squared Mahalanobis distance of centroids from uncertain points' projections.

    For pair i, point ``point[i]`` (position ``X``, covariance ``cov``) is projected by camera
    ``cam[i]``; its offset ``r`` from centroid ``uv[i]`` is weighed by the projected covariance
    plus the centroid's own error: ``r^T (J cov J^T + sigma^2 I)^-1 r``, ``J`` the 2 x 3
    Jacobian of the projection at the point. For a Gaussian point and centroid it is a
    chi-square with 2 degrees of freedom.

    Parameters
    ----------
    P : (C, 3, 4) float64 projection matrices (undistorted pixels)
    X : (H, 3) float64 positions, metres; cov : (H, 3, 3) float64 their covariances, m^2
    sigma_px : float, a centroid's error on each axis, pixels
    point, cam : (N,) int64 pairs (point row, camera); uv : (N, 2) float64 centroids, pixels

    Returns
    -------
    (N,) float64 squared distances (inf where the point is not in front of the camera)
    """
    return _covariance_gate(np.ascontiguousarray(P, dtype=np.float64),
                            np.ascontiguousarray(X, dtype=np.float64),
                            np.ascontiguousarray(cov, dtype=np.float64), float(sigma_px),
                            np.asarray(point, dtype=np.int64), np.asarray(cam, dtype=np.int64),
                            np.ascontiguousarray(uv, dtype=np.float64))


@njit(cache=True, nogil=True)
def _covariance_gate(P, X, cov, sigma_px, point, cam, uv):  # pragma: no cover
    N = len(point)
    d2 = np.full(N, np.inf)
    s2 = sigma_px * sigma_px
    J = np.empty((2, 3))
    for n in range(N):
        h = point[n]
        u, v, w = _projection_jacobian(P[cam[n]], X, h, J)
        if not w > 0.0:
            continue
        c = cov[h]
        s00 = s2
        s01 = 0.0
        s11 = s2
        for i in range(3):
            for j in range(3):
                s00 += J[0, i] * c[i, j] * J[0, j]
                s01 += J[0, i] * c[i, j] * J[1, j]
                s11 += J[1, i] * c[i, j] * J[1, j]
        det = s00 * s11 - s01 * s01
        if not det > 0.0:
            continue
        du = uv[n, 0] - u
        dv = uv[n, 1] - v
        d2[n] = (s11 * du * du - 2.0 * s01 * du * dv + s00 * dv * dv) / det
    return d2
