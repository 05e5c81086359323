"""Joining the messages of a node's children by batch (`Joiner`), a pure state machine."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Any

from ..topology import SOURCE

logger = logging.getLogger("distmocap.runtime.node")


# ------------------------------------------------------------------------------------------------
# joining children's messages by batch

@dataclass
class _Input:
    """One child's message for a batch (decoded payload or a lost notice)."""

    frames: tuple
    payload: Any = None
    lost: str | None = None
    lost_node: int | None = None
    nbytes: int = 0
    transport_ns: int = -1
    t_recv_ns: int = 0
    decode_ns: int = 0
    decode_cpu_ns: int = 0


@dataclass(frozen=True)
class JoinEvent:
    """What the joiner hands on: ``kind`` "ready" (every sender's input is in), "lost" (a
    sender's input was a lost notice) or "gap" (dropped: the buffer was full and some sender
    never delivered); ``inputs`` sender -> _Input of what arrived."""

    kind: str
    key: int
    frames: tuple
    inputs: dict
    reason: str = ""
    lost_node: int | None = None


class Joiner:
    """Join the messages of a node's senders by batch key (the batch's first frame).

    Inputs may arrive in any order. A batch is complete when every sender delivered it. An input
    for a batch already complete (or lost, or forgotten by `purge`) is a duplicate or stale and
    is dropped and counted. At most `capacity` batches wait; when one more arrives the oldest is
    dropped as a gap (reported with the senders that never delivered).

    Parameters
    ----------
    senders : tuple of sender ids (the join slots)
    capacity : int >= 1, batches held at most
    """

    def __init__(self, senders, capacity: int):
        if not senders:
            raise ValueError("a joiner needs at least one sender")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.senders = tuple(senders)
        self.capacity = int(capacity)
        self.pending: dict = {}
        self._done: set = set()
        self._done_order: deque = deque()
        self.floor: int | None = None
        self.duplicates = 0
        self.stale = 0
        self.gaps = 0
        self.mismatched = 0
        self.max_pending = 0

    def __len__(self):
        return len(self.pending)

    def _finish(self, key):
        self.pending.pop(key, None)
        self._done.add(key)
        self._done_order.append(key)
        while len(self._done_order) > 4 * self.capacity:
            old = self._done_order.popleft()
            self._done.discard(old)
            self.floor = old if self.floor is None else max(self.floor, old)

    def add(self, sender, key: int, item: _Input) -> list:
        """Add one sender's input for batch `key`; returns the JoinEvents it completes."""
        if sender not in self.senders:
            raise ValueError(f"{sender!r} is not a sender of this joiner ({self.senders})")
        slot = self.pending.get(key)
        if slot is None:
            if key in self._done:
                self.duplicates += 1
                return []
            if self.floor is not None and key <= self.floor:
                self.stale += 1
                return []
        elif sender in slot:
            self.duplicates += 1
            return []
        if item.lost is not None:
            got = dict(slot or {})
            got[sender] = item
            self._finish(key)
            return [JoinEvent("lost", key, item.frames, got, item.lost, item.lost_node)]
        if slot is None:
            slot = self.pending[key] = {}
        slot[sender] = item
        first = next(iter(slot.values()))
        if item.frames != first.frames:
            self.mismatched += 1
            self._finish(key)
            return [JoinEvent("lost", key, first.frames, slot,
                              f"children sent different frames for batch {key}: "
                              f"{list(first.frames)} and {list(item.frames)}")]
        events = []
        if len(slot) == len(self.senders):
            self._finish(key)
            events.append(JoinEvent("ready", key, item.frames, slot))
        while len(self.pending) > self.capacity:
            events.append(self._gap(min(self.pending)))
        self.max_pending = max(self.max_pending, len(self.pending))
        return events

    def _gap(self, key) -> JoinEvent:
        slot = self.pending[key]
        missing = [s for s in self.senders if s not in slot]
        self.gaps += 1
        self._finish(key)
        frames = next(iter(slot.values())).frames
        names = ", ".join("the source" if s == SOURCE else f"node {s}" for s in missing)
        return JoinEvent("gap", key, frames, slot, f"no input from {names}")

    def purge(self, upto: int) -> list:
        """Forget every batch with key <= `upto` (their frames are lost); later inputs for them
        are stale. Returns the keys dropped from the buffer."""
        dropped = sorted(k for k in self.pending if k <= upto)
        for k in dropped:
            self.pending.pop(k)
        self.floor = upto if self.floor is None else max(self.floor, upto)
        return dropped

    def drain(self) -> list:
        """Gap events for everything still waiting (end of a run)."""
        return [self._gap(k) for k in sorted(self.pending)]
