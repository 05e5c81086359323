"""Centroid files: the CSV table and the ``.dmcb`` binary stream (see docs/formats.md).

A centroid file lists, frame by frame, the 2D centroids every camera reported, in *distorted*
pixels (what the camera measures). Both forms are read as a stream of `CentroidFrame`, one frame
at a time in file order, so that captures far larger than memory can be processed.

The CSV machinery it shares with the other frame tables lives in `distmocap.io._tables`.
"""

from __future__ import annotations

import operator
import os
import struct
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from distmocap.errors import FormatError
from distmocap.io._tables import (_Bad, _first_bad, _float_column, _float_texts, _FrameTable,
                                  _FrameWriter, _csv_rows, _name_problem, _open_read, _readonly)

__all__ = [
    "CentroidFrame",
    "iter_centroids",
    "CentroidWriter",
    "count_frames",
    "BINARY_SUFFIX",
    "BINARY_MAGIC",
    "BINARY_VERSION",
]


BINARY_SUFFIX = ".dmcb"
BINARY_MAGIC = b"DMCB\r\n\x1a\n"
BINARY_VERSION = 1

_FILE_HEAD = struct.Struct("<8sHHI")   # magic, version, flags, camera count
_NAME_LEN = struct.Struct("<H")
_RECORD_HEAD = struct.Struct("<qI")    # frame, centroid count
_U32 = struct.Struct("<I")
_END_COUNT = 0xFFFFFFFF                # centroid count that marks the end record
_CENTROID_BYTES = 2 + 16               # uint16 camera + 2 float64
_MAX_CAMERAS = 0xFFFF

_CSV_COLUMNS = ("frame", "camera", "x", "y")


# ------------------------------------------------------------------------------------------------
# Centroids

@dataclass(frozen=True, eq=False)
class CentroidFrame:
    """The centroids of one frame.

    Attributes
    ----------
    frame : int, capture frame number (>= 0)
    cam : (K,) int32 ndarray, camera index of each centroid (into the rig given to the reader)
    uv : (K, 2) float64 ndarray, distorted pixels (u right, v down), as the camera reported them
    """

    frame: int
    cam: np.ndarray
    uv: np.ndarray

    def __post_init__(self):
        frame = operator.index(self.frame)
        if frame < 0:
            raise ValueError(f"frame must be >= 0, got {frame}")
        cam = np.asarray(self.cam)
        if cam.ndim != 1:
            raise ValueError(f"cam must be (K,), got {cam.shape}")
        if cam.size and cam.dtype.kind not in "iu":
            raise ValueError(f"cam must hold integer camera indices, got dtype {cam.dtype}")
        cam = cam.astype(np.int32, copy=False)
        uv = np.asarray(self.uv, dtype=np.float64)
        if uv.size == 0 and len(cam) == 0:
            uv = uv.reshape(0, 2)
        if uv.shape != (len(cam), 2):
            raise ValueError(f"uv must be ({len(cam)}, 2), got {uv.shape}")
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "cam", cam)
        object.__setattr__(self, "uv", uv)

    def __len__(self):
        return len(self.cam)


def _is_binary(f) -> bool:
    magic = f.read(len(BINARY_MAGIC))
    f.seek(0)
    return magic == BINARY_MAGIC


def iter_centroids(path, rig) -> Iterator[CentroidFrame]:
    """Stream the frames of a centroid file (CSV or binary, told apart by the magic bytes).

    The header (and, for the binary form, the camera names) is checked before this returns; the
    rows are read lazily, one block at a time, so memory does not grow with the capture length.

    Parameters
    ----------
    path : str or Path
    rig : Rig, whose camera names the file's camera names are looked up in

    Returns
    -------
    iterator of CentroidFrame, in file order; ``cam`` indexes `rig`, ``uv`` is in distorted
    pixels; the arrays are read-only

    Raises
    ------
    FormatError
        Naming the file, the line (CSV) or frame (binary) and the camera, at the first problem:
        wrong header, wrong field count, a frame that is not a non-negative integer, an unknown
        camera, a non-numeric or non-finite coordinate, rows of a frame that are not contiguous,
        a truncated or corrupt binary record.
    """
    f = _open_read(path)
    try:
        if _is_binary(f):
            return _iter_binary(path, f, rig, *_read_binary_header(path, f, rig))
        table = _FrameTable(path, f, _CSV_COLUMNS, camera_column="camera")
    except BaseException:
        f.close()
        raise
    return _iter_csv(table, rig)


def _iter_csv(table: _FrameTable, rig) -> Iterator[CentroidFrame]:
    index = {name.encode("utf-8"): i for i, name in enumerate(rig.names)}
    get = index.get

    def convert(cols):
        names = cols["camera"]
        try:
            cam = np.fromiter(map(index.__getitem__, names), np.int32, len(names))
        except KeyError:
            cam = np.array([get(s, -1) for s in names], dtype=np.int32)
        bad = None
        for i in np.flatnonzero(cam < 0).tolist():
            j = get(names[i].strip(), -1)
            if j < 0:
                bad = _Bad(i, "unknown camera (not in the calibration)")
                break
            cam[i] = j
        x, bad_x = _float_column(cols["x"], "x")
        y, bad_y = _float_column(cols["y"], "y")
        return {"cam": cam, "x": x, "y": y}, _first_bad(bad, bad_x, bad_y)

    for frame, arrays, _ in table.frames(convert):
        uv = np.column_stack([arrays["x"], arrays["y"]])
        yield CentroidFrame(frame, _readonly(arrays["cam"]), _readonly(uv))


def _read_binary_header(path, f, rig):
    """Check the binary header; return (camera names, header index -> rig index, file size)."""
    size = os.fstat(f.fileno()).st_size
    head = f.read(_FILE_HEAD.size)
    if len(head) < _FILE_HEAD.size:
        raise FormatError(path, "truncated binary header")
    _, version, _flags, n_cameras = _FILE_HEAD.unpack(head)
    if version != BINARY_VERSION:
        raise FormatError(path, f"binary centroid format version {version} is not supported "
                                f"(this reader knows version {BINARY_VERSION})")
    if n_cameras > _MAX_CAMERAS:
        raise FormatError(path, f"corrupt binary header: {n_cameras} cameras")
    crc = zlib.crc32(head)
    names = []
    for i in range(n_cameras):
        raw_len = f.read(_NAME_LEN.size)
        raw = f.read(_NAME_LEN.unpack(raw_len)[0]) if len(raw_len) == _NAME_LEN.size else b""
        if len(raw_len) < _NAME_LEN.size or len(raw) < _NAME_LEN.unpack(raw_len)[0]:
            raise FormatError(path, f"truncated binary header (camera name {i} of {n_cameras})")
        crc = zlib.crc32(raw_len + raw, crc)
        try:
            names.append(raw.decode("utf-8"))
        except UnicodeDecodeError:
            names.append(None)
    stored = f.read(_U32.size)
    if len(stored) < _U32.size:
        raise FormatError(path, "truncated binary header (no header CRC)")
    if _U32.unpack(stored)[0] != crc:
        raise FormatError(path, "binary header CRC mismatch (corrupt camera names)")
    if None in names:
        raise FormatError(path, f"binary header camera name {names.index(None)} is not UTF-8")
    duplicates = sorted(n for n, c in Counter(names).items() if c > 1)
    if duplicates:
        raise FormatError(path, f"duplicate camera names in the binary header: "
                                f"{', '.join(map(repr, duplicates))}", camera=duplicates[0])
    unknown = [n for n in names if n not in rig.index]
    if unknown:
        shown = ", ".join(map(repr, unknown[:5])) + (f" and {len(unknown) - 5} more"
                                                     if len(unknown) > 5 else "")
        raise FormatError(path, f"camera names of the binary header not in the calibration: "
                                f"{shown}", camera=unknown[0])
    mapping = np.array([rig.index[n] for n in names], dtype=np.int32)
    return names, mapping, size


def _iter_binary(path, f, rig, names, mapping, size) -> Iterator[CentroidFrame]:
    n_cameras = len(names)
    seen = set()
    last = None
    try:
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                where = "before the first frame" if last is None else "after this frame"
                raise FormatError(path, f"truncated file: the record at byte {offset} is "
                                        f"incomplete or the end marker is missing ({where})",
                                  frame=last)
            frame, k = _RECORD_HEAD.unpack(head)
            if k == _END_COUNT:
                stored = f.read(_U32.size)
                if len(stored) < _U32.size:
                    raise FormatError(path, f"truncated file: the end marker at byte {offset} is "
                                            "incomplete", frame=last)
                if _U32.unpack(stored)[0] != zlib.crc32(head):
                    raise FormatError(path, f"corrupt end marker at byte {offset}", frame=last)
                if frame != len(seen):
                    raise FormatError(path, f"end marker counts {frame} frames, the file holds "
                                            f"{len(seen)}", frame=last)
                if f.read(1):
                    raise FormatError(path, f"data after the end marker at byte {offset}")
                return
            need = k * _CENTROID_BYTES + _U32.size
            left = size - f.tell()
            if need > left:
                raise FormatError(path, f"truncated or corrupt record at byte {offset}: it "
                                        f"claims {k} centroids ({need} bytes), {left} bytes left",
                                  frame=frame)
            body = f.read(need)
            if len(body) < need:
                raise FormatError(path, f"truncated record at byte {offset}", frame=frame)
            crc = zlib.crc32(memoryview(body)[:-_U32.size], zlib.crc32(head))
            if crc != _U32.unpack_from(body, need - _U32.size)[0]:
                raise FormatError(path, f"CRC mismatch: the record at byte {offset} is corrupt",
                                  frame=frame)
            if frame < 0:
                raise FormatError(path, f"negative frame number in the record at byte {offset}",
                                  frame=frame)
            if frame in seen:
                raise FormatError(path, f"frame {frame} appears twice (record at byte {offset})",
                                  frame=frame)
            cam_h = np.frombuffer(body, "<u2", k, 0)
            uv = np.frombuffer(body, "<f8", 2 * k, 2 * k).reshape(k, 2)
            out_of_range = np.flatnonzero(cam_h >= n_cameras)
            if out_of_range.size:
                raise FormatError(path, f"camera index {cam_h[out_of_range[0]]} out of range "
                                        f"(the header names {n_cameras} cameras)", frame=frame)
            nonfinite = np.flatnonzero(~np.isfinite(uv).all(axis=1))
            if nonfinite.size:
                raise FormatError(path, "centroid x/y must be finite", frame=frame,
                                  camera=names[cam_h[nonfinite[0]]])
            seen.add(frame)
            last = frame
            yield CentroidFrame(frame, _readonly(mapping[cam_h]),
                                _readonly(uv.astype(np.float64)))
    finally:
        f.close()


def count_frames(path) -> int:
    """Number of frames in a centroid file (or any frame-keyed CSV table), cheaply.

    The binary form stores the count in its end record (read from the end of the file); a CSV is
    scanned for runs of equal frame numbers without converting anything else. Only the header
    is validated: a malformed file may give a count that `iter_centroids` would not reach.

    Raises
    ------
    FormatError
        Missing file, wrong header, or a binary file without a valid end record.
    """
    f = _open_read(path)
    try:
        if not _is_binary(f):
            return _FrameTable(path, f, ("frame",)).count_frames()
        size = os.fstat(f.fileno()).st_size
        tail_size = _RECORD_HEAD.size + _U32.size
        if size < _FILE_HEAD.size + _U32.size + tail_size:
            raise FormatError(path, "truncated binary file")
        f.seek(size - tail_size)
        tail = f.read(tail_size)
        frames, k = _RECORD_HEAD.unpack_from(tail)
        crc = _U32.unpack_from(tail, _RECORD_HEAD.size)[0]
        if k != _END_COUNT or crc != zlib.crc32(tail[: _RECORD_HEAD.size]) or frames < 0:
            raise FormatError(path, "no valid end marker at the end of the file (truncated?)")
        return frames
    finally:
        f.close()


class CentroidWriter(_FrameWriter):
    """Write a centroid file frame by frame: binary for a ``.dmcb`` path, CSV otherwise.

    The file is written under a temporary name in the same directory and renamed onto `path` by
    `close` (or a clean exit of the ``with`` block); on an exception inside the block, or
    `abort`, the temporary file is removed and `path` is left untouched.

    CSV coordinates are written with Python's shortest round-trip representation (``repr``), so
    they read back bit-identical; the binary form stores float64 as is. A frame without
    centroids is a record in the binary form and nothing at all in a CSV.

    Parameters
    ----------
    path : str or Path
    camera_names : sequence of str, the cameras `write`'s indices refer to
    extra_columns : sequence of str, CSV only: more columns after ``x,y`` (readers ignore
        them), e.g. ``("area_px", "intensity")``; `write` then takes one value per centroid
        for each

    Examples
    --------
    >>> with CentroidWriter("capture.dmcb", rig.names) as out:   # doctest: +SKIP
    ...     out.write(0, cam, uv)
    """

    def __init__(self, path, camera_names, extra_columns=()):
        names = tuple(camera_names)
        for name in names:
            problem = _name_problem(name)
            if problem:
                raise ValueError(f"camera name {problem}")
        if len(set(names)) != len(names):
            raise ValueError("camera names must be unique")
        extra = tuple(extra_columns)
        for column in extra:
            problem = _name_problem(column)
            if problem:
                raise ValueError(f"column name {problem}")
        if len(set(extra)) != len(extra) or set(extra) & set(_CSV_COLUMNS):
            raise ValueError(f"extra columns must be unique and new, got {extra}")
        self.binary = Path(path).suffix.lower() == BINARY_SUFFIX
        if self.binary and len(names) > _MAX_CAMERAS:
            raise ValueError(f"the binary format holds at most {_MAX_CAMERAS} cameras")
        if self.binary and extra:
            raise ValueError("the binary format holds no extra columns (write a CSV)")
        super().__init__(path)
        self.camera_names = names
        self.extra_columns = extra
        if self.binary:
            header = bytearray(_FILE_HEAD.pack(BINARY_MAGIC, BINARY_VERSION, 0, len(names)))
            for name in names:
                raw = name.encode("utf-8")
                header += _NAME_LEN.pack(len(raw)) + raw
            header += _U32.pack(zlib.crc32(header))
            self._out.write(bytes(header))
        else:
            self._out.write((",".join(_CSV_COLUMNS + extra) + "\n").encode())

    def write(self, frame, cam, uv, extra=()):
        """Append one frame.

        Parameters
        ----------
        frame : int, >= 0, not written before
        cam : (K,) int ndarray, indices into `camera_names`
        uv : (K, 2) ndarray, distorted pixels, finite
        extra : one (K,) ndarray per extra column (integers written as integers, floats in
            their shortest round-trip form)
        """
        cf = CentroidFrame(frame, cam, uv)
        extra = [np.asarray(v) for v in extra]
        if len(extra) != len(self.extra_columns):
            raise ValueError(f"extra must hold {len(self.extra_columns)} columns "
                             f"{self.extra_columns}, got {len(extra)}")
        for column, values in zip(self.extra_columns, extra):
            if values.shape != (len(cf.cam),):
                raise ValueError(f"{column} must be ({len(cf.cam)},), got {values.shape}")
            if values.dtype.kind not in "iuf" or not np.isfinite(values).all():
                raise ValueError(f"{column} of frame {cf.frame} must be finite numbers")
        if len(cf.cam) and (cf.cam.min() < 0 or cf.cam.max() >= len(self.camera_names)):
            raise ValueError(f"cam indices must be in [0, {len(self.camera_names)}), got "
                             f"[{cf.cam.min()}, {cf.cam.max()}]")
        if not np.isfinite(cf.uv).all():
            raise ValueError(f"uv of frame {cf.frame} must be finite")
        frame = self._begin_frame(cf.frame)
        if self.binary:
            head = _RECORD_HEAD.pack(frame, len(cf.cam))
            body = cf.cam.astype("<u2").tobytes() + cf.uv.astype("<f8").tobytes()
            crc = zlib.crc32(body, zlib.crc32(head))
            self._out.write(head + body + _U32.pack(crc))
        elif len(cf.cam):
            names = self.camera_names
            self._out.write(_csv_rows([
                [str(frame)] * len(cf.cam),
                [names[c] for c in cf.cam.tolist()],
                _float_texts(cf.uv[:, 0]),
                _float_texts(cf.uv[:, 1]),
                *(list(map(str, v.tolist())) if v.dtype.kind in "iu" else _float_texts(v)
                  for v in extra),
            ]))

    def _finish(self):
        if self.binary:
            head = _RECORD_HEAD.pack(len(self._frames), _END_COUNT)
            self._out.write(head + _U32.pack(zlib.crc32(head)))
