"""Stable compiled sorts: one bottom-up merge sort, specialised by its comparator.

`merge_sort_by(before)` compiles the merge sort for one comparator ``before(i, j, keys)``
(element `i` goes before element `j`; `keys` is the tuple of arrays it reads). numba inlines
the comparator into the sort it is built for; a comparator passed as an argument at run time
would make every caller uncachable (a dispatcher argument is a dynamic global to numba's
cache), so each order is built once here, at import.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["merge_sort_by", "rank_by_score", "slot_x_order"]


def merge_sort_by(before):
    """A compiled ``order(m, keys) -> (m,) int64``: the positions 0..m-1 sorted by
    ``before(i, j, keys)`` (a strict order; ties keep their positions: stable), by a bottom-up
    merge sort. `before` must be a compiled (``njit``) function."""

    def order_by(m, keys):  # pragma: no cover (compiled)
        order = np.arange(m)
        tmp = np.empty(m, np.int64)
        width = 1
        while width < m:
            for lo in range(0, m, 2 * width):
                mid, hi = min(lo + width, m), min(lo + 2 * width, m)
                i, j, k = lo, mid, lo
                while i < mid and j < hi:
                    if before(order[j], order[i], keys):
                        tmp[k] = order[j]
                        j += 1
                    else:
                        tmp[k] = order[i]
                        i += 1
                    k += 1
                while i < mid:
                    tmp[k] = order[i]
                    i += 1
                    k += 1
                while j < hi:
                    tmp[k] = order[j]
                    j += 1
                    k += 1
            order, tmp = tmp, order
            width *= 2
        return order

    return njit(cache=True, nogil=True)(order_by)


@njit(cache=True, nogil=True)
def _score_before(a, b, n, rms):  # pragma: no cover
    """Hypothesis `a` ranks before `b`: more rays, then smaller RMS (non-finite as infinite),
    then the lower index."""
    if n[a] != n[b]:
        return n[a] > n[b]
    ra = rms[a] if np.isfinite(rms[a]) else np.inf
    rb = rms[b] if np.isfinite(rms[b]) else np.inf
    if ra != rb:
        return ra < rb
    return a < b


@njit(cache=True, nogil=True)
def _queued_before(i, j, keys):  # pragma: no cover
    """Position `i` of the queue ``q`` goes before position `j` (`_score_before` of the
    hypotheses there); ``keys = (q, n, rms)``."""
    q, n, rms = keys
    return _score_before(q[i], q[j], n, rms)


@njit(cache=True, nogil=True)
def _slot_x_before(i, j, keys):  # pragma: no cover
    """Element `i` goes before `j`: smaller slot, then smaller x; ``keys = (slot, x)``."""
    slot, x = keys
    return slot[i] < slot[j] or (slot[i] == slot[j] and x[i] < x[j])


_by_score = merge_sort_by(_queued_before)
_by_slot_x = merge_sort_by(_slot_x_before)


@njit(cache=True, nogil=True)
def rank_by_score(q, n, rms):  # pragma: no cover
    """Positions 0..len(q)-1 of the hypotheses `q` best first (more rays ``n``, then smaller
    RMS ``rms``, then the lower index: a total order).

    q : (Q,) int64 hypothesis indices; n : (H,) int64 rays; rms : (H,) float64 px
    """
    return _by_score(len(q), (q, n, rms))


@njit(cache=True, nogil=True)
def slot_x_order(slot, x):  # pragma: no cover
    """``np.lexsort((x, slot))``: by slot, then x, then index (stable).

    slot : (N,) int64; x : (N,) float64
    """
    return _by_slot_x(len(x), (slot, x))
