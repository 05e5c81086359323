"""camera_error_px = "auto": the centroid error measured from the data."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from distmocap.cli import main
from distmocap.geometry.camera import Rig
from distmocap.reconstruct.camera_error import measure_camera_error, resolve_camera_error
from distmocap.reconstruct.centralized import CentralizedReconstructor
from distmocap.reconstruct.frame import Hypotheses, centroids_from_frame
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.scene.scenarios import generate_scene, load_scene_config, write_scene
from distmocap.io.calibration import read_calibration

ROOT = Path(__file__).resolve().parents[1]


def _frames(noise, frames=3, seed=2):
    cfg = load_scene_config(ROOT / "configs" / "small-5m.toml",
                            {"detection": {"noise_px": noise}, "frames": frames, "seed": seed})
    scene = generate_scene(cfg)
    return scene.rig, [centroids_from_frame(f.frame, f.cam, f.uv, scene.rig)
                       for f in scene.frames()]


@pytest.mark.parametrize("noise", [0.2, 0.8])
def test_measured_error_is_the_noise(noise):
    rig, frames = _frames(noise)
    error = measure_camera_error(rig, frames, ReconstructionParams())
    assert error.rig_px == pytest.approx(noise, rel=0.06)
    assert error.points >= 200 and error.frames == 3
    assert (error.rays > 0).all()
    assert np.all(np.abs(error.per_camera_px / noise - 1) < 0.3)


def test_per_camera_prior_of_a_camera_without_rays():
    rig, frames = _frames(0.5)
    prior = np.full(len(rig), np.nan)
    prior[0] = 2.0
    rig = Rig(rig.names, rig.size, rig.K, rig.dist, rig.R, rig.t, rig.d_min, rig.d_max, prior)
    # camera 0 reports nothing: it keeps its calibration's value, the others get theirs
    frames = [f.take(np.flatnonzero(f.cam != 0)) for f in frames]
    error = measure_camera_error(rig, frames, ReconstructionParams(), guess_px=1.0)
    assert error.rays[0] == 0 and error.per_camera_px[0] == 2.0
    assert error.rig_px == pytest.approx(0.5, rel=0.06)


def test_auto_resolves_and_a_configured_value_far_off_is_warned(caplog):
    rig, frames = _frames(0.6)
    params, error = resolve_camera_error(ReconstructionParams(), rig, frames)
    assert params.camera_error_px == error.rig_px == error.used_px
    assert error.configured_px is None
    CentralizedReconstructor(rig, params)  # resolved: accepted
    with pytest.raises(ValueError, match="auto"):
        CentralizedReconstructor(rig, ReconstructionParams())
    # more than 1.5x below the measured value: the measured one is used, with a warning
    with caplog.at_level(logging.WARNING):
        raised, error = resolve_camera_error(ReconstructionParams(camera_error_px=0.25), rig,
                                             frames)
    assert error.rig_px == pytest.approx(0.6, rel=0.06)
    assert raised.camera_error_px == error.rig_px == error.used_px
    assert error.configured_px == 0.25 and raised.sampson_tol_px == 3 * error.rig_px
    warned = [r.getMessage() for r in caplog.records if "measured" in r.getMessage()]
    assert len(warned) == 1 and "0.25 px is configured" in warned[0]
    assert f"{error.rig_px:.3g} px is measured" in warned[0]
    assert "the thresholds use the measured value" in warned[0]
    # more than 1.5x above: kept (wider gates), with a warning
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        kept, error = resolve_camera_error(ReconstructionParams(camera_error_px=1.0), rig,
                                           frames)
    assert kept.camera_error_px == 1.0 == error.used_px
    warned = [r.getMessage() for r in caplog.records if "measured" in r.getMessage()]
    assert len(warned) == 1 and "the thresholds follow the configured value" in warned[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        resolve_camera_error(ReconstructionParams(camera_error_px=0.7), rig, frames)
    assert not [r for r in caplog.records if "measured" in r.getMessage()]


def test_too_few_points_fall_back_with_a_warning(caplog):
    rig, frames = _frames(0.5, frames=1)
    few = [frames[0].take(np.flatnonzero(frames[0].cam < 3))]  # three cameras: no 4-ray point
    with caplog.at_level(logging.WARNING):
        params, error = resolve_camera_error(ReconstructionParams(), rig, few)
    assert error.rig_px is None and params.camera_error_px == 0.25
    assert any("too few well-supported points" in r.getMessage() for r in caplog.records)


def test_cli_reports_the_measured_error(tmp_path):
    cfg = load_scene_config(ROOT / "configs" / "small-5m.toml",
                            {"detection": {"noise_px": 0.5}, "frames": 4, "seed": 3})
    write_scene(cfg, tmp_path / "scene")
    s = tmp_path / "scene"
    args = ["reconstruct", "--calibration", str(s / "calibration.toml"), "--centroids",
            str(s / "centroids.csv")]
    result = CliRunner().invoke(main, args + ["--out", str(tmp_path / "a.csv"), "--json"])
    assert result.exit_code == 0, result.output
    d = json.loads(result.output.strip().splitlines()[-1])
    measured = d["camera_error"]["measured_px"]
    assert measured == pytest.approx(0.5, rel=0.06)
    names = read_calibration(s / "calibration.toml").names
    assert set(d["camera_error"]["per_camera_px"]) == set(names)
    log = (tmp_path / "a.frames.csv").read_text().splitlines()
    assert log[0].endswith(",camera_error_px")
    assert all(line.endswith(f",{measured:.4g}") for line in log[1:])
    # measured on every frame as the run goes: the run's value, the same points' in each mode
    run = d["camera_error"]["run"]
    assert run["frames"] == 4 and run["points"] >= 100 and run["drift_frame"] is None
    assert run["rig_px"] == pytest.approx(0.5, rel=0.1)
    assert set(run["per_camera_px"]) <= set(names)
    result = CliRunner().invoke(main, args + ["--out", str(tmp_path / "b.csv"), "--mode", "tree"])
    assert result.exit_code == 0, result.output
    assert f"camera error: {measured:.3g} px measured" in result.output
    assert "over the run" in result.output


def test_a_configured_underestimate_settles_at_the_measured_error():
    # within 1.5x of the measured value the configured one sets the thresholds, and the final
    # settling tests at the measured one
    rig, frames = _frames(0.6)
    params, error = resolve_camera_error(ReconstructionParams(camera_error_px=0.45), rig, frames)
    assert params.camera_error_px == 0.45 and params.sampson_tol_px == pytest.approx(1.35)
    assert params.measured_error_px == error.rig_px
    settling = params.settling()
    assert settling.camera_error_px == pytest.approx(0.6, rel=0.06)
    assert settling.distance2d3d_tol_px == 3 * settling.camera_error_px
    # an overestimate keeps its value everywhere; "auto" has nothing to raise
    over, _ = resolve_camera_error(ReconstructionParams(camera_error_px=1.0), rig, frames)
    assert over.settling().camera_error_px == 1.0
    auto, _ = resolve_camera_error(ReconstructionParams(), rig, frames)
    assert auto.settling() is auto
    # what the distributed mode's nodes receive: the same numbers
    assert ReconstructionParams(**params.model_dump(mode="json")) == params


def test_a_noise_free_rig_uses_the_floor_and_finds_every_marker():
    # a simulated rig without noise measures rounding error (about 1e-13 px); "auto" uses
    # FLOOR_PX instead, at which the fits' chi-square tests keep every true ray
    from distmocap.evaluate import score_frame
    from distmocap.reconstruct.camera_error import FLOOR_PX

    cfg = load_scene_config(ROOT / "configs" / "small-5m.toml",
                            {"detection": {"noise_px": 0.0}, "frames": 3, "seed": 2})
    scene = generate_scene(cfg)
    frames = [centroids_from_frame(f.frame, f.cam, f.uv, scene.rig) for f in scene.frames()]
    params, error = resolve_camera_error(ReconstructionParams(), scene.rig, frames)
    assert error.rig_px < 1e-6 and error.used_px == params.camera_error_px == FLOOR_PX
    rec = CentralizedReconstructor(scene.rig, params)
    from distmocap.reconstruct.camera_error import CameraErrorMonitor
    monitor = CameraErrorMonitor(scene.rig, params.camera_error_px, params.distance2d3d_tol_px)
    for f, cent in zip(scene.frames(), frames):
        points = rec.reconstruct(cent).points
        s = score_frame(f.X, f.n_views, points.X)
        assert s.missed == 0 and s.ghosts == 0
        # reading rounding error below the floor it runs at is no drift
        for k in range(100):
            assert monitor.observe(k, points) is None
    assert monitor.recent_px() < FLOOR_PX


@pytest.mark.parametrize("sigma", [0.3, 1.0])
def test_untruncated_sigma_undoes_the_outlier_cut(sigma):
    from distmocap.reconstruct.camera_error import untruncated_sigma

    rng = np.random.default_rng(4)
    r2 = np.sum(rng.normal(0.0, sigma, (100000, 2)) ** 2, axis=1)
    gate = 1.5 * 0.5  # 3 x a camera error of 0.25 px
    kept = r2[r2 < gate ** 2]
    assert untruncated_sigma(np.median(kept), gate) == pytest.approx(sigma, rel=0.03)
    assert untruncated_sigma(np.median(r2), np.inf) == pytest.approx(sigma, rel=0.03)
    assert untruncated_sigma(0.5 * gate ** 2, gate) == np.inf


def test_the_monitor_reads_the_error_of_each_frame_and_says_once_when_it_drifts():
    from distmocap.reconstruct.camera_error import CameraErrorMonitor

    rig, frames = _frames(0.3, frames=2, seed=4)
    params, _ = resolve_camera_error(ReconstructionParams(), rig, frames)
    rec = CentralizedReconstructor(rig, params)
    points = [rec.reconstruct(f).points for f in frames]
    monitor = CameraErrorMonitor(rig, params.camera_error_px, params.distance2d3d_tol_px)
    assert [monitor.observe(k, p) for k, p in enumerate(points)] == [None, None]
    assert monitor.run_px() == pytest.approx(0.3, rel=0.1)
    # the same points with 2x the centroid error on every ray (a lens fogged): one line, once
    rng = np.random.default_rng(1)
    worse = []
    for p in points:
        noisy = Hypotheses.unchecked(p.frame, p.X, p.rms_px, p.ray_ptr, p.ray_gid, p.ray_cam,
                                p.ray_uv + rng.normal(0.0, 0.5, p.ray_uv.shape))
        worse.append(noisy)
    said = [monitor.observe(k, worse[k % 2]) for k in range(2, 400)]
    lines = [s for s in said if s is not None]
    assert len(lines) == 1 and "the thresholds use" in lines[0]
    assert monitor.drift_frame is not None and monitor.recent_px() > 1.5 * 0.3
    d = monitor.to_dict(rig.names)
    assert d["drift_frame"] == monitor.drift_frame and d["frames"] == 400
