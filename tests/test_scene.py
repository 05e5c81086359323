"""Synthetic scenes: rigs, subjects, visibility, noise, configs and the named scenarios."""

from __future__ import annotations

import math
import time
import types
from pathlib import Path

import numpy as np
import pytest

from distmocap.errors import ConfigError
from distmocap.geometry.camera import Rig, look_at
from distmocap.scene import render
from distmocap.scene.render import DetectionConfig, detect, visible_detections
from distmocap.scene.rigs import build_rig, grid_shape
from distmocap.scene.scenarios import (SceneStats, generate_scene, load_scene_config,
                                       parse_scene_config, scene_stats, write_scene)
from distmocap.scene.subjects import (MARKER_PRIORITY, MARKER_SET, MARKERS_PER_PERSON,
                                      c3d_normals, people_markers)

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
DATA = Path(__file__).resolve().parent / "data"


def small_config(**over):
    """A small scene: 5 x 5 x 3 m, ceiling grid + wall ring, 2 walking people."""
    data = {
        "seed": 3, "frames": 5, "rate_hz": 100.0,
        "room": {"size": [5.0, 5.0, 3.0]},
        "cameras": {"focal_px": 800.0, "resolution": [1280, 1024], "d_min": 0.3, "d_max": 9.0,
                    "distortion": [-0.05, 0.01, 0.001, -0.001, 0.0]},
        "rigs": [{"kind": "ceiling_grid", "nx": 3, "ny": 3, "height": 2.9, "tilt_deg": 15.0},
                 {"kind": "wall_ring", "count": 8, "height": 2.2, "aim": [0.0, 0.0, 1.0]}],
        "subjects": [{"kind": "people", "count": 2, "groups": 1,
                      "motion": {"kind": "walk", "speed_m_s": [1.0, 1.2]}}],
        "detection": {"noise_px": 0.25},
    }
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return parse_scene_config(data)


def one_camera_rig(position=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), d_min=0.0,
                   d_max=math.inf, dist=None, size=(2000, 2000), f=1000.0):
    R, t = look_at(np.array([position]), np.array([target]))
    K = np.array([[[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1]]])
    return Rig(("cam_0",), np.array([size]), K,
               np.zeros((1, 5)) if dist is None else np.array([dist], float), R, t,
               np.array([d_min]), np.array([d_max]))


# ------------------------------------------------------------------------------------------
# configs


def _scene_configs():
    """configs/*.toml that describe a scene (a run config with a [capture] table reads recorded
    files instead; test_docs loads those as run configs)."""
    import tomllib

    return [p for p in sorted(CONFIGS.glob("*.toml"))
            if "capture" not in tomllib.loads(p.read_text())]


@pytest.mark.parametrize("path", _scene_configs(), ids=lambda p: p.name)
def test_every_config_loads(path):
    # a named scenario may also carry job tables ([run], [runtime], ...): generate uses the
    # scene part and checks the rest
    from distmocap.jobs import load_scene_for_generate
    cfg = load_scene_for_generate(path)
    assert cfg.frames >= 1 and len(cfg.rigs) >= 1 and len(cfg.subjects) >= 1
    text = path.read_text()
    assert text.startswith("#") and "Measured" in text and "filled in" not in text


def test_named_configs_exist():
    names = {p.stem for p in CONFIGS.glob("*.toml")}
    wanted = {"thesis-256", "thesis-128", "thesis-512", "thesis-1024", "thesis-256-m141",
              "thesis-256-m212", "thesis-256-m282", "thesis-256-m424", "thesis-256-m1692",
              "small-5m", "big-40m", "big-40m-128", "big-40m-64", "big-40m-32", "big-40m-16",
              "demo"}
    assert wanted <= names


def test_config_errors_name_the_key(tmp_path):
    def fails(text, *needles):
        p = tmp_path / "bad.toml"
        p.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_scene_config(p)
        msg = str(exc.value)
        assert str(p) in msg and "\n" not in msg
        for needle in needles:
            assert needle in msg, msg

    good = (CONFIGS / "small-5m.toml").read_text()
    fails(good.replace("tilt_deg = 15.0", "tilt_dg = 15.0"), "rigs[0].tilt_dg",
          "did you mean 'tilt_deg'")
    fails(good.replace("noise_px = 0.25", "noise_px = -1.0"), "detection.noise_px",
          "greater than or equal to 0")
    fails(good.replace("d_max = 8.0", "d_max = nan"), "cameras.d_max", "finite")
    fails(good.replace("count = 2\n", "count = \"2\"\n"), "subjects[0].count")
    fails(good.replace('kind = "wall_ring"', 'kind = "wall_rung"'), "rigs[1]", "wall_rung")
    fails(good.replace("[room]\nsize = [5.0, 5.0, 5.0]", "[room]\nsize = [5.0, 5.0]"), "room.size")
    fails(good.replace("height = 4.8", "height = 6.0"), "rigs[0].height", "above the ceiling")
    fails(good.replace("group_radius_m = 0.6", "group_radius_m = 0.6\nmax_markers = 95"),
          "max_markers", "94")
    fails('base = "bad.toml"\n', "circular")
    fails('base = "missing.toml"\n', "base", "not found")


def test_base_and_overrides(tmp_path):
    derived = tmp_path / "derived.toml"
    derived.write_text(f'base = "{CONFIGS / "thesis-256.toml"}"\nframes = 3\n'
                       '[cameras]\nd_max = 7.0\n')
    cfg = load_scene_config(derived)
    base = load_scene_config(CONFIGS / "thesis-256.toml")
    assert cfg.frames == 3 and cfg.cameras.d_max == 7.0
    assert cfg.cameras.d_min == base.cameras.d_min and cfg.rigs == base.rigs  # merged, kept
    over = load_scene_config(CONFIGS / "thesis-256.toml", overrides={"detection": {"noise_px": 1}})
    assert over.detection.noise_px == 1.0 and over.detection.shuffle == base.detection.shuffle


# ------------------------------------------------------------------------------------------
# rigs


def test_grid_shape_follows_room_aspect():
    assert grid_shape(256, 1.0) == (16, 16)
    assert sorted(grid_shape(128, 1.0)) == [8, 16]
    assert grid_shape(12, 4 / 3) == (4, 3)
    assert grid_shape(12, 3 / 4) == (3, 4)
    assert grid_shape(7, 1.0) in {(1, 7), (7, 1)}


def test_ceiling_grid_layout_and_tilt():
    cfg = load_scene_config(CONFIGS / "thesis-256.toml",
                            overrides={"cameras": {"shuffle_order": False}})
    rig = build_rig(cfg, np.random.default_rng(0))
    c = rig.centers
    assert len(rig) == 256
    np.testing.assert_allclose(np.unique(np.round(c[:, 0], 9)), np.arange(-15, 16, 2.0))
    np.testing.assert_allclose(c[:, 2], 5.0)
    down = np.degrees(np.arccos(-rig.axes[:, 2]))
    np.testing.assert_allclose(down, 10.0, atol=1e-9)
    # tilted toward the centre: the horizontal part of the axis points at the room's axis
    inward = -c[:, :2] / np.linalg.norm(c[:, :2], axis=1, keepdims=True)
    h = rig.axes[:, :2] / np.linalg.norm(rig.axes[:, :2], axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", inward, h) > 1 - 1e-9)
    assert np.all(rig.d_min == 2.0) and np.all(rig.d_max == 6.4)


def test_spacing_only_grid_and_radial_tilt():
    cfg = small_config(rigs=[{"kind": "ceiling_grid", "spacing": 1.0, "height": 2.5,
                              "tilt_deg": 30.0, "tilt_profile": "radial"}])
    rig = build_rig(cfg, np.random.default_rng(0))
    assert len(rig) == 25
    r = np.hypot(rig.centers[:, 0], rig.centers[:, 1])
    tilt = np.degrees(np.arccos(-rig.axes[:, 2]))
    np.testing.assert_allclose(tilt, 30.0 * r / r.max(), atol=1e-9)


def test_wall_ring_looks_at_aim_point():
    for ring in ({"kind": "wall_ring", "count": 10, "height": 2.0, "inset": 0.3,
                  "aim": [0.5, -0.5, 1.0]},
                 {"kind": "wall_ring", "count": 7, "height": 2.0, "radius": 2.0,
                  "aim": [0.5, -0.5, 1.0]}):
        cfg = small_config(rigs=[ring], cameras={"distortion": [0.0] * 5})
        rig = build_rig(cfg, np.random.default_rng(0))
        uv, depth = rig.project(np.array([[0.5, -0.5, 1.0]]))
        np.testing.assert_allclose(uv[:, 0], rig.K[:, :2, 2], atol=1e-6)
        assert np.all(depth > 0)
        c = rig.centers
        np.testing.assert_allclose(c[:, 2], 2.0)
        if "inset" in ring:  # on the rectangle 0.3 m inside the walls
            edge = np.maximum(np.abs(c[:, 0]), np.abs(c[:, 1]))
            np.testing.assert_allclose(edge, 2.2, atol=1e-9)
        else:
            np.testing.assert_allclose(np.hypot(c[:, 0], c[:, 1]), 2.0, atol=1e-9)


def test_random_rig_in_box():
    cfg = small_config(rigs=[{"kind": "random", "count": 40, "position_min": [-2, -2, 2],
                              "position_max": [2, 2, 3]}])
    rig = build_rig(cfg, np.random.default_rng(5))
    c = rig.centers
    assert np.all(c >= [-2, -2, 2]) and np.all(c <= [2, 2, 3])
    # each camera looks at a point of the capture volume (room floor up to 2 m): its optical
    # axis enters that box (slab test)
    lo, hi = np.array([-2.5, -2.5, 0.0]), np.array([2.5, 2.5, 2.0])
    with np.errstate(divide="ignore"):
        s1, s2 = (lo - c) / rig.axes, (hi - c) / rig.axes
    enter = np.minimum(s1, s2).max(axis=1)
    leave = np.maximum(s1, s2).min(axis=1)
    assert np.all(leave >= np.maximum(enter, 0.0))
    rig2 = build_rig(cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(rig.t, rig2.t)


def test_camera_order_random_names_unique():
    cfg = load_scene_config(CONFIGS / "thesis-256.toml")
    shuffled = build_rig(cfg, np.random.default_rng(1))
    ordered = build_rig(cfg.model_copy(update={
        "cameras": cfg.cameras.model_copy(update={"shuffle_order": False})}),
        np.random.default_rng(1))
    assert ordered.names == tuple(f"cam_{i:03d}" for i in range(256))
    assert len(set(shuffled.names)) == 256 and set(shuffled.names) == set(ordered.names)
    assert shuffled.names != ordered.names
    idx = np.array([ordered.index[n] for n in shuffled.names])
    np.testing.assert_allclose(shuffled.centers, ordered.centers[idx])


# ------------------------------------------------------------------------------------------
# visibility


def test_visibility_behind_outside_and_range():
    rig = one_camera_rig(d_min=2.0, d_max=6.0)
    X = np.array([
        [0.0, 0.0, 1.0],   # 4 m below: visible
        [0.0, 0.0, 7.0],   # behind the camera (2 m above it)
        [20.0, 0.0, 1.0],  # in front but far outside the image
        [0.0, 0.0, 4.0],   # 1 m away: nearer than d_min
        [0.0, 0.0, -2.0],  # 7 m away: beyond d_max
        [2.0, 2.0, 0.0],   # 5.7 m away, inside the image: visible
    ])
    cam, marker, uv = visible_detections(rig, X)
    assert marker.tolist() == [0, 5]
    np.testing.assert_allclose(uv[0], [1000.0, 1000.0])
    # without the range both near and far are seen, the others still not
    _, marker, _ = visible_detections(one_camera_rig(), X)
    assert marker.tolist() == [0, 3, 4, 5]


def test_visibility_image_border():
    rig = one_camera_rig(size=(2000, 1000))
    # at 5 m depth: u = 1000 + 200 x, v = 500 + 200 y (v down along world -y for a down-looking
    # camera with the world y axis fixing its roll)
    xs = np.array([-5.01, -4.99, 4.99, 5.01])
    X = np.stack([xs, np.zeros(4), np.zeros(4)], axis=1)
    _, marker, uv = visible_detections(rig, X)
    assert marker.tolist() == [1, 2]
    ys = np.array([-2.51, -2.49, 2.49, 2.51])
    _, marker, _ = visible_detections(rig, np.stack([np.zeros(4), ys, np.zeros(4)], axis=1))
    assert marker.tolist() == [1, 2]


def test_visibility_distortion_fold_rejected():
    rig = one_camera_rig(dist=[-0.5, 0, 0, 0, 0], size=(2000, 2000))
    # normalized radius 1.2 would distort to 0.336 (inside the image) though the lens folds there
    X = np.array([[1.2 * 5.0, 0.0, 0.0], [0.3 * 5.0, 0.0, 0.0]])
    uv, _ = rig.project(X)
    assert 0 <= uv[0, 0, 0] < 2000  # the naive projection lands in the image
    _, marker, _ = visible_detections(rig, X)
    assert marker.tolist() == [1]


def test_self_occlusion_angle():
    rig = one_camera_rig()  # at (0, 0, 5), marker at the origin: the camera is straight up
    X = np.zeros((4, 3))
    a = np.radians([0.0, 80.0, 100.0, 180.0])  # angle between normal and the camera direction
    normals = np.stack([np.sin(a), np.zeros(4), np.cos(a)], axis=1)
    for angle, seen in ((90.0, [0, 1]), (70.0, [0]), (120.0, [0, 1, 2]), (180.0, [0, 1, 2, 3])):
        min_cos = np.full(4, math.cos(math.radians(angle)))
        _, marker, _ = visible_detections(rig, X, normals, min_cos)
        assert marker.tolist() == seen, angle
    _, marker, _ = visible_detections(rig, X, normals, None)  # occlusion off
    assert marker.tolist() == [0, 1, 2, 3]


def test_self_occlusion_in_scene_reduces_views():
    base = small_config(frames=1)
    off = small_config(frames=1, subjects=[{**base.subjects[0].model_dump(),
                                            "self_occlusion": False}])
    v_on = scene_stats(generate_scene(base)).mean_views_per_marker
    v_off = scene_stats(generate_scene(off)).mean_views_per_marker
    assert v_off > 1.3 * v_on


# ------------------------------------------------------------------------------------------
# noise, dropout, spurious, shuffle


def test_noise_is_gaussian_on_distorted_pixels():
    clean = generate_scene(small_config(frames=4, detection={"noise_px": 0.0}))
    noisy = generate_scene(small_config(frames=4, detection={"noise_px": 0.5}))
    diffs, ideal_diffs = [], []
    for fc, fn in zip(clean.frames(), noisy.frames()):
        np.testing.assert_array_equal(fc.X, fn.X)
        key_c = {(c, m): uv for c, m, uv in zip(fc.cam, fc.marker_of_centroid, fc.uv)}
        ideal, _ = noisy.rig.project(fn.X, distorted=False)
        for c, m, uv in zip(fn.cam, fn.marker_of_centroid, fn.uv):
            if (c, m) in key_c:
                diffs.append(uv - key_c[(c, m)])
                ideal_diffs.append(uv - ideal[c, m])
        # the clean centroids are exactly the distorted projections
        uv_d, _ = clean.rig.project(fc.X)
        np.testing.assert_allclose(fc.uv, uv_d[fc.cam, fc.marker_of_centroid], atol=1e-9)
    d = np.array(diffs)
    assert len(d) > 2000
    assert abs(d.std() - 0.5) < 0.03 and np.all(np.abs(d.mean(axis=0)) < 0.03)
    assert np.abs(np.array(ideal_diffs)).mean() > 1.0  # distortion is not negligible here


def test_noise_sigma_zero_is_exact():
    rig = one_camera_rig()
    X = np.array([[0.5, 0.2, 1.0]])
    det = detect(rig, X, None, None, DetectionConfig(noise_px=0.0), np.random.default_rng(0))
    uv, _ = rig.project(X)
    np.testing.assert_array_equal(det.uv, uv[0])


def test_dropout_and_spurious_rates():
    rng = np.random.default_rng(11)
    positions = np.stack([np.linspace(-4, 4, 20), np.zeros(20), np.full(20, 4.0)], axis=1)
    R, t = look_at(positions, positions * [1, 1, 0])
    C = len(positions)
    K = np.tile([[1000.0, 0, 1000], [0, 1000.0, 800], [0, 0, 1]], (C, 1, 1))
    rig = Rig(tuple(f"c{i}" for i in range(C)), np.tile([2000, 1600], (C, 1)), K,
              np.zeros((C, 5)), R, t)
    X = rng.uniform([-4, -2, 0], [4, 2, 2], size=(500, 3))
    n_vis = len(visible_detections(rig, X)[0])
    params = DetectionConfig(noise_px=0.0, dropout=0.3, spurious_per_camera=2.5)
    kept = spurious = dropped = 0
    uvs = []
    for _ in range(40):
        det = detect(rig, X, None, None, params, rng)
        true = det.marker >= 0
        kept += true.sum()
        spurious += det.n_spurious
        dropped += det.n_dropped
        assert det.n_spurious == np.count_nonzero(~true)
        assert true.sum() + det.n_dropped == n_vis
        np.testing.assert_array_equal(det.n_views, np.bincount(det.marker[true], minlength=500))
        uvs.append(det.uv[~true] / rig.size[det.cam[~true]])
    total = 40 * n_vis
    p = dropped / total
    assert abs(p - 0.3) < 4 * math.sqrt(0.3 * 0.7 / total)
    lam = spurious / (40 * C)
    assert abs(lam - 2.5) < 4 * math.sqrt(2.5 / (40 * C))
    u = np.concatenate(uvs)
    assert np.all((u >= 0) & (u < 1))
    assert np.all(np.abs(u.mean(axis=0) - 0.5) < 0.05) and abs(u.std() - 0.2887) < 0.03


def test_centroids_shuffled_within_cameras():
    shuffled = generate_scene(small_config(frames=1)).frame(0)
    ordered = generate_scene(small_config(frames=1, detection={"shuffle": False})).frame(0)
    for fr in (shuffled, ordered):
        assert np.all(np.diff(fr.cam) >= 0)  # cameras in rig order, rows contiguous
    def pairs(fr):
        return sorted(zip(fr.cam.tolist(), fr.marker_of_centroid.tolist()))

    assert pairs(shuffled) == pairs(ordered)
    unsorted = 0
    for c in np.unique(ordered.cam):
        m_o = ordered.marker_of_centroid[ordered.cam == c]
        m_s = shuffled.marker_of_centroid[shuffled.cam == c]
        assert np.all(np.diff(m_o) > 0)
        unsorted += bool(np.any(np.diff(m_s) < 0))
    assert unsorted >= len(np.unique(ordered.cam)) // 2


# ------------------------------------------------------------------------------------------
# subjects


def test_marker_set_consistent():
    labels = [m[0] for m in MARKER_SET]
    assert MARKERS_PER_PERSON == 47 and len(set(labels)) == 47
    assert sorted(MARKER_PRIORITY) == sorted(labels)


def test_body_model_proportions_and_normals():
    q = np.zeros((2, 20))
    X, N = people_markers(np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]]), np.array([0.0, np.pi / 2]),
                          np.array([1.75, 1.5]), q)
    assert X.shape == (2, 47, 3) and N.shape == (2, 47, 3)
    np.testing.assert_allclose(np.linalg.norm(N, axis=2), 1.0)
    lab = [m[0] for m in MARKER_SET]
    head = X[0, lab.index("LFHD"), 2]
    assert 1.6 < head < 1.75 and X[1, lab.index("LFHD"), 2] < 1.5
    assert np.all(X[:, :, 2] > 0)
    # left markers on the left (+y of the body): person 0 faces +x, so left is +y
    assert X[0, lab.index("LASI"), 1] > 2.0 > X[0, lab.index("RASI"), 1]
    # person 1 faces +y, so its left is -x
    assert X[1, lab.index("LASI"), 0] < 0 < X[1, lab.index("RASI"), 0]
    # normals point away from the body's vertical axis for markers on the sides
    for name in ("LTHI", "RTHI", "LUPA", "RUPA", "T10", "STRN"):
        i = lab.index(name)
        radial = X[0, i, :2] - [1.0, 2.0]
        assert np.dot(radial, N[0, i, :2]) > 0, name


def test_thesis_256_statistics_in_band():
    scene = generate_scene(load_scene_config(CONFIGS / "thesis-256.toml"))
    st = scene_stats(scene)
    assert st.markers_per_frame == 846 and st.people == 18 and st.cameras == 256
    assert 8.0 <= st.mean_views_per_marker <= 11.0
    assert 25.0 <= st.mean_centroids_per_camera <= 38.0
    assert st.seen_3plus_fraction > 0.95
    groups = scene.subjects.group_of_subject
    assert sorted(np.bincount(groups).tolist()) == [6, 6, 6]


def test_people_grouped():
    scene = generate_scene(load_scene_config(CONFIGS / "thesis-256-m1692.toml"))
    fr = scene.frame(0)
    subj = scene.subjects.subject_of_marker[fr.marker_index]
    centre = np.array([fr.X[subj == s, :2].mean(axis=0) for s in range(36)])
    group = scene.subjects.group_of_subject
    assert sorted(np.bincount(group).tolist()) == [6] * 6
    for g in range(6):
        c = centre[group == g]
        spread = np.linalg.norm(c[:, None] - c[None], axis=2).max()
        assert spread < 3.0
        others = centre[group != g]
        assert np.linalg.norm(others[:, None] - c[None], axis=2).min() > 4.0
        # no two people of a group stand inside each other
        d = np.linalg.norm(c[:, None] - c[None], axis=2) + 10 * np.eye(len(c))
        assert d.min() > 0.5


@pytest.mark.parametrize("name,count,people", [("m141", 141, 3), ("m212", 212, 5),
                                               ("m282", 282, 6), ("m424", 424, 10),
                                               ("m1692", 1692, 36)])
def test_exact_marker_variants(name, count, people):
    scene = generate_scene(load_scene_config(CONFIGS / f"thesis-256-{name}.toml"))
    assert len(scene.marker_ids) == count == len(scene.frame(0).X)
    assert len(set(scene.marker_ids)) == count
    per = np.bincount(scene.subjects.subject_of_marker)
    assert len(per) == people and per.max() - per.min() <= 1


def test_cap_last_person():
    cfg = small_config(subjects=[{"kind": "people", "count": 10, "groups": 2,
                                  "group_radius_m": 0.5, "max_markers": 424,
                                  "cap_mode": "last_person"}],
                       room={"size": [8.0, 8.0, 3.0]})
    scene = generate_scene(cfg)
    per = np.bincount(scene.subjects.subject_of_marker)
    assert per.tolist() == [47] * 9 + [1] and len(scene.marker_ids) == 424
    assert scene.marker_ids[-1].endswith(":" + MARKER_PRIORITY[0])


def test_walk_motion_smooth_and_bounded():
    cfg = small_config(frames=600, subjects=[{"kind": "people", "count": 4, "groups": 2,
                                              "group_radius_m": 0.4,
                                              "motion": {"kind": "walk"}}],
                       room={"size": [6.0, 5.0, 3.0]})
    scene = generate_scene(cfg)
    X = np.array([scene.subjects.markers(f)[0] for f in range(cfg.frames)])
    assert np.all(np.abs(X[..., 0]) < 3.0) and np.all(np.abs(X[..., 1]) < 2.5)
    assert np.all(X[..., 2] > 0) and np.all(X[..., 2] < 2.0)
    v = np.diff(X, axis=0) * cfg.rate_hz
    speed = np.linalg.norm(v, axis=2)
    assert speed.max() < 5.0
    acc = np.linalg.norm(np.diff(v, axis=0), axis=2) * cfg.rate_hz
    assert acc.max() < 60.0
    # they really walk: the pelvis moves about 1 m/s on average and covers the room
    pelvis = X[:, [m[0] for m in MARKER_SET].index("LASI")]  # person 0's left hip
    assert 0.6 < np.linalg.norm(np.diff(pelvis, axis=0), axis=1).mean() * cfg.rate_hz < 1.6
    assert np.ptp(X[..., 0]) > 2.5
    # people of a group keep their distance
    fr = scene.frame(300)
    subj = scene.subjects.subject_of_marker[fr.marker_index]
    c = np.array([fr.X[subj == s, :2].mean(axis=0) for s in range(4)])
    assert np.linalg.norm(c[0] - c[1]) < 2.0 and np.linalg.norm(c[2] - c[3]) < 2.0


def test_sway_stays_in_place():
    cfg = load_scene_config(CONFIGS / "thesis-256-m282.toml", overrides={"frames": 400})
    scene = generate_scene(cfg)
    X = np.array([scene.subjects.markers(f)[0] for f in range(0, 400, 4)])
    assert np.abs(X - X.mean(axis=0)).max() < 0.5
    assert np.linalg.norm(np.diff(X, axis=0), axis=2).max() * cfg.rate_hz / 4 < 2.0
    assert np.abs(X[1:] - X[:-1]).max() > 1e-3  # they do move


def test_uniform_subjects():
    cfg = small_config(subjects=[{"kind": "uniform", "count": 300, "box_min": [-1, -1, 0.5],
                                  "box_max": [1, 1, 1.5]}], frames=2)
    scene = generate_scene(cfg)
    fr = scene.frame(1)
    assert np.all(fr.X >= [-1, -1, 0.5]) and np.all(fr.X <= [1, 1, 1.5])
    np.testing.assert_array_equal(fr.X, scene.frame(0).X)
    assert fr.marker_ids[0] == "uniform0-00000"


# ------------------------------------------------------------------------------------------
# C3D subjects


class _FakePoints(types.SimpleNamespace):
    pass


def _fake_capture(T=50, rate=100.0):
    """A 'person' of 4 markers walking along x, marker 2 invalid at samples 10..19."""
    t = np.arange(T) / rate
    base = np.array([[0.1, 0.0, 1.0], [-0.1, 0.0, 1.0], [0.0, 0.1, 1.6], [0.0, -0.1, 0.1]])
    pos = base[None] + np.stack([2.0 + t, np.full(T, 5.0), np.zeros(T)], axis=1)[:, None]
    valid = np.ones((T, 4), bool)
    valid[10:20, 2] = False
    pos[~valid] = np.nan
    return _FakePoints(positions=pos, valid=valid, residual=np.zeros((T, 4)),
                       labels=["A", "B", "C", "D"], rate_hz=rate, first_frame=1)


@pytest.fixture
def fake_c3d(monkeypatch):
    import distmocap.io.c3d as c3d_io

    pts = _fake_capture()
    monkeypatch.setattr(c3d_io, "read_c3d_points", lambda path: pts)
    return pts


def test_c3d_placement_gaps_and_beyond_end(fake_c3d):
    def scene(**block):
        sub = {"kind": "c3d", "file": "fake.c3d", "self_occlusion": False, **block}
        return generate_scene(small_config(subjects=[sub], frames=70, rate_hz=100.0))

    s = scene(placements=[{"offset": [1.0, -1.0, 0.0], "yaw_deg": 90.0, "start_frame": 5}])
    assert s.marker_ids == ("c3d0-00:A", "c3d0-00:B", "c3d0-00:C", "c3d0-00:D")
    # centred (mean x, y of the valid samples at the origin), turned by 90 deg, moved by offset
    mean_xy = fake_c3d.positions[fake_c3d.valid][:, :2].mean(axis=0)
    raw = fake_c3d.positions[5, 0]
    want = np.array([-(raw[1] - mean_xy[1]), raw[0] - mean_xy[0], raw[2]]) + [1.0, -1.0, 0.0]
    fr = s.frame(0)
    np.testing.assert_allclose(fr.X[0], want, atol=1e-12)
    # marker C absent at file samples 10..19, i.e. scene frames 5..14
    assert "c3d0-00:C" not in s.frame(5).marker_ids and "c3d0-00:C" in s.frame(15).marker_ids
    assert len(s.frame(5).X) == 3
    # past the end (scene frame 45 = sample 50): loop restarts at sample 0, 5 samples before
    # the start, i.e. 0.05 m back along the capture's x
    loop = scene(placements=[{"start_frame": 5}], beyond_end="loop")
    np.testing.assert_allclose(loop.frame(45).X, loop.frame(0).X - [0.05, 0, 0], atol=1e-12)
    hold = scene(placements=[{"start_frame": 5}], beyond_end="hold")
    np.testing.assert_allclose(hold.frame(60).X, hold.frame(44).X)
    absent = scene(placements=[{"start_frame": 5}], beyond_end="absent")
    assert len(absent.frame(44).X) == 4 and len(absent.frame(45).X) == 0


def test_c3d_file_slower_than_the_scene_is_interpolated(monkeypatch):
    # a 50 Hz file played at 100 Hz: every other scene frame lies half-way between two file
    # samples, interpolated (not the nearest sample held for two frames, then a double jump);
    # a marker is present only where both samples around a frame are
    import distmocap.io.c3d as c3d_io

    pts = _fake_capture(T=50, rate=50.0)
    monkeypatch.setattr(c3d_io, "read_c3d_points", lambda path: pts)
    sub = {"kind": "c3d", "file": "fake.c3d", "self_occlusion": False, "beyond_end": "absent",
           "placements": [{"start_frame": 0}]}
    s = generate_scene(small_config(subjects=[sub], frames=100, rate_hz=100.0))
    a = np.array([s.subjects.markers(f)[0][0] for f in range(99)])  # marker A
    step = np.diff(a[:, 0])
    np.testing.assert_allclose(step, 0.01, atol=1e-12)  # the file's 1 m/s, 1 cm per frame
    np.testing.assert_allclose(a[1], 0.5 * (a[0] + a[2]), atol=1e-12)
    present = [f for f in range(100) if "c3d0-00:C" in s.frame(f).marker_ids]
    # C is invalid at samples 10..19: absent from frame 19 (sample 9.5) to 39 (sample 19.5)
    assert 18 in present and 40 in present
    assert not set(range(19, 40)) & set(present)
    # the file ends at sample 49 (frame 98); frame 99 would need sample 50
    assert len(s.frame(98).X) == 4 and len(s.frame(99).X) == 0


def test_catmull_rom_passes_through_the_samples_and_keeps_a_parabola():
    from distmocap.scene.subjects import catmull_rom

    t = np.arange(4.0)
    p = np.stack([t ** 2, 3.0 * t, np.zeros(4)], axis=1)[None]  # (1, 4, 3): one copy
    at = lambda w: catmull_rom(p[:, 0], p[:, 1], p[:, 2], p[:, 3], np.array([w]))[0]
    np.testing.assert_allclose(at(0.0), p[0, 1])
    np.testing.assert_allclose(at(1.0), p[0, 2])
    np.testing.assert_allclose(at(0.5), [2.25, 4.5, 0.0])  # exact on a quadratic
    # the line through p1, p2 standing in for the missing neighbours: linear interpolation
    line = catmull_rom(2 * p[:, 1] - p[:, 2], p[:, 1], p[:, 2], 2 * p[:, 2] - p[:, 1],
                       np.array([0.25]))[0]
    np.testing.assert_allclose(line, 0.75 * p[0, 1] + 0.25 * p[0, 2])


def test_c3d_automatic_copies_stay_in_room(fake_c3d):
    cfg = small_config(subjects=[{"kind": "c3d", "file": "fake.c3d", "copies": 5}], frames=60)
    scene = generate_scene(cfg)
    assert len(scene.subjects.subject_names) == 5
    X = np.concatenate([scene.frame(f).X for f in range(60)])
    assert np.all(np.abs(X[:, :2]) <= 2.5)
    # random start samples: marker C (absent at samples 10..19) is missing at different frames
    gaps = []
    for s in range(5):
        name = f"c3d0-{s:02d}:C"
        gaps.append(tuple(f for f in range(60) if name not in scene.frame(f).marker_ids))
    assert all(len(g) in (0, 10) or len(g) < 20 for g in gaps)
    assert len(set(gaps)) > 1


def test_c3d_normals_from_vertical_axis():
    X = np.array([[0.2, 0.0, 1.0], [-0.2, 0.0, 1.0], [0.0, 0.0, 1.8], [0.0, 0.2, 0.05],
                  [0.0, -0.2, 0.05], [5.0, 0.0, 1.0], [5.0, 0.3, 1.0]])
    subject = np.array([0, 0, 0, 0, 0, 1, 1])
    present = np.ones(7, dtype=bool)
    n = c3d_normals(X, present, subject)
    np.testing.assert_allclose(n[0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(n[1], [-1, 0, 0], atol=1e-12)
    assert n[2, 2] > 0.99  # head: up
    np.testing.assert_allclose(n[3], [0, 1, 0], atol=1e-12)  # foot: sideways, not down
    np.testing.assert_allclose(n[6], [0, 1, 0], atol=1e-12)
    present[6] = False
    n2 = c3d_normals(X, present, subject)
    np.testing.assert_array_equal(n2[6], 0.0)
    np.testing.assert_allclose(n2[5], [0, 0, 1], atol=1e-12)  # alone on its axis: up


def test_c3d_real_file():
    path = DATA / "pyc3d_my-motion.c3d"
    if not path.exists():
        pytest.skip("tests/data/pyc3d_my-motion.c3d not present (placed by the C3D reader's tests)")
    cfg = small_config(subjects=[{"kind": "c3d", "file": str(path), "copies": 2}], frames=30,
                       rate_hz=50.0, room={"size": [6.0, 6.0, 3.0]})
    scene = generate_scene(cfg)
    assert len(scene.marker_ids) == 2 * 26
    st = scene_stats(scene)
    assert 19 * 2 <= st.markers_per_frame <= 26 * 2 and st.mean_views_per_marker > 2


# ------------------------------------------------------------------------------------------
# scenes, frames, files


def test_determinism_and_seed():
    a = generate_scene(small_config(frames=3, detection={"spurious_per_camera": 1.0,
                                                         "dropout": 0.05}))
    b = generate_scene(small_config(frames=3, detection={"spurious_per_camera": 1.0,
                                                         "dropout": 0.05}))
    c = generate_scene(small_config(frames=3, seed=4, detection={"spurious_per_camera": 1.0,
                                                                 "dropout": 0.05}))
    assert a.rig.names == b.rig.names and np.array_equal(a.rig.t, b.rig.t)
    for fa, fb, fc in zip(a.frames(), b.frames(), c.frames()):
        for key in ("cam", "uv", "marker_of_centroid", "X", "n_views", "marker_ids"):
            np.testing.assert_array_equal(getattr(fa, key), getattr(fb, key))
        assert not np.array_equal(fa.X, fc.X)
    assert a.rig.names != c.rig.names


def test_frames_lazy_and_random_access():
    scene = generate_scene(small_config(frames=6))
    gen = scene.frames()
    assert isinstance(gen, types.GeneratorType)
    seq = list(gen)
    assert [f.frame for f in seq] == list(range(6))
    f3 = scene.frame(3)
    np.testing.assert_array_equal(f3.uv, seq[3].uv)
    np.testing.assert_array_equal(f3.X, seq[3].X)
    with pytest.raises(ValueError):
        scene.frame(6)


def test_frame_fields_and_n_views():
    scene = generate_scene(small_config(frames=2, detection={"spurious_per_camera": 2.0}))
    for fr in scene.frames():
        K, M = len(fr.cam), len(fr.X)
        assert fr.cam.dtype == np.int32 and fr.uv.shape == (K, 2)
        assert fr.marker_of_centroid.shape == (K,) and fr.marker_ids.shape == (M,)
        true = fr.marker_of_centroid >= 0
        np.testing.assert_array_equal(np.bincount(fr.marker_of_centroid[true], minlength=M),
                                      fr.n_views)
        assert fr.n_spurious == np.count_nonzero(~true) > 0
        # every centroid lies in its camera's image
        size = scene.rig.size[fr.cam]
        assert np.all((fr.uv >= 0) & (fr.uv < size))


def test_write_scene_files(tmp_path):
    pytest.importorskip("distmocap.io.truth")
    from distmocap.io.calibration import read_calibration
    from distmocap.io.centroids import iter_centroids
    from distmocap.io.truth import iter_truth

    cfg = small_config(frames=4, detection={"spurious_per_camera": 1.0})
    stats = write_scene(cfg, tmp_path / "out")
    assert isinstance(stats, SceneStats)
    rig = read_calibration(tmp_path / "out" / "calibration.toml")
    scene = generate_scene(cfg)
    assert rig.names == scene.rig.names
    np.testing.assert_allclose(rig.d_min, 0.3)
    np.testing.assert_allclose(rig.d_max, 9.0)
    cents = list(iter_centroids(tmp_path / "out" / "centroids.csv", rig))
    truths = list(iter_truth(tmp_path / "out" / "truth.csv"))
    assert len(truths) == 4
    for cf, tf, fr in zip(cents, truths, scene.frames()):
        assert cf.frame == tf.frame == fr.frame
        np.testing.assert_array_equal(cf.uv, fr.uv)
        np.testing.assert_array_equal(tf.n_views, fr.n_views)
        assert int(tf.n_views.sum()) + fr.n_spurious == len(cf.cam)
    assert stats.centroids == sum(len(c.cam) for c in cents)
    assert stats.frames == 4 and stats.spurious > 0
    # identical files for the same config; binary centroids on request
    write_scene(cfg, tmp_path / "again")
    for name in ("calibration.toml", "centroids.csv", "truth.csv"):
        assert (tmp_path / "out" / name).read_bytes() == (tmp_path / "again" / name).read_bytes()
    binary = cfg.model_copy(update={"output": cfg.output.model_copy(
        update={"centroid_format": "dmcb"})})
    write_scene(binary, tmp_path / "bin")
    bc = list(iter_centroids(tmp_path / "bin" / "centroids.dmcb", rig))
    np.testing.assert_array_equal(bc[2].uv, cents[2].uv)


def test_stats_format_and_dict():
    st = scene_stats(generate_scene(small_config(frames=2)))
    d = st.to_dict()
    for key in ("mean_views_per_marker", "mean_centroids_per_camera", "max_centroids_per_camera",
                "seen_3plus", "seen_3plus_fraction", "centroids", "spurious", "dropped",
                "frames"):
        assert key in d
    text = st.format()
    assert f"{st.mean_views_per_marker:.2f}" in text and str(st.centroids) in text
    assert len(text.splitlines()) <= 8
    assert d["markers_total"] == 2 * 94 and d["people"] == 2


def test_thesis_256_one_frame_fast():
    cfg = load_scene_config(CONFIGS / "thesis-256.toml")
    t0 = time.perf_counter()
    scene = generate_scene(cfg)
    fr = scene.frame(0)
    elapsed = time.perf_counter() - t0
    assert len(fr.X) == 846 and elapsed < 2.0  # the target is < 1 s; slack for a loaded CI box


def test_input_shapes_checked():
    rig = one_camera_rig()
    with pytest.raises(ValueError, match=r"X must be \(M, 3\)"):
        visible_detections(rig, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="normals"):
        visible_detections(rig, np.zeros((3, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="min_cos"):
        render.visible_detections(rig, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(2))
