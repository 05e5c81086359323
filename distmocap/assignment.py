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

__all__ = ["sparse_assignment"]


@njit(cache=True, nogil=True)
def _components(rows, cols, n_rows, n_cols):  # pragma: no cover
    """Compiled: the connected components of the bipartite graph with edges (rows, cols).

    Returns
    -------
    trivial : (E,) bool, the edge is its component (one row, one column, one edge)
    ptr : (K+1,) int64, edges of the k-th other component are ``edges[ptr[k]:ptr[k + 1]]``
    edges : (E',) int64, in ascending order within a component
    local_r, local_c : (E',) int64, rank of the edge's row (column) among the component's
        distinct rows (columns), ascending
    n_r, n_c : (K,) int64, distinct rows and columns of each component
    """
    E = len(rows)
    N = n_rows + n_cols
    parent = np.arange(N)
    for e in range(E):
        a, b = rows[e], n_rows + cols[e]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            parent[max(a, b)] = min(a, b)
    root = np.empty(E, np.int64)
    n_edges = np.zeros(N, np.int64)
    for e in range(E):
        a = rows[e]
        while parent[a] != a:
            a = parent[a]
        root[e] = a
        n_edges[a] += 1
    # distinct rows and columns per component: mark each node once
    n_rn = np.zeros(N, np.int64)
    n_cn = np.zeros(N, np.int64)
    seen = np.zeros(N, np.bool_)
    for e in range(E):
        if not seen[rows[e]]:
            seen[rows[e]] = True
            n_rn[root[e]] += 1
        if not seen[n_rows + cols[e]]:
            seen[n_rows + cols[e]] = True
            n_cn[root[e]] += 1
    trivial = np.empty(E, np.bool_)
    comp = np.full(N, -1, np.int64)
    K = 0
    for e in range(E):
        r = root[e]
        trivial[e] = n_rn[r] == 1 and n_cn[r] == 1 and n_edges[r] == 1
        if not trivial[e] and comp[r] < 0:
            comp[r] = K
            K += 1
    ptr = np.zeros(K + 1, np.int64)
    n_r = np.zeros(K, np.int64)
    n_c = np.zeros(K, np.int64)
    for r in range(N):
        if comp[r] >= 0:
            ptr[comp[r] + 1] = n_edges[r]
            n_r[comp[r]] = n_rn[r]
            n_c[comp[r]] = n_cn[r]
    for k in range(K):
        ptr[k + 1] += ptr[k]
    edges = np.empty(ptr[K], np.int64)
    fill = ptr[:K].copy()
    for e in range(E):
        if not trivial[e]:
            k = comp[root[e]]
            edges[fill[k]] = e
            fill[k] += 1
    local_r = np.empty(ptr[K], np.int64)
    local_c = np.empty(ptr[K], np.int64)
    for k in range(K):
        sel = edges[ptr[k]:ptr[k + 1]]
        ur = np.unique(rows[sel])
        uc = np.unique(cols[sel])
        local_r[ptr[k]:ptr[k + 1]] = np.searchsorted(ur, rows[sel])
        local_c[ptr[k]:ptr[k + 1]] = np.searchsorted(uc, cols[sel])
    return trivial, ptr, edges, local_r, local_c, n_r, n_c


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
    trivial, ptr, edges, local_r, local_c, n_r, n_c = _components(rows, cols, int(n_rows),
                                                                  int(n_cols))
    chosen = [np.flatnonzero(trivial)]
    for k in range(len(ptr) - 1):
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
