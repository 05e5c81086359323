"""Synthetic IR camera images: markers as blurred bright disks at sub-pixel positions.

What a camera of a passive-marker system sees: a dark background, each retro-reflective marker a
small disk (its image through the lens), softened by the optics, plus sensor noise. Used to test
`distmocap.detect` against known positions (the disk centre is the true centroid) and to make
sample videos. Pixel convention of `distmocap.detect`: x the column, y the row, pixel centres at
integer coordinates.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["render_spots"]


def render_spots(size, uv, radius_px, peak, *, blur_px=1.0, background=0.0, noise_sigma=0.0,
                 rng=None, supersample=8, dtype=np.uint8):
    """One image of bright disks on a flat background.

    Each disk's pixel coverage is measured on a ``supersample x supersample`` grid inside every
    pixel, the sum of the disks (times their peak levels) is blurred by a Gaussian of
    `blur_px`, then the background, Gaussian noise of `noise_sigma` and the rounding (and
    clipping) to `dtype` are applied.

    Parameters
    ----------
    size : (width, height) in pixels
    uv : (K, 2) ndarray, disk centres, px (x column, y row); NaN rows are skipped
    radius_px : float or (K,) ndarray, disk radii, px
    peak : float or (K,) ndarray, grey level of a fully covered pixel above the background
    blur_px : float >= 0, sigma of the optical blur, px
    background, noise_sigma : float, grey levels
    rng : np.random.Generator, needed when noise_sigma > 0
    supersample : int >= 1
    dtype : numpy integer or float dtype of the result (integers are clipped to their range)

    Returns
    -------
    image : (height, width) ndarray of `dtype`
    """
    width, height = (int(s) for s in size)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = len(uv)
    radius = np.broadcast_to(np.asarray(radius_px, dtype=np.float64), (K,))
    level = np.broadcast_to(np.asarray(peak, dtype=np.float64), (K,))
    if (radius <= 0).any():
        raise ValueError("radius_px must be > 0")
    if noise_sigma > 0 and rng is None:
        raise ValueError("noise_sigma > 0 needs rng")
    light = np.zeros((height, width))
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5        # (S,) offsets in a pixel
    for (u, v), r, a in zip(uv, radius, level):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        c0, c1 = max(int(np.floor(u - r)) - 1, 0), min(int(np.ceil(u + r)) + 2, width)
        r0, r1 = max(int(np.floor(v - r)) - 1, 0), min(int(np.ceil(v + r)) + 2, height)
        if c0 >= c1 or r0 >= r1:
            continue
        x = (np.arange(c0, c1)[:, None] + sub[None, :]).ravel() - u     # (w*S,)
        y = (np.arange(r0, r1)[:, None] + sub[None, :]).ravel() - v     # (h*S,)
        inside = (y[:, None] ** 2 + x[None, :] ** 2) <= r * r           # (h*S, w*S)
        coverage = inside.reshape(r1 - r0, supersample, c1 - c0, supersample).mean(axis=(1, 3))
        light[r0:r1, c0:c1] += a * coverage
    if blur_px > 0:
        light = ndimage.gaussian_filter(light, blur_px, mode="constant")
    image = light + background
    if noise_sigma > 0:
        image = image + rng.normal(0.0, noise_sigma, image.shape)
    dtype = np.dtype(dtype)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        image = np.clip(np.rint(image), info.min, info.max)
    return image.astype(dtype)
