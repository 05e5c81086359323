"""The node step of a node over two cameras, compiled whole (one call instead of many small ones).

Half the nodes of a plan join two cameras (level 1). Such a node receives no hypotheses, and
its three phases reduce to one round of 2D+2D over its one camera pair: epipolar candidates
(`match_pairs`), two-ray points (`pair_hypotheses`, with their RMS residual), no
back-projection (no third camera holds a centroid), candidates of one point reduced to one
(`dedupe_close`, best score first), nothing BIG to claim (``min_rays > 2``), and the SMALL
points made one-to-one (`resolve` with ``min_rays = 2``). As the chain of calls of the general
path of `node_step` that cost about 0.45 ms a node whatever its data (measured on thesis-256,
single frames); `pair_round` runs it as one compiled call over the CSR arrays (the compiled
round of `candidates`, then the compiled body of `resolve`), about 20 us, with the same
output, array for array (tests/test_tree.py compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..geometry.triangulate import MIN_ANGLE_DEG, rcond_for_angle, camera_table_of
from .frame import Centroids, Hypotheses
from .candidates import _cent_arrays, _round
from .kernels import owned, resolve_passes, segment_rays

__all__ = ["pair_round"]

_RESOLVE_SLACK, _RESOLVE_FLOOR = 64, 65536
"""As `resolve`: the claim mask is indexed by gid minus the smallest gid when the gids span at
most ``_RESOLVE_SLACK * n + _RESOLVE_FLOOR`` values, else by the rank of the gid."""


def pair_round(cent: Centroids, pair, F, P, sampson_px: float, dedupe_radius_m: float):
    """The SMALL points of a node over camera pair ``(a, b)``: one 2D+2D round, one-to-one.

    The same as, in `node_step` of a node whose children hand up no hypotheses and whose one
    camera pair across the children is `pair` (with ``min_rays > 2``): `round_candidates` over
    that pair, then `resolve` of its output with ``min_rays = 2``.

    Parameters
    ----------
    cent : Centroids, the node's alive centroids (one frame or a batch), in the node's order
        (the first child's, then the second's)
    pair : (2,) int, cameras (a, b), a of the first child
    F : (3, 3) fundamental matrix of the pair, ``x_b^T F x_a = 0`` in ideal pixels
    P : (C, 3, 4) projection matrices (ideal pixels), the rig's
    sampson_px : float, gate on the Sampson error, pixels
    dedupe_radius_m : float, candidates closer than this are one point

    Returns
    -------
    small : Hypotheses, two-ray points, no centroid in two, in `resolve`'s output order
    n_candidates : int, epipolar candidates
    """
    P = owned(P, np.float64)
    ptr, gid, cam, uv, frame, X, rms, n_cand = _pair_round(
        *_cent_arrays(cent), owned(pair, np.int64).reshape(1, 2),
        owned(F, np.float64).reshape(1, 3, 3), len(P), camera_table_of(P),
        rcond_for_angle(MIN_ANGLE_DEG), float(sampson_px), float(dedupe_radius_m))
    return Hypotheses.unchecked(frame, X, rms, ptr, gid, cam, uv), int(n_cand)


@njit(cache=True, nogil=True)
def _pair_round(frame, cam, uv, gid, pairs, F, n_cameras, table, rcond, max_err,
                radius):  # pragma: no cover
    """Compiled body of `pair_round`. Returns the SMALL points as (ptr, gid, cam, uv, frame,
    X, rms) and the number of epipolar candidates."""
    # the round: two cameras hold centroids, so no back-projection (no grid, no pair groups)
    C = n_cameras
    (h_frame, h_X, h_rms, h_ptr, h_gid, h_cam, h_uv), N = _round(
        frame, cam, uv, gid, pairs, F, C, max_err, np.int64(1 << 62), table, rcond,
        np.zeros((C, 3, 4)),
        np.zeros((C, 3)), np.zeros(C), np.zeros(C), np.zeros(3), 1.0, np.ones(3, np.int64),
        np.array([0, C], np.int32), np.arange(C).astype(np.int32), 0.0, 0.0, np.int64(0), radius,
        np.int64(2))
    M = len(h_frame)
    if M == 0:
        return (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32),
                np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), N)
    # resolve(min_rays=2): every centroid in at most one, best score first
    lo, hi = h_gid.min(), h_gid.max()
    if hi - lo + 1 <= _RESOLVE_SLACK * len(h_gid) + _RESOLVE_FLOOR:
        local = h_gid - lo
        taken = np.zeros(hi - lo + 1, np.bool_)
    else:  # compact: the rank of each gid (only equality matters to the claims)
        srt = np.argsort(h_gid)
        local = np.empty(len(h_gid), np.int64)
        G = 0
        for i in range(len(srt)):
            if i > 0 and h_gid[srt[i]] != h_gid[srt[i - 1]]:
                G += 1
            local[srt[i]] = G
        taken = np.zeros(G + 1, np.bool_)
    acc, _, Xr, rmsr, n, rix = resolve_passes(table, rcond, np.int64(1), h_ptr, local,
                                              h_cam.astype(np.int64), h_uv, h_X, h_rms, taken,
                                              np.int64(2), np.int64(64))
    o_ptr, o_gid, o_cam, o_uv = segment_rays(acc, h_ptr, n, rix, h_gid, h_cam, h_uv)
    A = len(acc)
    o_frame = np.empty(A, np.int64)
    o_X = np.empty((A, 3))
    o_rms = np.empty(A)
    for i in range(A):
        h = acc[i]
        o_frame[i] = h_frame[h]
        o_X[i, 0], o_X[i, 1], o_X[i, 2] = Xr[h, 0], Xr[h, 1], Xr[h, 2]
        o_rms[i] = rmsr[h]
    return o_ptr, o_gid, o_cam, o_uv, o_frame, o_X, o_rms, N
