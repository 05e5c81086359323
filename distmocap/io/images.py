"""Camera images in: a folder of image files or a video file, one camera's frames in order.

Decoding is imageio's (v3 API): Pillow for PNG, JPEG and BMP, tifffile (Pillow without it) for
TIFF, and imageio-ffmpeg's ffmpeg for video (mp4, avi, mov, mkv); distmocap holds no codec code.
imageio is the optional ``video`` extra (``pip install 'distmocap[video]'``); without it the
first read says so in one line.

Frame numbers:

- a **video**'s frames are numbered 0, 1, 2, ... in decoding order;
- a **folder**'s image files (``.png .tif .tiff .jpg .jpeg .bmp``, any case; other files,
  hidden files and sub-folders are skipped) take the **last number in the file name** when
  every name has one (``cam0_000017.png`` is frame 17; two files with one number are an
  error), else their position in the sorted list of names (0, 1, 2, ...). Frames are read in
  frame order.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from distmocap.errors import DistmocapError, FormatError

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "INSTALL_HINT", "CameraImage", "FrameSource",
           "open_frames", "read_image"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
INSTALL_HINT = "pip install 'distmocap[video]'"
_NUMBER = re.compile(r"(\d+)")


def _imageio():
    try:
        import imageio.v3 as iio
    except ImportError:
        raise DistmocapError("reading images and video needs imageio (and imageio-ffmpeg for "
                             f"video): {INSTALL_HINT}") from None
    return iio


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


@dataclass(frozen=True, eq=False)
class CameraImage:
    """One decoded frame of one camera.

    Attributes
    ----------
    frame : int, >= 0
    image : (H, W) or (H, W, 3|4) ndarray, as decoded (grey levels or RGB(A)), read-only
    where : str, the file it came from (a folder's image, or the video)
    """

    frame: int
    image: np.ndarray
    where: str


def _plugin(path: Path) -> str:
    """The imageio plugin of an image file: tifffile for TIFF when installed, else Pillow (so
    that a broken file gets its decoder's error, not a tour of every imageio plugin)."""
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile  # noqa: F401
        except ImportError:
            return "pillow"
        return "tifffile"
    return "pillow"


def read_image(path) -> np.ndarray:
    """Decode one image file (its first page).

    Returns
    -------
    image : (H, W) or (H, W, 3|4) ndarray, read-only

    Raises
    ------
    FormatError naming the file when it is missing or cannot be decoded
    """
    path = Path(path)
    iio = _imageio()
    if not path.is_file():
        raise FormatError(path, "image file not found")
    try:
        image = np.asarray(iio.imread(path, index=0, plugin=_plugin(path)))
    except Exception as exc:  # noqa: BLE001 - each decoder raises its own errors
        raise FormatError(path, f"cannot read the image ({_reason(exc)})") from None
    image.setflags(write=False)
    return image


def _folder_frames(folder: Path) -> list[tuple[int, Path]]:
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FormatError(folder, "no image files in the folder (looked for "
                          f"{' '.join(IMAGE_SUFFIXES)})")
    numbers = [_NUMBER.findall(p.stem) for p in files]
    if not all(numbers):
        return list(enumerate(files))
    frames: dict[int, Path] = {}
    for p, found in zip(files, numbers):
        frame = int(found[-1])
        if frame in frames:
            raise FormatError(folder, f"{frames[frame].name} and {p.name} both hold frame "
                              f"{frame} (the last number in a file name is its frame)")
        frames[frame] = p
    return sorted(frames.items())


class FrameSource:
    """The frames of one camera's input: a folder of images or a video file.

    Opening checks what can be checked without decoding (the path exists, a folder holds
    image files, imageio is installed); iterating decodes one frame at a time.

    Attributes
    ----------
    path : Path
    kind : "images" or "video"
    frames : list of (frame, Path) for a folder, None for a video
    """

    def __init__(self, path):
        self.path = Path(path)
        _imageio()
        if not self.path.exists():
            raise FormatError(self.path, "no such file or folder")
        if self.path.is_dir():
            self.kind = "images"
            self.frames = _folder_frames(self.path)
        else:
            suffix = self.path.suffix.lower()
            if suffix in IMAGE_SUFFIXES:
                raise FormatError(self.path, "is a single image: give the folder of a "
                                  "camera's images, or a video file")
            if suffix not in VIDEO_SUFFIXES:
                raise FormatError(self.path, f"not a video file ({' '.join(VIDEO_SUFFIXES)}) "
                                  "nor a folder of images")
            try:
                import imageio_ffmpeg  # noqa: F401 - imageio's ffmpeg backend
            except ImportError:
                raise DistmocapError("reading video needs imageio-ffmpeg: "
                                     f"{INSTALL_HINT}") from None
            self.kind = "video"
            self.frames = None

    def __iter__(self) -> Iterator[CameraImage]:
        if self.kind == "images":
            for frame, p in self.frames:
                yield CameraImage(frame, read_image(p), str(p))
            return
        yield from self._video()

    def _video(self) -> Iterator[CameraImage]:
        iio = _imageio()
        frame = 0
        try:
            frames = iio.imiter(self.path)
            while True:
                try:
                    image = next(frames)
                except StopIteration:
                    break
                image = np.asarray(image)
                image.setflags(write=False)
                yield CameraImage(frame, image, str(self.path))
                frame += 1
        except (GeneratorExit, KeyboardInterrupt):
            raise
        except Exception as exc:  # noqa: BLE001 - ffmpeg and imageio raise their own errors
            if frame == 0:
                raise FormatError(self.path, f"cannot read the video ({_reason(exc)})") \
                    from None
            raise FormatError(self.path, f"cannot decode the video ({_reason(exc)})",
                              frame=frame) from None
        if frame == 0:
            raise FormatError(self.path, "the video holds no frame")


def open_frames(path) -> FrameSource:
    """A camera's frames from a folder of images or a video file (see the module docstring)."""
    return FrameSource(path)
