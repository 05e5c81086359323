"""TRC output (OpenSim's marker trajectory text format): one column triple per trajectory.

What `TRCReconWriter` writes (tab-separated, the layout OpenSim's ``TRCFileAdapter`` reads)::

    PathFileType	4	(X/Y/Z)	recon.trc
    DataRate	CameraRate	NumFrames	NumMarkers	Units	OrigDataRate	OrigDataStartFrame	OrigNumFrames
    100	100	400	197	mm	100	1	400
    Frame#	Time	T0001			T0002			...
    		X1	Y1	Z1	X2	Y2	Z2	...
    <blank line>
    1	0.000000	812.49	-1250.03	1687.47	...

- Coordinates in millimetres with 3 decimals (micrometres), world frame (z up, as distmocap
  writes every output).
- Frames are consecutive: row ``Frame#`` ``f - first + 1`` holds distmocap frame ``f``, ``Time`` =
  ``(f - first) / rate``; frames the reconstruction skipped are rows of empty fields.
- Tracked frames (every frame carries ``track``, docs/tracking.md): marker ``T0001`` is
  trajectory 0, and so on (the CSV's ``track`` numbers); a trajectory without a sample in a frame
  has empty fields there (OpenSim reads them as missing). Untracked frames: point *k* of a frame
  goes to ``M{k+1:04d}``, which, as in C3D, names no marker identity.

The number of markers goes in the header before the rows, so the rows are spooled to a temporary
binary file beside the output (``.NAME.TOKEN.spool``, locked while the writer lives) and the text
is written and renamed onto the final name at `close`: no half-written file carries it.
"""

from __future__ import annotations

import array
import secrets
from pathlib import Path

import numpy as np

from distmocap.errors import DistmocapError
from distmocap.io.files import AtomicFile, open_spool

__all__ = ["TRCReconWriter"]

_SPOOL = np.dtype([("slot", "<u4"), ("xyz", "<f4", (3,))])
_ROWS_PER_CHUNK = 256


class TRCReconWriter:
    """Write reconstructed frames as a TRC file (see the module docstring).

    Parameters
    ----------
    path : str or Path
    rate_hz : float > 0, the frame rate
    """

    def __init__(self, path, rate_hz: float = 100.0):
        self.path = Path(path)
        rate_hz = float(rate_hz)
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self._frames = array.array("q")
        self._counts = array.array("q")
        self._slot_of: dict | None = None
        self._max_points = 0
        self._closed = False
        try:
            self._spool, self._spool_path, self._finalizer = open_spool(
                self, self.path, secrets.token_hex(6))
        except OSError as e:
            raise DistmocapError(f"{self.path}: cannot write here: {e.strerror}") from None

    def write(self, frame) -> None:
        """Add one frame (a `ReconFrame`: ``frame`` ascending, ``X`` (N, 3) metres, finite,
        ``track`` (N,) ids >= 0 on every frame or on none)."""
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        f = int(frame.frame)
        if self._frames and f <= self._frames[-1]:
            raise ValueError(f"frames must be written in ascending order: frame {f} after "
                             f"frame {self._frames[-1]}")
        X = np.asarray(frame.X, dtype=float).reshape(-1, 3)
        if not np.isfinite(X).all():
            raise ValueError(f"frame {f}: X must be finite")
        n = len(X)
        track = getattr(frame, "track", None)
        if (track is not None) != (self._slot_of is not None) and self._frames:
            raise ValueError(f"frame {f}: every frame must carry tracks, or none")
        if track is not None:
            if self._slot_of is None:
                self._slot_of = {}
            slot = np.fromiter((self._slot_of.setdefault(t, len(self._slot_of))
                                for t in np.asarray(track).tolist()), np.int64, n)
        else:
            slot = np.arange(n)
        rec = np.empty(n, _SPOOL)
        rec["slot"] = slot
        rec["xyz"] = X * 1000.0
        try:
            self._spool.write(rec.tobytes())
        except OSError as e:
            self.abort()
            raise DistmocapError(f"{self.path}: cannot write: {e.strerror}") from None
        self._frames.append(f)
        self._counts.append(n)
        self._max_points = max(self._max_points, n)

    def close(self) -> None:
        """Write the TRC text and rename it onto ``path``; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self._spool.close()
            if not self._frames:
                raise DistmocapError(f"{self.path}: no frames to write")
            self._write_text()
        finally:
            self._finalizer()

    def abort(self) -> None:
        """Remove the temporary files; the final name is left untouched."""
        self._closed = True
        self._finalizer()

    def __enter__(self) -> TRCReconWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _write_text(self) -> None:
        tracked = self._slot_of is not None
        n_markers = max(1, len(self._slot_of) if tracked else self._max_points)
        first = self._frames[0]
        n_frames = self._frames[-1] - first + 1
        kind = "T" if tracked else "M"
        names = [f"{kind}{i + 1:04d}" for i in range(n_markers)]
        rate = f"{self.rate_hz:g}"
        head = [f"PathFileType\t4\t(X/Y/Z)\t{self.path.name}",
                "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
                "OrigDataStartFrame\tOrigNumFrames",
                f"{rate}\t{rate}\t{n_frames}\t{n_markers}\tmm\t{rate}\t1\t{n_frames}",
                "Frame#\tTime\t" + "\t".join(f"{m}\t\t" for m in names).rstrip("\t"),
                "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(n_markers)),
                ""]
        out = AtomicFile(self.path)
        try:
            out.write(("\n".join(head) + "\n").encode())
            spool = (np.memmap(self._spool_path, dtype=_SPOOL, mode="r")
                     if sum(self._counts) else np.zeros(0, _SPOOL))
            frames = np.frombuffer(self._frames, dtype=np.int64)
            offsets = np.concatenate([[0], np.cumsum(np.frombuffer(self._counts, np.int64))])
            where = dict(zip((frames - first).tolist(), range(len(frames))))
            for a in range(0, n_frames, _ROWS_PER_CHUNK):
                lines = []
                for row in range(a, min(a + _ROWS_PER_CHUNK, n_frames)):
                    cells = [""] * (3 * n_markers)
                    k = where.get(row)
                    if k is not None:
                        rec = spool[offsets[k]:offsets[k + 1]]
                        for s, xyz in zip(rec["slot"].tolist(), rec["xyz"].tolist()):
                            cells[3 * s:3 * s + 3] = [f"{v:.3f}" for v in xyz]
                    lines.append(f"{row + 1}\t{row / self.rate_hz:.6f}\t" + "\t".join(cells))
                out.write(("\n".join(lines) + "\n").encode())
            del spool
            out.commit()
        except BaseException:
            out.abort()
            raise
