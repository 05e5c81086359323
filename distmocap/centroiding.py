"""`distmocap centroids`: cameras' IR images or videos to one centroid file.

Each camera's input (a folder of images or a video, `distmocap.io.images`) is decoded frame by
frame, its blobs found by `distmocap.detect`, and the cameras' centroids merged by frame number
into one centroid file (`distmocap.io.centroids`: CSV ``frame,camera,x,y``, optionally with
``area_px,intensity,roundness`` after them, or ``.dmcb``), which `distmocap reconstruct` reads
with the rig's calibration.

Static reflections are masked by a mask image per camera (non-zero pixels ignored) and/or by a
mask built from the camera's first N frames (pixels foreground in all of them, grown by a few
pixels, `distmocap.detect.always_on_mask`); both are applied to every frame, those N included.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from distmocap.detect import DetectionParams, always_on_mask, detect_blobs, to_gray
from distmocap.errors import DistmocapError, FormatError
from distmocap.io.centroids import BINARY_SUFFIX, CentroidWriter
from distmocap.io.images import open_frames, read_image

__all__ = ["CameraInput", "CameraReport", "CentroidsReport", "parse_inputs", "find_centroids",
           "SIZE_COLUMNS"]

log = logging.getLogger(__name__)

SIZE_COLUMNS = ("area_px", "intensity", "roundness")


@dataclass(frozen=True)
class CameraInput:
    """One camera's images: its calibration name, a folder or video, an optional mask image."""

    name: str
    path: Path
    mask: Path | None = None


@dataclass
class CameraReport:
    """What one camera's input gave."""

    name: str
    path: str
    frames: int = 0
    blobs: int = 0
    too_small: int = 0
    too_large: int = 0
    too_dim: int = 0
    not_round: int = 0
    masked_px: int = 0
    threshold_min: float = math.inf
    threshold_max: float = -math.inf
    width: int = 0
    height: int = 0
    frames_missing: int = 0

    def to_dict(self) -> dict:
        out = dict(self.__dict__)
        if not self.frames:
            out["threshold_min"] = out["threshold_max"] = None
        return out


@dataclass
class CentroidsReport:
    """The whole command's result."""

    out: str
    frames: int = 0
    centroids: int = 0
    cameras: list[CameraReport] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"out": self.out, "frames": self.frames, "centroids": self.centroids,
                "cameras": [c.to_dict() for c in self.cameras]}

    def format(self) -> str:
        head = (f"{'camera':<12} {'size':>10} {'frames':>7} {'missing':>7} {'blobs':>7} "
                f"{'per frame':>9} {'small':>6} {'large':>6} {'dim':>6} {'not round':>9} "
                f"{'masked px':>9} {'threshold':>13}")
        lines = [head]
        for c in self.cameras:
            per = c.blobs / c.frames if c.frames else 0.0
            thr = (f"{c.threshold_min:.1f}" if c.threshold_min == c.threshold_max
                   else f"{c.threshold_min:.1f}-{c.threshold_max:.1f}")
            size = f"{c.width}x{c.height}"
            lines.append(f"{c.name:<12} {size:>10} {c.frames:>7} "
                         f"{c.frames_missing:>7} {c.blobs:>7} {per:>9.2f} {c.too_small:>6} "
                         f"{c.too_large:>6} {c.too_dim:>6} {c.not_round:>9} {c.masked_px:>9} "
                         f"{thr:>13}")
        lines.append(f"{self.frames} frames, {self.centroids} centroids of "
                     f"{len(self.cameras)} camera(s)")
        return "\n".join(lines)


def _split_pair(text: str, option: str):
    name, sep, path = text.partition("=")
    if not sep or not name.strip() or not path:
        raise DistmocapError(f"{option} {text!r}: expected NAME=PATH (or one PATH with "
                             "--camera NAME)")
    return name.strip(), path


def parse_inputs(videos, camera=None, masks=()) -> list[CameraInput]:
    """Camera inputs from the command line's ``--video``, ``--camera`` and ``--mask`` values.

    With `camera`, exactly one video (a plain path) and at most one mask (a plain path) are
    given; without it every video and mask is ``NAME=PATH``, one video per camera.
    """
    videos = list(videos)
    masks = list(masks)
    if not videos:
        raise DistmocapError("give at least one --video")
    if camera is not None:
        if len(videos) != 1:
            raise DistmocapError(f"--camera names one camera, got {len(videos)} --video; use "
                                 "--video NAME=PATH for each camera instead")
        if len(masks) > 1:
            raise DistmocapError(f"--camera takes at most one --mask, got {len(masks)}")
        return [CameraInput(camera, Path(videos[0]), Path(masks[0]) if masks else None)]
    pairs = [_split_pair(v, "--video") for v in videos]
    names = [n for n, _ in pairs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise DistmocapError(f"--video names camera {repeated[0]!r} more than once")
    mask_of = {}
    for text in masks:
        name, path = _split_pair(text, "--mask")
        if name not in names:
            raise DistmocapError(f"--mask {text!r}: camera {name!r} has no --video")
        if name in mask_of:
            raise DistmocapError(f"--mask names camera {name!r} more than once")
        mask_of[name] = Path(path)
    return [CameraInput(n, Path(p), mask_of.get(n)) for n, p in pairs]


def _gray(image, where, frame, camera):
    try:
        return to_gray(image)
    except ValueError as exc:
        raise FormatError(where, f"not a grey or colour image: {exc}", frame=frame,
                          camera=camera) from None


def _static_mask(inp: CameraInput):
    if inp.mask is None:
        return None
    mask = _gray(read_image(inp.mask), inp.mask, None, inp.name)
    return mask > 0


def _camera_blobs(inp: CameraInput, index: int, params: DetectionParams, report: CameraReport,
                  expected_size, mask_frames: int, mask_grow_px: int):
    """(frame, camera index, Blobs) of one camera's frames, in frame order."""
    source = open_frames(inp.path)
    mask = _static_mask(inp)
    frames = iter(source)
    first = list(itertools.islice(frames, mask_frames))
    shape = None
    if mask_frames and len(first) < mask_frames:
        raise FormatError(inp.path, f"holds {len(first)} frames, fewer than the "
                          f"{mask_frames} the mask is built from (--mask-frames)",
                          camera=inp.name)
    held = [] if mask_frames else None      # the first frames, until the mask is built
    if mask is not None:
        report.masked_px = int(mask.sum())
    for item in itertools.chain(first, frames):
        gray = _gray(item.image, item.where, item.frame, inp.name)
        if shape is None:
            shape = gray.shape
            report.height, report.width = shape
            if expected_size is not None and tuple(expected_size) != (shape[1], shape[0]):
                raise FormatError(item.where, f"image is {shape[1]}x{shape[0]} px, the "
                                  f"calibration says {expected_size[0]}x{expected_size[1]}",
                                  frame=item.frame, camera=inp.name)
            if mask is not None and mask.shape != shape:
                raise FormatError(inp.mask, f"mask is {mask.shape[1]}x{mask.shape[0]} px, the "
                                  f"images {shape[1]}x{shape[0]}", camera=inp.name)
        elif gray.shape != shape:
            raise FormatError(item.where, f"image is {gray.shape[1]}x{gray.shape[0]} px, the "
                              f"camera's first was {shape[1]}x{shape[0]}", frame=item.frame,
                              camera=inp.name)
        if held is None:
            yield item.frame, index, _detect(gray, params, mask, report)
            continue
        held.append((item.frame, gray))
        if len(held) == mask_frames:
            always = always_on_mask([g for _, g in held], params, mask_grow_px)
            mask = always if mask is None else (mask | always)
            report.masked_px = int(mask.sum())
            for frame, g in held:
                yield frame, index, _detect(g, params, mask, report)
            held = None


def _detect(gray, params, mask, report: CameraReport):
    blobs = detect_blobs(gray, params, mask)
    report.frames += 1
    report.blobs += len(blobs)
    report.too_small += blobs.too_small
    report.too_large += blobs.too_large
    report.too_dim += blobs.too_dim
    report.not_round += blobs.not_round
    report.threshold_min = min(report.threshold_min, blobs.threshold)
    report.threshold_max = max(report.threshold_max, blobs.threshold)
    return blobs


def find_centroids(inputs, out_path, params: DetectionParams = DetectionParams(), rig=None,
                   mask_frames=0, mask_grow_px=2, sizes=False) -> CentroidsReport:
    """Detect every camera's markers and write one centroid file.

    Parameters
    ----------
    inputs : list of CameraInput, one per camera
    out_path : CSV path, or ``.dmcb`` (without `sizes`)
    params : DetectionParams
    rig : Rig or None; when given, every camera name must be one of its cameras and its images
        of the calibration's size
    mask_frames : int >= 0, build each camera's always-on mask from its first N frames (0: none)
    mask_grow_px : int >= 0, growth of that mask
    sizes : bool, also write the ``area_px,intensity,roundness`` columns (CSV only)

    Returns
    -------
    CentroidsReport
    """
    out_path = Path(out_path)
    if sizes and out_path.suffix.lower() == BINARY_SUFFIX:
        raise DistmocapError(f"{out_path}: the binary centroid stream holds no sizes; write a "
                             ".csv with --sizes")
    names = [inp.name for inp in inputs]
    sizes_of = {}
    if rig is not None:
        unknown = [n for n in names if n not in rig.index]
        if unknown:
            raise DistmocapError(f"camera {unknown[0]!r} is not in the calibration (it has "
                                 f"{', '.join(rig.names[:8])}{', ...' if len(rig) > 8 else ''})")
        sizes_of = {n: tuple(int(v) for v in rig.size[rig.index[n]]) for n in names}
    report = CentroidsReport(str(out_path),
                             cameras=[CameraReport(inp.name, str(inp.path)) for inp in inputs])
    try:
        writer = CentroidWriter(out_path, names, SIZE_COLUMNS if sizes else ())
    except ValueError as exc:
        raise DistmocapError(f"{out_path}: {exc}") from None
    streams = [_camera_blobs(inp, i, params, report.cameras[i], sizes_of.get(inp.name),
                             mask_frames, mask_grow_px)
               for i, inp in enumerate(inputs)]
    with writer:
        merged = heapq.merge(*streams, key=lambda item: item[0])
        for frame, items in itertools.groupby(merged, key=lambda item: item[0]):
            items = list(items)
            cam = np.concatenate([np.full(len(b), c, dtype=np.int32) for _, c, b in items])
            uv = np.concatenate([b.uv for _, _, b in items])
            extra = ()
            if sizes:
                extra = (np.concatenate([b.area_px for _, _, b in items]),
                         np.concatenate([b.intensity for _, _, b in items]),
                         np.concatenate([b.roundness for _, _, b in items]))
            writer.write(frame, cam, uv, extra)
            report.frames += 1
            report.centroids += len(cam)
    for c in report.cameras:
        c.frames_missing = report.frames - c.frames
        if c.frames_missing:
            log.warning("camera %r (%s) has no image for %d of the %d frames: no centroids of "
                        "it there", c.name, c.path, c.frames_missing, report.frames)
    return report
