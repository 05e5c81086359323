"""Synthetic subjects carrying markers: uniform clouds, articulated people, and C3D captures.

Each ``[[subjects]]`` block of a scene config is one of the models below (tagged by ``kind``).
At run time a block becomes a `SubjectBlock` whose `markers(frame, t)` returns every marker's
position, its outward surface normal (zero where unknown) and whether it is present that frame.
Everything is a pure function of the block's layout (drawn once from the scene seed) and time, so
any frame can be produced on its own, in any order, without keeping the others in memory.

People
------
A person is a 15-segment skeleton (pelvis, torso, head, upper arms, forearms, hands, thighs,
shanks, feet) scaled to the person's height, carrying the 47-marker full-body set `MARKER_SET`
(Plug-in-Gait's 39 markers plus medial elbows, knees, ankles and the fifth metatarsals). Every
marker sits at an anatomical offset on its segment and has an outward surface normal that turns
with the segment. Coordinates of the body frame: x forward, y left, z up, origin on the floor
under the pelvis.

Ground-truth marker ids are ``"{name}-{person:02d}:{label}"`` (people and C3D copies) and
``"{name}-{index:05d}"`` (uniform markers), where ``name`` is the block's name (default
``"{kind}{block index}"``, e.g. ``people0``).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from typing import Annotated, Literal, Optional, Union

import numpy as np
from pydantic import Field, model_validator

from ..config import PositiveFloat, PositiveInt, StrictModel, Vec2, Vec3
from ..config import invalid as _invalid
from ..errors import ConfigError
from ..geometry.camera import rotation_matrices
from .rigs import capture_box, grid_shape

__all__ = [
    "NoMotion",
    "SwayMotion",
    "WalkMotion",
    "UniformSubjects",
    "PeopleSubjects",
    "C3DPlacement",
    "C3DSubjects",
    "SubjectConfig",
    "MARKER_SET",
    "MARKER_PRIORITY",
    "SEGMENTS",
    "MARKERS_PER_PERSON",
    "SubjectBlock",
    "SubjectSet",
    "build_subjects",
    "people_markers",
    "c3d_normals",
]

log = logging.getLogger(__name__)


Range = Annotated[list[PositiveFloat], Field(min_length=2, max_length=2)]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.]+$", max_length=40)]

# --------------------------------------------------------------------------------------------
# Body model
# --------------------------------------------------------------------------------------------

#: (name, parent index, joint position at rest as fractions of body height, body frame).
SEGMENTS = (
    ("pelvis", -1, (0.0, 0.0, 0.52)),
    ("torso", 0, (0.0, 0.0, 0.58)),
    ("head", 1, (0.0, 0.0, 0.86)),
    ("l_upperarm", 1, (0.0, 0.12, 0.81)),
    ("l_forearm", 3, (0.0, 0.12, 0.62)),
    ("l_hand", 4, (0.0, 0.12, 0.475)),
    ("r_upperarm", 1, (0.0, -0.12, 0.81)),
    ("r_forearm", 6, (0.0, -0.12, 0.62)),
    ("r_hand", 7, (0.0, -0.12, 0.475)),
    ("l_thigh", 0, (0.0, 0.05, 0.52)),
    ("l_shank", 9, (0.0, 0.05, 0.285)),
    ("l_foot", 10, (0.0, 0.05, 0.045)),
    ("r_thigh", 0, (0.0, -0.05, 0.52)),
    ("r_shank", 12, (0.0, -0.05, 0.285)),
    ("r_foot", 13, (0.0, -0.05, 0.045)),
)
_SEG = {name: i for i, (name, _, _) in enumerate(SEGMENTS)}

# (label, segment, rest position as fractions of height, outward normal) -- left side and midline;
# "<side>" markers are mirrored to the right (y -> -y).
_LEFT_AND_MID = (
    ("LFHD", "head", (0.055, 0.035, 0.955), (1.0, 0.6, 0.5)),
    ("RFHD", "head", (0.055, -0.035, 0.955), (1.0, -0.6, 0.5)),
    ("LBHD", "head", (-0.06, 0.035, 0.95), (-1.0, 0.6, 0.5)),
    ("RBHD", "head", (-0.06, -0.035, 0.95), (-1.0, -0.6, 0.5)),
    ("C7", "torso", (-0.045, 0.0, 0.825), (-1.0, 0.0, 0.5)),
    ("T10", "torso", (-0.07, 0.0, 0.70), (-1.0, 0.0, 0.0)),
    ("CLAV", "torso", (0.045, 0.0, 0.81), (1.0, 0.0, 0.4)),
    ("STRN", "torso", (0.07, 0.0, 0.72), (1.0, 0.0, 0.0)),
    ("RBAK", "torso", (-0.065, -0.05, 0.76), (-1.0, -0.2, 0.0)),
    ("<SHO", "torso", (0.0, 0.125, 0.825), (0.0, 0.3, 1.0)),
    ("<UPA", "<upperarm", (-0.01, 0.145, 0.72), (0.0, 1.0, 0.0)),
    ("<ELB", "<upperarm", (-0.01, 0.145, 0.62), (-0.3, 1.0, 0.0)),
    ("<MELB", "<upperarm", (0.0, 0.095, 0.62), (0.0, -1.0, 0.0)),
    ("<FRM", "<forearm", (0.0, 0.145, 0.55), (0.0, 1.0, 0.0)),
    ("<WRA", "<forearm", (0.025, 0.125, 0.48), (1.0, 0.3, 0.0)),
    ("<WRB", "<forearm", (-0.025, 0.125, 0.48), (-1.0, 0.3, 0.0)),
    ("<FIN", "<hand", (0.015, 0.135, 0.43), (0.0, 1.0, 0.0)),
    ("<ASI", "pelvis", (0.06, 0.07, 0.555), (1.0, 0.3, 0.0)),
    ("<PSI", "pelvis", (-0.06, 0.03, 0.57), (-1.0, 0.2, 0.0)),
    ("<THI", "<thigh", (0.0, 0.085, 0.40), (0.0, 1.0, 0.0)),
    ("<KNE", "<thigh", (0.0, 0.08, 0.285), (0.0, 1.0, 0.0)),
    ("<MKNE", "<thigh", (0.0, 0.02, 0.285), (0.0, -1.0, 0.0)),
    ("<TIB", "<shank", (0.0, 0.075, 0.16), (0.0, 1.0, 0.0)),
    ("<ANK", "<shank", (-0.005, 0.07, 0.045), (0.0, 1.0, 0.0)),
    ("<MANK", "<shank", (0.0, 0.03, 0.045), (0.0, -1.0, 0.0)),
    ("<HEE", "<foot", (-0.035, 0.05, 0.02), (-1.0, 0.0, 0.0)),
    ("<TOE", "<foot", (0.10, 0.055, 0.02), (0.3, 0.0, 1.0)),
    ("<MT5", "<foot", (0.065, 0.085, 0.015), (0.0, 1.0, 0.3)),
)


def _expand_markers():
    out = []
    for label, seg, pos, normal in _LEFT_AND_MID:
        if label.startswith("<"):
            for side, sign in (("L", 1.0), ("R", -1.0)):
                p = (pos[0], sign * pos[1], pos[2])
                n = (normal[0], sign * normal[1], normal[2])
                out.append((side + label[1:], seg.replace("<", side.lower() + "_"), p, n))
        else:
            out.append((label, seg, pos, normal))
    return tuple(out)


#: The full-body marker set: (label, segment, rest position / height, outward normal).
MARKER_SET = _expand_markers()
MARKERS_PER_PERSON = len(MARKER_SET)  # 47

#: Order in which a partial person keeps markers: any prefix is spread over the whole body.
MARKER_PRIORITY = (
    "LFHD", "RBHD", "CLAV", "C7", "LASI", "RPSI", "LWRA", "RWRA", "LANK", "RANK",
    "LELB", "RELB", "LKNE", "RKNE", "LTOE", "RTOE", "RFHD", "LBHD", "STRN", "T10",
    "RASI", "LPSI", "LSHO", "RSHO", "LHEE", "RHEE", "LFIN", "RFIN", "LTHI", "RTHI",
    "LTIB", "RTIB", "LUPA", "RUPA", "LFRM", "RFRM", "RBAK", "LWRB", "RWRB", "LMT5",
    "RMT5", "LMKNE", "RMKNE", "LMANK", "RMANK", "LMELB", "RMELB",
)

_LABELS = tuple(m[0] for m in MARKER_SET)
_MARKER_SEG = np.array([_SEG[m[1]] for m in MARKER_SET])
_JOINT0 = np.array([s[2] for s in SEGMENTS], dtype=float)  # (S, 3) / height
_PARENT = np.array([s[1] for s in SEGMENTS])
_MARKER_OFFSET = np.array([m[2] for m in MARKER_SET]) - _JOINT0[_MARKER_SEG]  # (47, 3) / height
_MARKER_NORMAL = np.array([m[3] for m in MARKER_SET], dtype=float)
_MARKER_NORMAL /= np.linalg.norm(_MARKER_NORMAL, axis=1, keepdims=True)
_PRIORITY_RANK = np.array([MARKER_PRIORITY.index(lbl) for lbl in _LABELS])

# --------------------------------------------------------------------------------------------
# Config models
# --------------------------------------------------------------------------------------------


class NoMotion(StrictModel):
    """People stand still in their (randomly varied) pose."""

    kind: Literal["none"] = Field("none", description="Motion type.")


class SwayMotion(StrictModel):
    """People stay in place and sway: the pelvis drifts, the body turns, arms and head move."""

    kind: Literal["sway"] = Field(description="Motion type.")
    amplitude_m: float = Field(0.03, ge=0, le=0.5,
                               description="Horizontal sway of the pelvis, metres (per axis).")
    frequency_hz: PositiveFloat = Field(0.25, le=3.0,
                                        description="Mean sway frequency; each person varies it "
                                                    "by up to +-25 %.")
    yaw_deg: float = Field(8.0, ge=0, le=90,
                           description="Amplitude of the body's turning, degrees.")
    arm_deg: float = Field(10.0, ge=0, le=60,
                           description="Amplitude of shoulder and elbow movement, degrees.")


class WalkMotion(StrictModel):
    """People walk with a gait cycle (legs, arms, pelvis bob and turn) along smooth closed paths.

    Each group walks as a formation (people keep their places around the group's path point,
    fixed in the world, each facing its direction of travel) along a smooth loop: an ellipse
    with a second harmonic, sized and placed so that it stays ``margin_m`` inside the walls. With
    ``path = "shared"`` all groups of the block walk one loop, evenly spaced along it (they never
    meet); with ``"independent"`` each group has its own loop (paths may cross).
    """

    kind: Literal["walk"] = Field(description="Motion type.")
    speed_m_s: Range = Field([0.9, 1.4], description="Range of mean walking speeds, m/s (one "
                                                      "drawn per loop).")
    path: Literal["shared", "independent"] = Field("shared",
                                                   description="One loop for all groups, or one "
                                                               "loop per group.")
    margin_m: float = Field(0.5, ge=0, description="Clearance between a person's pelvis and the "
                                                   "walls, metres.")

    @model_validator(mode="after")
    def _range(self):
        if self.speed_m_s[0] > self.speed_m_s[1]:
            raise _invalid("speed_m_s must be [min, max] with min <= max")
        if self.speed_m_s[1] > 3.0:
            raise _invalid("speed_m_s above 3 m/s is running, not walking")
        return self


Motion = Annotated[Union[NoMotion, SwayMotion, WalkMotion], Field(discriminator="kind")]


class _SubjectBlock(StrictModel):
    name: Optional[Name] = Field(None, description="Prefix of marker ids (default "
                                                   "'{kind}{block index}'); unique per scene.")


class UniformSubjects(_SubjectBlock):
    """Markers drawn uniformly in a box, static, without surface normals (never self-occluded)."""

    kind: Literal["uniform"] = Field(description="Block type.")
    count: PositiveInt = Field(description="Number of markers.")
    box_min: Optional[Vec3] = Field(None, description="Lower corner, metres (default: the capture "
                                                      "volume, floor to 2 m).")
    box_max: Optional[Vec3] = Field(None, description="Upper corner, metres.")

    @model_validator(mode="after")
    def _box(self):
        if (self.box_min is None) != (self.box_max is None):
            raise _invalid("give box_min and box_max together")
        if self.box_min is not None and any(a > b for a, b in zip(self.box_min, self.box_max)):
            raise _invalid("box_min must be <= box_max on every axis")
        return self


class PeopleSubjects(_SubjectBlock):
    """People wearing the 47-marker full-body set, standing close together in groups.

    ``count`` people are split into ``groups`` groups as evenly as possible (the first groups get
    one more). Group centres are ``group_centres`` or, by default, evenly spaced on a ring of
    radius ``group_ring_radius_m`` around the room centre (a single automatic group stands at the
    centre). A group's people stand evenly spaced on a circle of radius ``group_radius_m`` around
    its centre (a lone person at the centre), each with a random heading, height and pose
    (arms, elbows, legs and head varied). ``max_markers`` caps the total marker count (see
    ``cap_mode``), which gives exact counts such as 212 or 424.
    """

    kind: Literal["people"] = Field(description="Block type.")
    count: PositiveInt = Field(description="Number of people.")
    groups: PositiveInt = Field(1, description="Number of groups.")
    group_centres: Optional[list[Vec2]] = Field(
        None, description="Group centres [x, y] in metres, one per group (default: automatic).")
    group_ring_radius_m: Optional[Annotated[float, Field(ge=0)]] = Field(
        None, description="Radius of the ring of automatic group centres, metres (default "
                          "0.3 * the room's smaller side).")
    group_radius_m: float = Field(0.8, ge=0, le=10,
                                  description="Radius of the circle a group's people stand on.")
    height_m: Range = Field([1.6, 1.9], description="Range of body heights, metres (uniform).")
    max_markers: Optional[PositiveInt] = Field(
        None, description="Total number of markers of the block (at most count * 47).")
    cap_mode: Literal["spread", "last_person"] = Field(
        "spread", description="'spread': every person keeps about max_markers / count markers; "
                              "'last_person': people are filled in order, the last is partial "
                              "and the rest are left out. A partial person keeps the first "
                              "markers of MARKER_PRIORITY, spread over the body.")
    self_occlusion: bool = Field(True, description="Hide markers that face away from a camera.")
    occlusion_angle_deg: float = Field(
        90.0, gt=0, le=180, description="A marker is hidden from a camera when the direction to "
                                        "the camera makes more than this angle with its normal.")
    motion: Motion = Field(default_factory=NoMotion, description="Motion over frames.")

    @model_validator(mode="after")
    def _check(self):
        if self.groups > self.count:
            raise _invalid(f"groups ({self.groups}) must be <= count ({self.count})")
        if self.group_centres is not None and len(self.group_centres) != self.groups:
            raise _invalid(f"group_centres has {len(self.group_centres)} entries, groups is "
                             f"{self.groups}")
        if self.height_m[0] > self.height_m[1]:
            raise _invalid("height_m must be [min, max] with min <= max")
        if isinstance(self.motion, WalkMotion) and (self.group_centres is not None or
                                                    self.group_ring_radius_m is not None):
            raise _invalid("group_centres and group_ring_radius_m do not apply to motion 'walk' "
                           "(groups walk loops drawn inside the room)")
        total = self.count * MARKERS_PER_PERSON
        if self.max_markers is not None:
            if self.max_markers > total:
                raise _invalid(f"max_markers ({self.max_markers}) exceeds count * "
                                 f"{MARKERS_PER_PERSON} = {total}")
            if self.cap_mode == "spread" and self.max_markers < self.count:
                raise _invalid(f"max_markers ({self.max_markers}) must be >= count "
                                 f"({self.count}) with cap_mode 'spread'")
        return self


class C3DPlacement(StrictModel):
    """Where one copy of a C3D capture goes."""

    offset: Vec3 = Field([0.0, 0.0, 0.0], description="Where the capture's centre goes, metres "
                                                      "(z is added to the file's heights).")
    yaw_deg: float = Field(0.0, description="Rotation about the vertical axis, degrees.")
    start_frame: int = Field(0, ge=0, description="File sample shown at scene frame 0.")


class C3DSubjects(_SubjectBlock):
    """Real marker trajectories from a C3D file, placed as one or more subjects in the room.

    The capture is centred first: the mean x, y of all its valid samples goes to the origin
    (heights are kept). Each copy is then turned by its yaw and moved by its offset. Copies come
    from ``placements`` or, with ``copies``, are placed automatically: spread over a grid of cells
    over the floor, each with a random yaw, then shifted so that the whole trajectory stays inside
    the room; with ``random_start`` each copy starts at a random sample. Scene frame f shows
    the file at time ``start_frame + f * file_rate / scene_rate`` samples: between two samples
    (a scene rate above the file's, or rates that are no multiple of each other) the marker is
    interpolated (`catmull_rom`; linearly next to a gap), present where both samples are; past
    the file's end see ``beyond_end``. An invalid sample (the file's residual < 0, NaN, or
    (0, 0, 0)) means the marker is absent that frame. Surface normals, which C3D files lack,
    are estimated from the subject's vertical axis (see `c3d_normals`).
    """

    kind: Literal["c3d"] = Field(description="Block type.")
    file: str = Field(description="C3D file (relative to the config file's folder).")
    copies: Optional[PositiveInt] = Field(None, description="Number of automatically placed copies "
                                                            "(default 1).")
    placements: Optional[list[C3DPlacement]] = Field(
        None, description="Explicit placements, one per copy (instead of copies).")
    random_start: bool = Field(True, description="Automatic copies start at random samples.")
    beyond_end: Literal["loop", "hold", "absent"] = Field(
        "loop", description="Past the last sample: 'loop' restarts at sample 0, 'hold' keeps the "
                            "last sample, 'absent' removes the subject's markers.")
    up_axis: Literal["z", "y"] = Field("z", description="Vertical axis of the file's coordinates "
                                                        "('y': rotated to z up).")
    self_occlusion: bool = Field(True, description="Hide markers that face away from a camera.")
    occlusion_angle_deg: float = Field(90.0, gt=0, le=180,
                                       description="As for people, with estimated normals.")

    @model_validator(mode="after")
    def _check(self):
        if self.placements is not None and self.copies is not None:
            raise _invalid("give either copies or placements, not both")
        if self.placements is not None and not self.placements:
            raise _invalid("placements must not be empty")
        return self


SubjectConfig = Annotated[Union[UniformSubjects, PeopleSubjects, C3DSubjects],
                          Field(discriminator="kind")]

# --------------------------------------------------------------------------------------------
# People: layout and kinematics
# --------------------------------------------------------------------------------------------

# degrees of freedom of the pose vector (radians), per person
_DOF = ("yaw", "l_sh_flex", "r_sh_flex", "l_sh_abd", "r_sh_abd", "l_elbow", "r_elbow",
        "l_hip_flex", "r_hip_flex", "l_hip_abd", "r_hip_abd", "l_knee", "r_knee",
        "l_ankle", "r_ankle", "torso_lean", "torso_yaw", "head_pitch", "head_yaw", "pelvis_yaw")
_D = {n: i for i, n in enumerate(_DOF)}


def _pose_rotvecs(q):
    """Joint angles (P, D) to local rotation vectors (P, S, 3) in each parent's frame."""
    P = q.shape[0]
    rv = np.zeros((P, len(SEGMENTS), 3))
    rv[:, _SEG["pelvis"], 2] = q[:, _D["pelvis_yaw"]]
    rv[:, _SEG["torso"], 1] = q[:, _D["torso_lean"]]
    rv[:, _SEG["torso"], 2] = q[:, _D["torso_yaw"]]
    rv[:, _SEG["head"], 1] = q[:, _D["head_pitch"]]
    rv[:, _SEG["head"], 2] = q[:, _D["head_yaw"]]
    for side, sign in (("l", 1.0), ("r", -1.0)):
        rv[:, _SEG[f"{side}_upperarm"], 0] = sign * q[:, _D[f"{side}_sh_abd"]]
        rv[:, _SEG[f"{side}_upperarm"], 1] = -q[:, _D[f"{side}_sh_flex"]]
        rv[:, _SEG[f"{side}_forearm"], 1] = -q[:, _D[f"{side}_elbow"]]
        rv[:, _SEG[f"{side}_thigh"], 0] = sign * q[:, _D[f"{side}_hip_abd"]]
        rv[:, _SEG[f"{side}_thigh"], 1] = -q[:, _D[f"{side}_hip_flex"]]
        rv[:, _SEG[f"{side}_shank"], 1] = q[:, _D[f"{side}_knee"]]
        rv[:, _SEG[f"{side}_foot"], 1] = -q[:, _D[f"{side}_ankle"]]
    return rv


def people_markers(root, heading, height, q):
    """Forward kinematics of the body model: marker positions and normals of P people.

    Parameters
    ----------
    root : (P, 3) ndarray, metres, floor point under the pelvis (z = vertical pelvis offset)
    heading : (P,) ndarray, radians, direction of the body's x (forward) axis from world +x
    height : (P,) ndarray, metres, body heights (the model scales uniformly)
    q : (P, D) ndarray, radians, joint angles (order `_DOF`; yaw adds to heading)

    Returns
    -------
    X : (P, 47, 3) ndarray, metres, markers in `MARKER_SET` order
    normals : (P, 47, 3) ndarray, unit outward normals
    """
    root = np.asarray(root, dtype=float)
    P = root.shape[0]
    if root.shape != (P, 3):
        raise ValueError(f"root must be (P, 3), got {root.shape}")
    psi = np.asarray(heading, float) + q[:, _D["yaw"]]
    c, s = np.cos(psi), np.sin(psi)
    Rz = np.zeros((P, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    Rloc = rotation_matrices(_pose_rotvecs(q))  # (P, S, 3, 3)
    H = np.asarray(height, float)[:, None]
    S = len(SEGMENTS)
    Rw = np.empty((P, S, 3, 3))
    Jw = np.empty((P, S, 3))
    for i in range(S):  # loop over segments (parents come first), vectorized over people
        p = _PARENT[i]
        if p < 0:
            Rw[:, i] = Rz @ Rloc[:, i]
            Jw[:, i] = root + np.einsum("pij,pj->pi", Rz, _JOINT0[i] * H)
        else:
            Rw[:, i] = Rw[:, p] @ Rloc[:, i]
            Jw[:, i] = Jw[:, p] + np.einsum("pij,pj->pi", Rw[:, p], (_JOINT0[i] - _JOINT0[p]) * H)
    Rm = Rw[:, _MARKER_SEG]  # (P, 47, 3, 3)
    X = Jw[:, _MARKER_SEG] + np.einsum("pmij,pmj->pmi", Rm, _MARKER_OFFSET[None] * H[:, :, None])
    normals = np.einsum("pmij,mj->pmi", Rm, _MARKER_NORMAL)
    return X, normals


def _bump(x, mu, sigma):
    """Periodic Gaussian bump over a cycle fraction x in [0, 1)."""
    d = (x - mu + 0.5) % 1.0 - 0.5
    return np.exp(-0.5 * (d / sigma) ** 2)


def _gait(phase):
    """Sagittal gait angles (radians) of one leg/arm at cycle phase (radians, 0 = heel strike)."""
    x = (phase / (2 * np.pi)) % 1.0
    hip = np.radians(7.5 + 17.5 * np.cos(phase))
    knee = np.radians(5.0 + 12.0 * _bump(x, 0.15, 0.07) + 55.0 * _bump(x, 0.72, 0.13))
    ankle = np.radians(8.0 * _bump(x, 0.45, 0.1) - 16.0 * _bump(x, 0.62, 0.07))
    shoulder = np.radians(5.0 - 15.0 * np.cos(phase))
    elbow = np.radians(20.0 - 10.0 * np.cos(phase))
    return hip, knee, ankle, shoulder, elbow


@dataclass(frozen=True, eq=False)
class _Loop:
    """Closed paths p(theta) = c + (a1 cos th + a2 cos(2 th + fx), b1 sin th + b2 sin(2 th + fy)).

    Arrays (L,) per loop; theta(t) = theta0 + omega * t per group (theta0 (G,), loop index (G,)).
    """

    c: np.ndarray  # (L, 2)
    a1: np.ndarray
    b1: np.ndarray
    a2: np.ndarray
    b2: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    omega: np.ndarray  # (L,) rad/s, signed
    speed: np.ndarray  # (L,) mean speed, m/s
    loop_of_group: np.ndarray  # (G,)
    theta0: np.ndarray  # (G,)

    def at(self, t):
        """Group path points (G, 2) and unit velocity directions (G, 2) at time t (s)."""
        k = self.loop_of_group
        th = self.theta0 + self.omega[k] * t
        a1, b1, a2, b2, fx, fy = (v[k] for v in (self.a1, self.b1, self.a2, self.b2, self.fx,
                                                 self.fy))
        p = self.c[k] + np.stack([a1 * np.cos(th) + a2 * np.cos(2 * th + fx),
                                  b1 * np.sin(th) + b2 * np.sin(2 * th + fy)], axis=1)
        v = np.stack([-a1 * np.sin(th) - 2 * a2 * np.sin(2 * th + fx),
                      b1 * np.cos(th) + 2 * b2 * np.cos(2 * th + fy)], axis=1)
        v *= np.sign(self.omega[k])[:, None]
        return p, v / np.linalg.norm(v, axis=1, keepdims=True)


def _make_loops(n_loops, half_extent, speed_range, rng):
    """Random loops inside +-half_extent (2,) metres (the budget for the path point)."""
    hx, hy = half_extent
    ax = rng.uniform(0.55, 1.0, n_loops) * hx  # total x amplitude
    ay = rng.uniform(0.55, 1.0, n_loops) * hy
    ratio = ay / ax  # keep the ellipse from being too flat so that the speed never vanishes
    ay = np.where(ratio < 0.5, 0.5 * ax, ay)
    ax = np.where(ratio > 2.0, 0.5 * ay, ax)
    ax, ay = np.minimum(ax, hx), np.minimum(ay, hy)
    cx = rng.uniform(-1, 1, n_loops) * (hx - ax)
    cy = rng.uniform(-1, 1, n_loops) * (hy - ay)
    a1, b1 = ax / 1.1, ay / 1.1
    a2, b2 = 0.1 * a1, 0.1 * b1
    speed = rng.uniform(speed_range[0], speed_range[1], n_loops)
    omega = speed / (0.5 * (a1 + b1)) * rng.choice([-1.0, 1.0], n_loops)
    return dict(c=np.stack([cx, cy], axis=1), a1=a1, b1=b1, a2=a2, b2=b2,
                fx=rng.uniform(0, 2 * np.pi, n_loops), fy=rng.uniform(0, 2 * np.pi, n_loops),
                omega=omega, speed=speed)


@dataclass(frozen=True, eq=False)
class _PeopleLayout:
    """Everything drawn once for a people block (P people kept after the marker cap)."""

    base_xy: np.ndarray  # (P, 2) standing place (none/sway) or formation offset (walk)
    heading: np.ndarray  # (P,)
    height: np.ndarray  # (P,)
    q0: np.ndarray  # (P, D) static pose
    group: np.ndarray  # (P,)
    phase: np.ndarray  # (P, 4) random phases
    freq: np.ndarray  # (P,) sway frequency or stride frequency, Hz
    keep: np.ndarray  # (P, 47) bool
    loops: Optional[_Loop]


def _split(count, groups):
    sizes = np.full(groups, count // groups)
    sizes[: count % groups] += 1
    return sizes


def _people_layout(block: PeopleSubjects, room_size, rng) -> _PeopleLayout:
    X, Y, _ = room_size
    P, G = block.count, block.groups
    sizes = _split(P, G)
    group = np.repeat(np.arange(G), sizes)
    # group centres
    if block.group_centres is not None:
        centres = np.asarray(block.group_centres, dtype=float)
        rng.uniform()  # keep the stream aligned with the automatic case
    else:
        a0 = rng.uniform(0, 2 * np.pi)
        if G == 1 and block.group_ring_radius_m is None:
            centres = np.zeros((1, 2))
        else:
            ring = (0.3 * min(X, Y) if block.group_ring_radius_m is None
                    else block.group_ring_radius_m)
            ang = a0 + 2 * np.pi * np.arange(G) / G
            centres = ring * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    # places in each group
    offsets = np.zeros((P, 2))
    start = np.concatenate([[0], np.cumsum(sizes)])
    b0 = rng.uniform(0, 2 * np.pi, G)
    jitter = rng.uniform(-0.05, 0.05, (P, 2))
    for g in range(G):  # loop over groups (a handful), vectorized over their people
        n = sizes[g]
        if n > 1:
            ang = b0[g] + 2 * np.pi * np.arange(n) / n
            offsets[start[g]:start[g + 1]] = block.group_radius_m * np.stack(
                [np.cos(ang), np.sin(ang)], axis=1) + jitter[start[g]:start[g + 1]]
    heading = rng.uniform(0, 2 * np.pi, P)
    height = rng.uniform(block.height_m[0], block.height_m[1], P)
    q0 = np.zeros((P, len(_DOF)))
    deg = np.radians
    for side in ("l", "r"):
        q0[:, _D[f"{side}_sh_abd"]] = deg(rng.uniform(8, 25, P))
        q0[:, _D[f"{side}_sh_flex"]] = deg(rng.uniform(-10, 20, P))
        q0[:, _D[f"{side}_elbow"]] = deg(rng.uniform(10, 50, P))
        q0[:, _D[f"{side}_hip_abd"]] = deg(rng.uniform(2, 6, P))
    q0[:, _D["torso_lean"]] = deg(rng.uniform(-3, 5, P))
    q0[:, _D["head_pitch"]] = deg(rng.uniform(-5, 15, P))
    q0[:, _D["head_yaw"]] = deg(rng.uniform(-20, 20, P))
    phase = rng.uniform(0, 2 * np.pi, (P, 4))
    freq = np.ones(P)
    loops = None
    motion = block.motion
    if isinstance(motion, SwayMotion):
        freq = motion.frequency_hz * rng.uniform(0.75, 1.25, P)
    elif isinstance(motion, WalkMotion):
        reach = block.group_radius_m if sizes.max() > 1 else 0.0
        half = np.array([X / 2, Y / 2]) - motion.margin_m - reach
        n_loops = 1 if motion.path == "shared" else G
        lp = _make_loops(n_loops, half, motion.speed_m_s, rng)
        if motion.path == "shared":
            theta0 = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(G) / G
            loop_of_group = np.zeros(G, dtype=int)
        else:
            theta0 = rng.uniform(0, 2 * np.pi, G)
            loop_of_group = np.arange(G)
        loops = _Loop(loop_of_group=loop_of_group, theta0=theta0, **lp)
        # strides per second: a stride is ~0.8 body heights at normal speed
        freq = lp["speed"][loop_of_group[group]] / (0.8 * height)
        q0[:, _D["l_sh_flex"]] = q0[:, _D["r_sh_flex"]] = 0.0
        q0[:, _D["l_elbow"]] = q0[:, _D["r_elbow"]] = 0.0
        q0[:, _D["head_yaw"]] *= 0.3
        base = offsets
    if loops is None:
        base = centres[group] + offsets
    keep = _marker_cap(block, P)
    kept = keep.any(axis=1)
    return _PeopleLayout(base[kept], heading[kept], height[kept], q0[kept], group[kept],
                         phase[kept], freq[kept], keep[kept], loops)


def _marker_cap(block: PeopleSubjects, P):
    """(P, 47) bool: which markers each person wears after ``max_markers``."""
    n = np.full(P, MARKERS_PER_PERSON)
    cap = block.max_markers
    if cap is not None:
        if block.cap_mode == "spread":
            n = np.full(P, cap // P)
            n[: cap % P] += 1
        else:
            n = np.clip(cap - MARKERS_PER_PERSON * np.arange(P), 0, MARKERS_PER_PERSON)
    return _PRIORITY_RANK[None, :] < n[:, None]


def _people_pose(layout: _PeopleLayout, motion, t):
    """Root (P, 3), heading (P,) and joint angles (P, D) of every person at time t (s)."""
    q = layout.q0.copy()
    P = len(q)
    root = np.zeros((P, 3))
    heading = layout.heading.copy()
    ph = layout.phase
    if isinstance(motion, SwayMotion):
        w = 2 * np.pi * layout.freq * t
        amp = motion.amplitude_m
        root[:, 0] = layout.base_xy[:, 0] + amp * np.sin(w + ph[:, 0])
        root[:, 1] = layout.base_xy[:, 1] + amp * np.sin(0.8 * w + ph[:, 1])
        heading = heading + np.radians(motion.yaw_deg) * np.sin(0.6 * w + ph[:, 2])
        arm = np.radians(motion.arm_deg)
        for i, side in enumerate(("l", "r")):
            q[:, _D[f"{side}_sh_flex"]] += arm * np.sin(0.9 * w + ph[:, 3] + i * np.pi)
            q[:, _D[f"{side}_elbow"]] += arm * (0.5 + 0.5 * np.sin(1.1 * w + ph[:, 3] + i))
        q[:, _D["head_yaw"]] += 1.5 * arm * np.sin(0.7 * w + ph[:, 2])
    elif isinstance(motion, WalkMotion):
        gp, gv = layout.loops.at(t)
        gp, gv = gp[layout.group], gv[layout.group]
        heading = np.arctan2(gv[:, 1], gv[:, 0])
        # formation offsets are fixed in the world: each person walks a translated copy of the
        # group's loop, so nobody walks backwards in tight turns and distances stay constant
        root[:, :2] = gp + layout.base_xy
        phase = 2 * np.pi * layout.freq * t + ph[:, 0]
        for side, phi in (("l", phase), ("r", phase + np.pi)):
            hip, knee, ankle, shoulder, elbow = _gait(phi)
            q[:, _D[f"{side}_hip_flex"]] += hip
            q[:, _D[f"{side}_knee"]] += knee
            q[:, _D[f"{side}_ankle"]] += ankle
            q[:, _D[f"{side}_sh_flex"]] += shoulder
            q[:, _D[f"{side}_elbow"]] += elbow
        q[:, _D["pelvis_yaw"]] += np.radians(-4.0) * np.cos(phase)
        q[:, _D["torso_yaw"]] += np.radians(7.0) * np.cos(phase)
        # the pelvis is highest at mid-stance: twice per stride
        root[:, 2] = 0.012 * layout.height * 0.5 * (1 - np.cos(2 * phase))
    else:
        root[:, :2] = layout.base_xy
    return root, heading, q


# --------------------------------------------------------------------------------------------
# Runtime blocks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SubjectBlock:
    """One subject block at run time.

    Attributes
    ----------
    name : str
    kind : str, "uniform" | "people" | "c3d"
    marker_ids : tuple of m str
    subject_of_marker : (m,) int, index into `subject_names`
    subject_names : tuple of s str (uniform: one subject, the cloud)
    group_of_subject : (s,) int, group index inside the block (-1 where not grouped)
    min_cos : (m,) ndarray, a marker is seen only where cos(normal, direction to camera) >=
        min_cos; -2 disables the test
    """

    name: str
    kind: str
    marker_ids: tuple
    subject_of_marker: np.ndarray
    subject_names: tuple
    group_of_subject: np.ndarray
    min_cos: np.ndarray
    _source: object
    _rate_hz: float

    def markers(self, frame):
        """Markers at scene frame `frame`.

        Returns
        -------
        X : (m, 3) ndarray, metres (NaN where absent)
        normals : (m, 3) ndarray, unit outward normals (zero where unknown)
        present : (m,) bool ndarray
        """
        return self._source(int(frame), int(frame) / self._rate_hz)


def _occlusion_cos(enabled, angle_deg, m):
    return np.full(m, math.cos(math.radians(angle_deg)) if enabled else -2.0)


def _uniform_block(block: UniformSubjects, name, room_size, rng):
    if block.box_min is None:
        lo, hi = capture_box(room_size)
    else:
        lo, hi = np.asarray(block.box_min, float), np.asarray(block.box_max, float)
    X = rng.uniform(lo, hi, size=(block.count, 3))
    X.setflags(write=False)
    zeros = np.zeros_like(X)
    present = np.ones(block.count, dtype=bool)
    width = max(5, len(str(block.count - 1)))
    ids = tuple(f"{name}-{i:0{width}d}" for i in range(block.count))
    return dict(marker_ids=ids, subject_of_marker=np.zeros(block.count, dtype=np.intp),
                subject_names=(name,), group_of_subject=np.array([-1]),
                min_cos=np.full(block.count, -2.0),
                source=lambda f, t: (X.copy(), zeros.copy(), present.copy()))


def _people_block(block: PeopleSubjects, name, room_size, rng):
    layout = _people_layout(block, room_size, rng)
    P = len(layout.height)
    pi, mi = np.nonzero(layout.keep)  # person-major, MARKER_SET order inside a person
    names = tuple(f"{name}-{j:02d}" for j in range(P))
    ids = tuple(f"{names[p]}:{_LABELS[m]}" for p, m in zip(pi, mi))
    motion = block.motion

    def source(frame, t):
        root, heading, q = _people_pose(layout, motion, t)
        X, N = people_markers(root, heading, layout.height, q)
        return X[pi, mi], N[pi, mi], np.ones(len(pi), dtype=bool)

    return dict(marker_ids=ids, subject_of_marker=pi.astype(np.intp), subject_names=names,
                group_of_subject=layout.group.astype(np.intp),
                min_cos=_occlusion_cos(block.self_occlusion, block.occlusion_angle_deg, len(pi)),
                source=source)


def c3d_normals(X, present, subject):
    """Outward normals estimated from each subject's vertical axis (for captures without any).

    Per subject and frame: the axis is the vertical segment through the mean x, y of the present
    markers, from the lowest marker up to 80 % of the subject's height span. A marker's normal
    points from the nearest point of that axis to the marker: horizontal along the body, tilted
    up above it (head), straight up for a marker on the axis.

    Parameters
    ----------
    X : (M, 3) ndarray, metres
    present : (M,) bool ndarray
    subject : (M,) int ndarray, subject index of each marker (0..S-1)

    Returns
    -------
    normals : (M, 3) ndarray, unit vectors (zero where absent)
    """
    X = np.asarray(X, float)
    present = np.asarray(present, bool)
    subject = np.asarray(subject, np.intp)
    S = int(subject.max()) + 1 if len(subject) else 0
    w = present.astype(float)
    Xz = np.where(present[:, None], X, 0.0)
    cnt = np.bincount(subject, weights=w, minlength=S)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = np.bincount(subject, weights=Xz[:, 0], minlength=S) / cnt
        cy = np.bincount(subject, weights=Xz[:, 1], minlength=S) / cnt
    zmin = np.full(S, np.inf)
    zmax = np.full(S, -np.inf)
    np.minimum.at(zmin, subject[present], X[present, 2])
    np.maximum.at(zmax, subject[present], X[present, 2])
    with np.errstate(invalid="ignore"):  # subjects without a present marker give NaN, unused
        top = zmin + 0.8 * (zmax - zmin)
        axis = np.stack([cx[subject], cy[subject],
                         np.clip(X[:, 2], zmin[subject], np.maximum(zmin, top)[subject])], axis=1)
        n = X - axis
        norm = np.linalg.norm(n, axis=1)
    up = ~(norm > 1e-6)
    n[up] = [0.0, 0.0, 1.0]
    norm[up] = 1.0
    n = n / norm[:, None]
    n[~present] = 0.0
    return n


def _sanitize(label, index):
    label = re.sub(r"[\s,;\"'\x00-\x1f\x7f]+", "_", str(label).strip())
    return label or f"M{index}"


def _c3d_block(block: C3DSubjects, name, room_size, scene_rate, rng):
    from ..io.c3d import read_c3d_points

    pts = read_c3d_points(block.file)
    pos = np.asarray(pts.positions, dtype=float)
    valid = np.asarray(pts.valid, dtype=bool) & np.all(np.isfinite(pos), axis=2)
    T, M = valid.shape
    if T == 0 or M == 0 or not valid.any():
        raise ConfigError(f"{block.file}: no valid marker samples")
    if block.up_axis == "y":
        pos = np.stack([pos[..., 0], -pos[..., 2], pos[..., 1]], axis=-1)
    centre = pos[valid][:, :2].mean(axis=0)
    pos = pos.copy()
    pos[..., :2] -= centre
    pos[~valid] = np.nan
    labels = [_sanitize(lbl, i) for i, lbl in enumerate(list(pts.labels)[:M])]
    labels += [f"M{i}" for i in range(len(labels), M)]
    seen = {}
    for i, lbl in enumerate(labels):  # make labels unique inside the file
        if lbl in seen:
            labels[i] = f"{lbl}_{i}"
        seen[lbl] = i

    if block.placements is not None:
        n = len(block.placements)
        yaw = np.radians([p.yaw_deg for p in block.placements])
        offset = np.array([p.offset for p in block.placements], dtype=float)
        start = np.array([p.start_frame for p in block.placements], dtype=np.int64)
    else:
        n = block.copies or 1
        yaw = rng.uniform(0, 2 * np.pi, n)
        start = rng.integers(0, T, n) if block.random_start else np.zeros(n, dtype=np.int64)
        offset = _auto_offsets(pos, valid, yaw, room_size, rng)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    step = float(pts.rate_hz) / scene_rate if pts.rate_hz else 1.0
    names = tuple(f"{name}-{j:02d}" for j in range(n))
    ids = tuple(f"{nm}:{lbl}" for nm in names for lbl in labels)
    subject = np.repeat(np.arange(n), M)
    mode = block.beyond_end

    def sample(k):
        """File sample index of each copy at whole samples `k` (n,): positions (n, M, 3),
        validity (n, M) and whether `k` lies inside the file (n,)."""
        inside = k < T
        k = k % T if mode == "loop" else np.minimum(k, T - 1)
        return pos[k], valid[k], inside

    def source(frame, t):
        u = start + frame * step  # (n,) file time, samples
        k0 = np.floor(u + 1e-9).astype(np.int64)
        w = u - k0
        Xs, ok, inside = sample(k0)
        # between two file samples (a scene faster than the file): interpolated, the marker
        # present where both samples are; at the file's end (no next sample inside it) the
        # nearest sample, as a loop's wrap is a jump no interpolation should smooth
        kk = k0 % T if mode == "loop" else k0
        last = kk + 1 >= T  # no next sample in the file
        between = (w > 1e-9) & ~last
        if between.any():
            X1, ok1, _ = sample(k0 + 1)
            # the samples before and after the two (Catmull-Rom: the velocity is continuous
            # across file samples, as a marker's is); where one is missing (a gap, the file's
            # ends), the line through the two stands in for it: linear interpolation there
            Xm, okm, _ = sample(np.maximum(k0 - 1, 0))
            X2, ok2, _ = sample(k0 + 2)
            okm = okm & (kk >= 1)[:, None]
            ok2 = ok2 & (kk + 2 < T)[:, None]
            Xm = np.where(okm[..., None], Xm, 2.0 * Xs - X1)
            X2 = np.where(ok2[..., None], X2, 2.0 * X1 - Xs)
            Xs = np.where(between[:, None, None], catmull_rom(Xm, Xs, X1, X2, w), Xs)
            ok = np.where(between[:, None], ok & ok1, ok)
        late = (w >= 0.5 - 1e-9) & last  # past the file's last sample, by rounding
        if late.any():
            Xl, okl, insidel = sample(k0 + 1)
            Xs = np.where(late[:, None, None], Xl, Xs)
            ok = np.where(late[:, None], okl, ok)
            inside = np.where(late, insidel, inside)
        ok = ok.copy()
        if mode == "absent":
            ok &= inside[:, None]
        X = np.einsum("nij,nmj->nmi", rot, Xs) + offset[:, None, :]
        X = X.reshape(n * M, 3)
        ok = ok.reshape(n * M)
        X[~ok] = np.nan
        return X, c3d_normals(X, ok, subject), ok

    return dict(marker_ids=ids, subject_of_marker=subject.astype(np.intp), subject_names=names,
                group_of_subject=np.full(n, -1, dtype=np.intp),
                min_cos=_occlusion_cos(block.self_occlusion, block.occlusion_angle_deg, n * M),
                source=source)


def catmull_rom(p0, p1, p2, p3, w):
    """The Catmull-Rom spline between samples `p1` and `p2` (..., 3) at fraction `w` (n,) of
    the way (per copy: the leading axis), with `p0` and `p3` the samples before and after: it
    passes through the samples, with the velocity at each the central difference of its
    neighbours (so continuous); where ``p0 = 2 p1 - p2`` and ``p3 = 2 p2 - p1`` it is the
    straight line. Positions in any unit."""
    w = np.asarray(w, dtype=float).reshape((-1,) + (1,) * (np.ndim(p1) - 1))
    return (p1 + 0.5 * w * (p2 - p0)
            + w ** 2 * (p0 - 2.5 * p1 + 2.0 * p2 - 0.5 * p3)
            + w ** 3 * (-0.5 * p0 + 1.5 * p1 - 1.5 * p2 + 0.5 * p3))


def _auto_offsets(pos, valid, yaw, room_size, rng):
    """Offsets (n, 3) that spread n copies over floor cells and keep each inside the room."""
    X, Y, _ = room_size
    n = len(yaw)
    nx, ny = grid_shape(_next_fit(n, X / Y), X / Y)
    cells = np.stack(np.meshgrid((np.arange(nx) + 0.5) / nx * X - X / 2,
                                 (np.arange(ny) + 0.5) / ny * Y - Y / 2), axis=-1).reshape(-1, 2)
    cells = cells[rng.permutation(len(cells))[:n]]
    xy = pos[valid][:, :2]
    margin = 0.2
    out = np.zeros((n, 3))
    for j in range(n):  # loop over copies (a few), vectorized over samples
        c, s = math.cos(yaw[j]), math.sin(yaw[j])
        r = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], axis=1)
        lo, hi = r.min(axis=0), r.max(axis=0)
        for ax, half in ((0, X / 2), (1, Y / 2)):
            a, b = -half + margin - lo[ax], half - margin - hi[ax]
            if a > b:
                log.warning("a C3D subject's trajectory is wider than the room; centred")
                out[j, ax] = 0.5 * (a + b)
            else:
                out[j, ax] = np.clip(cells[j, ax], a, b)
    return out


def _next_fit(n, aspect):
    """Smallest cell count >= n that factorises near the aspect (avoids n prime -> n x 1)."""
    m = n
    while True:
        nx, ny = grid_shape(m, aspect)
        if max(nx / ny, ny / nx) <= 2.5 * max(aspect, 1 / aspect) or m > 4 * n:
            return m
        m += 1


@dataclass(frozen=True, eq=False)
class SubjectSet:
    """All subject blocks of a scene, concatenated.

    Attributes
    ----------
    blocks : tuple of SubjectBlock
    marker_ids : tuple of M str
    subject_of_marker : (M,) int, index into `subject_names`
    subject_names : tuple of S str
    subject_kind : tuple of S str
    group_of_subject : (S,) int, scene-wide group id (-1 where not grouped)
    min_cos : (M,) ndarray
    """

    blocks: tuple
    marker_ids: tuple
    subject_of_marker: np.ndarray
    subject_names: tuple
    subject_kind: tuple
    group_of_subject: np.ndarray
    min_cos: np.ndarray

    @property
    def n_markers(self) -> int:
        return len(self.marker_ids)

    def markers(self, frame):
        """All markers at scene frame `frame`: X (M, 3), normals (M, 3), present (M,) bool."""
        parts = [b.markers(frame) for b in self.blocks]
        if not parts:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=bool)
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def block_names(subjects) -> list:
    """Names of the subject blocks (explicit or ``{kind}{index}``)."""
    return [b.name if b.name is not None else f"{b.kind}{i}" for i, b in enumerate(subjects)]


def build_subjects(config, rng) -> SubjectSet:
    """Lay out every subject block of a scene config.

    Parameters
    ----------
    config : SceneConfig (uses ``room.size``, ``rate_hz`` and ``subjects``)
    rng : np.random.Generator; one child stream per block

    Returns
    -------
    SubjectSet
    """
    room_size = tuple(config.room.size)
    streams = rng.spawn(len(config.subjects))
    blocks = []
    for i, (block, name) in enumerate(zip(config.subjects, block_names(config.subjects))):
        if isinstance(block, UniformSubjects):
            d = _uniform_block(block, name, room_size, streams[i])
        elif isinstance(block, PeopleSubjects):
            d = _people_block(block, name, room_size, streams[i])
        else:
            d = _c3d_block(block, name, room_size, config.rate_hz, streams[i])
        src = d.pop("source")
        for key in ("subject_of_marker", "group_of_subject", "min_cos"):
            d[key].setflags(write=False)
        blocks.append(SubjectBlock(name=name, kind=block.kind, _source=src,
                                   _rate_hz=float(config.rate_hz), **d))
    ids, som, names, kinds, groups, min_cos = [], [], [], [], [], []
    s_off = g_off = 0
    for b in blocks:
        ids.extend(b.marker_ids)
        som.append(b.subject_of_marker + s_off)
        names.extend(b.subject_names)
        kinds.extend([b.kind] * len(b.subject_names))
        g = b.group_of_subject
        groups.append(np.where(g >= 0, g + g_off, -1))
        g_off += int(g.max()) + 1 if (g >= 0).any() else 0
        s_off += len(b.subject_names)
        min_cos.append(b.min_cos)
    def cat(parts, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

    out = SubjectSet(tuple(blocks), tuple(ids), cat(som, np.intp), tuple(names), tuple(kinds),
                     cat(groups, np.intp), cat(min_cos, float))
    for arr in (out.subject_of_marker, out.group_of_subject, out.min_cos):
        arr.setflags(write=False)
    return out
