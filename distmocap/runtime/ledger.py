"""The coordinator's frame ledger: which frames are where, as a pure state machine.

A frame enters the ledger when the source hands it over (`take`) and leaves it as one
`FrameOutcome`, in frame order (`ready`): ``ok`` with its points, or ``lost`` with its reason.
In between it waits in the batch being filled (`pending`), then is in flight (sent to the leaves
as part of a batch, result not back). The ledger decides:

- the credit window: at most ``credit_window`` frames pending or in flight; with policy
  ``every_frame`` the source waits (`blocked`), with ``latency`` a frame that finds the window
  full is dropped (lost at once);
- batching: ``batch_frames`` frames make one batch (`Batch`, its centroids stacked with
  `stack_frames`), a short batch goes when the source is exhausted, the window is full, or its
  first frame has waited ``max_wait_s`` (`flush`); the batch size, the window (at most
  ``credit_window``) and the wait may change between batches (`set_batching`: what
  `distmocap.runtime.batching` chooses); unbatching: a result of several frames is split per frame and its gids shifted back
  (`unstack_frames`);
- losses: frames named lost (a node died, a message too big, the run ends), frames overtaken by a
  later batch's result (results come back in batch order, so an earlier batch still in flight
  was lost inside the tree), frames stalled (no result for ``stall_timeout_s`` while frames are
  in flight).

Events in, records out: every method that ends frames returns their `FrameDone` records (for
`RunMetrics.frame_done`), in the order they ended; a method that makes a batch returns it for the
caller to send. The ledger does no I/O and reads no clock: times come in with the events, so it is
tested without processes (tests/test_ledger.py).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from ..reconstruct.frame import Centroids, stack_frames, unstack_frames
from ..reconstruct.stream import FrameOutcome

__all__ = ["Batch", "FrameDone", "FrameLedger", "InFlight"]


@dataclass(frozen=True)
class FrameDone:
    """A frame that left the ledger (the arguments of `RunMetrics.frame_done`)."""

    frame: int
    ok: bool
    t_in_ns: int
    t_out_ns: int
    reason: str | None = None


@dataclass(frozen=True)
class Batch:
    """Frames to send as one message per leaf: their centroids stacked (gids unique in it)."""

    frames: tuple
    cent: Centroids
    first_s: float = 0.0  # when its first frame was taken (the caller's clock, seconds)

    @property
    def key(self) -> int:
        """The batch key every node joins by: its first frame."""
        return self.frames[0]


@dataclass
class InFlight:
    """A frame sent and not back: when it entered, its batch key, its gid shift in the batch."""

    frame: int
    t_in_ns: int
    key: int
    gid_offset: int = 0


class FrameLedger:
    """Credit, batching, in flight, order and losses of a coordinator's frames (see the module).

    Parameters
    ----------
    credit_window : int >= 1, frames pending or in flight at most
    batch_frames : int, 1 <= batch_frames <= credit_window, frames per batch
    policy : "every_frame" (the source waits for credit) or "latency" (a frame that finds the
        window full is dropped)
    n_cameras : int, cameras of the rig (a source frame's camera indices are checked against it)
    """

    def __init__(self, credit_window: int, batch_frames: int, policy: str, n_cameras: int):
        if not 1 <= batch_frames <= credit_window:
            raise ValueError(f"batch_frames ({batch_frames}) must be in 1..credit_window "
                             f"({credit_window})")
        if policy not in ("every_frame", "latency"):
            raise ValueError(f"unknown policy {policy!r}")
        self.capacity = int(credit_window)
        self.window = int(credit_window)
        self.batch_frames = int(batch_frames)
        self.max_wait_s = float("inf")
        self.fill = False
        self.pending_since_s = 0.0  # when the pending batch's first frame was taken
        self.policy = policy
        self.n_cameras = int(n_cameras)
        self.inflight: OrderedDict = OrderedDict()  # frame -> InFlight, in send order
        self.pending: list = []  # (frame, Centroids, t_in_ns) taken, not sent yet
        self.order: deque = deque()  # every frame taken and not handed out, in frame order
        self.resolved: dict = {}  # frame -> FrameOutcome, waiting for its turn in `order`
        self.last_frame = -1  # frames increase across streams too
        self.last_result_s = 0.0  # the stall clock: last result, or the first frame sent
        self.max_in_flight = 0
        self.late_results = 0  # result frames that were no longer in flight

    # -- queries ------------------------------------------------------------------------------

    @property
    def room(self) -> int:
        """Credit left: frames that may still be taken before the window is full."""
        return self.window - len(self.inflight) - len(self.pending)

    @property
    def blocked(self) -> bool:
        """The source must wait for credit (policy every_frame, window full)."""
        return self.room <= 0 and self.policy == "every_frame"

    @property
    def head_ready(self) -> bool:
        """The next frame in order has its outcome: `ready` hands out at least one."""
        return bool(self.order) and self.order[0] in self.resolved

    @property
    def idle(self) -> bool:
        """Nothing taken is still unanswered or unhanded."""
        return not self.pending and not self.inflight and not self.order

    def in_flight(self, frame: int) -> bool:
        return frame in self.inflight

    # -- the source ---------------------------------------------------------------------------

    def check(self, item) -> tuple:
        """A source item as ``(frame, Centroids)``, checked: one frame per item, frame numbers
        increasing, camera indices in range. Raises TypeError / ValueError naming the frame."""
        if isinstance(item, Centroids):
            cent = item
            frames = np.unique(cent.frame)
            if len(frames) > 1:
                raise ValueError(f"a source item holds several frames ({frames[:3].tolist()}...); "
                                 "give one frame per item")
            frame = int(frames[0]) if len(frames) else self.last_frame + 1
        else:
            try:
                frame, cent = item
                frame = int(frame)
            except (TypeError, ValueError):
                raise TypeError("a source item is a Centroids or a (frame, Centroids) pair, got "
                                f"{type(item).__name__}") from None
            if not isinstance(cent, Centroids):
                raise TypeError(f"a source item is a Centroids or a (frame, Centroids) pair, "
                                f"got ({frame}, {type(cent).__name__})")
            if len(cent) and np.any(cent.frame != frame):
                raise ValueError(f"frame {frame}: its centroids are marked with other frame "
                                 "numbers")
        if frame <= self.last_frame:
            raise ValueError(f"frames must come in increasing order: frame {frame} after "
                             f"{self.last_frame}")
        if len(cent) and (cent.cam.min() < 0 or cent.cam.max() >= self.n_cameras):
            raise ValueError(f"frame {frame}: camera index out of range 0.."
                             f"{self.n_cameras - 1}")
        self.last_frame = frame
        return frame, cent

    def take(self, frame: int, cent: Centroids, now_ns: int, now_s: float):
        """A checked frame from the source.

        Returns
        -------
        FrameDone : the frame was dropped (policy latency, no credit): it is lost already
        Batch : the frame completed a batch, now in flight: send it
        None : the frame waits in the pending batch
        """
        self.order.append(frame)
        if self.room <= 0:
            reason = (f"dropped: {self.window} frames in flight fill the credit window "
                      "(policy latency)")
            self.resolved[frame] = FrameOutcome(frame, "lost", reason)
            return FrameDone(frame, False, now_ns, now_ns, reason)
        if not self.pending:
            self.pending_since_s = now_s
        self.pending.append((frame, cent, now_ns))
        if len(self.pending) >= self.batch_frames:
            return self._dispatch(now_s)
        return None

    def flush(self, exhausted: bool, now_s: float) -> Batch | None:
        """The pending frames as a short batch when no more will come soon: the source is
        exhausted, or the window is full (its results are what frees credit; not after
        `set_batching` with `fill`, unless nothing is in flight), or its first frame has waited
        ``max_wait_s`` for the source (with credit left); and a full batch after the batch size
        shrank."""
        full = len(self.inflight) + len(self.pending) >= self.window
        late = not full and now_s - self.pending_since_s >= self.max_wait_s  # the source is slow
        stuck = full and (not self.fill or not self.inflight)  # no result will free credit
        if self.pending and (exhausted or late or stuck
                             or len(self.pending) >= self.batch_frames):  # a smaller batch now
            return self._dispatch(now_s)
        return None

    def set_batching(self, batch_frames: int, window: int, max_wait_s: float = float("inf"),
                     fill: bool = False):
        """From now on: `batch_frames` frames per batch, at most `window` frames pending or in
        flight (clipped to 1..credit_window; frames in flight beyond a smaller window stay, the
        source waits until they are back), a short batch after `max_wait_s` seconds; with
        `fill`, a batch waits for its frames when the window is full instead of going short
        (a window that is not a multiple of the batches in flight would otherwise keep every
        batch short for ever; `max_wait_s` still bounds the wait)."""
        self.fill = bool(fill)
        self.window = max(1, min(int(window), self.capacity))
        self.batch_frames = max(1, min(int(batch_frames), self.window))
        self.max_wait_s = float(max_wait_s)

    @property
    def pending_first_s(self) -> float | None:
        """When the pending batch's first frame was taken (None: nothing pending)."""
        return self.pending_since_s if self.pending else None

    def _dispatch(self, now_s: float) -> Batch:
        batch, self.pending = self.pending, []
        frames = tuple(f for f, _, _ in batch)
        if not self.inflight:
            self.last_result_s = now_s  # the stall clock starts with the first frame
        cent, offsets = stack_frames([c for _, c, _ in batch])
        for (f, _, t_in), offset in zip(batch, offsets):
            self.inflight[f] = InFlight(f, t_in, frames[0], offset)
        self.max_in_flight = max(self.max_in_flight, len(self.inflight))
        return Batch(frames, cent, self.pending_since_s)

    # -- results and losses -------------------------------------------------------------------

    def lose(self, frames, reason: str, now_ns: int) -> list:
        """These frames are lost (those still in flight; others are ignored)."""
        done = []
        for f in frames:
            fr = self.inflight.pop(f, None)
            if fr is None:
                continue
            self.resolved[f] = FrameOutcome(f, "lost", reason)
            done.append(FrameDone(f, False, fr.t_in_ns, now_ns, reason))
        return done

    def overtaken(self, key: int, now_ns: int) -> list:
        """A result of batch `key` came back: every batch sent before it and still in flight was
        lost inside the tree (every edge is a FIFO and a node finishes its batches in the order
        its slower child delivers them)."""
        stuck = []
        for f, fr in self.inflight.items():
            if fr.key >= key:
                break
            stuck.append(f)
        if not stuck:
            return []
        return self.lose(stuck, f"no result: overtaken by frame {key} (lost inside the tree)",
                         now_ns)

    def resolve(self, frames, cent, hyp, t_out_ns: int) -> list:
        """The result of a batch (`frames`, its points and the centroids left), split per frame
        with its gids shifted back; frames no longer in flight are counted late."""
        live = [f for f in frames if f in self.inflight]
        self.late_results += len(frames) - len(live)
        if not live:
            return []
        offsets = [self.inflight[f].gid_offset if f in self.inflight else 0 for f in frames]
        done = []
        for f, (c, h) in zip(frames, unstack_frames(cent, hyp, frames, offsets)):
            fr = self.inflight.pop(f, None)
            if fr is None:
                continue
            self.resolved[f] = FrameOutcome(f, "ok", None, c, h, (t_out_ns - fr.t_in_ns) * 1e-9)
            done.append(FrameDone(f, True, fr.t_in_ns, t_out_ns))
        return done

    def heard(self, now_s: float) -> None:
        """A message reached the sink (a result, a loss notice, even a bad one): the stall clock
        restarts."""
        self.last_result_s = now_s

    def stalled(self, now_s: float, timeout_s: float) -> tuple:
        """Frames in flight with no result for more than `timeout_s` (the stall clock
        restarts): the caller loses them and tells the nodes.

        Returns
        -------
        frames : sorted list of the frames in flight ([] when not stalled)
        silent_s : float, seconds since the last result (or the first frame sent)
        """
        silent_s = now_s - self.last_result_s
        if not self.inflight or silent_s <= timeout_s:
            return [], silent_s
        self.last_result_s = now_s
        return sorted(self.inflight), silent_s

    def fail(self, reason: str, now_ns: int) -> list:
        """The run ends: every frame in flight or pending is lost with `reason`."""
        done = self.lose(sorted(self.inflight), reason, now_ns)
        for f, _, t_in in self.pending:
            self.resolved[f] = FrameOutcome(f, "lost", reason)
            done.append(FrameDone(f, False, t_in, now_ns, reason))
        self.pending = []
        return done

    def abandon(self, now_ns: int) -> tuple:
        """The stream is closed (its end, an exception, a consumer that stopped early): every
        frame still in flight or pending is recorded lost and the ledger is emptied for the next
        stream.

        Returns
        -------
        done : list of FrameDone
        forgotten : sorted list of the frames that were in flight (the nodes should forget them)
        """
        reason = "abandoned: the stream was closed before its result came back"
        done = [FrameDone(fr.frame, False, fr.t_in_ns, now_ns, reason)
                for fr in self.inflight.values()]
        done += [FrameDone(f, False, t_in, now_ns, reason) for f, _, t_in in self.pending]
        forgotten = sorted(self.inflight)
        self.inflight.clear()
        self.pending = []
        self.order.clear()
        self.resolved.clear()
        return done, forgotten

    # -- the consumer -------------------------------------------------------------------------

    def ready(self, every: bool = False):
        """Hand out the outcomes whose turn it is, in frame order; with `every`, all that are
        left (after `fail`, when every frame taken has its outcome)."""
        while self.order and (every or self.order[0] in self.resolved):
            yield self.resolved.pop(self.order.popleft())
