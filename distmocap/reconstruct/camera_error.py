"""The cameras' centroid error, measured from the data (``camera_error_px = "auto"``).

A user rarely knows the centroid error of a camera system to a factor of two, and every
threshold of the reconstructor is a multiple of it. So before a run the error is measured from
its first frames:

1. Reconstruct the first ``AUTO_FRAMES`` frames centralized with a conservative camera error
   (``FIRST_GUESS_PX``, or the calibration's image errors when larger): wide thresholds let a
   marker gather all its rays, so that its points are whole, not fragments.
2. Take the well-supported points (at least ``MEASURE_MIN_RAYS`` rays, fewer on small rigs) and
   the reprojection residuals of their rays. A point fitted to ``n`` rays (``2n`` residual
   components, 3 coordinates fitted) leaves residuals smaller than the centroid errors: each
   squared residual is scaled by ``n / (n - 1.5)``. For a Gaussian error of standard deviation
   ``s`` on each axis the squared distance is ``s^2`` times a chi-square with 2 degrees of
   freedom, whose median is ``2 ln 2``: ``s = sqrt(median / (2 ln 2))``. The median ignores the
   rays of a wrong association and the tail that the outlier test cut.
3. Repeat with the measured value until it moves less than ``CONVERGED`` (at most
   ``AUTO_PASSES`` passes): a first guess below the truth cuts the residual distribution and
   reads low, the next pass with wider thresholds reads closer.

The rig's value is the median over every ray; it sets the thresholds of every mode (the
resolved parameters are the same numbers for the centralized, tree and distributed modes). Each
camera's value is the median over its own rays, shrunk toward its prior with the weight of
``PRIOR_RAYS`` rays: the calibration's image error where it states one (`Rig.image_error`),
else the rig's value; a camera with no measured ray takes its prior. The per-camera values are
reported; the thresholds use the rig's value.

During the run `CameraErrorMonitor` goes on measuring it on every frame's points, over the
whole run and over the recent frames, and says when the recent value leaves the one the
thresholds use by more than ``DISAGREEMENT`` times (a camera knocked, a lens fogged, lighting
changed); the summary reports both.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Rig, project_ideal
from .frame import Centroids, concat_hypotheses
from .params import ReconstructionParams

__all__ = ["CameraError", "CameraErrorMonitor", "measure_camera_error", "resolve_camera_error",
           "untruncated_sigma", "MONITOR_HALF_LIFE_FRAMES", "AUTO_FRAMES",
           "FIRST_GUESS_PX", "FLOOR_PX", "MEASURE_MIN_RAYS", "PRIOR_RAYS", "DISAGREEMENT"]

logger = logging.getLogger(__name__)

AUTO_FRAMES = 3
"""Frames reconstructed to measure the camera error (the first ones with centroids)."""
ENOUGH_POINTS = 600
"""Fewer frames are used when they hold this many well-supported points."""
FIRST_GUESS_PX = 1.0
"""Camera error of the first measuring pass: wide thresholds, whole points."""
AUTO_PASSES = 3
"""Most measuring passes."""
CONVERGED = 0.1
"""Relative change of the measured value that ends the passes."""
MEASURE_MIN_RAYS = 6
"""Rays of a well-supported point; on rigs where fewer than ``MIN_POINTS`` points have that
many, points with 4 rays or more are used."""
MIN_POINTS = 20
"""Fewest measured points for a measurement."""
PRIOR_RAYS = 30
"""Weight of a camera's prior in its value, in rays."""
DISAGREEMENT = 1.5
"""A configured camera error further than this factor from the measured one is warned about."""
FLOOR_PX = 0.01
"""Smallest camera error "auto" uses. Centroid detectors do not locate a blob better than a
few hundredths of a pixel; a noise-free (simulated) rig measures 1e-13 px, rounding error, at
which the chi-square tests of the fits compare rounding errors and drop true rays."""
_CHI2_2_MEDIAN = 2.0 * math.log(2.0)


@dataclass
class CameraError:
    """What the measurement found.

    Attributes
    ----------
    rig_px : float or None, the rig's camera error (None: too few points to measure)
    per_camera_px : (C,) ndarray, each camera's value (its prior where it has no ray)
    rays : (C,) int ndarray, measured rays per camera
    points : int, measured points
    frames : int, frames reconstructed for it
    passes : int
    configured_px : float or None, the value the configuration gave (None: "auto")
    used_px : float, the camera error the run uses
    outlier_px : float, the outlier limit of a ray the run uses (``distance2d3d_px``)
    """

    rig_px: float | None
    per_camera_px: np.ndarray
    rays: np.ndarray
    points: int
    frames: int
    passes: int
    configured_px: float | None = None
    used_px: float = float("nan")
    outlier_px: float = float("inf")

    def to_dict(self, names) -> dict:
        return {"camera_error_px": self.used_px, "measured_px": self.rig_px,
                "outlier_px": self.outlier_px,
                "configured_px": self.configured_px, "frames": self.frames,
                "points": self.points, "passes": self.passes,
                "per_camera_px": {n: round(float(v), 4) for n, v in
                                  zip(names, self.per_camera_px)},
                "rays_per_camera": {n: int(r) for n, r in zip(names, self.rays)}}


def _residuals(points, P):
    """Dof-corrected squared reprojection residuals (R,) and the camera of each ray (R,)."""
    n = np.diff(points.ray_ptr)
    owner = np.repeat(np.arange(len(points)), n)
    uv = project_ideal(points.X[owner], P[points.ray_cam])
    r2 = np.sum((uv - points.ray_uv) ** 2, axis=1)
    r2 *= (n / (n - 1.5))[owner]
    ok = np.isfinite(r2)
    return r2[ok], points.ray_cam[ok]


def _sigma(r2) -> float:
    return float(math.sqrt(np.median(r2) / _CHI2_2_MEDIAN))


def measure_camera_error(rig: Rig, frames, params: ReconstructionParams,
                         guess_px: float | None = None) -> CameraError:
    """Measure the rig's and each camera's centroid error from a few frames' centroids.

    Parameters
    ----------
    rig : Rig
    frames : list of Centroids, the frames to measure on (the first ones of a run)
    params : ReconstructionParams, the run's other parameters (``camera_error_px`` ignored)
    guess_px : float or None, the first pass's camera error (default: the larger of
        ``FIRST_GUESS_PX`` and the calibration's largest stated image error)

    Returns
    -------
    CameraError (``rig_px`` None when fewer than ``MIN_POINTS`` points are well supported)
    """
    from .centralized import CentralizedReconstructor

    prior = np.asarray(rig.image_error, dtype=float)
    if guess_px is None:
        stated = prior[np.isfinite(prior)]
        guess_px = max(FIRST_GUESS_PX, float(stated.max()) if len(stated) else 0.0)
    frames = [f for f in frames if len(f)]
    C = len(rig)
    sigma = float(guess_px)
    grid = None
    r2 = cam = None
    points_n = passes = 0
    for passes in range(1, AUTO_PASSES + 1):
        rec = CentralizedReconstructor(rig, params.resolved(sigma), grid=grid)
        grid = rec.grid
        found = []
        for f in frames:
            try:
                found.append(rec.reconstruct(f).points)
            except Exception as exc:  # noqa: BLE001 - the run itself logs that frame lost
                if passes == 1:
                    logger.warning("camera error: frame %d could not be reconstructed to "
                                   "measure it (%s: %s); measured without it", int(f.frame[0]),
                                   type(exc).__name__, str(exc).splitlines()[0] if str(exc)
                                   else "")
        points = concat_hypotheses(found) if found else None
        if points is None or len(points) == 0:
            break
        n = np.diff(points.ray_ptr)
        need = MEASURE_MIN_RAYS if np.count_nonzero(n >= MEASURE_MIN_RAYS) >= MIN_POINTS else 4
        points = points.take(n >= need)
        points_n = len(points)
        if points_n < MIN_POINTS:
            r2 = None
            break
        r2, cam = _residuals(points, rig.P)
        measured = _sigma(r2)
        moved = abs(measured - sigma) / sigma
        sigma = measured
        if moved < CONVERGED:
            break
    if r2 is None:
        fallback = np.where(np.isfinite(prior), prior, np.nan)
        return CameraError(None, fallback, np.zeros(C, np.int64), points_n, len(frames), passes)
    rig_px = sigma
    rays = np.bincount(cam, minlength=C)
    prior_c = np.where(np.isfinite(prior), prior, rig_px)
    per_camera = prior_c.copy()
    order = np.argsort(cam, kind="stable")
    starts = np.concatenate([[0], np.cumsum(rays)])
    for c in np.flatnonzero(rays):
        own = r2[order[starts[c]:starts[c + 1]]]
        s2 = np.median(own) / _CHI2_2_MEDIAN
        k = len(own)
        per_camera[c] = math.sqrt((k * s2 + PRIOR_RAYS * prior_c[c] ** 2) / (k + PRIOR_RAYS))
    return CameraError(rig_px, per_camera, rays, points_n, len(frames), passes)


def first_frames(rig: Rig, centroids_path, count: int = AUTO_FRAMES) -> list:
    """The first `count` frames with centroids of a centroid file, as reconstructor tables."""
    from ..io.centroids import iter_centroids
    from .frame import centroids_from_frame

    out = []
    for cf in iter_centroids(centroids_path, rig):
        if len(cf.cam):
            out.append(centroids_from_frame(cf.frame, cf.cam, cf.uv, rig))
            if len(out) >= count:
                break
    return out


def resolve_camera_error(params: ReconstructionParams, rig: Rig, frames,
                         fallback_px: float | None = None):
    """The run's parameters with the camera error in pixels, and what was measured.

    ``"auto"`` takes the measured rig value (at least ``FLOOR_PX``). A configured value is kept
    when it is at most ``DISAGREEMENT`` times below the measured one (an overestimate widens the
    gates, a cautious choice; one warning line names both values when it is more than
    ``DISAGREEMENT`` times above); further below, the measured value is used instead, with one
    warning line naming both: an underestimate makes every gate too tight and splits markers
    into fragments (docs/results.md, ring rigs, the misestimate rows). When nothing can be measured (too few well-supported points), ``"auto"`` takes
    the median of the calibration's stated image errors, else `fallback_px` (default
    ``FIRST_GUESS_PX / 4``), with a warning.

    Parameters
    ----------
    params : ReconstructionParams
    rig : Rig
    frames : list of Centroids (see `first_frames`)

    Returns
    -------
    params : ReconstructionParams, resolved
    error : CameraError
    """
    configured = None if params.is_auto else float(params.camera_error_px)
    error = measure_camera_error(rig, frames, params)
    error.configured_px = configured
    if configured is not None:
        error.used_px = configured
        measured = error.rig_px
        if measured is not None:
            params = params.model_copy(update={"measured_error_px": measured})
        if measured is not None and configured * DISAGREEMENT < measured:
            # an underestimate splits markers into fragments (every gate too tight); the data
            # say the error is larger, so the thresholds follow them
            error.used_px = measured
            logger.warning("camera_error_px = %.3g px is configured, but %.3g px is measured "
                           "from the first %d frames (%d points): the thresholds use the "
                           "measured value (a configured value below the measured one by more "
                           "than %gx splits markers)", configured, measured, error.frames,
                           error.points, DISAGREEMENT)
            params = params.model_copy(update={"camera_error_px": measured})
        elif measured is not None and configured > DISAGREEMENT * measured:
            logger.warning("camera_error_px = %.3g px is configured, but %.3g px is measured "
                           "from the first %d frames (%d points): the thresholds follow the "
                           "configured value; \"auto\" would use the measured one", configured,
                           measured, error.frames, error.points)
        error.outlier_px = params.distance2d3d_tol_px
        return params, error
    if error.rig_px is not None:
        error.used_px = max(error.rig_px, FLOOR_PX)
    else:
        stated = rig.image_error[np.isfinite(rig.image_error)]
        if len(stated):
            error.used_px = float(np.median(stated))
            why = "the calibration's image errors"
        else:
            error.used_px = float(fallback_px if fallback_px is not None
                                  else FIRST_GUESS_PX / 4)
            why = "the default"
        logger.warning("camera_error_px = \"auto\": too few well-supported points in the first "
                       "%d frames (%d) to measure it; %.3g px from %s", error.frames,
                       error.points, error.used_px, why)
    params = params.resolved(error.used_px)
    error.outlier_px = params.distance2d3d_tol_px
    return params, error


MONITOR_HALF_LIFE_FRAMES = 100
"""Frames after which a frame's residuals weigh half in the monitor's recent estimate (1 s at
100 Hz)."""
MONITOR_POINTS = 64
"""Well-supported points a frame gives the monitor at most (every k-th: about 600 rays a frame,
90,000 in the recent weight; the cost stays that of a few hundred rays a frame)."""
MONITOR_MIN_RAYS = 200
"""Rays (decayed weight) the recent estimate needs before it is compared with the value used."""
_R2_EDGES = np.geomspace(1e-8, 1e4, 241)
"""Bin edges of the monitor's histograms of squared residuals, px^2 (about 9 % wide in px)."""


def untruncated_sigma(median_r2: float, gate_px: float) -> float:
    """The camera error whose residuals, cut at `gate_px`, have the median squared residual
    `median_r2` (px^2).

    A ray further than the outlier limit from its point's projection was dropped, so the kept
    residuals are a truncated Rayleigh distribution: for an error ``s`` per axis the median of
    the kept squared residuals is ``-2 s^2 ln(1 - (1 - exp(-g^2 / 2 s^2)) / 2)``, which grows
    with ``s`` toward ``g^2 / 2``. Without a gate (``inf``) it is ``2 s^2 ln 2``. Returns inf
    when the median is at that bound (the error is beyond the gate's reach).
    """
    if not np.isfinite(gate_px):
        return math.sqrt(median_r2 / _CHI2_2_MEDIAN)
    g2 = gate_px * gate_px

    def median_of(s):
        return -2.0 * s * s * math.log(1.0 - 0.5 * (1.0 - math.exp(-g2 / (2.0 * s * s))))

    lo = math.sqrt(median_r2 / _CHI2_2_MEDIAN)  # the untruncated reading: a lower bound
    if median_r2 >= 0.499 * g2:
        return float("inf")
    hi = lo
    while median_of(hi) < median_r2:
        hi *= 2.0
        if hi > 1e3 * gate_px:
            return float("inf")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if median_of(mid) < median_r2:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _histogram_median(counts, edges) -> float:
    """Median of a histogram (counts over bins `edges`), interpolated within its bin."""
    total = counts.sum()
    if total <= 0:
        return float("nan")
    cum = np.cumsum(counts)
    b = int(np.searchsorted(cum, 0.5 * total))
    before = cum[b - 1] if b else 0.0
    frac = (0.5 * total - before) / counts[b] if counts[b] > 0 else 0.5
    return float(edges[b] * (edges[b + 1] / edges[b]) ** frac)  # log-uniform within the bin


class CameraErrorMonitor:
    """The camera error measured on every frame of a run as it goes (events in, lines out).

    Each frame's points (from any mode: the same points give the same figures) feed the
    dof-corrected squared reprojection residuals of their well-supported points' rays (as
    `measure_camera_error` reads them; at most ``MONITOR_POINTS`` points a frame, evenly spread) into per-camera histograms: one over the whole run, one
    whose weights halve every ``MONITOR_HALF_LIFE_FRAMES`` frames (the recent error). The
    residuals were cut at the outlier limit (`gate_px`) when the points were made, so the
    readings are corrected for that truncation (`untruncated_sigma`). The first time the recent
    error leaves ``[used / DISAGREEMENT, used * DISAGREEMENT]`` (with at least
    ``MONITOR_MIN_RAYS`` rays of weight), `observe` returns one line that names the frame and
    both values. The thresholds stay those of the run's start: every mode reconstructs with the
    same numbers, and the distributed nodes have theirs from their start.

    Parameters
    ----------
    rig : Rig
    used_px : float, the camera error the run's thresholds use
    gate_px : float, the outlier limit of a ray (``distance2d3d_px``), pixels
    """

    def __init__(self, rig: Rig, used_px: float, gate_px: float):
        self._P = rig.P
        self.used_px = float(used_px)
        self.gate_px = float(gate_px)
        C, B = len(rig), len(_R2_EDGES) - 1
        self._min_rays = MEASURE_MIN_RAYS if C >= 2 * MEASURE_MIN_RAYS else 4
        self._run = np.zeros((C, B))
        self._recent = np.zeros(B)
        self._decay = 0.5 ** (1.0 / MONITOR_HALF_LIFE_FRAMES)
        self.frames = 0
        self.points = 0
        self.drift_frame = None
        self.drift_px = None

    def observe(self, frame: int, points) -> str | None:
        """Take one frame's points; returns a warning line the first time the recent error
        disagrees with the value used, else None."""
        self.frames += 1
        self._recent *= self._decay
        if len(points) == 0:
            return None
        strong = np.flatnonzero(np.diff(points.ray_ptr) >= self._min_rays)
        if len(strong) == 0:
            return None
        strong = points.take(strong[::-(-len(strong) // MONITOR_POINTS)])
        self.points += len(strong)
        r2, cam = _residuals(strong, self._P)
        b = np.clip(np.searchsorted(_R2_EDGES, r2) - 1, 0, len(_R2_EDGES) - 2)
        B = len(_R2_EDGES) - 1
        self._run += np.bincount(cam * B + b, minlength=self._run.size).reshape(self._run.shape)
        self._recent += np.bincount(b, minlength=B)
        if self.drift_frame is not None or self._recent.sum() < MONITOR_MIN_RAYS:
            return None
        recent = self.recent_px()
        # below the floor "auto" uses is no disagreement (a noise-free rig reads rounding error)
        if 1.0 / DISAGREEMENT <= max(recent, FLOOR_PX) / self.used_px <= DISAGREEMENT:
            return None
        self.drift_frame, self.drift_px = int(frame), float(recent)
        return (f"camera error: from frame {frame} the points measure {recent:.3g} px over the "
                f"last ~{MONITOR_HALF_LIFE_FRAMES} frames, {recent / self.used_px:.2g}x the "
                f"{self.used_px:.3g} px the thresholds use (set camera_error_px, or rerun with "
                f"\"auto\" from there)")

    def recent_px(self) -> float:
        """The camera error of the recent frames, pixels (nan before any ray)."""
        return untruncated_sigma(_histogram_median(self._recent, _R2_EDGES), self.gate_px)

    def run_px(self, camera: int | None = None) -> float:
        """The camera error over the whole run, of the rig or of one camera (nan: no ray)."""
        counts = self._run.sum(axis=0) if camera is None else self._run[camera]
        return untruncated_sigma(_histogram_median(counts, _R2_EDGES), self.gate_px)

    def to_dict(self, names) -> dict:
        rays = self._run.sum(axis=1)
        return {"rig_px": _rounded(self.run_px()), "recent_px": _rounded(self.recent_px()),
                "frames": self.frames, "points": self.points,
                "per_camera_px": {n: _rounded(self.run_px(c)) for c, n in enumerate(names)
                                  if rays[c] > 0},
                "drift_frame": self.drift_frame, "drift_px": _rounded(self.drift_px)}


def _rounded(x):
    return None if x is None or not np.isfinite(x) else round(float(x), 4)
