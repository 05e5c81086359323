"""Set operations on integer ids (centroid gids, frame numbers, keys) by lookup tables.

numpy's ``unique`` and ``isin`` sort or hash; the ids of one frame or batch are small dense
integers (gids 0..K-1 of a batch, frames of a batch, owner * C + camera), so a boolean or index
table over their range does the same in one linear pass. Each function falls back to numpy when
the range is much wider than the arrays (a table would cost more than it saves). Results equal
numpy's exactly (tests/test_reconstruct.py checks them against numpy on random input).

Measured on thesis-256 (tree, batch of 32 frames, one core): ``np.unique``/``np.isin`` took
1.7 s of 6.8 s of node time.
"""

from __future__ import annotations

import numpy as np

__all__ = ["isin", "unique", "unique_inverse", "has_duplicates", "lookup", "dense_span"]

# A table costs about its span in memory traffic; hashing or sorting costs tens of ns per
# element. Membership only clears and indexes the table (cheap per span element); the others
# scan it (flatnonzero, cumsum, bincount), so they get a tighter bound.
_ISIN_SLACK, _ISIN_FLOOR = 256, 65536
_SCAN_SLACK, _SCAN_FLOOR = 16, 4096


def dense_span(*arrays, slack=_SCAN_SLACK, floor=_SCAN_FLOOR):
    """(lo, span) over the arrays: a table indexed by ``value - lo`` holds every value of
    them; None when the span exceeds ``slack * n + floor`` (n values: a table would not pay)
    or the arrays are empty."""
    lo = hi = None
    n = 0
    for a in arrays:
        if len(a):
            amin, amax = int(a.min()), int(a.max())
            lo = amin if lo is None else min(lo, amin)
            hi = amax if hi is None else max(hi, amax)
            n += len(a)
    if lo is None:
        return None
    span = hi - lo + 1
    if span > slack * n + floor:
        return None
    return lo, span


def _ints(a):
    a = np.asarray(a)
    if a.dtype.kind not in "iu":
        if a.size == 0:
            return a.astype(np.int64)
        raise TypeError(f"integer ids expected, got dtype {a.dtype}")
    return a.ravel()


def isin(a, b) -> np.ndarray:
    """``np.isin(a, b)`` for integer arrays: (N,) bool, True where a[i] is in b."""
    a, b = _ints(a), _ints(b)
    if len(a) == 0 or len(b) == 0:
        return np.zeros(len(a), dtype=bool)
    r = dense_span(a, b, slack=_ISIN_SLACK, floor=_ISIN_FLOOR)
    if r is None:
        return np.isin(a, b)
    lo, span = r
    table = np.zeros(span, dtype=bool)
    table[b - lo] = True
    return table[a - lo]


def unique(a) -> np.ndarray:
    """``np.unique(a)`` for an integer array: sorted distinct values, a's dtype."""
    a = _ints(a)
    r = dense_span(a)
    if r is None:
        return np.unique(a)
    lo, span = r
    table = np.zeros(span, dtype=bool)
    table[a - lo] = True
    return (np.flatnonzero(table) + lo).astype(a.dtype, copy=False)


def unique_inverse(a) -> tuple:
    """``np.unique(a, return_inverse=True)`` for an integer array: (values, inverse int64)."""
    a = _ints(a)
    r = dense_span(a)
    if r is None:
        values, inverse = np.unique(a, return_inverse=True)
        return values, inverse.astype(np.int64, copy=False).ravel()
    lo, span = r
    table = np.zeros(span, dtype=bool)
    table[a - lo] = True
    values = np.flatnonzero(table)
    rank = np.cumsum(table, dtype=np.int64) - 1
    return (values + lo).astype(a.dtype, copy=False), rank[a - lo]


def has_duplicates(a) -> bool:
    """True when some value occurs twice in the integer array `a`."""
    a = _ints(a)
    r = dense_span(a)
    if r is None:
        return len(np.unique(a)) != len(a)
    lo, span = r
    return bool((np.bincount(a - lo, minlength=span) > 1).any())


def lookup(keys, values, queries, missing=-1) -> np.ndarray:
    """The value of each query's key: (Q,) int64, ``values[i]`` where ``keys[i] == queries[q]``,
    `missing` where no key equals it.

    keys : (N,) int, distinct; values : (N,) int; queries : (Q,) int
    """
    keys, queries = _ints(keys), _ints(queries)
    values = np.asarray(values, dtype=np.int64)
    out = np.full(len(queries), missing, np.int64)
    if len(keys) == 0 or len(queries) == 0:
        return out
    r = dense_span(keys, queries)
    if r is not None:
        lo, span = r
        table = np.full(span, missing, np.int64)
        table[keys - lo] = values
        return table[queries - lo]
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    at = np.minimum(np.searchsorted(sorted_keys, queries), len(keys) - 1)
    hit = sorted_keys[at] == queries
    out[hit] = values[order[at[hit]]]
    return out
