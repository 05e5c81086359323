"""A constant-velocity Kalman filter for many 3D trajectories at once (pure, vectorized).

Model, per trajectory and per axis (x, y, z independent, the same noise on each):
state ``(p, v)`` in metres and metres per second, ``p' = p + v dt``, ``v' = v``, with white
acceleration noise of spectral density ``accel_m_s2**2`` (the discrete process noise
``Q = accel² [[dt⁴/4, dt³/2], [dt³/2, dt²]]``), measurement ``z = p + e`` with ``e`` of standard
deviation ``point_error_m``. The three axes share one 2 x 2 covariance per trajectory (same
model, same updates), so a bank of T trajectories is ``p (T,3)``, ``v (T,3)`` and ``P (T,2,2)``.

Gate: the squared Mahalanobis distance of a point to a trajectory's prediction,
``|z - p|² / S`` with ``S = P[0,0] + point_error²`` (per axis), follows chi-square with 3 degrees
of freedom for the right point.
"""

from __future__ import annotations

import numpy as np

__all__ = ["gate_distance2", "initial_covariance", "predict", "update"]


def initial_covariance(n: int, point_error_m: float, speed_m_s: float) -> np.ndarray:
    """Covariance of `n` new trajectories born from one point: position as measured, velocity
    unknown up to `speed_m_s` (one standard deviation). Returns (n, 2, 2)."""
    P = np.zeros((n, 2, 2))
    P[:, 0, 0] = point_error_m ** 2
    P[:, 1, 1] = speed_m_s ** 2
    return P


def predict(p: np.ndarray, v: np.ndarray, P: np.ndarray, dt: np.ndarray | float,
            accel_m_s2: float) -> tuple:
    """Predict `dt` seconds ahead.

    Parameters
    ----------
    p, v : (T, 3) positions (m) and velocities (m/s)
    P : (T, 2, 2) shared per-axis covariances
    dt : float or (T,) seconds
    accel_m_s2 : float, standard deviation of the unmodelled acceleration

    Returns
    -------
    p, v, P : predicted, new arrays
    """
    dt = np.broadcast_to(np.asarray(dt, dtype=float), (len(p),))
    q = accel_m_s2 ** 2
    p2 = p + v * dt[:, None]
    P2 = np.empty_like(P)
    a, b, d = P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]
    # F P F^T with F = [[1, dt], [0, 1]], plus Q
    P2[:, 0, 0] = a + 2.0 * dt * b + dt * dt * d + q * dt ** 4 / 4.0
    P2[:, 0, 1] = P2[:, 1, 0] = b + dt * d + q * dt ** 3 / 2.0
    P2[:, 1, 1] = d + q * dt * dt
    return p2, v.copy(), P2


def gate_distance2(p: np.ndarray, P: np.ndarray, z: np.ndarray,
                   point_error_m: float) -> np.ndarray:
    """Squared Mahalanobis distance of points `z` (E, 3) to predictions `p` (E, 3) with
    covariances `P` (E, 2, 2), pair by pair. Returns (E,)."""
    S = P[:, 0, 0] + point_error_m ** 2
    return np.einsum("ij,ij->i", z - p, z - p) / S


def update(p: np.ndarray, v: np.ndarray, P: np.ndarray, z: np.ndarray,
           point_error_m: float) -> tuple:
    """Correct predictions with their measured points `z` (T, 3). Returns p, v, P (new)."""
    S = P[:, 0, 0] + point_error_m ** 2
    k0 = P[:, 0, 0] / S
    k1 = P[:, 1, 0] / S
    r = z - p
    p2 = p + k0[:, None] * r
    v2 = v + k1[:, None] * r
    P2 = np.empty_like(P)
    P2[:, 0, 0] = (1.0 - k0) * P[:, 0, 0]
    P2[:, 0, 1] = P2[:, 1, 0] = (1.0 - k0) * P[:, 0, 1]
    P2[:, 1, 1] = P[:, 1, 1] - k1 * P[:, 0, 1]
    return p2, v2, P2
