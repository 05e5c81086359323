"""Reconstruction CSV: the 3D markers distmocap found, frame by frame (see docs/formats.md).

Header ``frame,x,y,z,n_rays,residual_px`` and optionally a ``cameras`` and a ``track`` column:
one row per reconstructed point, world coordinates in metres (z up), ``n_rays`` = number of camera
rays that made the point, ``residual_px`` = RMS reprojection error of those rays in pixels,
``cameras`` = the names of the contributing cameras separated by semicolons, ``track`` = the
trajectory the point belongs to (an integer; -1 untracked). A *bridged* sample of a trajectory
(interpolated over a short gap, made by no ray) has ``n_rays`` 0 and ``residual_px`` 0. A frame
with no point has no rows.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from distmocap.io._tables import (_Bad, _count_column, _csv_rows, _first_bad, _float_column,
                                    _float_texts, _FrameTable, _FrameWriter, _name_problem,
                                    _open_read, _readonly)

__all__ = ["ReconFrame", "iter_recon", "ReconWriter"]

_COLUMNS = ("frame", "x", "y", "z", "n_rays", "residual_px")
_CAMERAS = "cameras"
_TRACK = "track"


@dataclass(frozen=True, eq=False)
class ReconFrame:
    """The reconstructed points of one frame.

    Attributes
    ----------
    frame : int, capture frame number (>= 0)
    X : (N, 3) float64 ndarray, world positions, metres
    n_rays : (N,) int64 ndarray, rays (one centroid each) that made each point
    residual_px : (N,) float64 ndarray, RMS reprojection error of each point's rays, pixels
    cameras : tuple of N tuples of str, or None
        Names of the cameras of each point's rays (None when unknown / not written).
    track : (N,) int64 ndarray or None
        Trajectory of each point (-1: untracked), None when the points are not tracked.
    """

    frame: int
    X: np.ndarray
    n_rays: np.ndarray
    residual_px: np.ndarray
    cameras: tuple | None = None
    track: np.ndarray | None = None

    def __post_init__(self):
        frame = operator.index(self.frame)
        if frame < 0:
            raise ValueError(f"frame must be >= 0, got {frame}")
        X = np.asarray(self.X, dtype=np.float64)
        if X.size == 0:
            X = X.reshape(0, 3)
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"X must be (N, 3), got {X.shape}")
        N = len(X)
        n_rays = np.asarray(self.n_rays)
        if n_rays.shape != (N,):
            raise ValueError(f"n_rays must be ({N},), got {n_rays.shape}")
        if N and n_rays.dtype.kind not in "iu":
            raise ValueError(f"n_rays must be integers, got dtype {n_rays.dtype}")
        residual = np.asarray(self.residual_px, dtype=np.float64)
        if residual.shape != (N,):
            raise ValueError(f"residual_px must be ({N},), got {residual.shape}")
        cameras = self.cameras
        if cameras is not None:
            cameras = tuple(tuple(str(c) for c in row) for row in cameras)
            if len(cameras) != N:
                raise ValueError(f"cameras must hold {N} tuples, got {len(cameras)}")
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "n_rays", n_rays.astype(np.int64, copy=False))
        object.__setattr__(self, "residual_px", residual)
        object.__setattr__(self, "cameras", cameras)
        if self.track is not None:
            track = np.asarray(self.track)
            if track.shape != (N,) or (N and track.dtype.kind not in "iu"):
                raise ValueError(f"track must be ({N},) integers, got {track.shape} "
                                 f"{track.dtype}")
            if N and track.min() < -1:
                raise ValueError(f"track ids must be >= -1, got {int(track.min())}")
            object.__setattr__(self, "track", track.astype(np.int64, copy=False))

    def __len__(self):
        return len(self.X)


def _cameras_column(col):
    out = np.empty(len(col), dtype=object)
    for i, raw in enumerate(col):
        try:
            text = raw.decode("utf-8").strip()
        except UnicodeDecodeError:
            return out[:i], _Bad(i, "cameras is not UTF-8 text")
        names = tuple(s.strip() for s in text.split(";")) if text else ()
        if not all(names):
            return out[:i], _Bad(i, f"empty camera name in cameras {text[:40]!r}")
        out[i] = names
    return out, None


def _convert(cols):
    xyz = [_float_column(cols[k], k) for k in "xyz"]
    n_rays, bad_n = _count_column(cols["n_rays"], "n_rays")
    residual, bad_r = _float_column(cols["residual_px"], "residual_px")
    negative = np.flatnonzero(residual < 0)
    if negative.size:
        i = int(negative[0])
        bad_r = _first_bad(bad_r, _Bad(i, f"residual_px must be >= 0, got {residual[i]!r}"))
    arrays = {"x": xyz[0][0], "y": xyz[1][0], "z": xyz[2][0], "n_rays": n_rays,
              "residual_px": residual}
    bad_c = bad_t = None
    if _CAMERAS in cols:
        arrays[_CAMERAS], bad_c = _cameras_column(cols[_CAMERAS])
    if _TRACK in cols:
        arrays[_TRACK], bad_t = _track_column(cols[_TRACK])
    return arrays, _first_bad(*(b for _, b in xyz), bad_n, bad_r, bad_c, bad_t)


def _track_column(col):
    """Track ids: integers >= -1, (n,) int64 and the first bad row."""
    shifted = [str(int(raw) + 1).encode() if raw.strip().lstrip(b"-").isdigit() else raw
               for raw in col]
    values, bad = _count_column(shifted, _TRACK)
    if bad is not None:
        return values - 1, _Bad(bad.row, f"track must be an integer >= -1, got "
                                         f"{col[bad.row][:40]!r}")
    return values - 1, None


def iter_recon(path) -> Iterator[ReconFrame]:
    """Stream the frames of a reconstruction CSV file, in file order.

    The header is checked before this returns; rows are read lazily, block by block. When the
    header has a ``cameras`` column (anywhere after the six required ones), every frame carries
    ``cameras``; otherwise ``cameras`` is None.

    Raises
    ------
    FormatError
        Naming the file, line and frame: missing file, wrong header, wrong field count, a frame
        or n_rays that is not a non-negative integer, a non-numeric or non-finite coordinate or
        residual, a negative residual, an empty name in ``cameras``, rows of a frame not
        contiguous.
    """
    f = _open_read(path)
    try:
        table = _FrameTable(path, f, _COLUMNS, optional=(_CAMERAS, _TRACK))
    except BaseException:
        f.close()
        raise
    return _iter(table)


def _iter(table):
    for frame, a, _ in table.frames(_convert):
        X = np.column_stack([a["x"], a["y"], a["z"]])
        cameras = tuple(a[_CAMERAS].tolist()) if _CAMERAS in a else None
        track = _readonly(a[_TRACK]) if _TRACK in a else None
        yield ReconFrame(frame, _readonly(X), _readonly(a["n_rays"]),
                         _readonly(a["residual_px"]), cameras, track)


class ReconWriter(_FrameWriter):
    """Write a reconstruction CSV frame by frame, atomically (temporary file renamed by `close`).

    Parameters
    ----------
    path : str or Path
    with_cameras : bool, also write the ``cameras`` column (every frame must then carry cameras)
    with_tracks : bool, also write the ``track`` column (every frame must then carry tracks)

    Coordinates and residuals are written with Python's shortest round-trip text (bit-exact on
    reading). A frame without points writes no rows.
    """

    def __init__(self, path, with_cameras: bool = False, with_tracks: bool = False):
        super().__init__(path)
        self.with_cameras = bool(with_cameras)
        self.with_tracks = bool(with_tracks)
        header = _COLUMNS + ((_CAMERAS,) if self.with_cameras else ()) + \
            ((_TRACK,) if self.with_tracks else ())
        self._out.write((",".join(header) + "\n").encode())

    def write(self, recon: ReconFrame):
        """Append one frame (X and residual_px finite, residual_px and n_rays >= 0)."""
        if not isinstance(recon, ReconFrame):
            raise TypeError(f"write expects a ReconFrame, got {type(recon).__name__}")
        if not (np.isfinite(recon.X).all() and np.isfinite(recon.residual_px).all()):
            raise ValueError(f"X and residual_px of frame {recon.frame} must be finite")
        if (recon.residual_px < 0).any() or (recon.n_rays < 0).any():
            raise ValueError(f"residual_px and n_rays of frame {recon.frame} must be >= 0")
        columns = [_float_texts(recon.X[:, 0]), _float_texts(recon.X[:, 1]),
                   _float_texts(recon.X[:, 2]), list(map(str, recon.n_rays.tolist())),
                   _float_texts(recon.residual_px)]
        if self.with_cameras:
            if recon.cameras is None:
                raise ValueError(f"frame {recon.frame} has no cameras, but the writer writes them")
            for row in recon.cameras:
                for name in row:
                    problem = _name_problem(name)
                    if problem:
                        raise ValueError(f"camera name {problem}")
            columns.append([";".join(row) for row in recon.cameras])
        if self.with_tracks:
            if recon.track is None:
                raise ValueError(f"frame {recon.frame} has no tracks, but the writer writes them")
            columns.append(list(map(str, recon.track.tolist())))
        frame = self._begin_frame(recon.frame)
        if len(recon):
            self._out.write(_csv_rows([[str(frame)] * len(recon)] + columns))
