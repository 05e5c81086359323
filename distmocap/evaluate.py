"""Score a reconstruction against ground truth: found, missed and ghost markers per frame.

Per frame, reconstructed points are assigned one-to-one to truth markers within a distance
tolerance (CLEAR-MOT style, as in py-motmetrics): candidate pairs come from a k-d tree and are
matched by `distmocap.assignment.sparse_assignment` (connected components, Hungarian method on
each): the assignment first maximises the number of matched pairs, then minimises their summed
distance.

Definitions (per frame; totals are sums over frames):

- truth: markers in the truth frame.
- reconstructable: truth markers with ``n_views >= min_rays``.
- found: truth markers matched to a reconstructed point (reconstructable or not).
- found_reconstructable: found markers that are reconstructable.
- missed: reconstructable markers that are not matched.
- ghosts: reconstructed points that are not matched.
- rms_mm / max_error_mm: RMS / largest distance of the matched pairs, in mm (NaN in a frame
  without matches; ``None`` in `Evaluation.to_dict`).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from distmocap.assignment import sparse_assignment

from distmocap.errors import FormatError

__all__ = ["FrameScore", "FrameRow", "Evaluation", "match_points", "score_frame", "evaluate"]

log = logging.getLogger(__name__)

_EMPTY_INDEX = np.zeros(0, dtype=np.intp)
_EMPTY_DIST = np.zeros(0, dtype=float)


def _points(name: str, X) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {X.shape}")
    bad = ~np.isfinite(X).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise ValueError(f"{name} has non-finite coordinates in {rows.size} row(s), "
                         f"first row {rows[0]}")
    return X


def match_points(A, B, tolerance_m: float = 0.015):
    """Optimal one-to-one assignment of points ``A`` to points ``B`` within a tolerance.

    Maximises the number of pairs closer than ``tolerance_m`` (inclusive), then minimises the sum
    of their distances.

    Parameters
    ----------
    A : (M, 3) array_like, metres
    B : (N, 3) array_like, metres
    tolerance_m : float
        Largest distance of a matched pair, metres, > 0.

    Returns
    -------
    ia : (P,) int ndarray
        Matched rows of ``A``, ascending.
    ib : (P,) int ndarray
        Matched rows of ``B`` (``A[ia[k]]`` is paired with ``B[ib[k]]``).
    distance_m : (P,) ndarray
        Distances of the pairs, metres.
    """
    A = _points("A", A)
    B = _points("B", B)
    tolerance_m = float(tolerance_m)
    if not (math.isfinite(tolerance_m) and tolerance_m > 0):
        raise ValueError(f"tolerance_m must be a finite number > 0, got {tolerance_m}")
    M, N = len(A), len(B)
    if M == 0 or N == 0:
        return _EMPTY_INDEX, _EMPTY_INDEX, _EMPTY_DIST
    pairs = cKDTree(A).sparse_distance_matrix(cKDTree(B), tolerance_m, output_type="ndarray")
    if len(pairs) == 0:
        return _EMPTY_INDEX, _EMPTY_INDEX, _EMPTY_DIST
    ei = pairs["i"].astype(np.intp)
    ej = pairs["j"].astype(np.intp)
    ed = pairs["v"].astype(float)
    chosen = sparse_assignment(ei, ej, ed, M, N)
    ia, ib, dist = ei[chosen], ej[chosen], ed[chosen]
    order = np.argsort(ia, kind="stable")
    return ia[order], ib[order], dist[order]


@dataclass(frozen=True)
class FrameScore:
    """Score of one frame (see the module docstring for the definitions).

    ``truth_index``/``recon_index`` are the matched rows of the truth and reconstruction arrays,
    ``error_m`` their distances in metres.
    """

    truth: int
    reconstructable: int
    found: int
    found_reconstructable: int
    missed: int
    ghosts: int
    reconstructed: int
    rms_mm: float
    max_error_mm: float
    sum_sq_mm2: float
    truth_index: np.ndarray = field(repr=False)
    recon_index: np.ndarray = field(repr=False)
    error_m: np.ndarray = field(repr=False)


def score_frame(truth_X, truth_n_views, recon_X, tolerance_m: float = 0.015,
                min_rays: int = 3) -> FrameScore:
    """Score one frame of a reconstruction against its ground truth.

    Parameters
    ----------
    truth_X : (M, 3) array_like
        Truth marker positions, metres.
    truth_n_views : (M,) array_like of int
        Number of cameras that saw each truth marker.
    recon_X : (N, 3) array_like
        Reconstructed points, metres.
    tolerance_m : float
        Largest truth-to-reconstruction distance of a match, metres (inclusive).
    min_rays : int
        A truth marker seen by at least this many cameras is reconstructable.

    Returns
    -------
    FrameScore

    Raises
    ------
    ValueError
        Wrong shapes, non-finite coordinates, bad tolerance.
    """
    truth_X = _points("truth_X", truth_X)
    recon_X = _points("recon_X", recon_X)
    n_views = np.asarray(truth_n_views)
    if n_views.shape != (len(truth_X),):
        raise ValueError(f"truth_n_views must be ({len(truth_X)},), got {n_views.shape}")
    ia, ib, dist = match_points(truth_X, recon_X, tolerance_m)

    reconstructable = n_views >= min_rays
    matched = np.zeros(len(truth_X), dtype=bool)
    matched[ia] = True
    err_mm = dist * 1000.0
    sum_sq = float(np.sum(err_mm ** 2))
    found = int(ia.size)
    return FrameScore(
        truth=len(truth_X),
        reconstructable=int(reconstructable.sum()),
        found=found,
        found_reconstructable=int((matched & reconstructable).sum()),
        missed=int((reconstructable & ~matched).sum()),
        ghosts=len(recon_X) - found,
        reconstructed=len(recon_X),
        rms_mm=math.sqrt(sum_sq / found) if found else math.nan,
        max_error_mm=float(err_mm.max()) if found else math.nan,
        sum_sq_mm2=sum_sq,
        truth_index=ia,
        recon_index=ib,
        error_m=dist,
    )


class FrameRow(NamedTuple):
    """One row of the per-frame table (`Evaluation.rows`, `Evaluation.write_per_frame_csv`)."""

    frame: int
    truth: int
    reconstructable: int
    found: int
    found_reconstructable: int
    missed: int
    ghosts: int
    rms_mm: float
    max_error_mm: float


_CSV_HEADER = list(FrameRow._fields)


@dataclass
class Evaluation:
    """Totals over all frames, plus one `FrameRow` per frame (in frame order)."""

    tolerance_m: float
    min_rays: int
    frames: int = 0
    truth: int = 0
    reconstructable: int = 0
    found: int = 0
    found_reconstructable: int = 0
    missed: int = 0
    ghosts: int = 0
    reconstructed: int = 0
    sum_sq_mm2: float = 0.0
    max_error_mm: float = math.nan
    rows: list[FrameRow] = field(default_factory=list, repr=False)
    tracks: "TrackScore | None" = field(default=None, repr=False)

    def add(self, frame: int, score: FrameScore) -> None:
        """Accumulate the score of one frame."""
        self.frames += 1
        self.truth += score.truth
        self.reconstructable += score.reconstructable
        self.found += score.found
        self.found_reconstructable += score.found_reconstructable
        self.missed += score.missed
        self.ghosts += score.ghosts
        self.reconstructed += score.reconstructed
        self.sum_sq_mm2 += score.sum_sq_mm2
        if score.found and not (score.max_error_mm <= self.max_error_mm):
            self.max_error_mm = score.max_error_mm
        self.rows.append(FrameRow(int(frame), score.truth, score.reconstructable, score.found,
                                  score.found_reconstructable, score.missed, score.ghosts,
                                  score.rms_mm, score.max_error_mm))

    @property
    def rms_mm(self) -> float:
        """RMS distance of all matched pairs, mm (NaN without matches)."""
        return math.sqrt(self.sum_sq_mm2 / self.found) if self.found else math.nan

    def to_dict(self) -> dict:
        """JSON-ready totals; ``rms_mm``/``max_error_mm`` are ``None`` without matches."""
        def num(x: float):
            return None if math.isnan(x) else round(float(x), 6)

        return {
            "frames": self.frames,
            "truth": self.truth,
            "reconstructable": self.reconstructable,
            "found": self.found,
            "found_reconstructable": self.found_reconstructable,
            "missed": self.missed,
            "ghosts": self.ghosts,
            "reconstructed": self.reconstructed,
            "rms_mm": num(self.rms_mm),
            "max_error_mm": num(self.max_error_mm),
            "tolerance_mm": round(self.tolerance_m * 1000.0, 9),
            "min_rays": self.min_rays,
            "tracking": self.tracks.to_dict() if self.tracks is not None else None,
        }

    def summary_table(self) -> str:
        """Human-readable summary, one quantity per line."""
        def pct(n: int, d: int) -> str:
            return f"{100.0 * n / d:6.2f} %" if d else "     - "

        def mm(x: float) -> str:
            return "-" if math.isnan(x) else f"{x:.3f} mm"

        lines = [
            f"frames                 {self.frames:>10d}",
            f"truth markers          {self.truth:>10d}",
            f"reconstructable        {self.reconstructable:>10d}   (n_views >= {self.min_rays})",
            f"found                  {self.found:>10d}   {pct(self.found, self.truth)} of truth",
            f"found reconstructable  {self.found_reconstructable:>10d}   "
            f"{pct(self.found_reconstructable, self.reconstructable)} of reconstructable",
            f"missed                 {self.missed:>10d}   "
            f"{pct(self.missed, self.reconstructable)} of reconstructable",
            f"reconstructed points   {self.reconstructed:>10d}",
            f"ghosts                 {self.ghosts:>10d}   "
            f"{pct(self.ghosts, self.reconstructed)} of reconstructed",
            f"rms error              {mm(self.rms_mm):>10}",
            f"max error              {mm(self.max_error_mm):>10}",
            f"tolerance              {mm(self.tolerance_m * 1000.0):>10}",
        ]
        if self.tracks is not None:
            t = self.tracks.to_dict()
            lines += [
                f"identity switches      {t['identity_switches']:>10d}   "
                f"{t['switches_per_10k']:.2f} per 10,000 matched marker-frames",
                f"fragments per marker   {t['fragments_per_marker']:>10.2f}",
                f"on majority track      {100 * t['majority_share_mean']:>9.2f} %   mean over "
                f"markers (lowest {100 * t['majority_share_min']:.1f} %)",
                f"mean track length      {t['mean_track_frames']:>10.1f}   frames "
                f"({t['tracks']} trajectories)",
            ]
        return "\n".join(lines)

    def write_per_frame_csv(self, path) -> None:
        """Write one CSV row per frame (header: frame,truth,reconstructable,found,
        found_reconstructable,missed,ghosts,rms_mm,max_error_mm; empty rms/max without matches)."""
        from distmocap.io.files import AtomicFile
        out = AtomicFile(Path(path))
        try:
            text = io.StringIO()
            w = csv.writer(text, lineterminator="\n")
            w.writerow(_CSV_HEADER)
            for r in self.rows:
                w.writerow([*r[:7], "" if math.isnan(r.rms_mm) else f"{r.rms_mm:.6f}",
                            "" if math.isnan(r.max_error_mm) else f"{r.max_error_mm:.6f}"])
            out.write(text.getvalue().encode())
            out.commit()
        except BaseException:
            out.abort()
            raise


class TrackScore:
    """How well a tracked reconstruction keeps each truth marker on one trajectory.

    Fed the matched (truth marker, trajectory) pairs of every frame, in frame order:

    - *identity switches*: a truth marker whose matched trajectory differs from the one it was
      matched to in its previous matched frame (a gap in between does not count as a switch
      if the trajectory is the same again);
    - *fragments per marker*: distinct trajectories a marker was matched to, mean over markers;
    - *majority share*: the fraction of a marker's matched frames on its most frequent
      trajectory (mean and lowest over markers);
    - *mean track length*: samples per trajectory of the reconstruction, all trajectories (those
      matched to no marker included).
    """

    def __init__(self):
        self._last: dict = {}      # marker -> its last matched trajectory
        self._counts: dict = {}    # marker -> {trajectory: matched frames}
        self._lengths: dict = {}   # trajectory -> samples
        self.switches = 0
        self.matched = 0

    def add(self, markers, tracks_matched, tracks_all) -> None:
        """One frame: `markers` (P,) and `tracks_matched` (P,) of its matched pairs, and the
        trajectory of every reconstructed point `tracks_all` (N,)."""
        for m, t in zip(markers, tracks_matched):
            last = self._last.get(m)
            if last is not None and last != t:
                self.switches += 1
            self._last[m] = t
            per = self._counts.setdefault(m, {})
            per[t] = per.get(t, 0) + 1
            self.matched += 1
        ids, n = np.unique(np.asarray(tracks_all, dtype=np.int64), return_counts=True)
        for t, k in zip(ids.tolist(), n.tolist()):
            if t >= 0:
                self._lengths[t] = self._lengths.get(t, 0) + k

    def to_dict(self) -> dict:
        shares = [max(c.values()) / sum(c.values()) for c in self._counts.values()]
        return {
            "identity_switches": self.switches,
            "switches_per_10k": 1e4 * self.switches / self.matched if self.matched else 0.0,
            "fragments_per_marker": float(np.mean([len(c) for c in self._counts.values()]))
            if self._counts else 0.0,
            "majority_share_mean": float(np.mean(shares)) if shares else 0.0,
            "majority_share_min": float(np.min(shares)) if shares else 0.0,
            "mean_track_frames": float(np.mean(list(self._lengths.values())))
            if self._lengths else 0.0,
            "tracks": len(self._lengths),
            "markers": len(self._counts),
        }


def _ordered(frames: Iterable, name: str) -> Iterator:
    previous = None
    for fr in frames:
        f = int(fr.frame)
        if previous is not None and f <= previous:
            raise FormatError(name, f"frames out of order: frame {f} after frame {previous}",
                              frame=f)
        previous = f
        yield fr


def evaluate(truth_frames: Iterable, recon_frames: Iterable, tolerance_m: float = 0.015,
             min_rays: int = 3, *, truth_name: str = "truth", recon_name: str = "reconstruction",
             ) -> Evaluation:
    """Score a reconstruction against ground truth, frame by frame, streaming.

    Parameters
    ----------
    truth_frames : iterable of TruthFrame
        Objects with ``frame`` (int), ``X`` (M, 3) metres and ``n_views`` (M,), ascending frames.
    recon_frames : iterable of ReconFrame
        Objects with ``frame`` (int) and ``X`` (N, 3) metres, ascending frames.
    tolerance_m : float
        Largest truth-to-reconstruction distance of a match, metres.
    min_rays : int
        A truth marker seen by at least this many cameras is reconstructable.
    truth_name, recon_name : str
        Names (file paths) used in error messages.

    Returns
    -------
    Evaluation
        A frame present on one side only is scored with the other side empty.

    Raises
    ------
    FormatError
        Frames out of order or duplicated on one side, or non-finite / wrongly shaped
        coordinates; the message names the side and the frame.
    ValueError
        Bad ``tolerance_m`` or ``min_rays``.
    """
    tolerance_m = float(tolerance_m)
    if not (math.isfinite(tolerance_m) and tolerance_m > 0):
        raise ValueError(f"tolerance_m must be a finite number > 0, got {tolerance_m}")
    if int(min_rays) != min_rays or min_rays < 0:
        raise ValueError(f"min_rays must be an integer >= 0, got {min_rays}")
    result = Evaluation(tolerance_m=tolerance_m, min_rays=int(min_rays))
    empty_X = np.zeros((0, 3))
    empty_n = np.zeros(0, dtype=int)
    truth_it = _ordered(truth_frames, truth_name)
    recon_it = _ordered(recon_frames, recon_name)
    t = next(truth_it, None)
    r = next(recon_it, None)
    while t is not None or r is not None:
        tf = rf = None
        if r is None or (t is not None and t.frame < r.frame):
            frame, tX, tn, rX = int(t.frame), t.X, t.n_views, empty_X
            tf, t = t, next(truth_it, None)
        elif t is None or r.frame < t.frame:
            frame, tX, tn, rX = int(r.frame), empty_X, empty_n, r.X
            rf, r = r, next(recon_it, None)
        else:
            frame, tX, tn, rX = int(t.frame), t.X, t.n_views, r.X
            tf, rf = t, r
            t = next(truth_it, None)
            r = next(recon_it, None)
        try:
            _points("truth X", tX)
        except ValueError as e:
            raise FormatError(truth_name, str(e), frame=frame) from None
        try:
            _points("reconstructed X", rX)
        except ValueError as e:
            raise FormatError(recon_name, str(e), frame=frame) from None
        try:
            score = score_frame(tX, tn, rX, tolerance_m, min_rays)
        except ValueError as e:
            raise FormatError(truth_name, str(e), frame=frame) from None
        result.add(frame, score)
        track = getattr(rf, "track", None)
        if track is not None:  # a tracked reconstruction: identities too
            if result.tracks is None:
                result.tracks = TrackScore()
            names = getattr(tf, "marker", None)
            matched = names[score.truth_index].tolist() if names is not None else []
            result.tracks.add(matched, track[score.recon_index].tolist() if names is not None
                              else [], track)
    log.debug("evaluated %d frames: %s", result.frames, result.to_dict())
    return result
