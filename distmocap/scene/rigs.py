"""Synthetic camera rigs: ceiling grids, wall rings and random placements, combined into one `Rig`.

World frame (see `distmocap.geometry.camera`): metres, z up; in a scene the origin is the centre of
the room's floor, so the room spans ``[-X/2, X/2] x [-Y/2, Y/2] x [0, Z]``.

Each ``[[rigs]]`` block of a scene config is one of the models below (tagged by ``kind``). Lens
and visibility settings come from the scene's ``[cameras]`` table; a block may override any of them
for its own cameras. Cameras are named ``cam_000``, ``cam_001``, ... in the order the blocks list
them (inside a block: the order documented on each model); the rig's camera order is then shuffled
(``cameras.shuffle_order``), as the thesis stored its cameras in random order.
"""

from __future__ import annotations

import logging
import math
from typing import Annotated, Literal, Optional, Union

import numpy as np
from pydantic import Field, model_validator

from ..config import PositiveFloat, PositiveInt, StrictModel, Vec2, Vec3
from ..config import invalid as _invalid
from ..errors import ConfigError
from ..geometry.camera import Rig, look_at

__all__ = [
    "CameraDefaults",
    "CeilingGridRig",
    "WallRingRig",
    "RandomRig",
    "RigConfig",
    "grid_shape",
    "rig_block_poses",
    "build_rig",
]

log = logging.getLogger(__name__)


Resolution = Annotated[list[PositiveInt], Field(min_length=2, max_length=2)]
Distortion = Annotated[list[float], Field(min_length=5, max_length=5)]


class CameraDefaults(StrictModel):
    """``[cameras]``: lens, image and visibility settings shared by every rig block."""

    focal_px: PositiveFloat = Field(1000.0, description="Focal length in pixels (fx = fy).")
    resolution: Resolution = Field([2048, 2048], description="Image width and height in pixels.")
    principal_point: Optional[Vec2] = Field(
        None,
        description="Principal point (cx, cy) in pixels; default the image centre (w/2, h/2).")
    distortion: Distortion = Field(
        [0.0, 0.0, 0.0, 0.0, 0.0], description="Lens distortion, OpenCV order k1 k2 p1 p2 k3.")
    d_min: float = Field(0.0, ge=0, description="Nearest distance (metres, from the camera centre) "
                                                 "at which a camera detects a marker.")
    d_max: Optional[PositiveFloat] = Field(
        None, description="Farthest detection distance in metres; omitted = unlimited. Written "
                          "with d_min into the calibration of every camera.")
    shuffle_order: bool = Field(
        True, description="Store the cameras in random order in the rig and calibration file "
                          "(names keep their build order).")

    @model_validator(mode="after")
    def _range(self):
        if self.d_max is not None and self.d_max <= self.d_min:
            raise _invalid(f"d_max ({self.d_max}) must be greater than d_min ({self.d_min})")
        return self


class _RigBlock(StrictModel):
    """Per-block overrides of ``[cameras]`` (None = inherit)."""

    focal_px: Optional[PositiveFloat] = Field(None, description="Overrides cameras.focal_px.")
    resolution: Optional[Resolution] = Field(None, description="Overrides cameras.resolution.")
    principal_point: Optional[Vec2] = Field(None, description="Overrides cameras.principal_point.")
    distortion: Optional[Distortion] = Field(None, description="Overrides cameras.distortion.")
    d_min: Optional[Annotated[float, Field(ge=0)]] = Field(None,
                                                           description="Overrides cameras.d_min.")
    d_max: Optional[PositiveFloat] = Field(None, description="Overrides cameras.d_max.")
    jitter_m: float = Field(0.0, ge=0, description="Random displacement of each camera, uniform in "
                                                   "+-jitter_m metres on every axis.")
    angle_jitter_deg: float = Field(0.0, ge=0, le=45,
                                    description="Random tilt of each viewing direction, degrees "
                                                "(uniform over a cone of this half-angle).")


class CeilingGridRig(_RigBlock):
    """A regular grid of cameras under the ceiling, looking down, tilted toward the room centre.

    The grid size comes from ``nx``/``ny``, else from ``count`` (factorised as nx * ny with nx / ny
    as close as possible to the room's x / y aspect), else from ``spacing`` alone (as many cameras
    as fit at that pitch). The grid is centred in the room; its pitch is ``spacing`` when given,
    else room size / n on each axis (each camera in the middle of its cell). Cameras are numbered
    row by row (x fastest).
    """

    kind: Literal["ceiling_grid"] = Field(description="Block type.")
    count: Optional[PositiveInt] = Field(None, description="Number of cameras (factorised nx*ny).")
    nx: Optional[PositiveInt] = Field(None, description="Cameras along x (with ny).")
    ny: Optional[PositiveInt] = Field(None, description="Cameras along y (with nx).")
    spacing: Optional[PositiveFloat] = Field(None, description="Grid pitch in metres.")
    height: PositiveFloat = Field(description="Camera height above the floor, metres.")
    tilt_deg: float = Field(0.0, ge=0, lt=90,
                            description="Tilt of the optical axis from straight down toward the "
                                        "room's vertical centre axis, degrees.")
    tilt_profile: Literal["constant", "radial"] = Field(
        "constant", description="'constant': every camera tilts by tilt_deg; 'radial': the tilt "
                                "grows linearly from 0 at the room centre to tilt_deg at the "
                                "farthest camera.")

    @model_validator(mode="after")
    def _shape(self):
        if (self.nx is None) != (self.ny is None):
            raise _invalid("give nx and ny together")
        if self.nx is not None and self.count is not None:
            raise _invalid("give either count or nx/ny, not both")
        if self.nx is None and self.count is None and self.spacing is None:
            raise _invalid("give count, nx/ny or spacing")
        return self


class WallRingRig(_RigBlock):
    """Cameras evenly spaced around the room at one height, all aimed at one point.

    With ``radius`` they stand on a circle of that radius around the room's vertical centre axis;
    otherwise on a rectangle ``inset`` metres inside the walls, evenly spaced along its perimeter.
    Cameras are numbered counter-clockwise (seen from above) from the angle ``start_deg`` (measured
    from +x; for the rectangle, the fraction start_deg / 360 of the perimeter from the point on
    the +x wall).
    """

    kind: Literal["wall_ring"] = Field(description="Block type.")
    count: PositiveInt = Field(description="Number of cameras.")
    height: PositiveFloat = Field(description="Camera height above the floor, metres.")
    radius: Optional[PositiveFloat] = Field(None, description="Circle radius in metres.")
    inset: Optional[Annotated[float, Field(ge=0)]] = Field(
        None, description="Distance of the cameras from the walls in metres (default 0.2 when "
                          "radius is not given).")
    aim: Vec3 = Field([0.0, 0.0, 1.0], description="World point (metres) every camera looks at.")
    start_deg: float = Field(0.0, description="Position of the first camera, degrees.")

    @model_validator(mode="after")
    def _where(self):
        if self.radius is not None and self.inset is not None:
            raise _invalid("give either radius or inset, not both")
        return self


class RandomRig(_RigBlock):
    """Cameras at uniformly random positions in a box, each looking at a uniformly random point.

    Targets are drawn in ``target_min``..``target_max``, by default the capture volume (the whole
    floor area, from the floor up to 2 m or the ceiling if lower). Numbered in drawing order.
    """

    kind: Literal["random"] = Field(description="Block type.")
    count: PositiveInt = Field(description="Number of cameras.")
    position_min: Vec3 = Field(description="Lower corner of the box of camera positions, metres.")
    position_max: Vec3 = Field(description="Upper corner of the box of camera positions, metres.")
    target_min: Optional[Vec3] = Field(None, description="Lower corner of the box of aim points.")
    target_max: Optional[Vec3] = Field(None, description="Upper corner of the box of aim points.")

    @model_validator(mode="after")
    def _boxes(self):
        if any(a > b for a, b in zip(self.position_min, self.position_max)):
            raise _invalid("position_min must be <= position_max on every axis")
        if (self.target_min is None) != (self.target_max is None):
            raise _invalid("give target_min and target_max together")
        if self.target_min is not None and any(a > b for a, b in
                                               zip(self.target_min, self.target_max)):
            raise _invalid("target_min must be <= target_max on every axis")
        return self


RigConfig = Annotated[Union[CeilingGridRig, WallRingRig, RandomRig], Field(discriminator="kind")]


def grid_shape(count, aspect):
    """Factorise `count` cameras as ``nx * ny`` with ``nx / ny`` closest to `aspect`.

    Parameters
    ----------
    count : int >= 1
    aspect : float > 0, room x / y

    Returns
    -------
    nx, ny : int
    """
    best = None
    for nx in range(1, count + 1):
        if count % nx:
            continue
        ny = count // nx
        err = abs(math.log((nx / ny) / aspect))
        if best is None or err < best[0] - 1e-12:
            best = (err, nx, ny)
    return best[1], best[2]


def capture_box(room_size):
    """Default capture volume: the whole floor, from 0 up to 2 m (or the ceiling if lower).

    Returns
    -------
    lo, hi : (3,) ndarray, metres
    """
    X, Y, Z = room_size
    return np.array([-X / 2, -Y / 2, 0.0]), np.array([X / 2, Y / 2, min(2.0, Z)])


def _ceiling_grid(block: CeilingGridRig, room_size):
    X, Y, _ = room_size
    if block.nx is not None:
        nx, ny = block.nx, block.ny
    elif block.count is not None:
        nx, ny = grid_shape(block.count, X / Y)
    else:
        nx = max(1, int(math.floor(X / block.spacing + 1e-9)))
        ny = max(1, int(math.floor(Y / block.spacing + 1e-9)))
    px = block.spacing if block.spacing is not None else X / nx
    py = block.spacing if block.spacing is not None else Y / ny
    gx = (np.arange(nx) - (nx - 1) / 2) * px
    gy = (np.arange(ny) - (ny - 1) / 2) * py
    xx, yy = np.meshgrid(gx, gy)  # (ny, nx): x fastest when flattened
    pos = np.stack([xx.ravel(), yy.ravel(), np.full(nx * ny, float(block.height))], axis=1)
    r = np.hypot(pos[:, 0], pos[:, 1])
    tilt = np.full(len(pos), math.radians(block.tilt_deg))
    if block.tilt_profile == "radial":
        tilt = tilt * (r / r.max() if r.max() > 0 else 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        inward = -pos[:, :2] / r[:, None]
    inward[r < 1e-9] = 0.0
    direction = np.concatenate([inward * np.sin(tilt)[:, None], -np.cos(tilt)[:, None]], axis=1)
    return pos, direction


def _wall_ring(block: WallRingRig, room_size):
    X, Y, _ = room_size
    n = block.count
    start = math.radians(block.start_deg)
    if block.radius is not None:
        ang = start + 2 * np.pi * np.arange(n) / n
        xy = block.radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    else:
        inset = 0.2 if block.inset is None else block.inset
        hx, hy = X / 2 - inset, Y / 2 - inset
        if hx <= 0 or hy <= 0:
            raise ValueError(f"inset {inset} leaves no room inside the walls")
        per = 4 * (hx + hy)
        # perimeter parameter from (hx, 0), counter-clockwise
        s = (start / (2 * np.pi) * per + per * np.arange(n) / n) % per
        edges = np.array([hy, 2 * hx, 2 * hy, 2 * hx, hy])
        cum = np.concatenate([[0.0], np.cumsum(edges)])
        seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, 4)
        u = s - cum[seg]
        x = np.select([seg == 0, seg == 1, seg == 2, seg == 3, seg == 4],
                      [np.full(n, hx), hx - u, np.full(n, -hx), -hx + u, np.full(n, hx)])
        y = np.select([seg == 0, seg == 1, seg == 2, seg == 3, seg == 4],
                      [u, np.full(n, hy), hy - u, np.full(n, -hy), -hy + u])
        xy = np.stack([x, y], axis=1)
    pos = np.concatenate([xy, np.full((n, 1), float(block.height))], axis=1)
    direction = np.asarray(block.aim, dtype=float) - pos
    return pos, direction


def _random(block: RandomRig, room_size, rng):
    lo, hi = np.asarray(block.position_min, float), np.asarray(block.position_max, float)
    if block.target_min is None:
        tlo, thi = capture_box(room_size)
    else:
        tlo, thi = np.asarray(block.target_min, float), np.asarray(block.target_max, float)
    pos = rng.uniform(lo, hi, size=(block.count, 3))
    target = rng.uniform(tlo, thi, size=(block.count, 3))
    direction = target - pos
    tiny = np.linalg.norm(direction, axis=1) < 1e-6
    direction[tiny] = [0.0, 0.0, -1.0]
    return pos, direction


def _perturb_directions(direction, max_angle, rng):
    """Tilt unit vectors (N, 3) by random angles within a cone of half-angle `max_angle` (rad)."""
    n = len(direction)
    a = direction / np.linalg.norm(direction, axis=1, keepdims=True)
    helper = np.where(np.abs(a[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(a, e1)
    cos_t = rng.uniform(math.cos(max_angle), 1.0, size=n)  # uniform over the spherical cap
    sin_t = np.sqrt(1 - cos_t ** 2)
    phi = rng.uniform(0, 2 * np.pi, size=n)
    return (a * cos_t[:, None] + sin_t[:, None] * (np.cos(phi)[:, None] * e1
                                                   + np.sin(phi)[:, None] * e2))


def rig_block_poses(block, room_size, rng):
    """Camera centres and viewing directions of one rig block.

    Parameters
    ----------
    block : CeilingGridRig | WallRingRig | RandomRig
    room_size : (3,) sequence, metres
    rng : np.random.Generator (random rigs and jitter)

    Returns
    -------
    position : (N, 3) ndarray, metres
    direction : (N, 3) ndarray, unit viewing directions
    """
    if isinstance(block, CeilingGridRig):
        pos, direction = _ceiling_grid(block, room_size)
    elif isinstance(block, WallRingRig):
        pos, direction = _wall_ring(block, room_size)
    elif isinstance(block, RandomRig):
        pos, direction = _random(block, room_size, rng)
    else:
        raise TypeError(f"unknown rig block {type(block).__name__}")
    if block.jitter_m > 0:
        pos = pos + rng.uniform(-block.jitter_m, block.jitter_m, size=pos.shape)
    if block.angle_jitter_deg > 0:
        direction = _perturb_directions(direction, math.radians(block.angle_jitter_deg), rng)
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError("a camera looks at its own position (aim point equals camera position)")
    return pos, direction / norm


def _lens(block, defaults: CameraDefaults, n):
    """Per-camera K (n,3,3), size (n,2), dist (n,5), d_min (n,), d_max (n,) of one block."""
    def pick(key):
        value = getattr(block, key)
        return getattr(defaults, key) if value is None else value

    f = pick("focal_px")
    w, h = pick("resolution")
    pp = pick("principal_point")
    cx, cy = (w / 2.0, h / 2.0) if pp is None else pp
    d_min = pick("d_min")
    d_max = pick("d_max")
    d_max = math.inf if d_max is None else d_max
    if d_max <= d_min:
        raise ValueError(f"d_max ({d_max}) must be greater than d_min ({d_min})")
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return (np.broadcast_to(K, (n, 3, 3)), np.tile([w, h], (n, 1)),
            np.tile(np.asarray(pick("distortion"), float), (n, 1)),
            np.full(n, float(d_min)), np.full(n, float(d_max)))


def build_rig(config, rng) -> Rig:
    """Build the scene's camera rig from its ``rigs`` blocks and ``cameras`` defaults.

    Parameters
    ----------
    config : SceneConfig (uses ``room.size``, ``cameras`` and ``rigs``)
    rng : np.random.Generator; one child stream per block plus one for the camera order, so that
        adding a block does not change the cameras of the others

    Returns
    -------
    Rig : cameras named ``cam_000``..., in random order when ``cameras.shuffle_order``
    """
    room_size = tuple(config.room.size)
    streams = rng.spawn(len(config.rigs) + 1)
    parts = []
    for i, block in enumerate(config.rigs):
        try:
            pos, direction = rig_block_poses(block, room_size, streams[i])
            lens = _lens(block, config.cameras, len(pos))
        except ValueError as exc:
            raise ConfigError(f"rigs[{i}]: {exc}") from None
        parts.append((pos, direction) + lens)
    pos = np.concatenate([p[0] for p in parts])
    direction = np.concatenate([p[1] for p in parts])
    K, size, dist, d_min, d_max = (np.concatenate([p[j] for p in parts]) for j in range(2, 7))
    C = len(pos)
    R, t = look_at(pos, pos + direction)
    width = max(3, len(str(C - 1)))
    names = np.array([f"cam_{i:0{width}d}" for i in range(C)])
    order = streams[-1].permutation(C) if config.cameras.shuffle_order else np.arange(C)
    log.debug("built rig of %d cameras from %d blocks", C, len(config.rigs))
    return Rig(tuple(names[order]), size[order], K[order], dist[order], R[order], t[order],
               d_min[order], d_max[order])
