"""What a picture of a capture holds, as arrays: the layers `distmocap show` draws.

A `Drawing` is a list of `Layer`: named sets of 3D points or polylines in world metres, each
with its colour(s). It knows nothing of the renderer: `render_png` (matplotlib) and `render_html`
(plotly) draw the same drawing. What is given decides what is drawn:

- the rig (always): camera centres, their optical axes and view frusta, the capture volume;
- a plan: the cameras coloured by the subtree they belong to (the plan's top splits, at most
  `PLAN_GROUPS` subtrees) and a line between the cameras each level-1 node pairs;
- a reconstruction and a truth: one frame's points, found (a reconstructed point matched to a
  marker within the tolerance), missed (a reconstructable marker with no point) and ghost (a point
  matched to no marker); a reconstruction alone: its points; a truth alone: its markers;
- tracks (a reconstruction with a ``track`` column): each trajectory's samples over a window of
  frames from the shown frame, as one polyline per trajectory.

Shape letters: C cameras, N points.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from ..evaluate import score_frame
from ..geometry.camera import Rig, pixels_to_normalized
from ..io.recon import ReconFrame
from ..plan.tree import Plan
from ..geometry.volume import CaptureVolume, default_volume

__all__ = ["Layer", "Drawing", "PLAN_GROUPS", "TRACK_WINDOW", "plan_groups", "draw"]

#: at most this many subtrees get a colour of their own in the plan view
PLAN_GROUPS = 8
#: frames of trajectories drawn from the shown frame on
TRACK_WINDOW = 100

#: the colours of the three fates of a frame's points, and of the rest
FOUND = "#2ca02c"
MISSED = "#ff7f0e"
GHOST = "#d62728"
POINTS = "#1f77b4"
CAMERA = "#444444"
VOLUME = "#999999"
#: subtree colours (matplotlib's tab10 without the fates' green, orange and red)
SUBTREE = ("#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf",
           "#393b79")
TRACK = ("#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf", "#393b79",
         "#637939", "#8c6d31", "#843c39")


@dataclass(frozen=True, eq=False)
class Layer:
    """One named set of things drawn alike.

    Attributes
    ----------
    name : str, legend label
    kind : "points" (markers at `xyz`) or "lines" (polylines: rows of `xyz`, NaN rows between)
    xyz : (N, 3) float64 ndarray, world metres
    color : str (one colour) or tuple of N str (one per row)
    size : float, marker size (points) or line width (lines), in the renderers' points
    count : int, how many things the layer holds (points, cameras, polylines), for the legend
    """

    name: str
    kind: str
    xyz: np.ndarray
    color: str | tuple
    size: float
    count: int


@dataclass(frozen=True, eq=False)
class Drawing:
    """Layers and a title; `views` names what was drawn (``rig``, ``plan``, ``frame``,
    ``tracks``)."""

    title: str
    layers: list = field(default_factory=list)
    views: tuple = ()

    def layer(self, name: str) -> Layer:
        """The layer called `name` (KeyError when the drawing has none)."""
        for layer in self.layers:
            if layer.name == name:
                return layer
        raise KeyError(name)


def _polylines(lines) -> np.ndarray:
    """Polylines (each (K, 3)) as one (sum K + count, 3) array with a NaN row after each."""
    rows = []
    gap = np.full((1, 3), np.nan)
    for line in lines:
        rows.append(np.asarray(line, dtype=float).reshape(-1, 3))
        rows.append(gap)
    return np.concatenate(rows) if rows else np.empty((0, 3))


def _box_edges(volume: CaptureVolume) -> np.ndarray:
    """The 12 edges of an axis-aligned box as polylines."""
    lo, hi = np.asarray(volume.lo), np.asarray(volume.hi)
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                        for i, j, k in itertools.product((0, 1), repeat=3)])
    edges = [(a, b) for a, b in itertools.combinations(range(8), 2)
             if bin(a ^ b).count("1") == 1]
    return _polylines(corners[[a, b]] for a, b in edges)


def _frusta(rig: Rig, depth_m: float) -> np.ndarray:
    """Each camera's view pyramid to `depth_m` (or its ``d_max`` when nearer), as polylines.

    The image corners are back-projected as ideal pixels (distortion ignored: a sketch of what
    the camera looks at, not a calibration check).
    """
    lines = []
    for c in range(len(rig)):
        w, h = rig.size[c]
        corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
        xn = pixels_to_normalized(corners, np.broadcast_to(rig.K[c], (4, 3, 3)))
        d = np.column_stack([xn, np.ones(4)]) @ rig.R[c]  # camera -> world directions
        far = rig.centers[c] + min(depth_m, rig.d_max[c]) * d
        centre = rig.centers[c]
        lines.append(np.vstack([far, far[:1]]))
        lines.extend(np.vstack([centre, f]) for f in far)
    return _polylines(lines)


def plan_groups(plan: Plan, n_groups: int = PLAN_GROUPS) -> np.ndarray:
    """(C,) int: the subtree of the plan each camera belongs to.

    The root is split into its children, then the highest node among the subtrees again, while
    that gives no more than `n_groups` subtrees; subtrees are numbered in plan order.
    """
    groups = [plan.root]
    while True:
        splittable = [g for g in groups
                      if any(kind == "node" for kind, _ in g.children)]
        if not splittable:
            break
        top = max(splittable, key=lambda g: (g.level, len(g.cameras)))
        children = [plan.node(i) for kind, i in top.children if kind == "node"]
        loose = [i for kind, i in top.children if kind == "camera"]
        if len(groups) - 1 + len(children) + bool(loose) > n_groups:
            break
        groups.remove(top)
        groups.extend(children)
        if loose:
            # a camera hung directly on a split node keeps a one-camera subtree of its own
            groups.extend(_CameraGroup(i) for i in loose)
    group_of = np.full(plan.n_cameras, -1, dtype=np.int64)
    for g, node in enumerate(sorted(groups, key=lambda n: min(n.cameras))):
        group_of[list(node.cameras)] = g
    return group_of


@dataclass(frozen=True)
class _CameraGroup:
    """A single camera taking a subtree's place in `plan_groups`."""

    camera: int
    children: tuple = ()
    level: int = 0

    @property
    def cameras(self) -> tuple:
        return (self.camera,)


def _rig_layers(rig: Rig, volume: CaptureVolume, group_of) -> list:
    span = float(np.linalg.norm(np.subtract(volume.hi, volume.lo)))
    layers = [Layer("capture volume", "lines", _box_edges(volume), VOLUME, 1.0, 1)]
    if group_of is None:
        layers.append(Layer("cameras", "points", rig.centers.copy(), CAMERA, 5.0, len(rig)))
    else:
        for g in range(int(group_of.max()) + 1):
            cams = np.flatnonzero(group_of == g)
            layers.append(Layer(f"subtree {g + 1}", "points", rig.centers[cams],
                                SUBTREE[g % len(SUBTREE)], 6.0, len(cams)))
    layers.append(Layer("view frusta", "lines", _frusta(rig, 0.08 * span), CAMERA, 0.5,
                        len(rig)))
    axes = _polylines(np.vstack([c, c + 0.15 * span * a]) for c, a in zip(rig.centers, rig.axes))
    layers.append(Layer("optical axes", "lines", axes, CAMERA, 1.0, len(rig)))
    return layers


def _plan_pairs(rig: Rig, plan: Plan) -> Layer:
    """A line between the two cameras of each level-1 node that pairs two cameras."""
    pairs = [[rig.centers[i] for _, i in node.children] for node in plan.nodes
             if len(node.children) == 2 and all(kind == "camera" for kind, _ in node.children)]
    return Layer("level-1 pairs", "lines", _polylines(pairs), "#555555", 1.0, len(pairs))


def _frame_layers(recon, truth, tolerance_m: float, min_rays: int) -> list:
    if truth is None:
        return [Layer(f"points ({len(recon)})", "points", recon.X, POINTS, 3.0, len(recon))]
    if recon is None:
        return [Layer(f"markers ({len(truth)})", "points", truth.X, POINTS, 3.0, len(truth))]
    score = score_frame(truth.X, truth.n_views, recon.X, tolerance_m, min_rays)
    found = np.zeros(len(recon), dtype=bool)
    found[score.recon_index] = True
    matched = np.zeros(len(truth), dtype=bool)
    matched[score.truth_index] = True
    missed = ~matched & (truth.n_views >= min_rays)
    return [Layer(f"found ({int(found.sum())})", "points", recon.X[found], FOUND, 3.0,
                  int(found.sum())),
            Layer(f"missed ({int(missed.sum())})", "points", truth.X[missed], MISSED, 6.0,
                  int(missed.sum())),
            Layer(f"ghosts ({int((~found).sum())})", "points", recon.X[~found], GHOST, 6.0,
                  int((~found).sum()))]


def _track_layer(window) -> Layer | None:
    """One polyline per trajectory over the frames `window` (ReconFrame with tracks)."""
    samples = [(r.frame, r.track[k], r.X[k]) for r in window if r.track is not None
               for k in range(len(r)) if r.track[k] >= 0]
    if not samples:
        return None
    samples.sort(key=lambda s: (s[1], s[0]))
    lines, colors = [], []
    for track, rows in itertools.groupby(samples, key=lambda s: s[1]):
        rows = list(rows)
        line = np.array([x for _, _, x in rows])
        frames = np.array([f for f, _, _ in rows])
        # a frame without a sample breaks the polyline rather than joining across the hole
        breaks = np.flatnonzero(np.diff(frames) > 1) + 1
        for piece in np.split(line, breaks):
            lines.append(piece)
            colors.extend([TRACK[track % len(TRACK)]] * (len(piece) + 1))
    n_tracks = len({s[1] for s in samples})
    return Layer(f"tracks ({n_tracks})", "lines", _polylines(lines), tuple(colors), 1.5,
                 n_tracks)


def draw(rig: Rig, plan: Plan | None = None, recon_frames=None, truth_frame=None,
         frame: int | None = None, volume: CaptureVolume | None = None,
         tolerance_m: float = 0.015, min_rays: int = 3,
         track_window: int = TRACK_WINDOW) -> Drawing:
    """The drawing of what is given.

    Parameters
    ----------
    rig : Rig
    plan : Plan or None, colours the cameras by subtree
    recon_frames : list of ReconFrame in frame order, or None; the shown frame's points, and the
        trajectories over `track_window` frames from it when the frames carry tracks
    truth_frame : TruthFrame or None, the shown frame's true markers
    frame : int or None, the frame number shown (in the title)
    volume : CaptureVolume or None for the rig's default volume
    tolerance_m, min_rays : the evaluation's match tolerance (metres) and reconstructable rays
    track_window : int, frames of trajectories drawn
    """
    volume = volume or default_volume(rig)
    group_of = None if plan is None else plan_groups(plan)
    layers = _rig_layers(rig, volume, group_of)
    views = ["rig"]
    title = f"{len(rig)} cameras"
    if plan is not None:
        layers.append(_plan_pairs(rig, plan))
        views.append("plan")
        title += f", {plan.strategy} plan of {plan.n_levels} levels"
    recon = None
    if recon_frames:
        recon = next((r for r in recon_frames if r.frame == frame), None)
        if recon is None:
            recon = ReconFrame(frame, np.empty((0, 3)), np.empty(0, np.int64), np.empty(0))
    if recon is not None or truth_frame is not None:
        layers.extend(_frame_layers(recon, truth_frame, tolerance_m, min_rays))
        views.append("frame")
        title += f", frame {frame}"
    if recon_frames:
        window = [r for r in recon_frames if frame <= r.frame < frame + track_window]
        tracks = _track_layer(window)
        if tracks is not None:
            layers.append(tracks)
            views.append("tracks")
            title += f", trajectories of frames {window[0].frame}-{window[-1].frame}"
    return Drawing(title, layers, tuple(views))
