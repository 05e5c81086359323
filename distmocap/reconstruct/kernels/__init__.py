"""The reconstruction kernels every mode shares (centralized, in-process tree, process tree).

All functions are pure; they work on whole tables (no Python loop over centroids or
hypotheses): numpy where an operation is a few array expressions, a compiled numba body
(``@njit(cache=True, nogil=True)``) where the work is a loop per point, per ray or per pass
(back-projection search, CSR gathers, clustering, the passes of `resolve`), which spares the
temporaries and the per-call overhead of many small numpy calls. Tables may hold a batch of
several frames: centroids and hypotheses of different frames never combine (a *virtual camera*
``frame_slot * C + cam`` keeps them apart in every index, `slots`).

Kernels, by module
------------------
- `epipolar`: `match_pairs`, epipolar candidates (Sampson error) between the centroids of camera
  pairs; `pair_hypotheses`, two-ray hypotheses from candidate pairs (triangulated).
- `index`: `CentroidIndex`, the centroids in a cell grid per (frame slot, camera).
- `gather`: `gather_rays`, back-project hypotheses into cameras, the nearest free centroid (or
  all) within a radius in each; `carry_hits`, reuse the hits of unmoved points.
- `csr`: `add_rays`, `drop_rays`, edits of the hypotheses' rays; `concat_ranges`, the rows of
  several CSR segments.
- `rays`: predicates on each hypothesis' rays (repeated centroids, one camera twice).
- `cluster`: `dedupe_close`, one representative of hypotheses closer than a radius (same frame).
- `refine`: re-triangulate, dropping the worst ray while it is an outlier.
- `resolve`: claim rays best-score first so that no centroid belongs to two hypotheses (C.2).
- `merge`: `merge_close`, merge hypotheses closer than a radius (3D + 3D), re-triangulated
  from the union.
- `settle`: `absorb`, `reassociate`, finished points settled against every centroid.
- `sort`: the compiled stable merge sort, one implementation specialised per comparator.

The compiled bodies exported below (`epipolar_candidates`, `cell_grid`, `project_search`,
`add_rays_csr`, ...) are the parts that the whole-round compiled kernels of
`distmocap.reconstruct.candidates` and `camera_pair` are built from.

Shape letters: C cameras, K centroids, H hypotheses, R rays, P camera pairs.
"""

from __future__ import annotations

from .cluster import close_components, dedupe_close
from .csr import (add_rays, add_rays_csr, concat_csr, concat_ranges, drop_rays, segment_rays,
                  take_csr)
from .epipolar import epipolar_candidates, match_pairs, pair_hypotheses
from .gather import carry_hits, gather_rays
from .index import CELLS_PER_CENTROID, CentroidIndex, cell_grid, project_search
from .merge import MERGE_CHI2_3DOF, merge_close
from .refine import FIT_QUANTILE, refine
from .resolve import resolve, resolve_passes, score_order
from .settle import absorb, reassociate
from .slots import FRAME_SEPARATION_M, frame_slots, owned
from .sort import merge_sort_by, rank_by_score, slot_x_order

__all__ = [
    "frame_slots",
    "match_pairs",
    "pair_hypotheses",
    "dedupe_close",
    "gather_rays",
    "carry_hits",
    "add_rays",
    "CentroidIndex",
    "absorb",
    "reassociate",
    "refine",
    "resolve",
    "merge_close",
    "drop_rays",
    "concat_ranges",
    "score_order",
    "FIT_QUANTILE",
    "MERGE_CHI2_3DOF",
    "FRAME_SEPARATION_M",
    "CELLS_PER_CENTROID",
    # the compiled bodies, for the compiled rounds of reconstruct.candidates / camera_pair
    "add_rays_csr",
    "cell_grid",
    "close_components",
    "concat_csr",
    "epipolar_candidates",
    "merge_sort_by",
    "owned",
    "project_search",
    "rank_by_score",
    "resolve_passes",
    "segment_rays",
    "slot_x_order",
    "take_csr",
]
