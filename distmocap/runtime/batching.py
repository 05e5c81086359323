"""Adaptive batching: frames per message and batches in flight chosen to meet a latency budget.

A batch of B frames costs the tree a fixed price per message (every node wakes, decodes, joins,
encodes and sends once per batch: the runtime floor) plus a price per frame (the
reconstruction). Big batches buy throughput; they cost latency twice: the first frame of a
batch waits for the last one to arrive from the source, and a big batch takes longer through the
tree. `AdaptiveBatching` measures both sides while the run goes and picks, after every result,
the batch size ``B`` and the batches in flight ``k`` (credit window ``B * k``) of the highest
throughput whose predicted latency stays within the budget.

What it measures (events in, all times in seconds on one monotonic clock):

- `arrival`: a frame came from the source; ``now - since`` is how long the source took to
  produce it once the coordinator was ready for it (a file: about nothing; a live source slower
  than the tree: its frame period), an exponential mean ``gap``;
- `sent` / `result` / `lost`: a batch of ``n`` frames went into the tree with ``k`` batches in
  flight allowed, its result came back at the sink (or it was lost). Its time in the tree is a
  sample of ``T_k(B)``, kept per k (a batch queues behind the others in flight, so it depends
  on k). A batch sent before the result of the batch ahead of it queued behind it: the time
  between the two results is a sample of the *service* ``S(B)``, what the tree's bottleneck
  (on a few cores: all of its CPU) needs per batch;
- every result also gives the batch's real latency, source to sink of its first frame, against
  what the model predicts for it: their ratio (``slack``, a slow exponential mean in [0.5, 3])
  scales every prediction, so that what the model misses (the coordinator's own work, a queue
  it does not see) is corrected.

The model (`predict`): ``T_k`` and ``S`` are lines in B (``a + b B``, least squares over the
sizes seen, recent ones weighted more, b >= 0; one size seen: a constant, the optimistic guess
that makes bigger batches worth a try). A k not measured lately is derived: never faster than a
smaller k measured (``T_k >= T_j``, j < k), and a saturated pipeline holds k batches for k
services (``T_k >= k S``); from a larger k only, ``T_k = T_j k / j``. By Little's law the tree
delivers ``min(B / S, k B / T_k)`` frames per second, the source at most ``1 / gap``; the first
frame of a batch waits ``(B - 1) gap`` for the rest. Predicted latency = slack x (fill + T_k).

The choice (`decide`): of every (B, k) with ``B k <= max_frames`` and B at most twice the
largest size measured so far (the search grows by doubling, so a wrong guess costs one step), the
highest predicted throughput whose latency is within ``headroom x budget``; ties (within 3 %)
go to the least latency, so a source slower than the tree gets small batches (waiting to fill a
batch only costs latency). When no choice meets the budget: the least latency. A change needs
``settle`` results measured under the current choice and, unless the current one misses the
budget, a clear gain. ``max_wait_s`` bounds how long a short batch waits for the rest of its
frames from the source (the ledger sends it then), so a source that slows down cannot hold
frames past the budget.

Pure: no I/O, no clock; tested with made-up timings (tests/test_batching.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AdaptiveBatching", "Choice", "FixedBatching"]

HEADROOM = 0.8
"""Predicted latency is kept under this share of the budget (noise, a late core)."""
TIE = 0.03
"""Throughputs within this share of the best count as equal (then the least latency wins)."""
SLACK_ALPHA = 0.1
"""Weight of a new batch in the slack (measured / predicted latency): slower than the model's
own means, so that it corrects what the model misses, not what it has yet to learn."""
HALF_LIFE = 20
"""Results after which a batch size's measurement counts half in the fit."""
STALE = 4
"""A table whose newest measurement is older than STALE x HALF_LIFE results is not used (the
choice that it measured is derived from the others instead)."""
GAIN = 0.05
"""A settled choice is changed only for this much more predicted throughput (or when it misses
the budget)."""


@dataclass(frozen=True)
class Choice:
    """What the coordinator uses: frames per message, batches in flight, the fill deadline.

    Attributes
    ----------
    batch_frames : int >= 1, frames per message
    batches_in_flight : int >= 1 (credit window = batch_frames * batches_in_flight)
    max_wait_s : float, longest a batch's first frame waits for the rest (inf: no deadline)
    latency_s, fps : float, what the model predicts for it (nan before any measurement)
    meets_budget : bool, the prediction is within the budget (True for a fixed choice)
    """

    batch_frames: int
    batches_in_flight: int
    max_wait_s: float = float("inf")
    latency_s: float = float("nan")
    fps: float = float("nan")
    meets_budget: bool = True

    @property
    def window(self) -> int:
        return self.batch_frames * self.batches_in_flight


class _Mean:
    """Exponential mean of one quantity (None until the first sample)."""

    __slots__ = ("alpha", "n", "value", "last")

    def __init__(self, alpha: float):
        self.alpha, self.n, self.value, self.last = alpha, 0, None, 0

    def add(self, x: float, when: int = 0) -> None:
        self.n += 1
        self.last = when
        self.value = x if self.value is None else self.value + self.alpha * (x - self.value)


def fit_line(sizes, values, weights) -> tuple:
    """Least-squares ``y = a + b B`` over the sizes seen, b >= 0 and a >= 0; one size: the
    constant (b = 0).

    Parameters
    ----------
    sizes, values, weights : (M,) arrays, batch sizes, mean seconds, sample counts

    Returns
    -------
    (a, b) : seconds, seconds per frame
    """
    B = np.asarray(sizes, float)
    y = np.asarray(values, float)
    w = np.asarray(weights, float)
    if len(B) == 1 or np.ptp(B) == 0:
        return float(np.average(y, weights=w)), 0.0
    Bm, ym = np.average(B, weights=w), np.average(y, weights=w)
    b = max(0.0, float(np.sum(w * (B - Bm) * (y - ym)) / np.sum(w * (B - Bm) ** 2)))
    a = ym - b * Bm
    if a < 0:  # no negative fixed cost: the line through the origin
        a, b = 0.0, float(np.sum(w * B * y) / np.sum(w * B * B))
    return float(a), b


class FixedBatching:
    """``batch_frames`` set in the config: one choice, whatever is measured (same events)."""

    adaptive = False

    def __init__(self, batch_frames: int, credit_window: int):
        self.choice = Choice(batch_frames, max(1, credit_window // batch_frames))
        self.window = credit_window

    def arrival(self, now_s, since_s):
        pass

    def sent(self, key, n, now_s, first_s):
        pass

    def result(self, key, now_s):
        pass

    def lost(self, key):
        pass

    def reset(self):
        pass

    def decide(self) -> Choice:
        return self.choice


class AdaptiveBatching:
    """Chooses batch size and batches in flight from measured timings (see the module).

    Parameters
    ----------
    budget_s : float > 0, the latency budget (a frame's time source to sink), seconds
    max_frames : int >= 1, frames in flight at most (``credit_window``)
    max_batches : int >= 1, batches in flight at most (2: one batch in the tree while the next
        one queues; on a few cores more only add latency, Little's law, and a queued batch's
        time in the tree cannot tell traversal from queueing: measured with made-up trees,
        tests/test_batching.py, 1..4 missed budgets that 1..2 met)
    min_batches : int, batches in flight at least
    settle : int >= 1, results under a choice before it may change
    alpha : float in (0, 1], weight of a new sample in every exponential mean
    """

    adaptive = True

    def __init__(self, budget_s: float, max_frames: int, max_batches: int = 2, settle: int = 3,
                 alpha: float = 0.25, min_batches: int = 1):
        if not budget_s > 0 or max_frames < 1 or max_batches < 1 or settle < 1:
            raise ValueError("budget_s > 0, max_frames >= 1, max_batches >= 1, settle >= 1")
        self.budget_s = float(budget_s)
        self.max_frames = int(max_frames)
        self.max_batches = int(max_batches)
        self.min_batches = min(int(min_batches), self.max_batches)
        self.settle = int(settle)
        self.alpha = float(alpha)
        self.gap = _Mean(alpha)  # the source's seconds per frame
        self.in_tree: dict = {}  # k -> {B -> _Mean}: a batch's time in the tree, T_k(B)
        self.service: dict = {}  # B -> _Mean of S(B) samples
        self.slack = 1.0
        self.choice = Choice(1, min(2, self.max_batches, self.max_frames))
        self.since_change = 0
        self.results = 0  # results so far (the age of a measurement)
        self._flight: dict = {}  # key -> (n, sent_s, first_s, k), in send order
        self._last_out_s = None  # the last result's time

    # -- events ------------------------------------------------------------------------------

    def arrival(self, now_s: float, since_s: float) -> None:
        """A frame from the source at `now_s`; the coordinator was ready for it since
        `since_s`."""
        self.gap.add(max(0.0, now_s - since_s))

    def sent(self, key: int, n: int, now_s: float, first_s: float) -> None:
        """A batch of `n` frames (named `key`, its first frame taken at `first_s`) was sent."""
        self._flight[key] = (int(n), now_s, first_s, self.choice.batches_in_flight)

    def result(self, key: int, now_s: float) -> None:
        """The result of batch `key` reached the sink at `now_s`."""
        entry = self._flight.pop(key, None)
        if entry is None:
            return
        for older in [b for b in self._flight if b < key]:  # lost inside the tree
            del self._flight[older]
        n, sent_s, first_s, k = entry
        last = self._last_out_s
        if last is not None and sent_s < last:  # it queued behind the batch ahead
            self._sample(self.service, n, now_s - last)
        self._sample(self.in_tree.setdefault(k, {}), n, now_s - sent_s)
        self._last_out_s = now_s
        # what the model (with this sample) predicts for this batch, against what it took
        predicted = float(self.predict(n, k)[1][0]) / self.slack
        if np.isfinite(predicted) and predicted > 0:
            ratio = min(3.0, max(0.5, (now_s - first_s) / predicted))
            self.slack += SLACK_ALPHA * (ratio - self.slack)
        self.since_change += 1
        self.results += 1

    def lost(self, key: int) -> None:
        """Batch `key` will not come back (lost in the tree, abandoned): no sample."""
        self._flight.pop(key, None)

    def reset(self) -> None:
        """The stream ended: nothing is in flight any more (the measurements stay)."""
        self._flight.clear()
        self._last_out_s = None

    def _sample(self, table, n, seconds):
        table.setdefault(n, _Mean(self.alpha)).add(max(seconds, 0.0), self.results)

    # -- the model ---------------------------------------------------------------------------

    def _line(self, table):
        """(a, b) of the table's line, or None when it is empty or not measured lately."""
        sizes = [b for b, m in table.items() if m.n]
        if not sizes:
            return None
        # recent sizes count: a size last measured HALF_LIFE results ago counts half (a tree
        # that got slower is not averaged with what it cost before)
        age = np.array([self.results - table[b].last for b in sizes], float)
        if age.min() > STALE * HALF_LIFE:
            return None
        w = np.array([min(table[b].n, 8) for b in sizes], float) * 0.5 ** (age / HALF_LIFE)
        keep = w >= 0.05 * w.max()
        return fit_line(np.array(sizes)[keep], np.array([table[b].value for b in sizes])[keep],
                        w[keep])

    def _in_tree(self, B, k: int, S, lines):
        """T_k(B), seconds, (M,) for the sizes B: measured, else derived (see the module)."""
        line = lines.get(k)
        if line is not None:
            return line[0] + line[1] * B
        smaller = [j for j in lines if j < k]
        if smaller:
            j = max(smaller)
            return np.maximum(lines[j][0] + lines[j][1] * B, k * S)
        j = min(lines)
        return np.maximum((lines[j][0] + lines[j][1] * B) * k / j, k * S)

    def predict(self, B, k):
        """Predicted (frames/s, latency s) of B frames per message, k batches in flight
        ((M,) arrays of sizes and batches in flight); (nan, nan) before any result."""
        B = np.atleast_1d(np.asarray(B, float))
        k = np.broadcast_to(np.atleast_1d(np.asarray(k)), B.shape)
        lines = {j: ln for j, t in self.in_tree.items() if (ln := self._line(t)) is not None}
        if not lines:
            nan = np.full(B.shape, np.nan)
            return nan, nan
        st = self._line(self.service)
        T = np.empty(B.shape)
        S = np.empty(B.shape)
        for kk in np.unique(k):
            sel = k == kk
            if st is not None:
                S[sel] = st[0] + st[1] * B[sel]
            else:  # never queued: assume no overlap between batches
                j = min(lines)
                S[sel] = lines[j][0] + lines[j][1] * B[sel]
            S[sel] = np.maximum(S[sel], 1e-6)
            T[sel] = np.maximum(self._in_tree(B[sel], int(kk), S[sel], lines), 1e-6)
        gap = self.gap.value or 0.0
        fps = np.minimum(np.minimum(B / S, k * B / T), 1.0 / gap if gap > 0 else np.inf)
        latency = self.slack * ((B - 1) * gap + T)
        return fps, latency

    def decide(self) -> Choice:
        """The choice after the events so far (the same one until it has settled)."""
        if self.since_change < self.settle:
            return self.choice
        seen = [b for t in self.in_tree.values() for b in t]
        if not seen:
            return self.choice
        b_max = min(self.max_frames, 2 * max(seen))
        B, k = np.meshgrid(np.arange(1, b_max + 1),
                           np.arange(self.min_batches, self.max_batches + 1), indexing="ij")
        ok = B * k <= self.max_frames
        B, k = B[ok], k[ok]
        fps, lat = self.predict(B, k)
        limit = HEADROOM * self.budget_s
        meets = lat <= limit
        if meets.any():
            best = fps[meets].max()
            pick = meets & (fps >= (1 - TIE) * best)
            i = np.flatnonzero(pick)[np.argmin(lat[pick])]
        else:
            i = int(np.argmin(lat))
        cur = np.flatnonzero((B == self.choice.batch_frames) & (k == self.choice.batches_in_flight))
        if len(cur):  # keep a settled choice unless another one is clearly better
            c = cur[0]
            if meets[c]:
                keep = fps[c] >= (1 - GAIN) * fps[i] and lat[c] <= (1 + 4 * GAIN) * lat[i]
            else:
                keep = not meets.any() and lat[c] <= (1 + GAIN) * lat[i]
            if keep:
                i = c
        new = self._choice(int(B[i]), int(k[i]), float(fps[i]), float(lat[i]), bool(meets[i]))
        if (new.batch_frames, new.batches_in_flight) != (self.choice.batch_frames,
                                                        self.choice.batches_in_flight):
            self.since_change = 0
        self.choice = new
        return new

    def _choice(self, B, k, fps, lat, meets) -> Choice:
        # a short batch goes when waiting longer for its other frames would spend the rest of
        # the budget (when the budget cannot be met: twice the expected fill time)
        gap = self.gap.value or 0.0
        in_tree = lat / self.slack - (B - 1) * gap
        if B == 1:
            wait = 0.0
        elif meets:
            wait = max(0.0, HEADROOM * self.budget_s / self.slack - in_tree)
        else:
            wait = 2.0 * (B - 1) * gap
        return Choice(B, k, wait, lat, fps, meets)
