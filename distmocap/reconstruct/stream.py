"""The stream interface every mode offers: frames in, one `FrameOutcome` per frame out, in
frame order.

- `LocalStream` puts an in-process reconstructor behind it (the centralized reconstructor, the
  tree run node by node);
- `distmocap.runtime.coordinator.Coordinator` is the distributed mode's (one OS process per tree
  node).

Both are context managers (``with stream:`` starts and stops what the mode needs) with
``run(frames)``, `frames` an iterable of ``(frame number, Centroids)``; the pipeline
(`distmocap.pipeline`) has one loop over either.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from ..errors import DistmocapError
from .frame import Centroids, Hypotheses

__all__ = ["FrameOutcome", "LocalStream"]

log = logging.getLogger(__name__)

LOST_ERRORS = (ValueError, FloatingPointError, MemoryError, IndexError)
"""What a reconstructor may raise on one frame's data: that frame is lost, the run goes on."""


@dataclass(frozen=True, eq=False)
class FrameOutcome:
    """One frame's result.

    Attributes
    ----------
    frame : int, capture frame number
    status : "ok" or "lost"
    reason : str or None, why a lost frame was lost
    centroids : Centroids or None, the centroids left alive (gids as the source gave)
    hypotheses : Hypotheses or None, the reconstructed points (ray gids as the source gave)
    latency_s : float or None, the frame entering the stream to its result
    compute_s : float or None, the reconstruction's own time for the frame (in-process modes)
    result : the in-process reconstructor's `FrameResult` (its stats), else None
    """

    frame: int
    status: str
    reason: str | None = None
    centroids: Centroids | None = None
    hypotheses: Hypotheses | None = None
    latency_s: float | None = None
    compute_s: float | None = None
    result: object = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class LocalStream:
    """An in-process reconstructor (``reconstruct(Centroids) -> FrameResult``) behind the
    stream interface. A frame whose reconstruction raises one of `LOST_ERRORS` is ``lost``
    with the error as its reason; a `DistmocapError` ends the stream."""

    def __init__(self, reconstructor):
        self.reconstructor = reconstructor

    def __enter__(self) -> LocalStream:
        return self

    def __exit__(self, *exc) -> bool:
        return False

    def run(self, frames):
        """`frames`: ``(frame, Centroids)`` items, or None where a live source has no frame yet
        (skipped)."""
        for item in frames:
            if item is None:
                continue
            frame, cent = item
            t0 = time.perf_counter()
            try:
                result = self.reconstructor.reconstruct(cent)
            except DistmocapError:
                raise
            except LOST_ERRORS as exc:
                reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
                log.warning("frame %d lost: %s", frame, reason)
                yield FrameOutcome(frame, "lost", reason)
                continue
            compute_s = result.stats.get("compute_s", 0.0)
            yield FrameOutcome(frame, "ok", None, None, result.points,
                               time.perf_counter() - t0, compute_s, result)
