"""Optimal one-to-one assignment on a sparse bipartite graph.

Used wherever distmocap pairs two sets under a gate: reconstructed points with truth markers
(`distmocap.evaluate`), back-projected hypotheses with the centroids of a camera
(`distmocap.reconstruct.kernels.reassociate`). Candidate edges come from a spatial index; the
graph is split into connected components (a compiled union-find, `_components`), a
component of one edge is taken as it is, and every other component is solved exactly with the
Hungarian method (`scipy.optimize.linear_sum_assignment`) on a dense matrix whose missing edges
cost a finite gate larger than any sum of admissible costs, so that the solution first maximises
the number of pairs, then minimises their summed cost.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

__all__ = ["sparse_assignment", "union"]


@njit(cache=True, nogil=True)
def union(parent, a, b):  # pragma: no cover
    """Union-find: join the sets of nodes `a` and `b` in the forest `parent` (N,) int64 (in
    place, halving the paths it walks); the smaller root becomes the root of both. Compiled,
    for the compiled kernels."""
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    while parent[b] != b:
        parent[b] = parent[parent[b]]
        b = parent[b]
    if a != b:
        parent[max(a, b)] = min(a, b)


@njit(cache=True, nogil=True)
def _components(rows, cols, n_rows, n_cols):  # pragma: no cover
    """Compiled: the connected components of the bipartite graph with edges (rows, cols).

    Returns
    -------
    comp : (E,) int64, component of each edge: -1 when the edge is its component (one row, one
        column, one edge), else 0..K-1 in order of first appearance
    n_r, n_c : (K,) int64, distinct rows and columns of each component
    """
    E = len(rows)
    N = n_rows + n_cols
    parent = np.arange(N)
    for e in range(E):
        union(parent, rows[e], n_rows + cols[e])
    root = np.empty(E, np.int64)
    n_edges = np.zeros(N, np.int64)
    n_rn = np.zeros(N, np.int64)  # distinct rows and columns per root: each node counted once
    n_cn = np.zeros(N, np.int64)
    seen = np.zeros(N, np.bool_)
    for e in range(E):
        a = rows[e]
        while parent[a] != a:
            a = parent[a]
        root[e] = a
        n_edges[a] += 1
        if not seen[rows[e]]:
            seen[rows[e]] = True
            n_rn[a] += 1
        if not seen[n_rows + cols[e]]:
            seen[n_rows + cols[e]] = True
            n_cn[a] += 1
    comp = np.empty(E, np.int64)
    index = np.full(N, -1, np.int64)
    K = 0
    for e in range(E):
        r = root[e]
        if n_rn[r] == 1 and n_cn[r] == 1 and n_edges[r] == 1:
            comp[e] = -1
            continue
        if index[r] < 0:
            index[r] = K
            K += 1
        comp[e] = index[r]
    n_r = np.empty(K, np.int64)
    n_c = np.empty(K, np.int64)
    for r in range(N):
        if index[r] >= 0:
            n_r[index[r]] = n_rn[r]
            n_c[index[r]] = n_cn[r]
    return comp, n_r, n_c


def _local_ranks(comp, values):
    """Rank of each value among the distinct values of its component, ascending (E,)."""
    if len(values) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((values, comp))
    c, v = comp[order], values[order]
    new_comp = np.r_[True, c[1:] != c[:-1]]
    new_value = new_comp | np.r_[True, v[1:] != v[:-1]]
    count = np.cumsum(new_value) - 1
    rank = np.empty(len(order), np.int64)
    rank[order] = count - np.maximum.accumulate(np.where(new_comp, count, 0))
    return rank


def _one_sided(edges, comp, rows, cols, cost, one_row):
    """The chosen edge of each component with one row or one column (E,) -> (K,).

    Its cheapest edge; among equal costs the one at the smallest node of the many-node side
    (``linear_sum_assignment`` on the component's dense matrix scans that side in order and
    keeps the first minimum), and among repeated edges of that node pair the last one (the
    dense matrix holds the last of equal costs written)."""
    other = np.where(one_row, cols, rows)
    order = np.lexsort((-edges, other, cost, comp))
    first = np.r_[True, comp[order][1:] != comp[order][:-1]]
    return edges[order[first]]


def _two_by_two(edges, comp, rows, cols, cost):
    """The chosen edges of components of two rows and two columns (E,): (chosen edges,
    components solved). A node pair's cost is its cheapest edge's (the last of equal ones, as
    the dense matrix holds); the matching of the smaller summed cost wins; components whose
    two matchings cost the same are left unsolved."""
    key = _local_ranks(comp, rows) * 2 + _local_ranks(comp, cols)
    order = np.lexsort((-edges, cost, key, comp))
    first = np.r_[True, (comp[order][1:] != comp[order][:-1]) |
                  (key[order][1:] != key[order][:-1])]
    best = order[first]
    ids, local = np.unique(comp[best], return_inverse=True)
    D = np.full((len(ids), 4), np.inf)
    at = np.full((len(ids), 4), -1, np.int64)
    D[local, key[best]] = cost[best]
    at[local, key[best]] = edges[best]
    straight, crossed = D[:, 0] + D[:, 3], D[:, 1] + D[:, 2]
    take = np.where((straight < crossed)[:, None], at[:, [0, 3]], at[:, [1, 2]])
    done = straight != crossed
    return take[done].ravel(), ids[done]


def sparse_assignment(rows, cols, cost, n_rows: int, n_cols: int) -> np.ndarray:
    """The edges of an optimal one-to-one matching.

    Parameters
    ----------
    rows : (E,) int, row node of each candidate edge (0..n_rows-1)
    cols : (E,) int, column node of each candidate edge (0..n_cols-1)
    cost : (E,) float, finite non-negative cost of each edge
    n_rows, n_cols : int

    Returns
    -------
    chosen : (P,) int64, indices into the edge arrays, ascending; no row or column twice
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    cost = np.asarray(cost, dtype=float)
    E = len(rows)
    if E == 0:
        return np.zeros(0, np.int64)
    if rows.min() < 0 or rows.max() >= n_rows or cols.min() < 0 or cols.max() >= n_cols:
        raise ValueError(f"rows must be in 0..{n_rows - 1} and cols in 0..{n_cols - 1}")
    comp, n_r, n_c = _components(rows, cols, int(n_rows), int(n_cols))
    chosen = [np.flatnonzero(comp < 0)]
    # a component with one row (or one column) takes its cheapest edge: vectorized, with the
    # Hungarian method's choice among equal costs (`_one_sided`)
    one = np.flatnonzero(comp >= 0)
    one = one[np.minimum(n_r, n_c)[comp[one]] == 1]
    if len(one):
        chosen.append(_one_sided(one, comp[one], rows[one], cols[one], cost[one],
                                 n_r[comp[one]] == 1))
    # 2 x 2 components: the cheaper of their two perfect matchings (every connected 2 x 2
    # graph has one); a tie goes to the Hungarian method below
    solved = np.minimum(n_r, n_c) == 1
    square = np.flatnonzero(comp >= 0)
    square = square[(n_r[comp[square]] == 2) & (n_c[comp[square]] == 2)]
    if len(square):
        picked, done = _two_by_two(square, comp[square], rows[square], cols[square],
                                   cost[square])
        chosen.append(picked)
        solved[done] = True
    hard = np.flatnonzero(comp >= 0)
    hard = hard[~solved[comp[hard]]]
    edges = hard[np.argsort(comp[hard], kind="stable")]  # by component, ascending within
    ptr = np.searchsorted(comp[edges], np.arange(len(n_r) + 1))
    local_r = _local_ranks(comp[edges], rows[edges])
    local_c = _local_ranks(comp[edges], cols[edges])
    for k in np.flatnonzero(~solved):
        sel = edges[ptr[k]:ptr[k + 1]]
        ri, ci = local_r[ptr[k]:ptr[k + 1]], local_c[ptr[k]:ptr[k + 1]]
        gate = (float(cost[sel].max()) + 1.0) * (min(n_r[k], n_c[k]) + 1) * 2.0
        dense = np.full((n_r[k], n_c[k]), gate)
        edge_at = np.full((n_r[k], n_c[k]), -1, np.int64)
        # where two edges join the same nodes the cheaper one counts
        srt = np.argsort(-cost[sel], kind="stable")
        dense[ri[srt], ci[srt]] = cost[sel][srt]
        edge_at[ri[srt], ci[srt]] = sel[srt]
        r, c = linear_sum_assignment(dense)
        keep = dense[r, c] < gate
        chosen.append(edge_at[r[keep], c[keep]])
    return np.sort(np.concatenate(chosen))
