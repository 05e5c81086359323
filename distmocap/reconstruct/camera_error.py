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
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Rig, project_ideal
from .frame import Centroids, concat_hypotheses
from .params import ReconstructionParams

__all__ = ["CameraError", "measure_camera_error", "resolve_camera_error", "AUTO_FRAMES",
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
    """

    rig_px: float | None
    per_camera_px: np.ndarray
    rays: np.ndarray
    points: int
    frames: int
    passes: int
    configured_px: float | None = None
    used_px: float = float("nan")

    def to_dict(self, names) -> dict:
        return {"camera_error_px": self.used_px, "measured_px": self.rig_px,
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

    ``"auto"`` takes the measured rig value (at least ``FLOOR_PX``). A configured value is kept,
    but when the measured one differs by more than ``DISAGREEMENT`` times, one warning line
    names both. When nothing can be measured (too few well-supported points), ``"auto"`` takes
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
        if error.rig_px is not None:
            params = params.model_copy(update={"measured_error_px": error.rig_px})
        if error.rig_px is not None and not (1 / DISAGREEMENT <= configured / error.rig_px
                                             <= DISAGREEMENT):
            logger.warning("camera_error_px = %.3g px is configured, but %.3g px is measured "
                           "from the first %d frames (%d points): the thresholds follow the "
                           "configured value; \"auto\" would use the measured one", configured,
                           error.rig_px, error.frames, error.points)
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
    return params.resolved(error.used_px), error
