"""Bright blobs of one IR image: threshold, connected components, weighted centroids, filters.

Every function is pure and vectorized over pixels (`scipy.ndimage.label` for the components,
`numpy.bincount` over the labelled foreground for the per-blob sums); none changes its input.

Images are (H, W) arrays of grey levels (any integer or float dtype); ``x`` is the column and
``y`` the row, pixel centres at integer coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["DetectionParams", "Blobs", "to_gray", "auto_threshold", "detect_blobs",
           "always_on_mask", "MAD_TO_SIGMA", "AUTO_SAMPLE_STEP"]

MAD_TO_SIGMA = 1.4826          # sigma of a normal distribution per median absolute deviation
AUTO_SAMPLE_STEP = 4           # the automatic threshold looks at every 4th row and column
_LUMA = np.array([0.299, 0.587, 0.114])   # ITU-R BT.601 weights of R, G, B
_EIGHT = np.ones((3, 3), dtype=bool)      # 8-connectivity: diagonal neighbours join a blob
_PIXEL_VARIANCE = 1.0 / 12.0   # variance of a uniform unit square along each axis, px^2


@dataclass(frozen=True)
class DetectionParams:
    """What counts as a marker in an image.

    Attributes
    ----------
    threshold : float or None, grey level a pixel must exceed to be foreground; None: automatic
        per image (`auto_threshold`: median + ``k_sigma`` robust noise sigmas)
    k_sigma : float > 0, noise sigmas above the background of the automatic threshold
    min_area_px, max_area_px : int, a blob's pixel count must lie in [min, max]
    min_roundness : float in [0, 1], smallest minor/major axis ratio of a blob's pixels
        (1: round; 0.5: twice as long as wide)
    min_intensity : float >= 0, smallest sum over a blob of (grey level - threshold): drops
        dim specks (a lossy codec's ringing beside a marker); 0 keeps every blob
    """

    threshold: float | None = None
    k_sigma: float = 6.0
    min_area_px: int = 2
    max_area_px: int = 2000
    min_roundness: float = 0.5
    min_intensity: float = 0.0

    def __post_init__(self):
        if self.threshold is not None and not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {self.threshold}")
        if not (math.isfinite(self.k_sigma) and self.k_sigma > 0):
            raise ValueError(f"k_sigma must be > 0, got {self.k_sigma}")
        if self.min_area_px < 1:
            raise ValueError(f"min_area_px must be >= 1, got {self.min_area_px}")
        if self.max_area_px < self.min_area_px:
            raise ValueError(f"max_area_px ({self.max_area_px}) must be >= min_area_px "
                             f"({self.min_area_px})")
        if not 0.0 <= self.min_roundness <= 1.0:
            raise ValueError(f"min_roundness must be in [0, 1], got {self.min_roundness}")
        if not (math.isfinite(self.min_intensity) and self.min_intensity >= 0):
            raise ValueError(f"min_intensity must be >= 0, got {self.min_intensity}")


@dataclass(frozen=True, eq=False)
class Blobs:
    """The blobs kept in one image, and how many each filter rejected.

    Attributes
    ----------
    uv : (K, 2) float64 ndarray, intensity-weighted centroids, px (x column, y row)
    area_px : (K,) int64 ndarray, pixels of each blob
    intensity : (K,) float64 ndarray, sum over the blob of (grey level - threshold)
    roundness : (K,) float64 ndarray, minor/major axis ratio of the blob's pixels, in (0, 1]
    threshold : float, the grey level used
    too_small, too_large, too_dim, not_round : int, blobs each filter rejected (area first,
        then intensity, then roundness)
    """

    uv: np.ndarray
    area_px: np.ndarray
    intensity: np.ndarray
    roundness: np.ndarray
    threshold: float
    too_small: int = 0
    too_large: int = 0
    too_dim: int = 0
    not_round: int = 0

    def __len__(self):
        return len(self.uv)


def to_gray(image):
    """One grey level per pixel.

    Parameters
    ----------
    image : (H, W), (H, W, 3) or (H, W, 4) ndarray; RGB(A) as image and video readers give it

    Returns
    -------
    gray : (H, W) ndarray; `image` itself when 2D, the first channel when R, G and B are equal
        (a grey image or video stored as colour: exact, dtype kept), else the BT.601 luma
        (float64); alpha is ignored
    """
    image = np.asarray(image)
    if image.ndim == 2:
        return image
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    rgb = image[..., :3]
    if np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2]):
        return rgb[..., 0]
    return rgb @ _LUMA


def _check_image(image):
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"image must be (H, W), got {image.shape}")
    if image.dtype.kind not in "iuf":
        raise ValueError(f"image must hold numbers, got dtype {image.dtype}")
    return image


def auto_threshold(image, k_sigma=6.0):
    """Automatic foreground threshold of an IR image: ``median + k_sigma * sigma``.

    The background level is the median grey level and the noise sigma is 1.4826 times the
    median absolute deviation from it (robust to the few bright marker pixels), both over
    every 4th row and column. For integer images sigma is at least 1 grey level (the
    quantization step), so that a clipped black background (MAD 0) does not make every
    non-zero pixel foreground.

    Parameters
    ----------
    image : (H, W) ndarray, grey levels
    k_sigma : float, noise sigmas above the background

    Returns
    -------
    threshold : float, grey levels
    """
    image = _check_image(image)
    sample = image[::AUTO_SAMPLE_STEP, ::AUTO_SAMPLE_STEP].astype(np.float64)
    background = float(np.median(sample))
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(sample - background)))
    if image.dtype.kind in "iu":
        sigma = max(sigma, 1.0)
    return background + k_sigma * sigma


def _threshold_of(image, params: DetectionParams) -> float:
    if params.threshold is not None:
        return float(params.threshold)
    return auto_threshold(image, params.k_sigma)


def _check_mask(mask, shape):
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise ValueError(f"mask must be {shape} like the image, got {mask.shape}")
    return mask.astype(bool, copy=False)


def detect_blobs(image, params: DetectionParams = DetectionParams(), mask=None) -> Blobs:
    """The marker blobs of one image.

    Pixels brighter than the threshold (and not masked) are foreground; 8-connected foreground
    pixels form a blob. A blob's centroid is the mean pixel position weighted by its grey level
    minus the threshold, so that a blob's light, not the flat background under it, sets the
    weights: for a symmetric spot the truncation at the threshold is symmetric and the centroid
    unbiased. Blobs outside [min_area_px, max_area_px] pixels, then blobs dimmer than
    `min_intensity`, then blobs less round than `min_roundness`, are dropped and counted.

    Roundness is sqrt(lambda_min / lambda_max) of the covariance of the blob's pixel squares
    (each pixel a uniform unit square, so a one-pixel blob is round).

    Parameters
    ----------
    image : (H, W) ndarray, grey levels
    params : DetectionParams
    mask : (H, W) bool ndarray or None, True where pixels are ignored (static reflections)

    Returns
    -------
    Blobs, in label order (raster order of each blob's first pixel)
    """
    image = _check_image(image)
    mask = _check_mask(mask, image.shape)
    threshold = _threshold_of(image, params)
    foreground = image > threshold
    if mask is not None:
        foreground &= ~mask
    labels, n = ndimage.label(foreground, structure=_EIGHT)
    if n == 0:
        return Blobs(np.empty((0, 2)), np.empty(0, np.int64), np.empty(0), np.empty(0), threshold)

    flat = np.flatnonzero(labels)
    lab = labels.ravel()[flat]
    row, col = np.divmod(flat, image.shape[1])
    row = row.astype(np.float64)
    col = col.astype(np.float64)
    w = image.ravel()[flat].astype(np.float64) - threshold

    def per_blob(values=None):
        return np.bincount(lab, weights=values, minlength=n + 1)[1:]

    area = per_blob().astype(np.int64)
    weight = per_blob(w)
    uv = np.stack([per_blob(w * col) / weight, per_blob(w * row) / weight], axis=1)

    # shape from the unweighted pixel moments, about each blob's first pixel (small numbers)
    first = np.zeros(n + 1, dtype=np.int64)
    first[lab[::-1]] = flat[::-1]      # the lowest flat index of every label
    r0, c0 = np.divmod(first[1:], image.shape[1])
    dc = col - c0[lab - 1]
    dr = row - r0[lab - 1]
    mc, mr = per_blob(dc) / area, per_blob(dr) / area
    cxx = per_blob(dc * dc) / area - mc * mc + _PIXEL_VARIANCE
    cyy = per_blob(dr * dr) / area - mr * mr + _PIXEL_VARIANCE
    cxy = per_blob(dc * dr) / area - mc * mr
    half_trace = 0.5 * (cxx + cyy)
    spread = np.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy ** 2)
    roundness = np.sqrt(np.maximum(half_trace - spread, 0.0) / (half_trace + spread))

    small = area < params.min_area_px
    large = area > params.max_area_px
    sized = ~small & ~large
    dim = sized & (weight < params.min_intensity)
    bright = sized & ~dim
    round_enough = roundness >= params.min_roundness
    keep = bright & round_enough
    return Blobs(uv[keep], area[keep], weight[keep], roundness[keep], threshold,
                 too_small=int(small.sum()), too_large=int(large.sum()),
                 too_dim=int(dim.sum()), not_round=int((bright & ~round_enough).sum()))


def always_on_mask(images, params: DetectionParams = DetectionParams(), grow_px=2):
    """Mask of static reflections: the pixels that are foreground in every one of `images`.

    Markers move and leave a pixel within a few frames; a reflection (or a lamp, or a marker
    that never moves) stays. The mask is grown by `grow_px` pixels (8-connected dilation) so
    that the dimmer halo around a reflection does not survive as a ring of small blobs.

    Parameters
    ----------
    images : (N, H, W) ndarray or sequence of N (H, W) ndarrays, grey levels, N >= 1
    params : DetectionParams, whose threshold (fixed or automatic per image) defines foreground
    grow_px : int >= 0

    Returns
    -------
    mask : (H, W) bool ndarray, True where pixels are ignored
    """
    if grow_px < 0:
        raise ValueError(f"grow_px must be >= 0, got {grow_px}")
    on = None
    for image in images:
        image = _check_image(image)
        foreground = image > _threshold_of(image, params)
        if on is None:
            on = foreground
        elif foreground.shape != on.shape:
            raise ValueError(f"images must share one shape, got {on.shape} and "
                             f"{foreground.shape}")
        else:
            on &= foreground
    if on is None:
        raise ValueError("always_on_mask needs at least one image")
    if grow_px and on.any():
        on = ndimage.binary_dilation(on, structure=_EIGHT, iterations=grow_px)
    return on
