"""Frames assembled from per-camera messages: a pure state machine (events in, actions out).

`FrameAssembler` takes the decoded messages of a live camera stream (`distmocap.io.camera_stream`)
and the time (it has no clock of its own: every event carries ``now``, seconds on any monotonic
clock) and returns what to do:

- `AssembledFrame`: a frame, once every awaited camera reported it, or at the first `tick`
  ``frame_timeout_ms`` or more after its first message (it then names the cameras missing;
  timeouts are judged at ticks only, so that a reader that was busy hands over every message
  it has queued before it ticks: a message is late only when it was not there); frames come out in increasing
  frame order, each once; a frame number no camera reported is not emitted (the pipeline logs
  it empty);
- `CameraSilent` / `CameraBack`: a camera (not ended) that sent nothing for ``silent_ms`` while
  the stream runs, reported once, and its recovery once; a silent camera is not awaited (its
  frames go out without it as soon as the other cameras reported);
- `Refused`: a message refused, with its one-line reason: an unknown camera, a malformed
  message (`malformed`), a second message of a camera for one frame, a frame of a camera not
  after its previous one, a frame already emitted (the camera was later than the timeout), a
  frame more than ``max_ahead`` frames beyond the last one emitted, a message after the
  camera's end;
- `StreamEnded`: every camera has sent its end message, or the ones that did not are silent
  (and at least one ended): the frames still held go out first.

Every frame also carries when it was captured, on the receiver's clock (``capture_s``): each
camera's capture timestamps (``time_s``, on the camera's clock) shifted by that camera's
offset, estimated as the smallest ``now - time_s`` it has shown (its clock's offset plus the
quickest delivery: a camera whose messages queue behind a busy receiver shows a larger
difference, and that is the age the receiver judges).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["AssembledFrame", "CameraSilent", "CameraBack", "Refused", "StreamEnded",
           "FrameAssembler"]


@dataclass(frozen=True, eq=False)
class AssembledFrame:
    """One frame of the rig.

    Attributes
    ----------
    frame : int
    cam : (K,) int32, camera index (into the assembler's cameras) of each centroid, cameras in
        rig order, each camera's centroids in the order it sent them
    uv : (K, 2) float64, distorted pixels
    missing : tuple of camera names that did not report this frame (rig order)
    last_s : float, time of the last message that went into the frame
    capture_s : float, when the frame was captured on the receiver's clock (the earliest of
        its cameras' estimates; see the module docstring)
    """

    frame: int
    cam: np.ndarray
    uv: np.ndarray
    missing: tuple
    last_s: float
    capture_s: float = float("nan")


@dataclass(frozen=True)
class CameraSilent:
    camera: str
    silent_s: float


@dataclass(frozen=True)
class CameraBack:
    camera: str
    silent_s: float


@dataclass(frozen=True)
class Refused:
    """A message refused; `camera` is its camera's name when known (one logged line)."""

    reason: str
    camera: str | None = None
    frame: int | None = None


@dataclass(frozen=True)
class StreamEnded:
    ended: tuple  # cameras that sent their end message
    silent: tuple  # cameras that did not, silent


@dataclass
class _Pending:
    first_s: float
    last_s: float
    parts: dict = field(default_factory=dict)  # camera index -> (K, 2) uv
    stamps: dict = field(default_factory=dict)  # camera index -> its capture timestamp


class FrameAssembler:
    """See the module docstring.

    Parameters
    ----------
    cameras : sequence of str, the rig's camera names (the calibration's order)
    frame_timeout_ms : float, longest wait for a frame's cameras after its first message
    silent_ms : float or None, a camera that sent nothing this long is silent (default: the
        larger of 1 s and 10 frame timeouts)
    max_ahead : int, a frame further than this beyond the last frame emitted is refused

    Attributes
    ----------
    done : bool, the stream ended (`StreamEnded` was returned)
    emitted, refused : counts of frames emitted and messages refused
    """

    def __init__(self, cameras, frame_timeout_ms: float = 50.0, silent_ms: float | None = None,
                 max_ahead: int = 1000):
        self.names = tuple(cameras)
        self.index = {n: i for i, n in enumerate(self.names)}
        if len(self.index) != len(self.names):
            raise ValueError("camera names must be unique")
        self.timeout_s = float(frame_timeout_ms) / 1000.0
        self.silent_s = (max(1.0, 10 * self.timeout_s) if silent_ms is None
                         else float(silent_ms) / 1000.0)
        self.max_ahead = int(max_ahead)
        C = len(self.names)
        self._pending: dict = {}  # frame -> _Pending
        self._last_emitted: int | None = None
        self._last_frame = np.full(C, -1, np.int64)  # each camera's last frame
        self._heard = np.full(C, np.nan)  # each camera's last message time
        self._offset = np.full(C, np.inf)  # each camera's smallest now - time_s
        self._silent = np.zeros(C, bool)
        self._ended = np.zeros(C, bool)
        self._started_s: float | None = None
        self.done = False
        self.emitted = 0
        self.refused = 0

    # -- events ------------------------------------------------------------------------------

    def message(self, msg, now: float) -> list:
        """A decoded camera message (`CameraMessage`) received at `now`."""
        if self.done:
            return [self._refuse("the stream has ended", msg.camera, msg.frame)]
        c = self.index.get(msg.camera)
        if c is None:
            return [self._refuse("unknown camera (not in the calibration)", msg.camera,
                                 None if msg.is_end else msg.frame)]
        if self._ended[c]:
            return [self._refuse("message after the camera's end of stream", msg.camera,
                                 None if msg.is_end else msg.frame)]
        out = self._hear(c, now)
        if msg.is_end:
            self._ended[c] = True
            out += self._emit_ready(now, expire=False)
            return out + self._maybe_end(now)
        f = int(msg.frame)
        if f <= self._last_frame[c]:
            out.append(self._refuse(f"frame {f} after frame {int(self._last_frame[c])} of this "
                                    "camera (out of order or repeated)", msg.camera, f))
            return out
        if self._last_emitted is not None and f <= self._last_emitted:
            self._last_frame[c] = f
            out.append(self._refuse(f"late: frame {f} already assembled without it (frame "
                                    f"{self._last_emitted} is out; frame_timeout_ms "
                                    f"{1000 * self.timeout_s:g})", msg.camera, f))
            return out
        ref = self._last_emitted if self._last_emitted is not None else (
            min(self._pending) if self._pending else None)
        if ref is not None and f - ref > self.max_ahead:
            out.append(self._refuse(f"frame {f} is {f - ref} frames beyond frame {ref} (more "
                                    f"than {self.max_ahead}: far out of order)", msg.camera, f))
            return out
        self._last_frame[c] = f
        p = self._pending.get(f)
        if p is None:
            p = self._pending[f] = _Pending(now, now)
        p.parts[c] = np.asarray(msg.uv, dtype=np.float64).reshape(-1, 2)
        p.stamps[c] = float(msg.time_s)
        self._offset[c] = min(self._offset[c], now - float(msg.time_s))
        p.last_s = max(p.last_s, now)
        return out + self._emit_ready(now, expire=False)

    def malformed(self, reason: str, now: float, camera: str | None = None) -> list:
        """A message that could not be decoded (`reason`: its one-line FormatError)."""
        return [self._refuse(reason, camera)] + self.tick(now)

    def tick(self, now: float) -> list:
        """Time passed: frames whose timeout expired, cameras that fell silent."""
        if self.done:
            return []
        out = []
        if self._started_s is not None:
            for c in range(len(self.names)):
                if self._ended[c] or self._silent[c]:
                    continue
                last = self._heard[c] if np.isfinite(self._heard[c]) else self._started_s
                if now - last >= self.silent_s:
                    self._silent[c] = True
                    out.append(CameraSilent(self.names[c], float(now - last)))
        out += self._emit_ready(now)
        return out + self._maybe_end(now)

    def finish(self, now: float) -> list:
        """The stream is stopped from outside (Ctrl-C): every frame held goes out, as it is."""
        if self.done:
            return []
        out = self._emit(sorted(self._pending))
        self.done = True
        return out + [StreamEnded(self._names(self._ended), self._names(~self._ended))]

    # -- state -------------------------------------------------------------------------------

    @property
    def silent(self) -> tuple:
        return self._names(self._silent)

    @property
    def ended(self) -> tuple:
        return self._names(self._ended)

    def _names(self, mask) -> tuple:
        return tuple(self.names[c] for c in np.flatnonzero(mask))

    def _refuse(self, reason, camera=None, frame=None) -> Refused:
        self.refused += 1
        return Refused(reason, camera, frame)

    def _hear(self, c, now) -> list:
        if self._started_s is None:
            self._started_s = now
        was = self._heard[c]
        self._heard[c] = now
        if self._silent[c]:
            self._silent[c] = False
            return [CameraBack(self.names[c], float(now - (was if np.isfinite(was)
                                                         else self._started_s)))]
        return []

    def _awaited(self) -> np.ndarray:
        return ~(self._silent | self._ended)

    def _complete(self, p: _Pending) -> bool:
        awaited = np.flatnonzero(self._awaited())
        return all(c in p.parts for c in awaited.tolist())

    def _emit_ready(self, now, expire=True) -> list:
        """The frames that may go out now, in order: the lowest pending frame goes when it is
        complete or (`expire`: at a `tick`) timed out, or when a later frame timed out (order
        is kept)."""
        if not self._pending:
            return []
        order = sorted(self._pending)
        expired = [f for f in order if now - self._pending[f].first_s >= self.timeout_s] \
            if expire else []
        upto = expired[-1] if expired else None
        ready = []
        for f in order:
            if (upto is not None and f <= upto) or self._complete(self._pending[f]):
                ready.append(f)
            else:
                break
        return self._emit(ready)

    def _emit(self, frames) -> list:
        out = []
        for f in frames:
            p = self._pending.pop(f)
            cams = sorted(p.parts)
            if cams:
                uv = np.concatenate([p.parts[c] for c in cams])
                cam = np.repeat(np.asarray(cams, np.int32),
                                [len(p.parts[c]) for c in cams]).astype(np.int32)
            else:
                uv, cam = np.zeros((0, 2)), np.zeros(0, np.int32)
            missing = tuple(n for c, n in enumerate(self.names) if c not in p.parts)
            capture = min((t + self._offset[c] for c, t in p.stamps.items()),
                          default=float("nan"))
            out.append(AssembledFrame(f, cam, uv, missing, p.last_s, float(capture)))
            self._last_emitted = f
            self.emitted += 1
        return out

    def _maybe_end(self, now) -> list:
        if not self._ended.any() or (self._awaited()).any():
            return []
        out = self._emit(sorted(self._pending))
        self.done = True
        return out + [StreamEnded(self._names(self._ended), self._names(~self._ended))]
