"""The tree reconstruction run in one process: the plan's nodes level by level (thesis ch. 3).

`TreeReconstructor(rig, plan, params).reconstruct(cent)` splits a frame's centroid table by
camera (the leaves), runs `node_step` for every node of level 1, then level 2, ... up to the root,
each node on its two children's outputs, and returns the root's points as a `FrameResult` (the
same as the centralized reconstructor's). The node operations are in `distmocap.reconstruct.node`;
the process tree runs the same `node_step` in one process per node.

Per level it records the thesis's table (Table 5.2, docs/tree.md): the slowest node's time, the
summed time of the level's nodes, the alive 2D centroids that entered the level's nodes, those
deleted there (claimed by BIG hypotheses), and the BIG and SMALL hypotheses the level's nodes
output. The thesis's distributed time (eq. 3.1) is the sum over levels of the slowest node:

    T = sum_levels max_{node in level} t_node

(no communication). `level_table` prints the table averaged over frames; `markers_by_level`
counts, against the ground truth, the markers first reconstructed at each level and those still
remaining (thesis §4.6).
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.camera import Rig
from ..geometry.volume import CaptureVolume, VisibilityGrid, visibility_grid
from .frame import FrameResult
from .frame import Centroids
from .node import NodeOutput, node_setups
from .params import ReconstructionParams

__all__ = ["LEVEL_KEYS", "TreeReconstructor", "level_table", "markers_by_level"]

LEVEL_KEYS = ("level", "nodes", "max_s", "total_s", "n2d_in", "n2d_deleted", "n3d_big",
              "n3d_small")
"""The keys of each entry of ``FrameResult.stats["levels"]``."""


class TreeReconstructor:
    """The tree of a plan run in one process; set up once, then `reconstruct` frame by frame.

    Parameters
    ----------
    rig : Rig
    plan : distmocap.plan.tree.Plan over the rig's cameras (checked against the rig)
    params : ReconstructionParams
    grid : VisibilityGrid or None (built from the rig and ``params.volume`` as the centralized
        reconstructor builds it)
    """

    def __init__(self, rig: Rig, plan, params: ReconstructionParams | None = None,
                 grid: VisibilityGrid | None = None):
        self.rig = rig
        self.plan = plan
        self.params = params or ReconstructionParams()
        p = self.params
        check = getattr(plan, "check_against", None)
        if check is not None:
            check(rig)
        if grid is None:
            volume = CaptureVolume(tuple(p.volume[:3]), tuple(p.volume[3:])) if p.volume else None
            grid = visibility_grid(rig, volume, p.voxel_m)
        self.grid = grid
        self.setups = node_setups(plan, rig, grid)
        self.levels = plan.levels

    def run_nodes(self, cent: Centroids, relay=None, clock=None):
        """Run every node on a centroid table (one frame or a batch).

        `relay`, when given, is applied to every node's output before its parent takes it
        (``relay(NodeOutput) -> NodeOutput``): the distributed runtime's wire, whose decoded
        arrays are read-only views (``distmocap.runtime.forkserver.warm_kernels`` compiles the
        kernels for those). `clock`, when given (``time.thread_time``: CPU seconds of this
        thread), times each node's step instead of the step's own wall clock: ``compute_s`` of
        its stats is then that clock's difference around the step.

        Returns
        -------
        outputs : list of NodeOutput, index = node id
        stats : list of NodeStats, index = node id
        """
        C = len(self.rig)
        order = np.argsort(cent.cam, kind="stable")
        start = np.searchsorted(cent.cam[order], np.arange(C + 1))
        leaves = [NodeOutput.leaf(cent.take(order[start[c]:start[c + 1]])) for c in range(C)]
        outputs = [None] * len(self.setups)
        stats = [None] * len(self.setups)
        for ids in self.levels:
            for nid in ids:
                setup = self.setups[nid]
                inputs = [leaves[ref] if kind == "camera" else outputs[ref]
                          for kind, ref in setup.children]
                while len(inputs) < 2:
                    inputs.append(NodeOutput.empty())
                c0 = clock() if clock is not None else 0.0
                outputs[nid], stats[nid] = setup.step(inputs[0], inputs[1], self.rig,
                                                      self.params, self.grid)
                if clock is not None:
                    stats[nid].compute_s = clock() - c0
                if relay is not None:
                    outputs[nid] = relay(outputs[nid])
        return outputs, stats

    def reconstruct(self, cent: Centroids) -> FrameResult:
        """Reconstruct one frame (a centroid table; gids unique).

        ``stats`` holds ``levels`` (one dict per level, keys `LEVEL_KEYS`), ``eq31_s`` (the sum
        over levels of the slowest node, thesis eq. 3.1), ``nodes_s`` (the sum of all nodes'
        times: one core), ``compute_s`` (wall time), ``points``, ``free_centroids`` and
        ``level_big_rays``: per level the BIG hypotheses its nodes output, as ``(ray_ptr,
        ray_gid)`` arrays (for `markers_by_level`; not JSON).
        """
        t0 = time.perf_counter()
        K = len(cent)
        frame = int(cent.frame[0]) if K else -1
        outputs, node_stats = self.run_nodes(cent)
        root = outputs[self.plan.root.id]
        points = root.hyp
        levels, big_rays = [], []
        for L, ids in enumerate(self.levels, start=1):
            st = [node_stats[i] for i in ids]
            times = [s.compute_s for s in st]
            levels.append({
                "level": L, "nodes": len(st), "max_s": max(times), "total_s": float(sum(times)),
                "n2d_in": sum(s.n2d_in for s in st), "n2d_deleted": sum(s.n2d_deleted for s in st),
                "n3d_big": sum(s.n3d_big for s in st), "n3d_small": sum(s.n3d_small for s in st),
            })
            big_rays.append(_concat_csr([(s.big_ray_ptr, s.big_ray_gid) for s in st]))
        stats = {
            "levels": levels,
            "eq31_s": float(sum(lv["max_s"] for lv in levels)),
            "nodes_s": float(sum(lv["total_s"] for lv in levels)),
            "points": len(points),
            "free_centroids": len(root.cent),
            "level_big_rays": big_rays,
            "compute_s": time.perf_counter() - t0,
        }
        return FrameResult(frame, points, K, stats)


def _concat_csr(parts):
    ptrs, gids, shift = [np.zeros(1, np.int64)], [], 0
    for ptr, gid in parts:
        ptrs.append(np.asarray(ptr[1:], np.int64) + shift)
        gids.append(np.asarray(gid, np.int64))
        shift += len(gid)
    return np.concatenate(ptrs), (np.concatenate(gids) if gids else np.zeros(0, np.int64))


def _stats_of(item) -> dict:
    return item.stats if isinstance(item, FrameResult) else item


def level_table(stats_list, markers=None) -> str:
    """The thesis's per-level table (Table 5.2 layout), averaged over frames.

    Parameters
    ----------
    stats_list : list of ``FrameResult.stats`` dicts (or FrameResults) of the tree mode
    markers : (reconstructed (L,), remaining (L,)) from `markers_by_level`, or None; summed over
        the frames, printed as per-frame means

    Returns
    -------
    str, one row per level: nodes, total time, max time, 2D points in, 2D deleted, 3D big,
    3D small (and markers first reconstructed / remaining); then eq. 3.1 and the one-core time.
    """
    stats_list = [_stats_of(s) for s in stats_list]
    if not stats_list:
        raise ValueError("stats_list must hold at least one frame's stats")
    T = len(stats_list)
    n_levels = max(len(s["levels"]) for s in stats_list)
    mean = np.zeros((n_levels, len(LEVEL_KEYS)))
    for s in stats_list:
        for lv in s["levels"]:
            mean[lv["level"] - 1] += [lv[k] for k in LEVEL_KEYS]
    mean /= T
    head = ["Level", "Nodes", "Total time (s)", "MAX time (s)", "2D in", "2D deleted", "3D big",
            "3D small"]
    if markers is not None:
        head += ["Markers first", "Remaining"]
    rows = []
    for L in range(n_levels):
        m = mean[L]
        row = [f"{L + 1}", f"{m[1]:.0f}", f"{m[3]:.4f}", f"{m[2]:.4f}", f"{m[4]:.1f}",
               f"{m[5]:.1f}", f"{m[6]:.1f}", f"{m[7]:.1f}"]
        if markers is not None:
            row += [f"{markers[0][L] / T:.1f}", f"{markers[1][L] / T:.1f}"]
        rows.append(row)
    width = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, width))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, width)) for r in rows]
    eq31 = float(np.mean([s["eq31_s"] for s in stats_list]))
    one_core = float(np.mean([s["nodes_s"] for s in stats_list]))
    lines.append(f"eq. 3.1 time (sum of MAX time) = {eq31:.4f} s; sum of total time (one core) "
                 f"= {one_core:.4f} s; mean over {T} frame{'s' if T != 1 else ''}")
    return "\n".join(lines)


def markers_by_level(results, truths, min_rays: int = 3):
    """Markers first reconstructed at each level of the tree, and those remaining (thesis §4.6).

    A marker counts as reconstructed at the first level where some BIG hypothesis output by a
    node of that level holds at least `min_rays` of its centroids.

    Parameters
    ----------
    results : list of FrameResult of the tree mode (``stats["level_big_rays"]``)
    truths : list of SceneFrame, the same frames; ``marker_of_centroid`` is indexed by centroid
        gid (the gids `centroids_from_frame` gives with ``gid_offset=0``), -1 spurious
    min_rays : int

    Returns
    -------
    reconstructed : (L,) int64, markers first reconstructed at level 1..L, summed over frames
    remaining : (L,) int64, markers (all markers present, seen or not) not reconstructed up to
        and including each level, summed over frames
    """
    if len(results) != len(truths):
        raise ValueError(f"truths must hold {len(results)} frames, got {len(truths)}")
    n_levels = max((len(r.stats["level_big_rays"]) for r in results), default=0)
    reconstructed = np.zeros(n_levels, np.int64)
    remaining = np.zeros(n_levels, np.int64)
    for res, truth in zip(results, truths):
        marker_of = np.asarray(truth.marker_of_centroid, dtype=np.int64)
        M = len(truth.X)
        first = np.full(M, n_levels, np.int64)
        for L, (ptr, gid) in enumerate(res.stats["level_big_rays"]):
            if len(gid) == 0:
                continue
            if gid.max() >= len(marker_of) or gid.min() < 0:
                raise ValueError(f"frame {res.frame}: centroid gid {int(gid.max())} is not in the "
                                 f"truth's {len(marker_of)} centroids")
            owner = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
            m = marker_of[gid]
            real = m >= 0
            key, count = np.unique(owner[real] * max(M, 1) + m[real], return_counts=True)
            found = np.unique(key[count >= min_rays] % max(M, 1))
            first[found] = np.minimum(first[found], L)
        per_level = np.bincount(first, minlength=n_levels + 1)[:n_levels]
        reconstructed += per_level
        remaining += M - np.cumsum(per_level)
    return reconstructed, remaining
