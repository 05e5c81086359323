"""Re-triangulation of hypotheses from their rays, dropping outlier rays (the per-ray gate
and the chi-square test of the whole fit)."""

from __future__ import annotations

import functools

import numpy as np
from scipy.stats import chi2

from ...geometry.triangulate import rms_residual, triangulate_dropping
from ..frame import Hypotheses, concat_hypotheses
from .csr import drop_rays

__all__ = ["FIT_QUANTILE", "refine"]

FIT_QUANTILE = 0.999
"""Quantile of the chi-square test on a point's whole fit (see `refine`)."""


def refine(hyp: Hypotheses, P, outlier_px, max_drop=2, refine_passes=1, sigma_px=None,
           fit_quantile=FIT_QUANTILE, only=None, return_kept=False):
    """Re-triangulate every hypothesis from all its rays, dropping outlier rays.

    While a hypothesis has more than two rays and its worst ray's reprojection error exceeds
    `outlier_px`, that ray is dropped and the point re-triangulated (at most `max_drop` times).
    When `sigma_px` (the centroid error) is given, the whole fit is tested too: a point whose
    sum of squared residuals exceeds the `fit_quantile` quantile of sigma_px**2 times a
    chi-square with 2n - 3 degrees of freedom (n rays) is not one marker seen n times; it drops
    its worst ray the same way (a neighbour's centroid taken within the radius, typically).
    Hypotheses that cannot be triangulated are removed.

    `only` ((H,) bool) restricts the work to the flagged hypotheses; the others must be refined
    already (X, rms_px and rays as this function would leave them) and are kept as they are,
    in place: the result is that of refining all of them.

    Returns
    -------
    Hypotheses with updated X and rms_px, in input order; with `return_kept` also kept, (H,)
    bool: which input hypotheses they are
    """
    out = _refine_kept(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile, only)
    ok = np.all(np.isfinite(out.X), axis=1)
    if not ok.all():
        out = out.take(ok)
    return (out, ok) if return_kept else out


def _refine_kept(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile, only):
    """`refine` without the removal of the points that cannot be triangulated (NaN rows)."""
    if len(hyp) == 0:
        return hyp
    if only is None or np.all(only):
        return _refine_all(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile)
    idx = np.flatnonzero(only)
    if len(idx) == 0:
        return hyp
    part = hyp.take(idx)
    done = _refine_all(part, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile)
    if done.ray_ptr[-1] == part.ray_ptr[-1]:  # no ray dropped: same CSR, new positions
        X, rms = hyp.X.copy(), hyp.rms_px.copy()
        X[idx], rms[idx] = done.X, done.rms_px
        return Hypotheses.unchecked(hyp.frame, X, rms, hyp.ray_ptr, hyp.ray_gid, hyp.ray_cam,
                                    hyp.ray_uv)
    rest = np.flatnonzero(~np.asarray(only, dtype=bool))
    return concat_hypotheses([hyp.take(rest), done]).take(
        np.argsort(np.concatenate([rest, idx]), kind="stable"))


def _refine_all(hyp, P, outlier_px, max_drop, refine_passes, sigma_px, fit_quantile):
    """`_refine_kept` of every hypothesis."""
    fit_limit = None
    if sigma_px is not None:
        fit_limit = _fit_limit(float(sigma_px), float(fit_quantile), int(hyp.n_rays.max()))
    X, res, keep = triangulate_dropping(P, hyp.ray_ptr, hyp.ray_cam, hyp.ray_uv, outlier_px,
                                        max_drop, fit_limit, refine=refine_passes)
    if not keep.all():
        hyp = drop_rays(hyp, ~keep)
        res = res[keep]
    rms = rms_residual(res, hyp.ray_ptr)
    return Hypotheses.unchecked(hyp.frame, X, rms, hyp.ray_ptr, hyp.ray_gid, hyp.ray_cam,
                                hyp.ray_uv)


@functools.lru_cache(maxsize=64)
def _fit_limit(sigma_px, fit_quantile, max_rays):
    """Largest sum of squared residuals (px**2) of one marker seen by n = 0..max_rays rays:
    the `fit_quantile` quantile of sigma_px**2 times a chi-square with 2n - 3 degrees of
    freedom. Cached (the quantiles cost about 75 us a call): callers must not modify it."""
    n = np.arange(max_rays + 1)
    return sigma_px ** 2 * chi2.ppf(fit_quantile, np.maximum(2 * n - 3, 1))


