"""Ground-truth CSV: where every marker really was, frame by frame (see docs/formats.md).

Header ``frame,marker,x,y,z,n_views``: one row per marker and frame, world coordinates in
metres (z up), ``n_views`` = number of cameras that have a centroid of that marker in that frame.
A frame in which no marker exists has no rows.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from distmocap.errors import FormatError
from distmocap.io._tables import (_count_column, _csv_rows, _first_bad, _float_column,
                                    _FrameTable, _FrameWriter, _name_problem, _open_read,
                                    _readonly, _float_texts, _text_column)

__all__ = ["TruthFrame", "iter_truth", "TruthWriter"]

_COLUMNS = ("frame", "marker", "x", "y", "z", "n_views")


@dataclass(frozen=True, eq=False)
class TruthFrame:
    """The true markers of one frame.

    Attributes
    ----------
    frame : int, capture frame number (>= 0)
    marker : (M,) str ndarray, marker ids, unique within the frame
    X : (M, 3) float64 ndarray, world positions, metres
    n_views : (M,) int64 ndarray, cameras that saw each marker
    """

    frame: int
    marker: np.ndarray
    X: np.ndarray
    n_views: np.ndarray

    def __post_init__(self):
        frame = operator.index(self.frame)
        if frame < 0:
            raise ValueError(f"frame must be >= 0, got {frame}")
        marker = np.asarray(self.marker, dtype=str)
        if marker.ndim != 1:
            raise ValueError(f"marker must be (M,), got {marker.shape}")
        M = len(marker)
        X = np.asarray(self.X, dtype=np.float64)
        if X.size == 0 and M == 0:
            X = X.reshape(0, 3)
        if X.shape != (M, 3):
            raise ValueError(f"X must be ({M}, 3), got {X.shape}")
        n_views = np.asarray(self.n_views)
        if n_views.shape != (M,):
            raise ValueError(f"n_views must be ({M},), got {n_views.shape}")
        if M and n_views.dtype.kind not in "iu":
            raise ValueError(f"n_views must be integers, got dtype {n_views.dtype}")
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "marker", marker)
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "n_views", n_views.astype(np.int64, copy=False))

    def __len__(self):
        return len(self.marker)


def _convert(cols):
    marker, bad_m = _text_column(cols["marker"], "marker")
    xyz = [_float_column(cols[k], k) for k in "xyz"]
    n_views, bad_n = _count_column(cols["n_views"], "n_views")
    arrays = {"marker": marker, "x": xyz[0][0], "y": xyz[1][0], "z": xyz[2][0], "n_views": n_views}
    return arrays, _first_bad(bad_m, *(b for _, b in xyz), bad_n)


def iter_truth(path) -> Iterator[TruthFrame]:
    """Stream the frames of a ground-truth CSV file, in file order.

    The header is checked before this returns; rows are read lazily, block by block.

    Returns
    -------
    iterator of TruthFrame (read-only arrays)

    Raises
    ------
    FormatError
        Naming the file, line and frame: missing file, wrong header, wrong field count, a frame
        or n_views that is not a non-negative integer, an empty marker id, a non-numeric or
        non-finite coordinate, a marker twice in one frame, rows of a frame not contiguous.
    """
    f = _open_read(path)
    try:
        table = _FrameTable(path, f, _COLUMNS)
    except BaseException:
        f.close()
        raise
    return _iter(table)


def _iter(table):
    for frame, a, lines in table.frames(_convert):
        seen = {}
        for i, m in enumerate(a["marker"].tolist()):
            if m in seen:
                raise FormatError(table.path, f"marker {m!r} appears twice in the frame (also at "
                                              f"line {lines[seen[m]]})",
                                  line=int(lines[i]), frame=frame)
            seen[m] = i
        X = np.column_stack([a["x"], a["y"], a["z"]])
        yield TruthFrame(frame, _readonly(a["marker"]), _readonly(X), _readonly(a["n_views"]))


class TruthWriter(_FrameWriter):
    """Write a ground-truth CSV frame by frame, atomically (temporary file renamed by `close`).

    Coordinates are written with Python's shortest round-trip text (bit-exact on reading).
    A frame without markers writes no rows.

    Examples
    --------
    >>> with TruthWriter("truth.csv") as out:   # doctest: +SKIP
    ...     out.write(TruthFrame(0, ["m0"], [[0.0, 0.0, 1.0]], [4]))
    """

    def __init__(self, path):
        super().__init__(path)
        self._out.write((",".join(_COLUMNS) + "\n").encode())

    def write(self, truth: TruthFrame):
        """Append one frame (markers unique and valid ids, X finite, n_views >= 0)."""
        if not isinstance(truth, TruthFrame):
            raise TypeError(f"write expects a TruthFrame, got {type(truth).__name__}")
        markers = truth.marker.tolist()
        for m in markers:
            problem = _name_problem(m)
            if problem:
                raise ValueError(f"marker id {problem}")
        if len(set(markers)) != len(markers):
            raise ValueError(f"marker ids of frame {truth.frame} must be unique")
        if not np.isfinite(truth.X).all():
            raise ValueError(f"X of frame {truth.frame} must be finite")
        if (truth.n_views < 0).any():
            raise ValueError(f"n_views of frame {truth.frame} must be >= 0")
        frame = self._begin_frame(truth.frame)
        if markers:
            self._out.write(_csv_rows([
                [str(frame)] * len(markers), markers,
                _float_texts(truth.X[:, 0]), _float_texts(truth.X[:, 1]),
                _float_texts(truth.X[:, 2]), list(map(str, truth.n_views.tolist())),
            ]))
