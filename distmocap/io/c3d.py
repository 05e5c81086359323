"""C3D input/output: write a reconstruction as C3D, read 3D points from any C3D file.

Writing goes through py-c3d (`c3d.Writer`) behind `C3DReconWriter`; reading through `c3d.Reader`
behind `read_c3d_points` / `iter_recon_c3d`, which turn every library failure into a one-line
`C3DFormatError`. ezc3d is used only in the tests, as an independent reader.

What `C3DReconWriter` writes (C3D spec, c3d.org):

- Intel processor format, floating-point 3D data (``POINT:SCALE < 0``), ``POINT:UNITS = "mm"``,
  ``POINT:RATE`` = the frame rate, no analog channels.
- ``POINT:USED`` = the largest number of points reconstructed in any frame (at least 1). Point
  ``k`` of a frame goes to slot ``k``; the unused slots of a frame are invalid. Slots are
  labelled ``M0001``, ``M0002``, … With tracked frames (every frame carries ``track``, docs/
  tracking.md) each trajectory has a slot of its own instead, labelled ``T0001``, ``T0002``, … in
  the order the trajectories first appear, invalid where the trajectory has no sample; a bridged
  sample (``n_rays`` 0, interpolated) has residual 0, the spec's "not measured". The labels go
  in ``POINT:LABELS`` (first 255), ``POINT:LABELS2`` (next 255),
  and so on, with matching ``DESCRIPTIONS``/``DESCRIPTIONS2`` (the spec's scheme for more than
  255 points; ezc3d reads it, py-c3d 0.6 returns only ``LABELS``, `read_c3d_points` joins them).
- Invalid points (unused slots, non-finite input coordinates) have the 4th word = -1 and
  X = Y = Z = 0; a NaN is never written.
- Residual: the point's RMS reprojection residual in **pixels** (not mm, unlike the spec's
  convention), stored in the low byte of the 4th word in steps of ``|POINT:SCALE|`` pixels,
  rounded, at least one step (the spec reserves 0 for "not measured"; a point without a
  residual is stored as 0). ``|POINT:SCALE| = max(max |coordinate| / 32000 mm, max residual /
  255 px, 0.001)``: the spec's recommendation for a later conversion to integer format, enlarged
  when needed so that no residual overflows the byte. ``DISTMOCAP:RESIDUAL_UNITS = "px"`` records
  the unit.
- Camera contribution mask (high byte, bits for cameras 1-7 in the order of ``camera_names``):
  written only when the rig has at most 7 cameras, otherwise 0 (then ``DISTMOCAP:CAMERAS`` is not
  written either and the contributing cameras are not stored in the C3D file). With at most 7
  cameras, ``DISTMOCAP:CAMERAS`` lists the camera of each bit (when the names are ASCII).
- Frames are consecutive: C3D frame ``f + 1`` holds distmocap frame ``f`` (C3D frame numbers are
  1-based), gaps in the reconstruction's frame numbers become frames with all points invalid, and
  the first frame is recorded in the header and in ``TRIAL:ACTUAL_START_FIELD``. The first
  distmocap frame must be <= 65534 (the header's first-frame field is 16-bit and readers such as
  ezc3d read only the header).
- 65535 frames or more: ``POINT:FRAMES`` saturates at 65535, ``POINT:LONG_FRAMES`` (float) and
  ``TRIAL:ACTUAL_END_FIELD`` hold the real count, and the file ends right after the last frame
  (no block padding) because ezc3d derives such a file's frame count from its size.

Known library disagreement (ezc3d issue #386): ezc3d <= 1.7.2 swaps the two bytes of the 4th
word (reports the camera mask as residual and vice versa); py-c3d follows the spec, and so do we.
"""

from __future__ import annotations

import array
import logging
import math
import os
import secrets
import warnings
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import Iterator, Sequence

import c3d as pyc3d
import numpy as np

from distmocap import __version__
from distmocap.errors import C3DFormatError, DistmocapError
from distmocap.io.files import create_temp, open_spool
from distmocap.io.recon import ReconFrame

__all__ = ["C3DReconWriter", "C3DPoints", "read_c3d_points", "iter_recon_c3d", "MAX_MASK_CAMERAS"]

log = logging.getLogger(__name__)

MAX_MASK_CAMERAS = 7
"""The C3D camera mask has one bit for each of cameras 1-7 only."""

_LABELS_PER_PARAM = 255
_MAX_SLOTS = 65535
"""Most point slots a C3D file holds (POINT:USED is a 16-bit word)."""
_INT16_FRAMES = 65535  # POINT:FRAMES saturates here; the header's frame words are 16-bit
_MAX_FIRST_FRAME = 65534  # distmocap frame; C3D frame = this + 1 must fit the header word
_MIN_SCALE = 1e-3
_CHUNK_RECORDS = 1 << 20
_UNITS_TO_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}

# One spooled point: position in mm, residual in px (NaN unknown, -1 invalid), camera mask byte.
_SPOOL = np.dtype([("xyz", "<f4", (3,)), ("residual", "<f4"), ("mask", "u1"), ("slot", "<u4")])


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _write_error(path, e: OSError) -> DistmocapError:
    return DistmocapError(f"{path}: cannot write: {_one_line(e.strerror or e)}")


def _remove(path) -> None:
    if path is not None:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


class C3DReconWriter:
    """Write a reconstruction to a C3D file, frame by frame (see the module docstring).

    Frames are spooled to a temporary binary file next to ``path`` (one 17-byte record per point,
    nothing kept in Python per point); the C3D file is written when the writer is closed, to a
    temporary name that is renamed to ``path`` only on success. Leaving the ``with`` block by an
    exception, or calling `abort`, writes nothing.

    Parameters
    ----------
    path : str or Path
        Output file.
    camera_names : sequence of str
        The rig's cameras, in order; bit ``k`` of the camera mask is ``camera_names[k]`` (rigs of
        at most 7 cameras only).
    rate_hz : float
        Frame rate written to ``POINT:RATE``.

    Examples
    --------
    >>> with C3DReconWriter("out.c3d", rig.names, rate_hz=100.0) as w:   # doctest: +SKIP
    ...     for frame in frames:
    ...         w.write(frame)
    """

    def __init__(self, path, camera_names: Sequence[str], rate_hz: float = 100.0):
        self.path = Path(path)
        names = tuple(str(n) for n in camera_names)
        if len(set(names)) != len(names):
            raise ValueError(f"camera_names must be unique, got {names}")
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz}")
        self.camera_names = names
        self.rate_hz = rate_hz
        self.use_mask = len(names) <= MAX_MASK_CAMERAS
        self._camera_index = {n: i for i, n in enumerate(names)}
        self._frames = array.array("q")
        self._counts = array.array("q")
        self._max_abs_mm = 0.0
        self._max_residual_px = 0.0
        self._non_finite = 0
        self._slot_of: dict | None = None  # track id -> slot, once a tracked frame came
        self._closed = False
        # temporary files .NAME.TOKEN.{spool,frames,tmp}; a lock on the spool, held until the
        # writer is done, tells a later run that they are not stale (`remove_stale_temps`)
        self._token = secrets.token_hex(6)
        try:
            self._spool, self._spool_path, self._finalizer = open_spool(self, self.path,
                                                                        self._token)
        except OSError as e:
            raise DistmocapError(f"{self.path}: cannot write here: {e.strerror}") from None

    # -- context manager ---------------------------------------------------------------------
    def __enter__(self) -> "C3DReconWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- writing -----------------------------------------------------------------------------
    def write(self, frame) -> None:
        """Add one reconstructed frame.

        Parameters
        ----------
        frame : ReconFrame-like
            ``frame`` (int >= 0, larger than the previous one), ``X`` (N, 3) metres, optional
            ``residual_px`` (N,) RMS reprojection residual in pixels (NaN: unknown), optional
            ``cameras``: per point a sequence of camera names or indices into ``camera_names``
            (used for the camera mask of rigs of at most 7 cameras). Points with non-finite
            coordinates are written as invalid.
        """
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        try:
            f = int(frame.frame)
        except (TypeError, ValueError):
            raise ValueError(f"frame number must be an integer, got {frame.frame!r}") from None
        if f < 0:
            raise ValueError(f"frame number must be >= 0, got {f}")
        if self._frames and f <= self._frames[-1]:
            raise ValueError(f"frames must be written in ascending order: frame {f} after "
                             f"frame {self._frames[-1]}")
        if not self._frames and f > _MAX_FIRST_FRAME:
            raise C3DFormatError(self.path, f"first frame {f} cannot be stored: C3D keeps the "
                                 f"first frame in a 16-bit header word (distmocap frame <= "
                                 f"{_MAX_FIRST_FRAME}); write CSV instead", frame=f)
        X = np.asarray(frame.X, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"frame {f}: X must be (N, 3), got {X.shape}")
        n = len(X)
        if n > 65535:
            raise ValueError(f"frame {f}: {n} points, C3D holds at most 65535 per frame")
        residual = getattr(frame, "residual_px", None)
        if residual is None:
            residual = np.full(n, np.nan)
        else:
            residual = np.asarray(residual, dtype=float)
            if residual.shape != (n,):
                raise ValueError(f"frame {f}: residual_px must be ({n},), got {residual.shape}")
            if np.any(residual < 0):
                raise ValueError(f"frame {f}: residual_px must be >= 0")

        track = getattr(frame, "track", None)
        if (track is not None) != (self._slot_of is not None) and self._frames:
            raise ValueError(f"frame {f}: every frame must carry tracks, or none")
        if track is not None:
            track = np.asarray(track, dtype=np.int64)
            if track.shape != (n,) or (n and track.min() < 0):
                raise ValueError(f"frame {f}: track must be ({n},) ids >= 0")
            if self._slot_of is None:
                self._slot_of = {}
            slot = np.fromiter((self._slot_of.setdefault(t, len(self._slot_of))
                                for t in track.tolist()), np.int64, n)
            if len(self._slot_of) > _MAX_SLOTS:
                raise ValueError(f"frame {f}: more than {_MAX_SLOTS} trajectories, more than a "
                                 "C3D file holds; write CSV instead")
            n_rays = getattr(frame, "n_rays", None)
            if n_rays is not None:  # bridged samples: residual 0, "not measured"
                residual = np.where(np.asarray(n_rays) == 0, np.nan, residual)
        else:
            slot = np.arange(n)
        rec = np.empty(n, dtype=_SPOOL)
        rec["slot"] = slot
        with np.errstate(over="ignore", invalid="ignore"):
            rec["xyz"] = X * 1000.0  # beyond float32 range -> inf -> invalid
        mm = rec["xyz"]
        valid = np.isfinite(mm).all(axis=1)
        res = np.where(np.isfinite(residual), residual, np.nan)  # inf residual: unknown
        rec["mask"] = self._masks(f, getattr(frame, "cameras", None), n) if self.use_mask else 0
        if not valid.all():
            mm[~valid] = 0.0
            res[~valid] = -1.0
            rec["mask"][~valid] = 0
            self._non_finite += int(n - valid.sum())
        rec["residual"] = res
        try:
            self._spool.write(rec.tobytes())
        except OSError as e:
            self.abort()
            raise _write_error(self.path, e) from None
        if n:
            self._max_abs_mm = max(self._max_abs_mm, float(np.abs(mm).max()))
            known = res[res >= 0]
            if known.size:
                self._max_residual_px = max(self._max_residual_px, float(known.max()))
        self._frames.append(f)
        self._counts.append(n)

    def _masks(self, f: int, cameras, n: int) -> np.ndarray:
        """(N,) uint8 camera masks from per-point camera lists (bit k = camera_names[k])."""
        mask = np.zeros(n, dtype=np.uint8)
        if cameras is None:
            return mask
        if len(cameras) != n:
            raise ValueError(f"frame {f}: cameras must have {n} entries, got {len(cameras)}")
        lengths = np.fromiter((len(c) for c in cameras), dtype=np.intp, count=n)
        flat = list(chain.from_iterable(cameras))
        if not flat:
            return mask
        try:
            idx = np.fromiter((c if isinstance(c, (int, np.integer)) else self._camera_index[c]
                               for c in flat), dtype=np.intp, count=len(flat))
        except KeyError as e:
            raise ValueError(f"frame {f}: unknown camera {e.args[0]!r}") from None
        if idx.min() < 0 or idx.max() >= len(self.camera_names):
            raise ValueError(f"frame {f}: camera index out of range "
                             f"0..{len(self.camera_names) - 1}")
        np.bitwise_or.at(mask, np.repeat(np.arange(n), lengths), (1 << idx).astype(np.uint8))
        return mask

    # -- closing -----------------------------------------------------------------------------
    def abort(self) -> None:
        """Discard everything; no file is written."""
        self._closed = True
        self._finalizer()

    def close(self) -> None:
        """Write the C3D file and rename it to ``path`` (atomic); a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        tmp = dense_path = None
        try:
            self._spool.close()
            if not self._frames:
                raise C3DFormatError(self.path,
                                     "no frames to write (a C3D file needs at least one)")
            first = self._frames[0]
            n_frames = self._frames[-1] - first + 1
            n_points = max(1, len(self._slot_of) if self._slot_of is not None
                           else max(self._counts))
            scale = max(self._max_abs_mm / 32000.0, self._max_residual_px / 255.0, _MIN_SCALE)
            scale = float(np.float32(scale))
            if self._non_finite:
                log.warning("%s: %d point(s) with non-finite coordinates written as invalid",
                            self.path, self._non_finite)

            os.close(create_temp(self.path, self._token, "frames", lock=False))
            dense_path = self._temp("frames")
            dense = self._dense(dense_path, first, n_frames, n_points, scale)

            fd = create_temp(self.path, self._token, "tmp", lock=False)  # 0666 less the umask
            tmp = self._temp("tmp")
            with os.fdopen(fd, "wb") as handle:
                data_block = self._write_pyc3d(handle, dense, first, n_points, scale)
            del dense
            self._zero_invalid(tmp, data_block, n_frames, n_points)
            data_end = (data_block - 1) * 512 + n_frames * n_points * 16
            if n_frames >= _INT16_FRAMES:
                os.truncate(tmp, data_end)
            os.replace(tmp, self.path)
            tmp = None
            log.info("%s: wrote %d frames x %d points at %g Hz (POINT:SCALE -%g)", self.path,
                     n_frames, n_points, self.rate_hz, scale)
        except OSError as e:
            raise _write_error(self.path, e) from None
        finally:
            _remove(tmp)
            _remove(dense_path)
            self._finalizer()

    def _temp(self, kind: str) -> str:
        return str(self.path.with_name(f".{self.path.name}.{self._token}.{kind}"))

    def _dense(self, dense_path, first: int, n_frames: int, n_points: int, scale: float):
        """Scatter the spooled records into a (T, N, 5) float32 memmap in py-c3d's point layout:
        x, y, z (mm), residual (steps * scale; -1 invalid), camera mask."""
        dense = np.memmap(dense_path, dtype=np.float32, mode="w+", shape=(n_frames, n_points, 5))
        rows_per_chunk = max(1, _CHUNK_RECORDS // n_points)
        for a in range(0, n_frames, rows_per_chunk):
            dense[a:a + rows_per_chunk, :, 3] = -1.0
        spool = np.memmap(self._spool_path, dtype=_SPOOL, mode="r") if sum(self._counts) else None
        frames = np.frombuffer(self._frames, dtype=np.int64)
        counts = np.frombuffer(self._counts, dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        for a in range(0, len(frames), rows_per_chunk):
            b = min(a + rows_per_chunk, len(frames))
            lo, hi = offsets[a], offsets[b]
            if hi == lo:
                continue
            rec = np.asarray(spool[lo:hi])
            rows = np.repeat(frames[a:b] - first, counts[a:b])
            slots = rec["slot"].astype(np.int64)
            res = rec["residual"].astype(float)
            steps = np.where(np.isnan(res), 0.0, np.clip(np.rint(res / scale), 1, 255))
            dense[rows, slots, :3] = rec["xyz"]
            dense[rows, slots, 3] = np.where(res < 0, -1.0, steps * scale)
            dense[rows, slots, 4] = rec["mask"]
        del spool
        return dense

    def _write_pyc3d(self, handle, dense, first: int, n_points: int, scale: float) -> int:
        """Write header, parameters and frames through py-c3d; return the data start block."""
        w = pyc3d.Writer(point_rate=self.rate_hz, point_scale=-scale, point_units="mm")
        w.set_start_frame(first + 1)
        group = w.point_group
        kind = "T" if self._slot_of is not None else "M"
        labels = [f"{kind}{i + 1:04d}" for i in range(n_points)]
        for k in range(0, n_points, _LABELS_PER_PARAM):
            part = labels[k:k + _LABELS_PER_PARAM]
            suffix = "" if k == 0 else str(k // _LABELS_PER_PARAM + 1)
            text, width = pyc3d.Writer.pack_labels(part)
            group.add_str("LABELS" + suffix, "Point labels.", text, width, len(part))
            group.add_str("DESCRIPTIONS" + suffix, "Point descriptions.", " " * len(part), 1,
                          len(part))
        maker = w.get_create("MANUFACTURER")
        maker.add_str("COMPANY", "Company", "distmocap", len("distmocap"))
        maker.add_str("SOFTWARE", "Software", "distmocap", len("distmocap"))
        maker.add_str("VERSION_LABEL", "Software version", __version__, len(__version__))
        own = w.get_create("DISTMOCAP")
        own.add_str("RESIDUAL_UNITS", "Unit of the residual byte times |POINT:SCALE|", "px", 2)
        if self.use_mask and self.camera_names and all(n.isascii() for n in self.camera_names):
            text, width = pyc3d.Writer.pack_labels(list(self.camera_names))
            own.add_str("CAMERAS", "Camera of each camera-mask bit", text, width,
                        len(self.camera_names))
        no_analog = np.zeros((0, 0), dtype=np.float32)
        frames = np.asarray(dense)  # plain ndarray views: memmap slicing is slow
        w.add_frames([(frames[t], no_analog) for t in range(frames.shape[0])])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "No analog data found in file." and similar
            w.write(handle)
        return int(w.header.data_block)

    @staticmethod
    def _zero_invalid(path, data_block: int, n_frames: int, n_points: int) -> None:
        """py-c3d 0.6 leaves the previous frame's coordinates in invalid slots; zero them."""
        data = np.memmap(path, dtype="<f4", mode="r+", offset=(data_block - 1) * 512,
                         shape=(n_frames, n_points, 4))
        step = max(1, _CHUNK_RECORDS // n_points)
        for a in range(0, n_frames, step):
            block = data[a:a + step]
            invalid = block[..., 3] < 0
            if invalid.any():
                block[invalid, :3] = 0.0
        data.flush()
        del data


# ---------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True)
class C3DPoints:
    """The 3D points of a C3D file.

    Attributes
    ----------
    positions : (T, M, 3) ndarray
        Metres (converted from ``POINT:UNITS`` mm, cm or m); NaN where not valid.
    valid : (T, M) bool ndarray
        False where the residual word is negative, a coordinate is not finite, or the point is
        exactly (0, 0, 0).
    residual : (T, M) ndarray
        Residual byte times ``|POINT:SCALE|``, in ``residual_units``; -1 where not valid.
    camera_mask : (T, M) uint8 ndarray
        Camera contribution bits (bit k = camera k + 1); 0 where not valid.
    labels : list of str
        One per point (``LABELS``, ``LABELS2``, … joined; ``unlabeled_<i>`` where missing).
    rate_hz : float
        ``POINT:RATE``.
    first_frame : int
        C3D number (1-based) of the first frame; row t is C3D frame ``first_frame + t``.
    units : str
        ``POINT:UNITS`` as found (``mm`` assumed when absent).
    residual_units : str
        ``px`` for files written by distmocap, else ``units``.
    camera_names : tuple of str
        Cameras of the mask bits, from ``DISTMOCAP:CAMERAS`` (empty when absent).
    """

    positions: np.ndarray
    valid: np.ndarray
    residual: np.ndarray
    camera_mask: np.ndarray
    labels: list
    rate_hz: float
    first_frame: int
    units: str
    residual_units: str
    camera_names: tuple

    @property
    def frame_count(self) -> int:
        return int(self.positions.shape[0])


@dataclass(frozen=True)
class _Info:
    n_frames: int
    n_points: int
    first_frame: int
    rate_hz: float
    units: str
    to_m: float
    labels: list
    residual_units: str
    camera_names: tuple


def _name(e: Exception) -> str:
    kind = type(e)
    if kind.__module__ == "builtins":
        return kind.__qualname__
    return f"{kind.__module__}.{kind.__qualname__}"


def _fail(path, reason) -> C3DFormatError:
    return C3DFormatError(path, _one_line(reason))


def _check_header(path, handle) -> None:
    """Cheap checks before the library sees the file, for clear messages."""
    head = handle.read(512)
    if len(head) < 512:
        raise _fail(path, f"not a C3D file: {len(head)} bytes, shorter than the 512-byte header")
    if head[1] != 0x50:
        raise _fail(path, f"not a C3D file: header byte 2 is 0x{head[1]:02x}, expected 0x50")
    if head[0] < 2:
        raise _fail(path, f"not a C3D file: parameter section starts at block {head[0]}")
    handle.seek((head[0] - 1) * 512)
    param = handle.read(4)
    if len(param) < 4:
        raise _fail(path, f"truncated: parameter section (block {head[0]}) is past the end of "
                    "the file")
    if param[3] not in _PROCESSORS:
        raise _fail(path, f"unknown processor type byte {param[3]} (expected 84 Intel, 85 DEC or "
                    "86 MIPS)")
    end = (head[0] - 1 + param[2]) * 512
    size = os.fstat(handle.fileno()).st_size
    if end > size:
        raise _fail(path, f"truncated: the parameter section ends at byte {end}, the file at "
                    f"byte {size}")
    handle.seek(0)


def _strings(reader, name: str) -> list:
    param = reader.get(name)
    if param is None:
        return []
    values = param.string_array
    return [str(v).strip(" \x00") for v in np.ravel(values)]


def _info(path, reader, file_size: int) -> _Info:
    units = reader.get("POINT:UNITS")
    units = units.string_value.strip(" \x00").lower() if units is not None else ""
    if not units:
        log.warning("%s: no POINT:UNITS, assuming mm", path)
        units = "mm"
    if units not in _UNITS_TO_M:
        raise _fail(path, f"POINT:UNITS {units!r} is not one of mm, cm, m")
    n_points = int(reader.point_used)
    n_frames = int(reader.frame_count)
    if n_frames < 0:
        raise _fail(path, f"inconsistent frame range: first frame {reader.first_frame}, last "
                    f"frame {reader.last_frame}")
    rate = float(reader.point_rate)
    if not (math.isfinite(rate) and rate > 0):
        raise _fail(path, f"POINT:RATE {rate} is not a positive number")
    word = 4 if reader.point_scale < 0 else 2
    analog = int(reader.analog_used) * int(reader.analog_per_frame) if reader.analog_used else 0
    frame_bytes = n_points * 4 * word + analog * word
    start = (int(reader.header.data_block) - 1) * 512
    need = start + n_frames * frame_bytes
    if need > file_size:
        complete = max(0, (file_size - start) // frame_bytes) if frame_bytes else 0
        raise _fail(path, f"truncated: the header announces {n_frames} frames but the file holds "
                    f"{complete} complete frame(s) ({file_size} of {need} bytes)")

    labels = []
    k = 1
    while True:
        name = "POINT:LABELS" if k == 1 else f"POINT:LABELS{k}"
        if reader.get(name) is None:
            break
        labels.extend(_strings(reader, name))
        k += 1
    labels = labels[:n_points] + [f"unlabeled_{i}" for i in range(len(labels), n_points)]
    own = _strings(reader, "DISTMOCAP:RESIDUAL_UNITS")
    residual_units = own[0] if own and own[0] else units
    cameras = tuple(_strings(reader, "DISTMOCAP:CAMERAS"))
    return _Info(n_frames, n_points, int(reader.first_frame), rate, units, _UNITS_TO_M[units],
                 labels, residual_units, cameras)


def _frames(path) -> Iterator:
    """Yield the file's `_Info` first, then one (points (M, 5) float32 view) per frame.

    Columns: x, y, z (file units), residual (-1 invalid), camera byte. Raises C3DFormatError on
    any library failure and when fewer frames than announced can be read. Library warnings are
    logged at debug level.
    """
    path = Path(path)
    try:
        handle = open(path, "rb")
    except OSError as e:
        raise _fail(path, f"cannot open: {e.strerror}") from None
    with handle:
        _check_header(path, handle)
        try:
            with _library_warnings(path):
                reader = pyc3d.Reader(handle)
                info = _info(path, reader, os.fstat(handle.fileno()).st_size)
        except C3DFormatError:
            raise
        except Exception as e:  # py-c3d raises struct.error, AssertionError, KeyError, ...
            raise _fail(path, f"corrupt C3D header or parameters ({_name(e)}: {e})") from None
        yield info
        frames = reader.read_frames(copy=False, check_nan=False)
        n = 0
        while n < info.n_frames:
            try:
                with _library_warnings(path):
                    _, points, _ = next(frames)
            except StopIteration:
                break
            except Exception as e:
                raise _fail(path, f"cannot read frame {n} ({_name(e)}: {e})") from None
            n += 1
            yield points
        frames.close()
    if n != info.n_frames:
        raise _fail(path, f"truncated: read {n} of the {info.n_frames} frames the header "
                    "announces")


class _library_warnings(warnings.catch_warnings):
    """Catch py-c3d's warnings around one library call and log them at debug level."""

    def __init__(self, path):
        super().__init__(record=True)
        self._path = path

    def __enter__(self):
        self._caught = super().__enter__()
        warnings.simplefilter("always")
        return self._caught

    def __exit__(self, *exc):
        super().__exit__(*exc)
        for w in self._caught:
            log.debug("%s: py-c3d: %s", self._path, _one_line(w.message))
        return False


def _decode(info: _Info, points: np.ndarray):
    """(..., M, 5) py-c3d rows -> positions (..., M, 3) m with NaN, valid (..., M),
    residual (..., M) with -1 where invalid, camera mask (..., M) uint8 with 0 where invalid."""
    xyz = points[..., :3]
    residual = points[..., 3]
    valid = (residual >= 0) & np.isfinite(xyz).all(axis=-1) & (xyz != 0).any(axis=-1)
    positions = np.where(valid[..., None], xyz * info.to_m, np.nan)
    residual = np.where(valid, residual.astype(float), -1.0)
    mask = np.where(valid, points[..., 4], 0).astype(np.uint8)
    return positions, valid, residual, mask


def read_c3d_points(path) -> C3DPoints:
    """Read all 3D points of a C3D file (any processor format, integer or float data).

    Raises
    ------
    C3DFormatError
        The file cannot be opened, is not C3D, names an unknown processor, is truncated (fewer
        frames than the header and parameters announce) or the library fails on it; the message
        is one line naming the file.
    """
    gen = _frames(path)
    info = next(gen)
    raw = np.empty((info.n_frames, info.n_points, 5), dtype=np.float32)
    for t, points in enumerate(gen):
        raw[t] = points
    positions, valid, residual, mask = _decode(info, raw)
    return C3DPoints(positions=positions, valid=valid, residual=residual, camera_mask=mask,
                     labels=info.labels, rate_hz=info.rate_hz, first_frame=info.first_frame,
                     units=info.units, residual_units=info.residual_units,
                     camera_names=info.camera_names)


_BITS = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)


def iter_recon_c3d(path) -> Iterator:
    """Stream a C3D file as reconstruction frames.

    Yields one `ReconFrame` per C3D frame (empty frames included): ``frame`` = C3D frame - 1
    (C3D numbers are 1-based; a file starting at frame 0 is taken as 0-based), ``X`` the valid
    points in metres, ``n_rays`` the number of camera-mask bits (0 without a mask),
    ``residual_px`` the stored residual (pixels for files distmocap wrote, ``POINT:UNITS``
    otherwise), ``cameras`` the mask's camera names when the file names them
    (``DISTMOCAP:CAMERAS``), else None; ``track`` the trajectory of each point (slot ``T0001``
    is track 0) when every label is a trajectory's, else None.

    Raises
    ------
    C3DFormatError
        As `read_c3d_points`; a truncated file is detected before the first frame.
    """
    gen = _frames(path)
    info = next(gen)
    offset = info.first_frame - 1 if info.first_frame >= 1 else 0
    names = info.camera_names[:MAX_MASK_CAMERAS]
    # camera names of each possible mask byte
    table = [tuple(n for k, n in enumerate(names) if b & (1 << k)) for b in range(256)]
    slot_track = None
    if info.labels and all(len(x) >= 2 and x[0] == "T" and x[1:].isdigit() for x in info.labels):
        slot_track = np.array([int(x[1:]) - 1 for x in info.labels], np.int64)
    for t, points in enumerate(gen):
        positions, valid, residual, mask = _decode(info, points)
        keep = np.flatnonzero(valid)
        m = mask[keep]
        cameras = tuple(table[b] for b in m.tolist()) if names else None
        yield ReconFrame(frame=offset + t, X=positions[keep], n_rays=_BITS[m],
                         residual_px=residual[keep], cameras=cameras,
                         track=slot_track[keep] if slot_track is not None else None)
