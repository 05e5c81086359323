"""The affinity plan: which cameras to join in which node of the reconstruction tree.

After the thesis, chapter 4. Two cameras are a good pair when they share much of the capture
volume (they see the same markers) and their optical axes are near 90 degrees apart (their rays
cross well):

- angle cost (eq. 4.1-4.3): ``y(θ) = sin θ`` on [0, π/2] and ``sin³ θ`` on (π/2, π], θ the angle
  between the two optical axes (cameras facing each other are penalized: a marker on a body is
  seldom seen from both sides);
- volume cost (eq. 4.4): the number of voxels both cameras may see (`VisibilityGrid.shared`),
  divided by its largest value over all pairs, so in [0, 1];
- total cost (eq. 4.5): ``angle_weight * angle + volume_weight * volume`` (0.25 and 0.75).

Level 1 pairs the cameras greedily: the best pair first, then the best of the pairs left, and so
on (the thesis's scan of the cost matrix, done here by sorting all pairs once). A pair that shares
no voxel is taken only when no pair that shares some is left. Higher levels pair the groups the
same way, the cost of two groups being the sum of the pair costs between their members (eq. 4.6).

Any number of cameras: at a level with an odd number of groups, the one group the greedy scan
leaves over goes up to the next level unchanged and is paired there (so a camera may be paired
with a node, or a small node with a larger one). The tree has ``ceil(log2 C)`` levels; one camera
gives a single node with one child.

Shape letters: C cameras, G groups, P pairs.
"""

from __future__ import annotations

import logging
import secrets
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry.camera import Rig
from ..geometry.volume import CaptureVolume, VisibilityGrid, visibility_grid
from .tree import STRATEGIES, Plan, PlanNode

__all__ = ["ANGLE_WEIGHT", "VOLUME_WEIGHT", "VOXEL_M", "Affinity", "affinity", "angle_cost",
           "angle_matrix", "build_tree", "greedy_pairs", "group_matrix", "make_plan",
           "plan_affinity", "plan_random", "random_pairs", "volume_matrix"]

logger = logging.getLogger(__name__)

ANGLE_WEIGHT = 0.25
VOLUME_WEIGHT = 0.75
VOXEL_M = 0.25


# ------------------------------------------------------------------------------------------------
# cost kernels

def angle_cost(theta):
    """Angle cost of two cameras (thesis eq. 4.1).

    Parameters
    ----------
    theta : ndarray of any shape, radians, angle between two optical axes in [0, π]

    Returns
    -------
    y : ndarray, same shape: ``sin θ`` for θ <= π/2, ``sin³ θ`` above; NaN outside [0, π]
    """
    theta = np.asarray(theta, dtype=float)
    s = np.sin(theta)
    with np.errstate(invalid="ignore"):
        inside = (theta >= 0.0) & (theta <= np.pi)
    return np.where(inside, np.where(theta <= 0.5 * np.pi, s, s ** 3), np.nan)


def angle_matrix(axes):
    """Angle costs of all camera pairs (thesis eq. 4.2-4.3).

    Parameters
    ----------
    axes : (C, 3) ndarray, optical axes (viewing directions) in the world

    Returns
    -------
    cost : (C, C) ndarray in [0, 1], symmetric, ``y(arccos(a_j . a_k))``; a zero axis gives a
        NaN row and column
    """
    axes = np.asarray(axes, dtype=float)
    if axes.ndim != 2 or axes.shape[1] != 3:
        raise ValueError(f"axes must be (C, 3), got {axes.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    cos = np.clip(unit @ unit.T, -1.0, 1.0)
    return angle_cost(np.arccos(cos))


def volume_matrix(shared):
    """Volume costs of all camera pairs (thesis eq. 4.4, normalized as §4.3 asks).

    Parameters
    ----------
    shared : (C, C) ndarray, voxels both cameras may see (`VisibilityGrid.shared`)

    Returns
    -------
    cost : (C, C) float ndarray in [0, 1]: ``shared`` over its largest off-diagonal value, 0 on
        the diagonal (all zeros when no two cameras share a voxel)
    """
    shared = np.asarray(shared, dtype=float)
    if shared.ndim != 2 or shared.shape[0] != shared.shape[1]:
        raise ValueError(f"shared must be (C, C), got {shared.shape}")
    off = shared.copy()
    np.fill_diagonal(off, 0.0)
    top = off.max() if off.size else 0.0
    return off / top if top > 0 else np.zeros_like(off)


@dataclass(frozen=True, eq=False)
class Affinity:
    """The pair costs of a rig.

    Attributes
    ----------
    angle : (C, C) ndarray, angle cost (eq. 4.3)
    volume : (C, C) ndarray, normalized volume cost
    shared : (C, C) int64 ndarray, shared voxels (diagonal: voxels each camera may see)
    total : (C, C) ndarray, ``angle_weight * angle + volume_weight * volume``, 0 diagonal
    grid : VisibilityGrid
    angle_weight, volume_weight : float
    """

    angle: np.ndarray
    volume: np.ndarray
    shared: np.ndarray
    total: np.ndarray
    grid: VisibilityGrid
    angle_weight: float
    volume_weight: float


def _check_weights(angle_weight, volume_weight):
    for name, w in (("angle_weight", angle_weight), ("volume_weight", volume_weight)):
        if not (isinstance(w, (int, float)) and np.isfinite(w) and w >= 0):
            raise ConfigError(f"{name} must be a finite number >= 0, got {w!r}")


def affinity(rig: Rig, angle_weight: float = ANGLE_WEIGHT, volume_weight: float = VOLUME_WEIGHT,
             voxel_m: float = VOXEL_M, volume: CaptureVolume | None = None,
             grid: VisibilityGrid | None = None) -> Affinity:
    """Angle, volume and total pair costs of every camera pair of `rig` (thesis §4.1-4.3).

    Parameters
    ----------
    rig : Rig of C cameras
    angle_weight, volume_weight : float >= 0, weights of eq. 4.5
    voxel_m : float, voxel edge in metres (used when `grid` is None)
    volume : CaptureVolume or None for `default_volume(rig)` (used when `grid` is None)
    grid : VisibilityGrid or None, a precomputed grid of this rig

    Returns
    -------
    Affinity
    """
    _check_weights(angle_weight, volume_weight)
    if grid is None:
        if not (isinstance(voxel_m, (int, float)) and np.isfinite(voxel_m) and voxel_m > 0):
            raise ConfigError(f"voxel_m must be a number > 0, got {voxel_m!r}")
        try:
            grid = visibility_grid(rig, volume, float(voxel_m))
        except ValueError as e:
            raise ConfigError(str(e)) from None
    elif grid.n_cameras != len(rig):
        raise ValueError(f"grid has {grid.n_cameras} cameras, the rig {len(rig)}")
    shared = np.asarray(grid.shared, dtype=np.int64)
    angle = angle_matrix(rig.axes)
    vol = volume_matrix(shared)
    total = angle_weight * angle + volume_weight * vol
    np.fill_diagonal(total, 0.0)
    return Affinity(angle, vol, shared, total, grid, float(angle_weight), float(volume_weight))


# ------------------------------------------------------------------------------------------------
# pairing

def greedy_pairs(cost, shared=None):
    """Greedy pairing: the best pair, then the best pair of what is left, and so on (§4.3).

    All pairs are sorted once (O(G² log G)) and scanned; a pair is taken when neither member is
    taken yet. Pairs whose `shared` is 0 come after every pair whose `shared` is positive, so
    they are taken only when nothing better is left. Ties go to the lower indices.

    Parameters
    ----------
    cost : (G, G) ndarray, symmetric pair costs (higher is better; NaN is worst)
    shared : (G, G) ndarray or None, shared volume of each pair (None: every pair shares some)

    Returns
    -------
    pairs : (G // 2, 2) int64 ndarray, ``(a, b)`` with a < b, in the order they were taken
    leftover : int, the group left over when G is odd, else -1
    """
    cost = np.asarray(cost, dtype=float)
    G = cost.shape[0] if cost.ndim == 2 else -1
    if cost.ndim != 2 or cost.shape[1] != G:
        raise ValueError(f"cost must be (G, G), got {cost.shape}")
    if shared is not None:
        shared = np.asarray(shared)
        if shared.shape != cost.shape:
            raise ValueError(f"shared must be {cost.shape}, got {shared.shape}")
    ia, ib = np.triu_indices(G, 1)
    c = cost[ia, ib]
    c = np.where(np.isnan(c), -np.inf, c)
    none = np.zeros(len(c), bool) if shared is None else ~(shared[ia, ib] > 0)
    order = np.lexsort((ib, ia, -c, none))  # shares volume, then cost descending, then index
    taken = np.zeros(G, dtype=bool)
    want = G // 2
    pairs = []
    for a, b in zip(ia[order].tolist(), ib[order].tolist()):
        if taken[a] or taken[b]:
            continue
        taken[a] = taken[b] = True
        pairs.append((a, b))
        if len(pairs) == want:
            break
    left = np.flatnonzero(~taken)
    return (np.array(pairs, dtype=np.int64).reshape(-1, 2),
            int(left[0]) if len(left) else -1)


def random_pairs(n_groups: int, rng: np.random.Generator):
    """Random pairing of `n_groups` groups (the same shape rules as `greedy_pairs`).

    Returns
    -------
    pairs : (G // 2, 2) int64 ndarray, a < b in each pair
    leftover : int, the group left over when G is odd, else -1
    """
    perm = rng.permutation(n_groups)
    k = n_groups // 2
    pairs = np.sort(perm[: 2 * k].reshape(k, 2), axis=1).astype(np.int64)
    return pairs, int(perm[-1]) if n_groups % 2 else -1


def group_matrix(matrix, groups):
    """Group-to-group sums of a camera pair matrix (thesis eq. 4.6).

    ``out[g, h] = sum over cameras i of g and j of h of matrix[i, j]``, computed as
    ``A.T @ matrix @ A`` with the (C, G) assignment matrix A.

    Parameters
    ----------
    matrix : (C, C) ndarray
    groups : (C,) int ndarray, group of each camera (0..G-1, -1 for none), or a list of G
        lists of camera indices

    Returns
    -------
    out : (G, G) float ndarray
    """
    matrix = np.asarray(matrix, dtype=float)
    C = matrix.shape[0]
    if matrix.ndim != 2 or matrix.shape[1] != C:
        raise ValueError(f"matrix must be (C, C), got {matrix.shape}")
    if isinstance(groups, (list, tuple)):
        label = np.full(C, -1, dtype=np.int64)
        for g, members in enumerate(groups):
            label[np.asarray(members, dtype=np.int64)] = g
        n_groups = len(groups)
    else:
        label = np.asarray(groups, dtype=np.int64)
        if label.shape != (C,):
            raise ValueError(f"groups must be ({C},), got {label.shape}")
        n_groups = int(label.max()) + 1 if C else 0
    A = np.zeros((C, n_groups))
    member = label >= 0
    A[np.flatnonzero(member), label[member]] = 1.0
    return A.T @ matrix @ A


# ------------------------------------------------------------------------------------------------
# the tree

def build_tree(n_cameras: int, pair, total, shared=None):
    """Pair groups level by level up to the root.

    Parameters
    ----------
    n_cameras : int >= 1
    pair : callable ``pair(cost (G, G), shared (G, G) or None) -> (pairs (P, 2), leftover)``
    total : (C, C) ndarray, camera pair costs (node costs are their group sums)
    shared : (C, C) ndarray or None, shared volume (passed to `pair`, group-summed)

    Returns
    -------
    nodes : tuple of PlanNode, topological order, root last
    shared_between : list of float, the shared voxels between the two children of each node
    """
    if n_cameras < 1:
        raise ValueError(f"a plan needs at least one camera, got {n_cameras}")
    total = np.asarray(total, dtype=float)
    if total.shape != (n_cameras, n_cameras):
        raise ValueError(f"total must be ({n_cameras}, {n_cameras}), got {total.shape}")
    shared_f = None if shared is None else np.asarray(shared, dtype=float)
    if n_cameras == 1:
        return (PlanNode(0, 1, (("camera", 0),), (0,), 0.0),), [0.0]
    groups = [("camera", i) for i in range(n_cameras)]
    members = [(i,) for i in range(n_cameras)]
    levels = [0] * n_cameras
    nodes = []
    between = []
    while len(groups) > 1:
        if len(nodes) == 0:
            g_total, g_shared = total, shared_f
        else:
            g_total = group_matrix(total, list(members))
            g_shared = None if shared_f is None else group_matrix(shared_f, list(members))
        pairs, leftover = pair(g_total, g_shared)
        new_groups, new_members, new_levels = [], [], []
        for a, b in pairs.tolist():
            nid = len(nodes)
            level = 1 + max(levels[a], levels[b])
            nodes.append(PlanNode(nid, level, (groups[a], groups[b]), members[a] + members[b],
                                  float(g_total[a, b])))
            between.append(0.0 if g_shared is None else float(g_shared[a, b]))
            new_groups.append(("node", nid))
            new_members.append(members[a] + members[b])
            new_levels.append(level)
        if leftover >= 0:
            new_groups.append(groups[leftover])
            new_members.append(members[leftover])
            new_levels.append(levels[leftover])
        groups, members, levels = new_groups, new_members, new_levels
    return tuple(nodes), between


def _parameters(aff: Affinity) -> dict:
    g = aff.grid
    lo = [float(v) for v in g.lo]
    hi = [float(v + s * g.voxel_m) for v, s in zip(g.lo, g.shape)]
    return {
        "angle_weight": aff.angle_weight,
        "volume_weight": aff.volume_weight,
        "voxel_m": float(g.voxel_m),
        "volume": {"lo": lo, "hi": hi},
        "grid_shape": [int(s) for s in g.shape],
        "odd_groups": "carried up unchanged to the next level",
    }


def _costs(nodes, between) -> dict:
    """Per level: the summed node costs and the pairings whose children share no voxel.

    (The sum over all levels is the same for every tree: each camera pair meets in exactly one
    node, so only its split over the levels tells plans apart.)
    """
    n_levels = nodes[-1].level
    per_level = [0.0] * n_levels
    blind = [0] * n_levels
    for n, b in zip(nodes, between):
        per_level[n.level - 1] += n.cost
        if len(n.children) == 2 and b <= 0:
            blind[n.level - 1] += 1
    return {
        "per_level": per_level,
        "pairings_without_shared_volume": blind,
        "node_shared_voxels": [round(v) for v in between],
    }


def _plan(rig, strategy, seed, aff, pair) -> Plan:
    nodes, between = build_tree(len(rig), pair, aff.total, aff.shared)
    costs = _costs(nodes, between)
    logger.info("%s plan of %d cameras: pairings without shared volume per level: %s",
                strategy, len(rig), costs["pairings_without_shared_volume"])
    return Plan(tuple(rig.names), nodes, strategy, seed, _parameters(aff), costs)


def plan_affinity(rig: Rig, angle_weight: float = ANGLE_WEIGHT,
                  volume_weight: float = VOLUME_WEIGHT, voxel_m: float = VOXEL_M,
                  volume: CaptureVolume | None = None,
                  grid: VisibilityGrid | None = None) -> Plan:
    """The affinity plan of `rig`: greedy pairing on the pair costs at every level."""
    _check_rig(rig)
    aff = affinity(rig, angle_weight, volume_weight, voxel_m, volume, grid)
    return _plan(rig, "affinity", None, aff, greedy_pairs)


def plan_random(rig: Rig, seed: int | None = None, angle_weight: float = ANGLE_WEIGHT,
                volume_weight: float = VOLUME_WEIGHT, voxel_m: float = VOXEL_M,
                volume: CaptureVolume | None = None,
                grid: VisibilityGrid | None = None) -> Plan:
    """A random plan (for comparison): random pairing at every level, deterministic by `seed`.

    The same tree shape rules as the affinity plan. Node costs are still the affinity of each
    pairing, so the two strategies can be compared. With `seed` None a fresh seed is drawn and
    recorded in the plan.
    """
    _check_rig(rig)
    if seed is None:
        seed = secrets.randbits(32)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    aff = affinity(rig, angle_weight, volume_weight, voxel_m, volume, grid)
    rng = np.random.default_rng(int(seed))
    return _plan(rig, "random", int(seed), aff,
                 lambda g_total, g_shared: random_pairs(len(g_total), rng))


def make_plan(rig: Rig, strategy: str = "affinity", seed: int | None = None,
              angle_weight: float = ANGLE_WEIGHT, volume_weight: float = VOLUME_WEIGHT,
              voxel_m: float = VOXEL_M, volume: CaptureVolume | None = None,
              grid: VisibilityGrid | None = None) -> Plan:
    """Plan the reconstruction tree of `rig`.

    Parameters
    ----------
    rig : Rig of C >= 1 cameras
    strategy : "affinity" (thesis ch. 4) or "random"
    seed : int or None, seed of the random strategy (ignored by affinity)
    angle_weight, volume_weight : float >= 0, eq. 4.5 weights
    voxel_m : float, voxel edge of the shared-volume grid, metres
    volume : CaptureVolume or None for `default_volume(rig)`
    grid : VisibilityGrid or None, a precomputed grid (overrides voxel_m and volume)

    Returns
    -------
    Plan with ``ceil(log2 C)`` levels (1 for one camera) and C - 1 nodes (1 for one camera)
    """
    if strategy not in STRATEGIES:
        raise ConfigError(f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    if strategy == "random":
        return plan_random(rig, seed, angle_weight, volume_weight, voxel_m, volume, grid)
    return plan_affinity(rig, angle_weight, volume_weight, voxel_m, volume, grid)


def _check_rig(rig: Rig):
    if len(rig) < 1:
        raise ConfigError("a plan needs at least one camera")
