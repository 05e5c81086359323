"""Optimal one-to-one assignment on a sparse bipartite graph.

Used wherever distmocap pairs two sets under a gate: reconstructed points with truth markers
(`distmocap.evaluate`), back-projected hypotheses with the centroids of a camera
(`distmocap.reconstruct.kernels.reassociate`). Candidate edges come from a spatial index; the
graph is split into connected components (`scipy.sparse.csgraph.connected_components`), a
component of one edge is taken as it is, and every other component is solved exactly with the
Hungarian method (`scipy.optimize.linear_sum_assignment`) on a dense matrix whose missing edges
cost a finite gate larger than any sum of admissible costs, so that the solution first maximises
the number of pairs, then minimises their summed cost.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = ["sparse_assignment"]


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
    graph = coo_matrix((np.ones(E, dtype=np.int8), (rows, cols + n_rows)),
                       shape=(n_rows + n_cols, n_rows + n_cols))
    _, label = connected_components(graph, directed=False)
    edge_label = label[rows]
    n_r = np.bincount(label[:n_rows], minlength=label.max() + 1)
    n_c = np.bincount(label[n_rows:], minlength=label.max() + 1)
    edges_in = np.bincount(edge_label, minlength=label.max() + 1)
    trivial = (n_r[edge_label] == 1) & (n_c[edge_label] == 1) & (edges_in[edge_label] == 1)
    chosen = [np.flatnonzero(trivial)]
    hard = np.flatnonzero(~trivial)
    if hard.size:
        order = hard[np.argsort(edge_label[hard], kind="stable")]
        comp = edge_label[order]
        starts = np.flatnonzero(np.r_[True, comp[1:] != comp[:-1]])
        for s, e in zip(starts, np.r_[starts[1:], order.size]):
            sel = order[s:e]
            ur, ri = np.unique(rows[sel], return_inverse=True)
            uc, ci = np.unique(cols[sel], return_inverse=True)
            gate = (float(cost[sel].max()) + 1.0) * (min(ur.size, uc.size) + 1) * 2.0
            dense = np.full((ur.size, uc.size), gate)
            edge_at = np.full((ur.size, uc.size), -1, np.int64)
            # where two edges join the same nodes the cheaper one counts
            srt = np.argsort(-cost[sel], kind="stable")
            dense[ri[srt], ci[srt]] = cost[sel][srt]
            edge_at[ri[srt], ci[srt]] = sel[srt]
            r, c = linear_sum_assignment(dense)
            keep = dense[r, c] < gate
            chosen.append(edge_at[r[keep], c[keep]])
    return np.sort(np.concatenate(chosen))
