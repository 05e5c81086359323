"""Epipolar geometry between the cameras of a rig: fundamental matrices and Sampson distances.

Everything here works in *ideal pixels* (see `distmocap.geometry.camera`): the centroids of a
camera, undistorted and mapped back through its ``K``. For a camera pair ``(a, b)`` the
fundamental matrix ``F`` satisfies ``x_b^T F x_a = 0`` for homogeneous ideal pixels
``x = (u, v, 1)`` of the same world point seen by camera ``a`` and camera ``b``.

The Sampson distance (Hartley & Zisserman, 2nd ed., eq. 11.9) is the first-order approximation of
the geometric (reprojection) error of a correspondence::

    d**2 = (x_b^T F x_a)**2 / ((F x_a)_1**2 + (F x_a)_2**2 + (F^T x_b)_1**2 + (F^T x_b)_2**2)

It is returned *not squared*, in pixels. The formula is homogeneous of degree 0 in ``F``, so the
scale of ``F`` (here unit Frobenius norm) does not matter, and it is symmetric in the two images:
``sampson(F, x_a, x_b) == sampson(F.T, x_b, x_a)``. No extra factor is applied; with this plain
convention the golden case ``K = I, R = I, t = (1, 0, 0)``, ``x_a = (0, 0)``,
``x_b = (2, 0), (2, 1), (2, 2)`` gives ``d**2 = 0, 0.5, 2``.

Shape letters: C cameras, N camera pairs or correspondences, K centroids.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "all_camera_pairs",
    "fundamental_matrices",
    "sampson_px",
    "sampson_px_paired",
]


def all_camera_pairs(n_cameras):
    """Every unordered camera pair ``(i, j)`` with ``i < j``, in row-major order.

    Parameters
    ----------
    n_cameras : int, C >= 0

    Returns
    -------
    pairs : (C * (C - 1) / 2, 2) int ndarray
    """
    n = int(n_cameras)
    if n != n_cameras or n < 0:
        raise ValueError(f"n_cameras must be an integer >= 0, got {n_cameras!r}")
    i, j = np.triu_indices(n, 1)
    return np.stack([i, j], axis=1).astype(np.intp)


def _inverse_intrinsics(K):
    """Closed-form inverse of upper-triangular intrinsics ``(..., 3, 3)`` (``K[2, 2] == 1``).

    A zero focal length gives inf/NaN entries instead of raising (and so NaN Sampson distances).
    """
    fx, fy, s = K[..., 0, 0], K[..., 1, 1], K[..., 0, 1]
    cx, cy = K[..., 0, 2], K[..., 1, 2]
    Kinv = np.zeros(K.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        Kinv[..., 0, 0] = 1.0 / fx
        Kinv[..., 0, 1] = -s / (fx * fy)
        Kinv[..., 0, 2] = (s * cy - cx * fy) / (fx * fy)
        Kinv[..., 1, 1] = 1.0 / fy
        Kinv[..., 1, 2] = -cy / fy
    Kinv[..., 2, 2] = 1.0
    return Kinv


def fundamental_matrices(rig, pairs):
    """Fundamental matrices of camera pairs, for ideal pixels.

    With the relative pose ``R = R_b R_a^T``, ``t = t_b - R t_a`` (``X_b = R X_a + t``) the
    essential matrix is ``E = [t]_x R`` and ``F = K_b^-T E K_a^-1``, scaled to unit Frobenius norm.
    ``F`` of the pair ``(b, a)`` is the transpose of ``F`` of ``(a, b)``.

    Parameters
    ----------
    rig : Rig
    pairs : (N, 2) int ndarray, camera indices ``(a, b)``

    Returns
    -------
    F : (N, 3, 3) ndarray, ``x_b^T F x_a = 0`` for homogeneous ideal pixels. A pair of cameras
        with the same centre (no baseline, e.g. ``a == b``) gives ``F = 0``, hence NaN Sampson
        distances.
    """
    pairs = np.asarray(pairs)
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"pairs must be (N, 2), got {pairs.shape}")
    if pairs.size and not np.issubdtype(pairs.dtype, np.integer):
        raise ValueError(f"pairs must hold integer camera indices, got dtype {pairs.dtype}")
    pairs = pairs.astype(np.intp, copy=False)
    C = rig.n_cameras
    if pairs.size and (pairs.min() < 0 or pairs.max() >= C):
        raise ValueError(f"pairs must index cameras 0..{C - 1}, got {pairs.min()}..{pairs.max()}")
    a, b = pairs[:, 0], pairs[:, 1]
    Ra, Rb = rig.R[a], rig.R[b]
    R = Rb @ Ra.transpose(0, 2, 1)
    t = rig.t[b] - np.einsum("nij,nj->ni", R, rig.t[a])
    tx = np.zeros((len(pairs), 3, 3))
    tx[:, 0, 1], tx[:, 0, 2] = -t[:, 2], t[:, 1]
    tx[:, 1, 0], tx[:, 1, 2] = t[:, 2], -t[:, 0]
    tx[:, 2, 0], tx[:, 2, 1] = -t[:, 1], t[:, 0]
    Kinv = _inverse_intrinsics(rig.K)
    F = Kinv[b].transpose(0, 2, 1) @ (tx @ R) @ Kinv[a]
    norm = np.sqrt(np.einsum("nij,nij->n", F, F))
    F /= np.where(norm > 0, norm, 1.0)[:, None, None]
    return F


def _check_uv(uv, name):
    uv = np.asarray(uv, dtype=float)
    if uv.ndim < 2 or uv.shape[-1] != 2:
        raise ValueError(f"{name} must be (K, 2), got {uv.shape}")
    return uv


def sampson_px(F, uv_a, uv_b):
    """Sampson distance of every centroid of camera ``a`` against every centroid of camera ``b``.

    Leading batch dimensions broadcast (``F (..., 3, 3)``, ``uv_a (..., Ka, 2)``,
    ``uv_b (..., Kb, 2)``), so many camera pairs padded to the same centroid counts (NaN rows)
    can be scored in one call.

    Parameters
    ----------
    F : (3, 3) ndarray, ``x_b^T F x_a = 0`` (see `fundamental_matrices`)
    uv_a : (Ka, 2) ndarray, ideal pixels of camera ``a``
    uv_b : (Kb, 2) ndarray, ideal pixels of camera ``b``

    Returns
    -------
    d : (Ka, Kb) ndarray, px, not squared. ``d[i, j]`` scores ``uv_a[i]`` against ``uv_b[j]``.
        Where the denominator is 0 (both points at their epipoles, or ``F = 0``) ``d`` is NaN
        (numerator 0) or inf; NaN centroids give NaN. Empty inputs give ``(0, Kb)`` / ``(Ka, 0)``.
    """
    F = np.asarray(F, dtype=float)
    if F.shape[-2:] != (3, 3):
        raise ValueError(f"F must be (3, 3), got {F.shape}")
    uv_a = _check_uv(uv_a, "uv_a")
    uv_b = _check_uv(uv_b, "uv_b")
    Ft = np.swapaxes(F, -1, -2)
    # F x_a (epipolar lines in image b) and F^T x_b (lines in image a), (..., K, 3)
    la = uv_a @ Ft[..., :2, :] + F[..., None, :, 2]
    lb = uv_b @ F[..., :2, :] + F[..., None, 2, :]
    num = la[..., :2] @ np.swapaxes(uv_b, -1, -2)
    num += la[..., 2:3]
    den = (la[..., 0] ** 2 + la[..., 1] ** 2)[..., :, None] \
        + (lb[..., 0] ** 2 + lb[..., 1] ** 2)[..., None, :]
    np.abs(num, out=num)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.sqrt(den, out=den)
        num /= den
    return num


def sampson_px_paired(F, uv_a, uv_b):
    """Sampson distance of chosen correspondences ``uv_a[n] <-> uv_b[n]``, elementwise.

    Parameters
    ----------
    F : (N, 3, 3) or (3, 3) ndarray, one fundamental matrix per correspondence or a shared one
    uv_a : (N, 2) ndarray, ideal pixels in camera ``a`` of each correspondence
    uv_b : (N, 2) ndarray, ideal pixels in camera ``b``

    Returns
    -------
    d : (N,) ndarray, px, not squared; NaN or inf where the denominator is 0 (see `sampson_px`)
    """
    F = np.asarray(F, dtype=float)
    uv_a = np.asarray(uv_a, dtype=float)
    uv_b = np.asarray(uv_b, dtype=float)
    if uv_a.ndim != 2 or uv_a.shape[1] != 2:
        raise ValueError(f"uv_a must be (N, 2), got {uv_a.shape}")
    if uv_b.shape != uv_a.shape:
        raise ValueError(f"uv_b must be {uv_a.shape}, got {uv_b.shape}")
    if F.shape != (3, 3) and F.shape != (len(uv_a), 3, 3):
        raise ValueError(f"F must be ({len(uv_a)}, 3, 3) or (3, 3), got {F.shape}")
    ua, va = uv_a[:, 0], uv_a[:, 1]
    ub, vb = uv_b[:, 0], uv_b[:, 1]
    f = F.reshape(F.shape[:-2] + (9,))
    f00, f01, f02, f10, f11, f12, f20, f21, f22 = (f[..., i] for i in range(9))
    la0 = f00 * ua + f01 * va + f02
    la1 = f10 * ua + f11 * va + f12
    la2 = f20 * ua + f21 * va + f22
    lb0 = f00 * ub + f10 * vb + f20
    lb1 = f01 * ub + f11 * vb + f21
    num = np.abs(ub * la0 + vb * la1 + la2)
    den = la0 * la0 + la1 * la1 + lb0 * lb0 + lb1 * lb1
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / np.sqrt(den)
