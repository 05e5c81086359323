"""Marker detection in IR camera images: threshold, connected components, centroids, filters.

Pure functions over image arrays (no file I/O: the readers live in `distmocap.io.images`).
Pixel convention: ``x`` is the column and ``y`` the row, pixel centres at integer coordinates
(pixel ``image[r, c]`` covers ``[c - 0.5, c + 0.5] x [r - 0.5, r + 0.5]``), as OpenCV and the
calibration's intrinsics count them; centroids are in the image's own, distorted pixels.
"""

from distmocap.detect.blobs import (Blobs, DetectionParams, always_on_mask, auto_threshold,
                                    detect_blobs, to_gray)

__all__ = ["Blobs", "DetectionParams", "always_on_mask", "auto_threshold", "detect_blobs",
           "to_gray"]
