"""Composite stages shared by the centralized reconstructor and the tree's nodes.

Both modes make points the same way from the same inputs: `round_candidates` is one round of
C.1 over a set of camera pairs (the centralized rounds, a node's 2D+2D), and `settle` is the
settling of finished points over a frame's centroids (the end of a centralized frame, the tree's
root). The constants are the tuning both share.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from ..geometry.camera import Rig, project_ideal
from ..geometry.triangulate import covariance_gate, point_information, triangulate
from . import intsets
from .candidates import compiled_round
from .frame import Centroids, Hypotheses, by_frame, concat_hypotheses
from .kernels import (CentroidIndex, absorb, add_rays, carry_hits, concat_ranges, drop_rays,
                      gather_rays, merge_close, reassociate, refine, resolve)
from .params import ReconstructionParams

__all__ = ["GATHER_PASSES", "FIRST_GATHER_FACTOR", "DEDUPE_RADIUS_M", "RECOVERY_PASSES",
           "MERGE_RADIUS_FACTOR", "MERGE_RESIDUAL_FACTOR", "LEND_QUANTILE", "FRAGMENT_QUANTILE",
           "round_candidates", "settle", "take_fragments", "borrow", "take_along_depth",
           "finish_frame"]

GATHER_PASSES = 2
"""Back-projection passes of a 2D+2D candidate: the second from the re-triangulated point."""
FIRST_GATHER_FACTOR = 1.5
"""Radius of the first back-projection of a two-ray candidate (and of a child's hypothesis into
the other child's cameras), in units of distance2d3d_px: a point triangulated from two rays is
less certain than the final fit, so its first search for more rays is wider (1.0 misses the
rays of markers that the centralized reconstructor finds; docs/results.md)."""
DEDUPE_RADIUS_M = 0.01
"""Largest radius within which candidates of one round are reduced to one."""
RECOVERY_PASSES = 2
"""Passes of the root's recovery: C.1 over the centroids that settling set free, then settle."""
MERGE_RADIUS_FACTOR = 3.0
"""Radius of the final merge of split markers, in units of distance3d_m."""
MERGE_RESIDUAL_FACTOR = 2.0
"""A merge may leave no ray further than this times distance2d3d_px (the chi-square test on the
whole fit decides first)."""
LEND_QUANTILE = 0.9
"""`borrow`: a point lends a centroid only when that centroid is an unlikely ray of it: its
squared distance to the point's projection exceeds this quantile of camera_error_px**2 times a
chi-square with 2 degrees of freedom (and the borrower's projection is nearer). Without the
test a marker seen by two cameras would take a third ray from the lender's own marker; the
quantile keeps most true borrowers (docs/results.md)."""
_LEND_CHI2 = float(chi2.ppf(LEND_QUANTILE, 2))  # the quantile itself (scipy: ~75 us a call)


def round_candidates(alive: Centroids, rig: Rig, p: ReconstructionParams, pairs, F, grid):
    """2D+2D: candidates of the camera pairs across the children, gathered and refined.

    One round of the centralized C.1 over `pairs`: Sampson-gated centroid pairs, triangulated,
    back-projected into the node's cameras (the alive table holds no other) with a first radius
    of ``FIRST_GATHER_FACTOR * distance2d3d_px``, reduced to one per cluster of candidates of one
    point, back-projected again from the better position (``GATHER_PASSES`` passes). A pass
    back-projects the candidates that moved since the last one (a candidate that gained nothing
    keeps its position and rays, and the next, smaller radius finds nothing) and
    re-triangulates the ones that gained rays and the ones whose last refinement ran out of
    drops (``max_outlier_drops`` rays dropped): refining any other again would change nothing,
    as `refine` stops at a fit without outliers. The matching runs over groups of pairs of at
    most ``pair_budget`` centroid combinations. One compiled call
    (`candidates.compiled_round`). Returns (Hypotheses, candidates).
    """
    if len(pairs) == 0 or len(alive) < 2:
        return Hypotheses.empty(), 0
    return compiled_round(alive, rig, pairs, F, grid, p.sampson_tol_px, p.pair_budget,
                          FIRST_GATHER_FACTOR * p.distance2d3d_tol_px, p.distance2d3d_tol_px,
                          p.max_outlier_drops, min(p.distance3d_tol_m, DEDUPE_RADIUS_M),
                          GATHER_PASSES)


def settle(points: Hypotheses, cent: Centroids, rig: Rig, params: ReconstructionParams,
           grid=None, every_point=False):
    """The centralized reconstructor's settling of finished points over a frame's centroids.

    Merge split markers (`merge_close`, chi-square test), let the strong points absorb
    centroids near their projections (`absorb`), assign centroids one-to-one (`reassociate`),
    and merge again (the one-to-one assignment can split a marker between two close points).

    Only the *contested* points and the points they reach go through these steps; the others
    are kept as they are. A point is uncontested when, in every camera that may see it, the
    centroids within ``distance2d3d_px`` of its projection are exactly its own rays: no step
    can change it (`absorb` and `reassociate` would give it back the rays it holds; a fragment
    of its marker or a ghost sharing its centroids would project onto them and be contested)
    unless a contested point reaches it, so the holders of every centroid within that radius of
    a contested point's projections are settled too, and the centroids the kept points hold
    are left out of the search. At low noise most points are uncontested: thesis-256 at
    0.25 px, 62 of 844 points are contested at the end of a centralized frame and 23 of 831 at
    the tree's root, and settling takes 30 % less time.

    The statistical tests run at ``params.settling()``: the camera error raised to the one
    measured from the data where that is larger (`measured_error_px`), so that an
    underestimated ``camera_error_px`` does not split markers here.

    Parameters
    ----------
    points : Hypotheses, BIG points (no centroid in two)
    cent : Centroids, every centroid of the frame(s)
    rig : Rig
    params : ReconstructionParams
    grid : VisibilityGrid or None
    every_point : bool, settle every point, contested or not (what the restriction saves is
        measured against this)

    Returns
    -------
    points : Hypotheses, the kept points first (in input order), then the settled ones
    n_merged : int, merges made
    """
    if every_point or len(points) == 0 or len(cent) == 0:
        return _settle_all(points, cent, rig, params, grid)
    p = params.settling()
    index = CentroidIndex(cent, len(rig))
    owner, rows, dist = gather_rays(points, cent, rig, p.distance2d3d_tol_px, grid, skip_held=False,
                                    nearest=False, index=index)
    # holder of each centroid row (-1: free); a centroid is a ray of one point at most
    holder = intsets.lookup(points.ray_gid, points.ray_owner, cent.gid)
    own = holder[rows] == owner
    contested = np.bincount(owner[own], minlength=len(points)) != points.n_rays
    contested[owner[~own]] = True
    if contested.all():
        return _settle_all(points, cent, rig, params, grid, index=index,
                           hits=(owner, rows, dist))
    active = contested.copy()
    reached = holder[rows[contested[owner]]]
    active[reached[reached >= 0]] = True
    # what the whole settling would do to a kept point: reassociate's refinement (its rays
    # unchanged), with the whole-fit test at the settling camera error
    kept = refine(points.take(~active), rig.P, p.distance2d3d_tol_px, max_drop=p.max_outlier_drops,
                  sigma_px=p.camera_error_px)
    kept = kept.take(kept.n_rays >= p.min_rays)
    free = cent.take(~intsets.isin(cent.gid, kept.ray_gid))
    if not active.any():
        return kept, 0
    settled, n = _settle_all(points.take(active), free, rig, params, grid)
    return concat_hypotheses([kept, settled]), n


def _settle_all(points: Hypotheses, cent: Centroids, rig: Rig, params: ReconstructionParams,
                grid=None, index=None, hits=None):
    """`settle` over every point: `hits` (and `index`), when given, are the all-hits
    `gather_rays` of `points` over `cent` at the settling radius."""
    p = params.settling()
    n_merged = 0
    if p.merge_duplicates:
        before_merge = len(points)
        points, n = merge_close(points, rig.P, MERGE_RADIUS_FACTOR * p.distance3d_tol_m,
                                max_residual_px=MERGE_RESIDUAL_FACTOR * p.distance2d3d_tol_px,
                                sigma_px=p.camera_error_px)
        n_merged += n
        if n or len(points) != before_merge:
            hits = None
    index = index if index is not None else CentroidIndex(cent, len(rig))

    def hits_of(hyp, only=None):
        return gather_rays(hyp, cent, rig, p.distance2d3d_tol_px, grid, skip_held=False,
                           nearest=False, index=index, only=only)

    # one search serves both: absorb takes the nearest hits, reassociate all of them for the
    # points absorb left where they were (most), searching again only for those it moved
    # in frame order (`by_frame`: a batch's searches stay within one frame's centroids)
    before, order = by_frame(points, np.arange(len(points)))
    if hits is None or not np.array_equal(order, np.arange(len(points))):
        hits = hits_of(before)
    points, source = absorb(before, cent, rig, p.distance2d3d_tol_px, p.min_rays, grid,
                            p.max_outlier_drops, index=index, hits=hits, return_source=True)
    points, source = by_frame(points, source)
    hits = carry_hits(hits, before, points, source, lambda only: hits_of(points, only))
    points = reassociate(points, cent, rig, p.distance2d3d_tol_px, p.min_rays, grid,
                         p.max_outlier_drops, index=index, sigma_px=p.camera_error_px,
                         hits=hits)
    if p.merge_duplicates:
        points, n = merge_close(points, rig.P, MERGE_RADIUS_FACTOR * p.distance3d_tol_m,
                                max_residual_px=MERGE_RESIDUAL_FACTOR * p.distance2d3d_tol_px,
                                sigma_px=p.camera_error_px)
        n_merged += n
    return points, n_merged


FRAGMENT_QUANTILE = 0.9999
"""`take_fragments`: a strong point takes a centroid within this quantile of its projection's
error (camera_error_px times the square root of a chi-square with 2 degrees of freedom: 4.3
camera errors, against 3 for ``distance2d3d_px``)."""
_FRAGMENT_CHI = float(np.sqrt(chi2.ppf(FRAGMENT_QUANTILE, 2)))
FRAGMENT_HOST_FACTOR = 2
"""`take_fragments`: a point takes centroids from a point with at most 1/this of its rays."""


def take_fragments(points: Hypotheses, cent: Centroids, rig: Rig, params: ReconstructionParams,
                   grid=None):
    """Strong points take back the centroids of their marker that fell outside the gate.

    A marker seen by many cameras has, at ``distance2d3d_px`` (3 camera errors), some of its
    centroids outside the gate of its point (1 % of the views at the gate; a marker seen 40
    times misses one in three frames). Those centroids stay free or make a fragment: a few-ray
    point near the marker, placed by the centroids' errors 15-80 mm from it (ring-64 at 1 px:
    half of the ghosts); free ones make ghosts later (borrowing starts from the free centroids:
    taking only the fragments' centroids, not the free ones, kept most of the ghosts this step
    removes). Here every point with at least ``2 * min_rays`` rays is projected into
    the cameras where it holds no ray and takes the nearest centroid within `FRAGMENT_QUANTILE`
    of its projection error (4.3 camera errors) that is free or held by a point with at most
    1/`FRAGMENT_HOST_FACTOR` of its rays within ``MERGE_RADIUS_FACTOR * distance3d_m`` of it
    (a fragment or a ghost at the marker, not a neighbour); a centroid two points want goes to
    the nearer. A point that took rays is re-triangulated with the outlier test at that gate and
    the whole-fit test at the settling camera error (rays that fail go back); the points that
    lost rays are re-triangulated from the rest and disappear below ``min_rays`` (their other
    centroids go free).

    Returns
    -------
    points : Hypotheses
    n_taken : int, centroids taken
    """
    p = params.settling()
    gate = p.camera_error_px * _FRAGMENT_CHI
    hosts = points.n_rays >= 2 * p.min_rays
    if gate <= 0 or not hosts.any() or len(cent) == 0:
        return points, 0
    # only the cameras holding a centroid that some host could take (free, or held by a point
    # with at most 1/FRAGMENT_HOST_FACTOR of the most rays) are searched: the same hits
    holder = intsets.lookup(points.ray_gid, points.ray_owner, cent.gid)
    most_takeable = int(points.n_rays[hosts].max()) // FRAGMENT_HOST_FACTOR
    takeable = (holder < 0) | (points.n_rays[np.maximum(holder, 0)] <= most_takeable)
    cameras = np.zeros(len(rig), dtype=bool)
    cameras[cent.cam[takeable]] = True
    if not cameras.any():
        return points, 0
    owner, rows, dist = gather_rays(points, cent, rig, gate, grid, cameras=cameras,
                                    skip_held=True, nearest=True, only=hosts)
    if len(owner) == 0:
        return points, 0
    h = holder[rows]
    hh = np.maximum(h, 0)
    near = np.linalg.norm(points.X[hh] - points.X[owner], axis=1) <= \
        MERGE_RADIUS_FACTOR * p.distance3d_tol_m
    weak = points.n_rays[hh] * FRAGMENT_HOST_FACTOR <= points.n_rays[owner]
    ok = (h < 0) | ((h != owner) & near & weak)
    owner, rows, dist = owner[ok], rows[ok], dist[ok]
    if len(owner) == 0:
        return points, 0
    owner, rows = _to_the_nearest(owner, rows, dist)
    gained = np.zeros(len(points), dtype=bool)
    gained[owner] = True
    grown = add_rays(points, owner, cent, rows)
    grown = refine(grown, rig.P, gate, max_drop=p.max_outlier_drops,
                   sigma_px=p.camera_error_px, only=gained)
    # the rays a host kept after its refit (refine keeps every point here: each was
    # triangulated before and gained rays); their former holders lose them
    taker = intsets.lookup(cent.gid[rows], owner, grown.ray_gid)  # one taker per centroid
    wanted = taker >= 0
    kept_by_taker = wanted & (grown.ray_owner == taker)
    taken = grown.ray_gid[kept_by_taker]
    if len(taken) == 0:
        return points, 0
    lose = wanted & ~kept_by_taker & intsets.isin(grown.ray_gid, taken)
    losers = np.zeros(len(grown), dtype=bool)
    losers[grown.ray_owner[lose]] = True
    grown = drop_rays(grown, lose)
    grown = refine(grown, rig.P, p.distance2d3d_tol_px, max_drop=0, only=losers)
    return grown.take(grown.n_rays >= p.min_rays), int(len(taken))


def _to_the_nearest(owner, rows, dist):
    """Candidate takes (point `owner` takes centroid `rows`, at `dist`), each centroid to its
    nearest point: the (owner, rows) kept, by owner (stable)."""
    order = np.lexsort((dist, rows))
    first = np.ones(len(order), dtype=bool)
    first[1:] = rows[order[1:]] != rows[order[:-1]]
    pick = order[first]
    owner, rows = owner[pick], rows[pick]
    sort = np.argsort(owner, kind="stable")
    return owner[sort], rows[sort]


def take_along_depth(points: Hypotheses, cent: Centroids, rig: Rig,
                     params: ReconstructionParams):
    """Points placed from a narrow baseline take the free centroids of their marker.

    A marker seen by a few cameras close together (a ring rig's marker on a subject's far side:
    3-8 rays spanning 7-13 degrees) is placed well across its rays but poorly along them, 15-50
    mm off at 0.5 px. Its centroid in a camera that looks from elsewhere is then further from
    the point's projection than the isotropic gates of `take_fragments` and `borrow` (a few
    camera errors), and stays free. A point is loose when its longest axis of uncertainty
    exceeds ``sqrt(n)`` times its shortest (n rays; `point_information`): its across-ray
    uncertainty is about one camera error over ``sqrt(n)``, so its along-ray uncertainty projects
    to more than one camera error in a camera that looks across. A loose point searches the free
    centroids of the cameras where it holds no ray with its projected covariance: centroid u in
    camera c is within the gate when ``r^T S^-1 r <= chi2_2(FRAGMENT_QUANTILE)``, ``r`` its offset
    from the projection and ``S = J_c cov J_c^T + sigma^2 I``. It takes its nearest
    (Mahalanobis) centroid per camera, a centroid two points want goes to the nearer, and it is
    re-triangulated with the outlier test at the `take_fragments` gate and the whole-fit test
    (taken rays that fail go free again); a point whose refit drops one of the rays it had, or
    that the refit loses, stays as it was.

    Returns
    -------
    points : Hypotheses (those that stayed as they were after the others)
    n_taken : int, centroids the points hold after their refit that they did not hold before
    """
    p = params.settling()
    sigma = p.camera_error_px
    if len(points) == 0 or sigma <= 0:
        return points, 0
    free = np.flatnonzero(~intsets.isin(cent.gid, points.ray_gid))
    if len(free) == 0:
        return points, 0
    info, elongated = point_information(rig.P, points.ray_ptr, points.ray_cam, points.X)
    loose = np.flatnonzero(elongated)
    if len(loose) == 0:
        return points, 0
    cov = sigma ** 2 * np.linalg.inv(info[loose])
    # every (loose point, free centroid of its frame) pair in a camera the point holds no ray
    # of (a batch holds several frames)
    free = free[np.argsort(cent.frame[free], kind="stable")]
    free_frame = cent.frame[free]
    start = np.searchsorted(free_frame, points.frame[loose], side="left")
    count = np.searchsorted(free_frame, points.frame[loose], side="right") - start
    k = np.repeat(np.arange(len(loose)), count)
    rows = free[concat_ranges(start, count)]
    if len(k) == 0:
        return points, 0
    owner, cam = loose[k], cent.cam[rows]
    local = np.full(len(points), -1)
    local[loose] = np.arange(len(loose))
    mine = local[points.ray_owner] >= 0
    holds = np.zeros((len(loose), len(rig)), dtype=bool)
    holds[local[points.ray_owner[mine]], points.ray_cam[mine]] = True
    held = holds[k, cam]
    k, owner, rows, cam = k[~held], owner[~held], rows[~held], cam[~held]
    d2 = covariance_gate(rig.P, points.X[loose], cov, sigma, k, cam, cent.uv[rows])
    inside = d2 <= _FRAGMENT_CHI ** 2
    owner, rows, cam, d2 = owner[inside], rows[inside], cam[inside], d2[inside]
    if len(owner) == 0:
        return points, 0
    # the nearest per (point, camera), then per centroid the nearest point
    order = np.lexsort((d2, cam, owner))
    first = np.ones(len(order), dtype=bool)
    first[1:] = (owner[order[1:]] != owner[order[:-1]]) | (cam[order[1:]] != cam[order[:-1]])
    pick = order[first]
    owner, rows = _to_the_nearest(owner[pick], rows[pick], d2[pick])
    gained = np.zeros(len(points), dtype=bool)
    gained[owner] = True
    grown = add_rays(points, owner, cent, rows)
    refit, kept = refine(grown, rig.P, sigma * _FRAGMENT_CHI, max_drop=p.max_outlier_drops,
                         sigma_px=sigma, only=gained, return_kept=True)
    # a point keeps what it took only when its refit keeps every ray it had: a wrong centroid
    # along its rays that passes the fit while pushing out one of its own is not taken
    # (only the points that took a centroid were refit: the others keep their rays)
    idx = np.flatnonzero(kept)
    which = np.full(len(points), -1)
    which[gained] = np.arange(int(gained.sum()))
    span = int(max(points.ray_gid.max(), cent.gid.max())) + 1
    before = which[points.ray_owner] >= 0
    after = which[idx[refit.ray_owner]] >= 0
    lost = ~intsets.isin(which[points.ray_owner[before]] * span + points.ray_gid[before],
                         which[idx[refit.ray_owner[after]]] * span + refit.ray_gid[after])
    revert = ~kept
    revert[points.ray_owner[before][lost]] = True
    out = concat_hypotheses([refit.take(~revert[idx]), points.take(np.flatnonzero(revert))])
    return out, int(len(out.ray_gid) - len(points.ray_gid))


def borrow(points: Hypotheses, cent: Centroids, rig: Rig, params: ReconstructionParams, pairs, F,
           grid=None, candidates=None):
    """Markers whose rays a stronger point took: a short candidate borrows the centroids it lacks.

    The last step of a frame, after settling and recovery. A marker seen by few cameras whose
    centroid in one camera lies within ``distance2d3d_px`` of another point's projection (a
    marker that camera does not see: occluded, out of range) loses that centroid to the
    stronger point in C.1, and stays below ``min_rays`` with the rest of its centroids, which
    remain free. Here the free centroids are matched again (`round_candidates` over `pairs`);
    each candidate with at least two but fewer than ``min_rays`` rays is back-projected into
    every camera that may see it, takes the nearest centroid within ``distance2d3d_px`` whoever
    holds it, and is re-triangulated with the outlier and whole-fit tests of `refine`.
    Candidates that reach ``min_rays`` are resolved among themselves best score first (C.2);
    one is kept only when every centroid it takes from a point is nearer its own projection than
    that point's and an unlikely ray of that point (`LEND_QUANTILE`), when every such point keeps
    at least ``min_rays`` rays without it (it loses that ray and is re-triangulated), and when it
    is not a fragment of such a point (closer to it than ``MERGE_RADIUS_FACTOR * distance3d_m``).

    Parameters
    ----------
    points : Hypotheses, the frame's points (no centroid in two)
    cent : Centroids, every centroid of the frame
    rig : Rig
    params : ReconstructionParams
    pairs : (P, 2) int64 camera pairs to match the free centroids over
    F : (P, 3, 3) fundamental matrices of `pairs`
    grid : VisibilityGrid or None
    candidates : None, or ``(Hypotheses, frames)`` when the caller has the ``round_candidates``
        of the free centroids over `pairs` of those frames already (a last recovery pass that
        found nothing); the other frames' are made here

    Returns
    -------
    points : Hypotheses, the holders (re-triangulated where they lent a ray) and the new points
    n_borrowed : int, points added
    """
    p = params
    held = intsets.isin(cent.gid, points.ray_gid)
    if np.count_nonzero(~held) < 2 or len(pairs) == 0:
        return points, 0
    if candidates is None:
        free = ~held
    else:
        candidates, known_frames = candidates
        free = ~held & ~intsets.isin(cent.frame, known_frames)
    if np.count_nonzero(free) >= 2:
        made, _ = round_candidates(cent.take(np.flatnonzero(free)), rig, p, pairs, F, grid)
        candidates = made if candidates is None else concat_hypotheses([candidates, made])
    cand = candidates.take((candidates.n_rays >= 2) & (candidates.n_rays < p.min_rays))
    if len(cand) == 0:
        return points, 0
    owner, rows, _ = gather_rays(cand, cent, rig, p.distance2d3d_tol_px, grid)
    lent = held[rows]
    if not lent.any():
        return points, 0
    cand = add_rays(cand, owner, cent, rows)
    cand = refine(cand, rig.P, p.distance2d3d_tol_px, max_drop=p.max_outlier_drops,
                  sigma_px=p.camera_error_px)
    cand, _, _ = resolve(cand.take(cand.n_rays >= p.min_rays), rig.P, p.min_rays)
    if len(cand) == 0:
        return points, 0
    # which point holds each ray of the candidates (-1: a free centroid; a centroid is in one
    # point at most)
    holder = intsets.lookup(points.ray_gid, points.ray_owner, cand.ray_gid)
    is_lent = holder >= 0
    if not is_lent.any():  # nothing to borrow
        return points, 0
    cand_of_ray = cand.ray_owner
    # a lent centroid must fit the borrower better, and the lender (triangulated from its other
    # rays, so that the centroid does not pull it) badly
    lose = intsets.isin(points.ray_gid, cand.ray_gid[is_lent])
    lenders = np.zeros(len(points), dtype=bool)
    lenders[points.ray_owner[lose]] = True
    rest = drop_rays(points, lose).take(lenders)
    X_rest = np.full((len(points), 3), np.nan)
    X_rest[lenders], _ = triangulate(rig.P, rest.ray_ptr, rest.ray_cam, rest.ray_uv)
    d_borrower = np.linalg.norm(project_ideal(cand.X[cand_of_ray], rig.P[cand.ray_cam])
                                - cand.ray_uv, axis=1)
    d_lender = np.linalg.norm(project_ideal(X_rest[np.maximum(holder, 0)], rig.P[cand.ray_cam])
                              - cand.ray_uv, axis=1)
    unlikely = d_lender ** 2 > p.camera_error_px ** 2 * _LEND_CHI2
    misfit = is_lent & ~((d_borrower < d_lender) & unlikely)
    # a holder must keep min_rays; a candidate near its holder is a fragment of that marker
    loss = np.bincount(holder[is_lent], minlength=len(points))
    poor = points.n_rays - loss < p.min_rays
    near = np.zeros(len(cand.ray_gid), dtype=bool)
    if is_lent.any():
        gap = np.linalg.norm(cand.X[cand_of_ray[is_lent]] - points.X[holder[is_lent]], axis=1)
        near[is_lent] = gap < MERGE_RADIUS_FACTOR * p.distance3d_tol_m
    bad = np.zeros(len(cand), dtype=bool)
    bad[cand_of_ray[is_lent & (poor[np.maximum(holder, 0)] | near)]] = True
    bad[cand_of_ray[misfit]] = True
    bad |= np.bincount(cand_of_ray[is_lent], minlength=len(cand)) == 0  # nothing borrowed
    keep = ~bad
    if not keep.any():
        return points, 0
    taken = cand.ray_gid[is_lent & keep[cand_of_ray]]
    lose = intsets.isin(points.ray_gid, taken)
    lenders = np.zeros(len(points), dtype=bool)
    lenders[points.ray_owner[lose]] = True
    points = drop_rays(points, lose)
    redone = refine(points.take(lenders), rig.P, p.distance2d3d_tol_px, max_drop=0)
    points = concat_hypotheses([points.take(~lenders), redone, cand.take(keep)])
    return points, int(keep.sum())


def finish_frame(points: Hypotheses, cent: Centroids, rig: Rig, params: ReconstructionParams,
                 pairs, F, recover, grid=None, small=()):
    """The end of a frame, the same in both modes: settle, recover, take fragments, borrow, take
    along the depth, C.2.

    `settle` the points over the frame's centroids; then up to ``RECOVERY_PASSES`` times,
    ``recover(free)`` makes points from the centroids no point holds (a wrong claim may have
    hidden a marker whose every centroid the settling set free) and the points are settled
    again with them; then `take_fragments`, `borrow` (over `pairs`, reusing the last recovery's
    candidates when it made no point), `take_along_depth`, and C.2 for the SMALL hypotheses when two-ray output is
    wanted (``min_rays_out < min_rays``); the points with ``min_rays_out`` rays or more go out.

    Parameters
    ----------
    points : Hypotheses, BIG points (no centroid in two)
    cent : Centroids, every centroid of the frame (or of the tree's root: the same)
    rig, params, grid : as `settle`
    pairs, F : (P, 2) camera pairs and their (P, 3, 3) fundamental matrices, for `borrow`
    recover : callable(Centroids free) -> (BIG Hypotheses, list of SMALL Hypotheses,
        Hypotheses candidates or None): the mode's C.1 over the free centroids (the centralized
        rounds; the tree's root: one round over every camera pair, resolved)
    small : sequence of Hypotheses, SMALL hypotheses made before (C.2 candidates)

    Returns
    -------
    points : Hypotheses
    small : list of Hypotheses, every SMALL hypothesis made
    stats : dict, ``merged``, ``fragments_taken`` (by `take_fragments` and `take_along_depth`),
        ``borrowed``
    """
    p = params
    points, merged = settle(points, cent, rig, p, grid)
    small = list(small)
    # A batch of frames ends as each of its frames would alone: a frame leaves the recovery
    # when it has fewer than two free centroids or a pass makes no point of it, and only the
    # frames a pass made points of are settled again.
    active = np.unique(cent.frame)
    unchanged, unchanged_frames = [], []  # the candidates of the frames a pass left unchanged
    for _ in range(RECOVERY_PASSES):
        free = ~intsets.isin(cent.gid, points.ray_gid)
        frames, count = np.unique(cent.frame[free], return_counts=True)
        active = np.intersect1d(active, frames[count >= 2])
        if len(active) == 0:
            break
        free = cent.take(np.flatnonzero(free & intsets.isin(cent.frame, active)))
        more, more_small, candidates = recover(free)
        small += more_small
        made = np.unique(more.frame)
        idle = np.setdiff1d(active, made)
        if candidates is not None and len(idle):
            unchanged.append(candidates.take(intsets.isin(candidates.frame, idle)))
            unchanged_frames.append(idle)
        active = made
        if len(made) == 0:
            break
        again = intsets.isin(points.frame, made)
        if again.all():
            points, n = settle(concat_hypotheses([points, more]), cent, rig, p, grid)
        else:
            settled, n = settle(concat_hypotheses([points.take(again), more]),
                                cent.take(intsets.isin(cent.frame, made)), rig, p, grid)
            points = concat_hypotheses([points.take(~again), settled])
        merged += n
    points, taken = take_fragments(points, cent, rig, p, grid)
    known = (concat_hypotheses(unchanged), np.concatenate(unchanged_frames)) if unchanged else None
    points, borrowed = borrow(points, cent, rig, p, pairs, F, grid, candidates=known)
    points, along = take_along_depth(points, cent, rig, p)
    taken += along
    if p.rays_out < p.min_rays and small:
        extra, _, _ = resolve(concat_hypotheses(small), rig.P, p.rays_out, points.ray_gid)
        points = concat_hypotheses([points, extra])
    points = points.take(points.n_rays >= p.rays_out)
    return points, small, {"merged": merged, "fragments_taken": taken, "borrowed": borrowed}
