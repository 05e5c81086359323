"""Scene configs, scene generation and writing: the library behind ``distmocap generate``.

A scene config (TOML, schema `SceneConfig`, documented in docs/scenarios.md) describes a room,
camera rigs, subjects carrying markers, and how the cameras' reports are degraded. From it:

- `load_scene_config(path)` reads and validates it (``base = "other.toml"`` inherits another
  config: tables merge key by key, every other value - arrays of tables such as ``rigs`` and
  ``subjects`` included - is replaced);
- `generate_scene(config)` builds the rig and subjects; `Scene.frames()` yields one `SceneFrame`
  at a time (each frame is computed on its own, from the seed and its frame number);
- `write_scene(config, out_dir)` writes calibration.toml, centroids.csv (or .dmcb) and truth.csv
  and returns `SceneStats`.

Randomness: every draw comes from ``np.random.SeedSequence(seed)`` streams: one for the rig, one
for the subjects' layout, one per frame for the detections, so that the same seed gives the same
files and frame f does not depend on which frames were generated before it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Iterator, Literal, Optional

import numpy as np
from pydantic import Field

from ..config import StrictModel, load_toml, parse_model
from ..errors import ConfigError
from ..geometry.camera import Rig
from .render import DetectionConfig, detect
from .rigs import CameraDefaults, CeilingGridRig, RandomRig, RigConfig, WallRingRig, build_rig
from .subjects import (C3DSubjects, PeopleSubjects, SubjectConfig, SubjectSet, UniformSubjects,
                       WalkMotion, block_names, build_subjects)

__all__ = [
    "scene_key",
    "RoomConfig",
    "OutputConfig",
    "SceneConfig",
    "load_scene_config",
    "parse_scene_config",
    "SceneFrame",
    "Scene",
    "generate_scene",
    "SceneStats",
    "scene_stats",
    "write_scene",
]

log = logging.getLogger(__name__)

_STREAM_RIG, _STREAM_SUBJECTS, _STREAM_FRAME = 0, 1, 2


class RoomConfig(StrictModel):
    """``[room]``: the capture room, a box with its origin at the centre of the floor."""

    size: Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=3, max_length=3)] = Field(
        description="Room size [x, y, z] in metres; the room spans -x/2..x/2, -y/2..y/2, 0..z.")


class OutputConfig(StrictModel):
    """``[output]``: file formats written by ``distmocap generate``."""

    centroid_format: Literal["csv", "dmcb"] = Field(
        "csv", description="centroids.csv (text) or centroids.dmcb (binary stream for large "
                           "captures).")


class SceneConfig(StrictModel):
    """A synthetic capture scene (top level of a scene TOML file)."""

    seed: int = Field(0, ge=0, description="Seed of every random draw of the scene.")
    frames: int = Field(1, ge=1, le=10_000_000, description="Number of frames.")
    rate_hz: float = Field(100.0, gt=0, le=100_000, description="Frame rate, frames per second.")
    room: RoomConfig = Field(description="The room.")
    cameras: CameraDefaults = Field(default_factory=CameraDefaults,
                                    description="Lens, image and visibility defaults.")
    rigs: list[RigConfig] = Field(min_length=1, description="Camera rig blocks (combined).")
    subjects: list[SubjectConfig] = Field(min_length=1, description="Subject blocks (combined).")
    detection: DetectionConfig = Field(default_factory=DetectionConfig,
                                       description="Noise, dropouts, spurious centroids.")
    output: OutputConfig = Field(default_factory=OutputConfig, description="Output formats.")


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def merge_config(base: dict, over: dict) -> dict:
    """Deep-merge `over` into `base` (tables merge, everything else is replaced)."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = value
    return out


def load_with_base(path: Path, chain: tuple = ()) -> dict:
    """The TOML document of a scene config with its ``base`` chain merged in (the base first,
    this file over it); C3D file names made relative to the file that names them. `chain`: the
    files that include this one (a circular include is a one-line ConfigError)."""
    path = Path(path)
    resolved = path.resolve()
    if resolved in chain:
        raise ConfigError(f"{path}: base: circular include ({' -> '.join(str(p) for p in chain)})")
    data = load_toml(path)
    for sub in data.get("subjects", []) if isinstance(data.get("subjects"), list) else []:
        # C3D files are relative to the config file that names them
        if isinstance(sub, dict) and sub.get("kind") == "c3d" and isinstance(sub.get("file"), str):
            f = Path(sub["file"])
            if not f.is_absolute():
                sub["file"] = str(path.parent / f)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: must be a file name (string), got {base!r}")
    base_path = path.parent / base
    if not base_path.exists():
        raise ConfigError(f"{path}: base: file not found: {base_path}")
    return merge_config(load_with_base(base_path, chain + (resolved,)), data)


def load_scene_config(path, overrides: Optional[dict] = None) -> SceneConfig:
    """Read and validate a scene config file.

    Parameters
    ----------
    path : str or Path, TOML file (may name a ``base`` config, relative to its own folder)
    overrides : dict or None, nested keys merged over the file's (e.g. ``{"frames": 200}``)

    Returns
    -------
    SceneConfig

    Raises
    ------
    ConfigError : one line naming the file and the key path
    """
    data = load_with_base(Path(path), ())
    if overrides:
        data = merge_config(data, overrides)
    return parse_scene_config(data, source=str(path))


def parse_scene_config(data: dict, source: str = "config") -> SceneConfig:
    """Validate a scene config given as a dict (C3D paths as given, relative to the cwd)."""
    if "base" in data:
        raise ConfigError(f"{source}: base: only allowed in a file (use load_scene_config)")
    config = parse_model(data, SceneConfig, source=source)
    _check_scene(config, source)
    return config


def _check_scene(cfg: SceneConfig, source: str):
    """Checks that need the room or several blocks at once."""
    X, Y, Z = cfg.room.size
    names = block_names(cfg.subjects)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{source}: subjects: duplicate block names {dup}")
    for i, rig in enumerate(cfg.rigs):
        key = f"rigs[{i}]"
        if isinstance(rig, (CeilingGridRig, WallRingRig)) and rig.height > Z:
            raise ConfigError(f"{source}: {key}.height: {rig.height} m is above the ceiling "
                              f"({Z} m)")
        if isinstance(rig, WallRingRig) and rig.inset is not None and \
                rig.inset >= min(X, Y) / 2:
            raise ConfigError(f"{source}: {key}.inset: {rig.inset} m leaves no room inside the "
                              f"walls")
        if isinstance(rig, RandomRig) and not _box_in_room(rig.position_min, rig.position_max,
                                                           cfg.room.size):
            raise ConfigError(f"{source}: {key}.position_min: the box of camera positions is "
                              f"not inside the room")
    margin = 0.3
    for i, blk in enumerate(cfg.subjects):
        key = f"subjects[{i}]"
        if isinstance(blk, PeopleSubjects):
            reach = blk.group_radius_m if blk.count > blk.groups else 0.0
            if isinstance(blk.motion, WalkMotion):
                half = min(X, Y) / 2 - blk.motion.margin_m - reach
                if half < 0.3:
                    raise ConfigError(
                        f"{source}: {key}.motion: the room ({X} x {Y} m) is too small to walk in "
                        f"with margin_m {blk.motion.margin_m} and group_radius_m "
                        f"{blk.group_radius_m}")
            elif blk.group_centres is not None:
                for g, (cx, cy) in enumerate(blk.group_centres):
                    if abs(cx) + reach + margin > X / 2 or abs(cy) + reach + margin > Y / 2:
                        raise ConfigError(
                            f"{source}: {key}.group_centres[{g}]: group at [{cx}, {cy}] with "
                            f"radius {blk.group_radius_m} m does not fit in the room "
                            f"(x in +-{X / 2}, y in +-{Y / 2})")
            elif blk.groups > 1 or blk.group_ring_radius_m is not None:
                ring = (0.3 * min(X, Y) if blk.group_ring_radius_m is None
                        else blk.group_ring_radius_m)
                if ring + reach + margin > min(X, Y) / 2:
                    raise ConfigError(
                        f"{source}: {key}.group_ring_radius_m: groups on a ring of {ring} m with "
                        f"radius {blk.group_radius_m} m do not fit in the room")
            if blk.height_m[1] > Z:
                raise ConfigError(f"{source}: {key}.height_m: people taller than the room")
        elif isinstance(blk, UniformSubjects) and blk.box_min is not None and \
                not _box_in_room(blk.box_min, blk.box_max, cfg.room.size):
            raise ConfigError(f"{source}: {key}.box_min: the marker box is not inside the room")
        elif isinstance(blk, C3DSubjects) and blk.placements is not None:
            for j, p in enumerate(blk.placements):
                if abs(p.offset[0]) > X / 2 or abs(p.offset[1]) > Y / 2:
                    raise ConfigError(f"{source}: {key}.placements[{j}].offset: outside the room")


def _box_in_room(lo, hi, size, tol=1e-9):
    X, Y, Z = size
    return (lo[0] >= -X / 2 - tol and hi[0] <= X / 2 + tol and lo[1] >= -Y / 2 - tol
            and hi[1] <= Y / 2 + tol and lo[2] >= -tol and hi[2] <= Z + tol)


# --------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SceneFrame:
    """One frame of a scene: what the cameras report and the ground truth.

    Attributes
    ----------
    frame : int
    cam : (K,) int32 ndarray, camera index in `Scene.rig`, non-decreasing
    uv : (K, 2) ndarray, distorted pixels
    marker_of_centroid : (K,) int ndarray, row of the centroid's marker in `X`, -1 spurious
    marker_ids : (M,) str ndarray, markers present in this frame
    X : (M, 3) ndarray, metres
    n_views : (M,) int ndarray, centroids of each marker in this frame
    marker_index : (M,) int ndarray, index of each marker in `Scene.marker_ids`
    n_dropped : int, visible detections lost (dropout, noise leaving the image)
    """

    frame: int
    cam: np.ndarray
    uv: np.ndarray
    marker_of_centroid: np.ndarray
    marker_ids: np.ndarray
    X: np.ndarray
    n_views: np.ndarray
    marker_index: np.ndarray
    n_dropped: int = 0

    @property
    def n_spurious(self) -> int:
        return int(np.count_nonzero(self.marker_of_centroid < 0))


def _stream(seed, *key):
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


@dataclass(frozen=True, eq=False)
class Scene:
    """A generated scene: the rig, the subjects, and frames computed on demand.

    Attributes
    ----------
    config : SceneConfig
    rig : Rig
    subjects : SubjectSet
    """

    config: SceneConfig
    rig: Rig
    subjects: SubjectSet

    @property
    def n_frames(self) -> int:
        return self.config.frames

    @property
    def marker_ids(self) -> tuple:
        """All marker ids of the scene (M_total,), whether present in a frame or not."""
        return self.subjects.marker_ids

    def frame(self, f: int) -> SceneFrame:
        """Frame `f` (0 <= f < n_frames), computed on its own."""
        f = int(f)
        if not 0 <= f < self.n_frames:
            raise ValueError(f"frame must be in 0..{self.n_frames - 1}, got {f}")
        X, normals, present = self.subjects.markers(f)
        idx = np.flatnonzero(present)
        Xp = X[idx]
        det = detect(self.rig, Xp, normals[idx], self.subjects.min_cos[idx],
                     self.config.detection, _stream(self.config.seed, _STREAM_FRAME, f))
        ids = np.asarray(self.subjects.marker_ids, dtype=object)[idx] if len(idx) else \
            np.zeros(0, dtype=object)
        return SceneFrame(f, det.cam, det.uv, det.marker, ids, Xp, det.n_views, idx,
                          det.n_dropped)

    def frames(self, start: int = 0, stop: Optional[int] = None) -> Iterator[SceneFrame]:
        """Yield frames ``start .. stop-1`` (default all), one at a time."""
        stop = self.n_frames if stop is None else min(int(stop), self.n_frames)
        for f in range(int(start), stop):
            yield self.frame(f)


def generate_scene(config: SceneConfig) -> Scene:
    """Build the rig and lay out the subjects of `config` (frames come lazily from the Scene)."""
    rig = build_rig(config, _stream(config.seed, _STREAM_RIG))
    subjects = build_subjects(config, _stream(config.seed, _STREAM_SUBJECTS))
    log.info("scene: %d cameras, %d markers, %d frames", len(rig), subjects.n_markers,
             config.frames)
    return Scene(config, rig, subjects)


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneStats:
    """Summary of a generated scene (totals over all frames).

    Attributes
    ----------
    frames, cameras : int
    people : int, subjects of people blocks
    markers_total : int, marker-frames (sum over frames of markers present)
    markers_per_frame : float, mean markers present per frame
    mean_views_per_marker : float, mean over marker-frames of the number of cameras that report it
    mean_centroids_per_camera : float, mean over cameras and frames (spurious included)
    max_centroids_per_camera : int, over cameras and frames
    seen_3plus : int, marker-frames reported by >= 3 cameras
    seen_3plus_fraction : float
    centroids : int, total centroids written (true + spurious)
    spurious : int
    dropped : int, visible detections lost
    """

    frames: int
    cameras: int
    people: int
    markers_total: int
    markers_per_frame: float
    mean_views_per_marker: float
    mean_centroids_per_camera: float
    max_centroids_per_camera: int
    seen_3plus: int
    seen_3plus_fraction: float
    centroids: int
    spurious: int
    dropped: int

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def format(self) -> str:
        """A short human-readable block (what ``distmocap generate`` prints)."""
        return "\n".join([
            f"frames             {self.frames}",
            f"cameras            {self.cameras}",
            f"markers            {self.markers_per_frame:.0f} per frame"
            + (f" ({self.people} people)" if self.people else ""),
            f"views per marker   {self.mean_views_per_marker:.2f} mean; >= 3 views: "
            f"{self.seen_3plus} of {self.markers_total} ({100 * self.seen_3plus_fraction:.1f} %)",
            f"centroids/camera   {self.mean_centroids_per_camera:.1f} mean, "
            f"{self.max_centroids_per_camera} max",
            f"centroids          {self.centroids} ({self.spurious} spurious, "
            f"{self.dropped} dropped)",
        ])


class _StatsAccumulator:
    def __init__(self, scene: Scene):
        self.scene = scene
        self.frames = self.marker_frames = self.views = self.seen3 = 0
        self.centroids = self.spurious = self.dropped = self.max_per_cam = 0

    def add(self, fr: SceneFrame):
        C = len(self.scene.rig)
        self.frames += 1
        self.marker_frames += len(fr.X)
        self.views += int(fr.n_views.sum())
        self.seen3 += int(np.count_nonzero(fr.n_views >= 3))
        self.centroids += len(fr.cam)
        self.spurious += fr.n_spurious
        self.dropped += fr.n_dropped
        if len(fr.cam):
            self.max_per_cam = max(self.max_per_cam, int(np.bincount(fr.cam, minlength=C).max()))

    def result(self) -> SceneStats:
        C = len(self.scene.rig)
        mf = max(self.marker_frames, 1)
        people = sum(1 for k in self.scene.subjects.subject_kind if k == "people")
        return SceneStats(
            frames=self.frames, cameras=C, people=people, markers_total=self.marker_frames,
            markers_per_frame=self.marker_frames / max(self.frames, 1),
            mean_views_per_marker=self.views / mf,
            mean_centroids_per_camera=self.centroids / max(C * self.frames, 1),
            max_centroids_per_camera=self.max_per_cam, seen_3plus=self.seen3,
            seen_3plus_fraction=self.seen3 / mf, centroids=self.centroids,
            spurious=self.spurious, dropped=self.dropped)


def scene_stats(scene: Scene, start: int = 0, stop: Optional[int] = None) -> SceneStats:
    """Statistics of frames ``start .. stop-1`` of `scene` without writing anything."""
    acc = _StatsAccumulator(scene)
    for fr in scene.frames(start, stop):
        acc.add(fr)
    return acc.result()


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def scene_key(config: SceneConfig) -> str:
    """A hex digest that changes whenever what `write_scene` would write for `config` may:
    the config itself, the contents of the C3D files it names, and the source of the code that
    generates and writes a capture (this package, geometry, the capture file writers)."""
    import hashlib

    from .. import __version__
    h = hashlib.sha256()
    h.update(config.model_dump_json().encode())
    h.update(__version__.encode())
    for sub in config.subjects:
        if isinstance(sub, C3DSubjects):
            h.update(Path(sub.file).read_bytes())
    root = Path(__file__).resolve().parent.parent
    sources = sorted([*root.joinpath("scene").glob("*.py"), *root.joinpath("geometry").glob("*.py"),
                      *(root / "io" / n for n in ("calibration.py", "centroids.py", "truth.py",
                                                  "_tables.py"))])
    for src in sources:
        h.update(src.name.encode())
        h.update(src.read_bytes())
    return h.hexdigest()


def write_scene(config: SceneConfig, out_dir, progress: bool = False) -> SceneStats:
    """Generate a scene and write it to `out_dir`.

    Writes ``calibration.toml`` (with each camera's d_min/d_max), ``centroids.csv`` (or
    ``centroids.dmcb`` when ``output.centroid_format = "dmcb"``) and ``truth.csv``.

    Parameters
    ----------
    config : SceneConfig
    out_dir : str or Path, created if missing
    progress : bool, show a progress bar (tqdm) over frames

    Returns
    -------
    SceneStats
    """
    from ..io.calibration import write_calibration
    from ..io.centroids import CentroidWriter
    from ..io.truth import TruthFrame, TruthWriter

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot create output folder: {exc.strerror}") from None
    scene = generate_scene(config)
    write_calibration(out / "calibration.toml", scene.rig)
    suffix = "dmcb" if config.output.centroid_format == "dmcb" else "csv"
    acc = _StatsAccumulator(scene)
    frames = scene.frames()
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, total=scene.n_frames, unit="frame", desc="generate",
                      disable=None, leave=False)
    with CentroidWriter(out / f"centroids.{suffix}", scene.rig.names) as cw, \
            TruthWriter(out / "truth.csv") as tw:
        for fr in frames:
            cw.write(fr.frame, fr.cam, fr.uv)
            tw.write(TruthFrame(fr.frame, fr.marker_ids, fr.X, fr.n_views))
            acc.add(fr)
    stats = acc.result()
    log.info("wrote %s: %d centroids over %d frames", out, stats.centroids, stats.frames)
    return stats

