"""Trajectories: each frame's points linked to the live tracks, streaming, with a bounded lag.

A pure state machine (frames in, finished frames out; no clock, no file):

``push(frame, X)``
    predicts every live track to ``frame`` (`kalman.predict`, constant velocity), finds the
    candidate (track, point) pairs inside the gate (a k-d tree over the points, radius from each
    track's innovation covariance), links them one-to-one at the least summed squared
    Mahalanobis distance (`distmocap.assignment.sparse_assignment`: Hungarian per connected
    component), corrects the linked tracks (`kalman.update`), starts a track at every point left
    over and ends the tracks missing for more than ``max_gap_frames``. A track found again after
    a gap of at most ``max_gap_frames`` keeps its id, and the frames it missed get *bridged*
    samples (linear interpolation between the samples around the gap), flagged as such.
    Returns the frames that are now final: frame ``frame - lag_frames`` and any older ones.

``flush()``
    returns every frame still held (end of the stream). A trajectory that the end of the stream
    cut short is judged on what it could show: one seen in every frame from its start to the
    last frame is kept even with fewer than ``min_track_frames`` samples (a 2-frame capture
    keeps its markers; a ghost in the very last frames is kept too).

A frame is final ``lag_frames = max(max_gap_frames, min_track_frames - 1)`` frames after it
arrived: by then every gap that ends within the bridge limit has been bridged, and a point's
track has had ``min_track_frames`` chances to show it is a marker. A point whose track has fewer
than ``min_track_frames`` samples by then is *rejected* (a short-lived ghost): its track id is
-1 and ``rejected`` says so. Its track may still grow later; its later samples are then kept.

The point error of the filter (``point_error_mm``) is re-estimated from the data as the run goes:
over the last ``FIT_SAMPLES`` consecutive samples of every track that has them, the residuals of
a least-squares quadratic in time (one per axis: a marker's acceleration changes little within
50 ms at 100 Hz) have ``FIT_SAMPLES - 3`` degrees of freedom per axis; the median over tracks of
their mean square, scaled to the mean, smoothed over frames, is the point variance. Never below
``MIN_POINT_ERROR_M``. (The innovations would not do: their expected size includes the
prediction's variance, which the filter computes from the very point error it estimates.)
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..assignment import sparse_assignment
from . import kalman

__all__ = ["MIN_POINT_ERROR_M", "TrackedFrame", "Tracker"]

MIN_POINT_ERROR_M = 0.0002
"""Smallest point error the filter assumes (0.2 mm), metres."""
CHI2_3_999 = 16.266
"""Chi-square quantile, 3 degrees of freedom, p = 0.999: the gate."""
FRAGMENT = -2
"""Track id of a point judged a fragment of a tracked marker (while its frame is pending)."""
CANDIDATES = 3
"""Points each track considers (its nearest, inside its gate): two markers and a ghost near
one prediction at once are the most the assignment needs to resolve."""
FIT_SAMPLES = 5
"""Consecutive samples of a track whose quadratic fit measures the point error."""
LEARN_EVERY_FRAMES = 5
"""How often the point error is re-estimated, frames."""
CHI2_3_MEDIAN = 2.366
"""Median of chi-square with 3 degrees of freedom."""
OUTLIER_SIGMA = 1.5
"""A linked point further than this many standard deviations (per axis) from its prediction
corrects its track as a point of larger error would (`Tracker._robust_error`)."""


def _fit_residual_operator(n: int) -> np.ndarray:
    """(n, n) matrix taking n equally spaced samples to the residuals of their least-squares
    quadratic."""
    t = np.arange(n) - (n - 1) / 2.0
    A = np.stack([np.ones(n), t, t * t], axis=1)
    return np.eye(n) - A @ np.linalg.solve(A.T @ A, A.T)


_FIT_RESIDUAL = _fit_residual_operator(FIT_SAMPLES)
_CHI2_6_MEDIAN_OVER_MEAN = 0.8909  # median of chi-square(6) / 6


def _lookup(ids_sorted: np.ndarray, X: np.ndarray, query: np.ndarray) -> tuple:
    """Rows of `X` (n, 3) by id: `ids_sorted` (n,) ascending, `query` (q,) ids. Returns
    (found (q,) bool, positions (q, 3), NaN where not found)."""
    out = np.full((len(query), 3), np.nan)
    if not len(ids_sorted) or not len(query):
        return np.zeros(len(query), bool), out
    pos = np.minimum(np.searchsorted(ids_sorted, query), len(ids_sorted) - 1)
    found = ids_sorted[pos] == query
    out[found] = X[pos[found]]
    return found, out


def _lookup_frame(pending, query: np.ndarray) -> tuple:
    """The points of a pending frame by track id (`_lookup`); its points with no track are
    never found."""
    if pending.by_track is None:  # its tracks are final once linked: sorted once
        order = np.argsort(pending.track, kind="stable")
        pending.by_track = (pending.track[order], pending.X[order])
    return _lookup(*pending.by_track, query)


def _pair_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distances (a, b) between the points `A` (a, 3) and `B` (b, 3), axis by axis (a sum
    over a last axis of 3 is slow in numpy)."""
    d2 = (A[:, None, 0] - B[None, :, 0]) ** 2
    d2 += (A[:, None, 1] - B[None, :, 1]) ** 2
    d2 += (A[:, None, 2] - B[None, :, 2]) ** 2
    return np.sqrt(d2)


def _others(n: int, taken: np.ndarray) -> np.ndarray:
    """0..n-1 without `taken` (distinct), ascending."""
    free = np.ones(n, bool)
    free[taken] = False
    return np.flatnonzero(free)


@dataclass(frozen=True, eq=False)
class TrackedFrame:
    """One final frame.

    Attributes
    ----------
    frame : int
    track : (N,) int64, track id of each of the frame's points, in the order they were pushed;
        -1 for a rejected point
    rejected : (N,) bool, the point's track was too short-lived (a ghost, most likely)
    bridged_X : (M, 3) float64, positions of the bridged samples of this frame, metres: the
        samples interpolated across a gap, and those that replace a spike
    bridged_track : (M,) int64, their track ids
    spike : (N,) bool, the point lay far off its trajectory's course between the frames around
        it (`Tracker._spikes`): its track id is -1 and its trajectory's sample this frame is a
        bridged one, interpolated between its neighbours
    """

    frame: int
    track: np.ndarray
    rejected: np.ndarray
    bridged_X: np.ndarray
    bridged_track: np.ndarray
    spike: np.ndarray


class _Pending:
    """A frame not final yet: its points, the track of each, the bridged samples so far."""

    __slots__ = ("frame", "X", "track", "bridged", "by_track")

    def __init__(self, frame, X, track):
        self.frame = frame
        self.X = X
        self.track = track
        self.bridged: list = []  # (track id, position (3,))
        self.by_track = None     # (track ids ascending, their points), see `_lookup_frame`


class Tracker:
    """The tracker (see the module docstring).

    Parameters
    ----------
    rate_hz : float, frames per second of the capture
    max_gap_frames : int >= 0, longest gap a track survives and bridges, frames
    min_track_frames : int >= 1, samples a track needs by the time a frame is final for its
        points to be kept
    point_error_mm : float > 0, the points' error the filter starts from, millimetres
    accel_m_s2 : float > 0, the unmodelled acceleration of a marker (one standard deviation)
    birth_speed_m_s : float > 0, how fast a new track may move (one standard deviation)
    fragment_mm : float >= 0, a point this close to a point of an established track is a
        fragment of the same marker (rejected, no new track), millimetres: the markers'
        diameter
    rescue_mm : float >= 0, an established track whose gate holds no point takes a point left
        over at most this far from its prediction, and nearer to it than to any other track's
        (`_rescue`), millimetres; 0: never
    """

    def __init__(self, rate_hz: float, max_gap_frames: int = 2, min_track_frames: int = 3,
                 point_error_mm: float = 2.0, accel_m_s2: float = 50.0,
                 birth_speed_m_s: float = 2.0, fragment_mm: float = 10.0,
                 rescue_mm: float = 30.0):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.max_gap_frames = int(max_gap_frames)
        self.min_track_frames = int(min_track_frames)
        self.lag_frames = max(self.max_gap_frames, self.min_track_frames - 1)
        self.point_error_m = max(float(point_error_mm) / 1000.0, MIN_POINT_ERROR_M)
        self.accel_m_s2 = float(accel_m_s2)
        self.birth_speed_m_s = float(birth_speed_m_s)
        self.fragment_m = float(fragment_mm) / 1000.0
        self.rescue_m = float(rescue_mm) / 1000.0
        # the live tracks, struct of arrays
        self._id = np.zeros(0, np.int64)
        self._p = np.zeros((0, 3))
        self._v = np.zeros((0, 3))
        self._P = np.zeros((0, 2, 2))
        self._last = np.zeros(0, np.int64)   # frame of the last sample
        self._hist = np.zeros((0, FIT_SAMPLES, 3))  # the last samples (m), oldest first
        self._run = np.zeros(0, np.int64)    # consecutive samples up to the last one
        self._n = np.zeros(0, np.int64)      # samples so far
        self._born = np.zeros(0, np.int64)   # frame of the first sample
        self._next_id = 0
        self._dead: dict = {}                # ended track id -> (samples, last frame)
        self._pending: deque = deque()
        self._last_frame: int | None = None
        # the trajectories' measured samples of the last final frame (ids ascending), for
        # `_spikes`
        self._final_frame: int | None = None
        self._final_ids = np.zeros(0, np.int64)
        self._final_X = np.zeros((0, 3))
        # variance per axis of a sample's offset from the midpoint of its neighbours, m²
        # (`_spikes`): the model's until measured
        self.curve_var_m2 = (1.5 * self.point_error_m ** 2
                             + (0.5 * self.accel_m_s2 / self.rate_hz ** 2) ** 2)

    # -- the stream --------------------------------------------------------------------------

    def push(self, frame: int, X) -> list:
        """Add the points `X` (N, 3) (metres) of `frame` (increasing); returns the frames that
        became final (a list of `TrackedFrame`, oldest first)."""
        frame = int(frame)
        if self._last_frame is not None and frame <= self._last_frame:
            raise ValueError(f"frames must increase: {frame} after {self._last_frame}")
        self._last_frame = frame
        X = np.asarray(X, dtype=float).reshape(-1, 3)
        track = self._link(frame, X)
        self._pending.append(_Pending(frame, X, track))
        out = []
        while self._pending and self._pending[0].frame <= frame - self.lag_frames:
            out.append(self._final(self._pending.popleft()))
        return out

    def flush(self) -> list:
        """Every frame still held, final now (the end of the stream)."""
        out = []
        while self._pending:
            out.append(self._final(self._pending.popleft(), ending=True))
        return out

    # -- linking -----------------------------------------------------------------------------

    def _link(self, frame, X) -> np.ndarray:
        gap = frame - self._last
        alive = gap <= self.max_gap_frames + 1
        self._keep(alive)
        gap = gap[alive]
        N, T = len(X), len(self._id)
        track = np.full(N, -1, np.int64)
        matched_t = np.zeros(0, np.int64)
        matched_x = np.zeros(0, np.int64)
        if T and N:
            p, _, P = kalman.predict(self._p, self._v, self._P, gap / self.rate_hz,
                                     self.accel_m_s2)
            S = P[:, 0, 0] + self.point_error_m ** 2
            # the CANDIDATES nearest points of each prediction within the widest gate, then
            # each track's own gate
            k = min(CANDIDATES, N)
            dist, near = cKDTree(X).query(p, k=k, distance_upper_bound=float(
                np.sqrt(CHI2_3_999 * S.max())))
            dist, near = dist.reshape(T, k), near.reshape(T, k)
            inside = dist ** 2 <= (CHI2_3_999 * S)[:, None]
            rows = np.repeat(np.arange(T), k)[inside.ravel()]
            cols = near.ravel()[inside.ravel()]
            if len(rows):
                # the negative log-likelihood of each link (up to a constant): the squared
                # Mahalanobis distance plus the log of the gate's volume, so that a young track
                # (a wide gate: any point looks near) does not outbid an established one
                d2 = dist.ravel()[inside.ravel()] ** 2 / S[rows]
                cost = d2 + 3.0 * np.log(S[rows] / S[rows].min())
                chosen = sparse_assignment(rows, cols, cost, T, N)
                matched_t, matched_x = rows[chosen], cols[chosen]
            matched_t, matched_x, error_m = self._rescue(p, X, matched_t, matched_x)
            if len(matched_t):
                error_m = self._robust_error(p[matched_t], P[matched_t], X[matched_x], error_m)
                self._bridge(matched_t, X[matched_x], frame)
                p2, v2, P2 = kalman.update(p[matched_t], self._v[matched_t], P[matched_t],
                                           X[matched_x], error_m)
                self._p[matched_t], self._v[matched_t], self._P[matched_t] = p2, v2, P2
                consecutive = self._last[matched_t] == frame - 1
                self._run[matched_t] = np.where(consecutive, self._run[matched_t] + 1, 1)
                self._hist[matched_t, :-1] = self._hist[matched_t, 1:]
                self._hist[matched_t, -1] = X[matched_x]
                if frame % LEARN_EVERY_FRAMES == 0:
                    self._learn_point_error(matched_t[self._run[matched_t] >= FIT_SAMPLES])
                self._last[matched_t] = frame
                self._n[matched_t] += 1
                track[matched_x] = self._id[matched_t]
        born = _others(N, matched_x)
        if len(born) and len(matched_x):
            # a point left over next to a point an established track took is a fragment of the
            # same marker (two markers cannot lie closer than their diameter): no new track
            held = matched_x[self._n[matched_t] >= self.min_track_frames]
            if len(held):
                d, _ = cKDTree(X[held]).query(X[born], distance_upper_bound=self.fragment_m)
                fragment = np.isfinite(d)
                track[born[fragment]] = FRAGMENT
                born = born[~fragment]
        if len(born):
            ids = np.arange(self._next_id, self._next_id + len(born))
            self._next_id += len(born)
            self._id = np.concatenate([self._id, ids])
            self._p = np.concatenate([self._p, X[born]])
            self._v = np.concatenate([self._v, np.zeros((len(born), 3))])
            self._P = np.concatenate([self._P, kalman.initial_covariance(
                len(born), self.point_error_m, self.birth_speed_m_s)])
            self._last = np.concatenate([self._last, np.full(len(born), frame)])
            hist = np.zeros((len(born), FIT_SAMPLES, 3))
            hist[:, -1] = X[born]
            self._hist = np.concatenate([self._hist, hist])
            self._run = np.concatenate([self._run, np.ones(len(born), np.int64)])
            self._n = np.concatenate([self._n, np.ones(len(born), np.int64)])
            self._born = np.concatenate([self._born, np.full(len(born), frame)])
            track[born] = ids
        return track

    def _robust_error(self, p, P, z, error_m):
        """Each link's measurement error for the update, inflated for an outlying point: one
        whose innovation exceeds `OUTLIER_SIGMA` standard deviations (per axis) is taken as if
        it were one standard deviation off (its error inflated to match), so that a point a
        few millimetres off (a marker seen by few cameras, a ray set that changed) moves the
        track less and does not throw its velocity, and the next prediction stays on the
        marker. (p, P: the predictions; z: their points; error_m: the errors so far.)"""
        e2 = ((z - p) ** 2).sum(axis=1) / 3.0
        S = P[:, 0, 0] + error_m ** 2
        outlying = e2 > OUTLIER_SIGMA ** 2 * S
        if not outlying.any():
            return error_m
        inflated = np.sqrt(np.maximum(e2 - P[:, 0, 0], error_m ** 2))
        return np.where(outlying, inflated, error_m)

    def _rescue(self, p, X, matched_t, matched_x):
        """Second chance for an established track whose point fell outside its gate: linked
        one-to-one to a point near its prediction, within `rescue_m` and within half the
        distance to the nearest other established track's prediction (so that the point is
        nearer to it than to any other marker): a point left over, or one a young track
        (fewer than ``min_track_frames`` samples) took, which then loses it (a young track
        beside an established one that lost its point is most likely a fragment of that
        marker: a split point started it, and it would take turns with the established one).
        Returns the links and each link's measurement error for the filter's update (the
        point error; `_robust_error` then makes a far point move the track less).

        The gate is the filter's chi-square test at the median point error; a marker seen by
        few cameras, or whose set of rays changed, comes out several millimetres from where
        its track predicts it, and without this its track would end and a new one start on
        the same marker (an identity switch)."""
        error = np.full(len(matched_t), self.point_error_m)
        T = len(self._id)
        if not self.rescue_m or len(matched_t) == T or T < 2:
            return matched_t, matched_x, error
        established = self._n >= self.min_track_frames
        free_t = _others(T, matched_t)
        free_t = free_t[established[free_t]]
        young = matched_x[~established[matched_t]]
        if len(matched_x) == len(X) and not len(young):
            return matched_t, matched_x, error
        free_x = np.concatenate([_others(len(X), matched_x), young])
        markers = np.flatnonzero(established)
        if not len(free_t) or not len(free_x) or len(markers) < 2:
            return matched_t, matched_x, error
        # few tracks lost their point and few points are free: all pairs, no k-d trees
        pf = p[free_t]
        to_markers = _pair_distances(pf, p[markers])
        to_markers[np.arange(len(free_t)), np.searchsorted(markers, free_t)] = np.inf  # itself
        radius = np.minimum(self.rescue_m, 0.5 * to_markers.min(axis=1))
        d = _pair_distances(pf, X[free_x])
        rows, cols = np.nonzero(d <= radius[:, None])
        d = d[rows, cols]
        if not len(rows):
            return matched_t, matched_x, error
        chosen = sparse_assignment(rows, cols, d ** 2, len(free_t), len(free_x))
        taken = free_x[cols[chosen]]
        gone = np.zeros(len(X), bool)
        gone[taken] = True
        kept = ~gone[matched_x]
        return (np.concatenate([matched_t[kept], free_t[rows[chosen]]]),
                np.concatenate([matched_x[kept], taken]),
                np.full(int(kept.sum()) + len(chosen), self.point_error_m))

    def _keep(self, alive):
        """Keep the tracks `alive`; the others end (their sample counts are kept while a frame
        that holds them may be pending)."""
        if self._dead and self._pending:
            oldest = self._pending[0].frame
            self._dead = {t: v for t, v in self._dead.items() if v[1] >= oldest}
        if alive.all():
            return
        for t, n, last in zip(self._id[~alive].tolist(), self._n[~alive].tolist(),
                              self._last[~alive].tolist()):
            self._dead[t] = (n, last)
        self._id, self._p, self._v = self._id[alive], self._p[alive], self._v[alive]
        self._P, self._last, self._n = self._P[alive], self._last[alive], self._n[alive]
        self._born = self._born[alive]
        self._hist, self._run = self._hist[alive], self._run[alive]

    def _bridge(self, rows, X, frame):
        """Bridged samples for the tracks `rows` found again at `frame` after a gap."""
        last = self._last[rows]
        gap = np.flatnonzero(frame - last > 1)
        for r, x, f0 in zip(rows[gap].tolist(), X[gap], last[gap].tolist()):
            x0 = self._hist[r, -1]  # its last sample (the new one is not in yet)
            for f in range(f0 + 1, frame):
                w = (f - f0) / (frame - f0)
                pending = self._pending_of(f)
                if pending is not None:
                    pending.bridged.append((int(self._id[r]), (1.0 - w) * x0 + w * x))

    def _pending_of(self, frame):
        for p in reversed(self._pending):
            if p.frame == frame:
                return p
            if p.frame < frame:
                return None
        return None

    def _learn_point_error(self, rows):
        """Re-estimate the point error from the tracks `rows`, each with `FIT_SAMPLES`
        consecutive samples (module docstring)."""
        if len(rows) < 8:
            return
        r = _FIT_RESIDUAL @ self._hist[rows]
        ms = (r * r).sum(axis=(1, 2)) / (3.0 * (FIT_SAMPLES - 3))
        estimate = max(float(np.median(ms)) / _CHI2_6_MEDIAN_OVER_MEAN, MIN_POINT_ERROR_M ** 2)
        self.point_error_m = float(np.sqrt(0.7 * self.point_error_m ** 2 + 0.3 * estimate))

    # -- final frames ------------------------------------------------------------------------

    def _final(self, pending: _Pending, ending: bool = False) -> TrackedFrame:
        """`pending` made final (it has left the queue: the frames after it are still there)."""
        track = pending.track.copy()
        rejected = ~self._confirmed(track, ending)
        track[rejected] = -1
        bt, bx = np.zeros(0, np.int64), np.zeros((0, 3))
        if pending.bridged:  # a bridged sample belongs to a trajectory seen again: confirmed?
            bt = np.array([t for t, _ in pending.bridged], np.int64)
            bx = np.array([x for _, x in pending.bridged], float).reshape(-1, 3)
            kept = self._confirmed(bt, ending)
            bt, bx = bt[kept], bx[kept]
        spike, mid = self._spikes(pending.frame, pending.X, track)
        if spike.any():
            bt = np.concatenate([bt, track[spike]])
            bx = np.concatenate([bx, mid])
            track[spike] = -1
        # the next frame's spike test compares with this frame's measured samples only (not
        # with an interpolated one: across a gap it can lie far off the marker's course)
        ids = track[track >= 0]
        order = np.argsort(ids, kind="stable")
        self._final_frame, self._final_ids = pending.frame, ids[order]
        self._final_X = pending.X[track >= 0][order]
        return TrackedFrame(pending.frame, track, rejected, bx, bt, spike)

    def _spikes(self, frame, X, track):
        """Which points of `frame` (final now) are spikes, and the samples that replace them.

        A trajectory's sample with a measured sample in the frame before (final, a point of
        the reconstruction: neither a spike nor a bridged sample) and in the frame after is
        tested against the midpoint of those two:
        its offset ``d`` follows, per axis, the point error of three samples and the
        trajectory's acceleration, variance ``curve_var_m2`` (measured: the median of ``|d|²``
        over the frame's trajectories, scaled by the median of chi-square(3)), so ``|d|² /
        curve_var_m2`` is chi-square with 3 degrees of freedom for a sample on its course. A
        sample beyond the gate's quantile (p = 0.999) is a spike (a marker that lost rays or
        got a wrong one for a frame) unless the next sample lies further off its own
        neighbours' midpoint (then the next one is the spike, and this sample's offset is
        half of it) or is not there (which one is the spike is not known then). A spike is
        replaced by the midpoint. Returns (spike (N,) bool, the
        replacing positions (S, 3))."""
        spike = np.zeros(len(X), bool)
        if self._final_frame != frame - 1 or not self._pending or not len(X):
            return spike, np.zeros((0, 3))
        nxt = self._pending[0]
        if nxt.frame != frame + 1:
            return spike, np.zeros((0, 3))
        rows = np.flatnonzero(track >= 0)
        ids = track[rows]
        has_prev, x_prev = _lookup(self._final_ids, self._final_X, ids)
        has_next, x_next = _lookup_frame(nxt, ids)
        both = has_prev & has_next
        rows, ids, x_prev, x_next = rows[both], ids[both], x_prev[both], x_next[both]
        if not len(rows):
            return spike, np.zeros((0, 3))
        x = X[rows]
        mid = 0.5 * (x_prev + x_next)
        d2 = ((x - mid) ** 2).sum(axis=1)
        if len(d2) >= 8:
            measured = float(np.median(d2)) / CHI2_3_MEDIAN
            self.curve_var_m2 = 0.7 * self.curve_var_m2 + 0.3 * max(
                measured, 1.5 * MIN_POINT_ERROR_M ** 2)
        far = d2 > CHI2_3_999 * self.curve_var_m2
        if far.any():
            # the next sample's own offset, from this sample and the one after it; without
            # the one after it, which of the two is the spike is not known: neither is
            if len(self._pending) > 1 and self._pending[1].frame == frame + 2:
                has2, x2 = _lookup_frame(self._pending[1], ids[far])
            else:
                has2, x2 = np.zeros(int(far.sum()), bool), np.zeros((int(far.sum()), 3))
            d2_next = np.full(int(far.sum()), np.inf)
            d2_next[has2] = ((x_next[far][has2] - 0.5 * (x[far][has2] + x2[has2])) ** 2
                             ).sum(axis=1)
            far[np.flatnonzero(far)[d2_next > d2[far]]] = False
        spike[rows[far]] = True
        return spike, mid[far]

    def _confirmed(self, track, ending: bool) -> np.ndarray:
        """Whether each track id's trajectory is long-lived enough to keep (a fragment never
        is); at the end of the stream a trajectory cut short by it counts too (`flush`)."""
        ok = (self._samples_of(track) >= self.min_track_frames) & (track != FRAGMENT)
        if ending and not ok.all():
            whole = self._id[(self._last == self._last_frame) &
                             (self._n == self._last_frame - self._born + 1)]
            ok |= np.isin(track, whole)
        return ok

    def _samples_of(self, track) -> np.ndarray:
        """Samples so far of each track id (those no longer live: their final count)."""
        if not len(track):
            return np.zeros(0, np.int64)
        # live ids are ascending (new ids are appended, ends keep the order)
        pos = np.minimum(np.searchsorted(self._id, track), max(len(self._id) - 1, 0))
        n = np.zeros(len(track), np.int64)
        hit = self._id[pos] == track if len(self._id) else np.zeros(len(track), bool)
        n[hit] = self._n[pos[hit]]
        for i in np.flatnonzero(~hit):
            n[i] = self._dead.get(int(track[i]), (0, 0))[0]
        return n
