"""Vicon .xcp and Qualisys .qca.txt calibrations: conventions, round trips, lens conversion,
malformed files; `distmocap calibration convert`."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from distmocap.cli import main
from distmocap.errors import FormatError
from distmocap.geometry.camera import Rig, look_at, undistort_pixels
from distmocap.geometry.lens import image_grid, opencv_to_vicon, vicon_to_opencv, vicon_undistort
from distmocap.io.calibration import read_calibration, write_calibration
from distmocap.io.qualisys import read_qca, write_qca
from distmocap.io.vicon import read_xcp, write_xcp


def _rig(distortion=True) -> Rig:
    """8 cameras on a ring, unequal focal lengths, one with skew, every one with an image error
    but the last."""
    n = 8
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.stack([5 * np.cos(ang), 5 * np.sin(ang), np.full(n, 2.5)], 1)
    R, t = look_at(pos, np.tile([0.0, 0.0, 1.0], (n, 1)))
    K = np.tile(np.array([[1800.0, 0, 1024.3], [0, 1790.0, 544.1], [0, 0, 1]]), (n, 1, 1))
    K[:, 0, 0] += np.arange(n) * 10.0
    K[3, 0, 1] = 0.7
    dist = np.zeros((n, 5))
    if distortion:
        dist[:, 0], dist[:, 1], dist[:, 4] = -0.06, 0.01, 0.002
    error = np.r_[np.linspace(0.1, 0.4, n - 1), np.nan]
    return Rig(tuple(f"cam {i}" for i in range(n)), np.tile([2048, 1088], (n, 1)), K, dist, R, t,
               image_error=error)


def _points(n=300):
    return np.random.default_rng(1).uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 2.0], (n, 3))


def _same_projections(a: Rig, b: Rig, distorted: bool, tol: float):
    X = _points()
    ua, _ = a.project(X, distorted=distorted)
    ub, _ = b.project(X, distorted=distorted)
    assert np.isfinite(ua).sum() > 0.9 * ua.size
    np.testing.assert_array_equal(np.isnan(ua), np.isnan(ub))
    assert np.nanmax(np.abs(ua - ub)) < tol


def test_xcp_round_trip_projects_the_same(tmp_path):
    rig = _rig(distortion=False)
    errors = write_xcp(tmp_path / "lab.xcp", rig)
    assert errors.max() == 0
    back = read_xcp(tmp_path / "lab.xcp")
    assert back.names == rig.names
    np.testing.assert_array_equal(back.size, rig.size)
    _same_projections(rig, back, distorted=True, tol=1e-6)
    np.testing.assert_allclose(back.image_error[:-1], rig.image_error[:-1], rtol=0, atol=1e-15)
    assert np.isnan(back.image_error[-1])


def test_xcp_round_trip_of_a_radial_lens_within_the_fit(tmp_path):
    rig = _rig(distortion=True)
    errors = write_xcp(tmp_path / "lab.xcp", rig)
    assert errors.max() < 0.02
    back = read_xcp(tmp_path / "lab.xcp")
    _same_projections(rig, back, distorted=False, tol=1e-6)  # the pinhole is exact
    for i in range(len(rig)):
        grid = image_grid(rig.size[i])
        a = undistort_pixels(grid, rig.K[i], rig.dist[i])
        b = undistort_pixels(grid, back.K[i], back.dist[i])
        assert np.max(np.linalg.norm(a - b, axis=1)) < 0.05


def test_qca_round_trip_is_exact_with_the_lens(tmp_path):
    rig = _rig(distortion=True)
    write_qca(tmp_path / "lab.qca.txt", rig)
    back = read_calibration(tmp_path / "lab.qca.txt")
    assert back.names == rig.names
    _same_projections(rig, back, distorted=True, tol=1e-6)
    np.testing.assert_allclose(back.dist, rig.dist, rtol=0, atol=1e-15)


def test_toml_keeps_the_image_error(tmp_path):
    rig = _rig()
    write_calibration(tmp_path / "cal.toml", rig)
    back = read_calibration(tmp_path / "cal.toml")
    np.testing.assert_array_equal(back.image_error[:-1], rig.image_error[:-1])
    assert np.isnan(back.image_error[-1])
    assert "image_error_px" in (tmp_path / "cal.toml").read_text()


@pytest.mark.parametrize("value", ["-0.1", "0", "nan", '"x"'])
def test_toml_rejects_a_bad_image_error(tmp_path, value):
    write_calibration(tmp_path / "cal.toml", _rig(distortion=False).subset([0]))
    text = (tmp_path / "cal.toml").read_text().replace("image_error_px = 0.1",
                                                       f"image_error_px = {value}")
    (tmp_path / "cal.toml").write_text(text)
    with pytest.raises(FormatError, match=r"cal\.toml, line 1, camera 'cam 0': .*image_error_px"):
        read_calibration(tmp_path / "cal.toml")


# A camera 5 m from the origin on -y, 1 m up, looking along +y: world -> camera is the rotation
# of +90 degrees about x (rows: right = +x, down = -z, forward = +y).
_XCP = """<?xml version="1.0" encoding="UTF-8" standalone="no" ?>
<Cameras VERSION="1.0">
  <Camera DEVICEID="2107123" USERID="1" SENSOR_SIZE="2048 1088" PIXEL_ASPECT_RATIO="1"
          TYPE="Vantage">
    <KeyFrames>
      <KeyFrame FRAME="0" FOCAL_LENGTH="1700" PRINCIPAL_POINT="1020 540"
                POSITION="0 -5000 1000" ORIENTATION="0.7071067811865476 0 0 0.7071067811865476"
                VICON_RADIAL2="ThreeParameter 1020 540 0 0 0" IMAGE_ERROR="0.15"
                WORLD_ERROR="0.3"/>
    </KeyFrames>
  </Camera>
</Cameras>
"""
# The same camera as Qualisys writes it: r = diag(1, -1, -1) @ R (its camera looks along -z)
_QCA = """<?xml version="1.0" encoding="UTF-8"?>
<calibration source="test" type="regular">
  <cameras>
    <camera active="1" serial="21324" model="Miqus M3" avg-residual="0.2">
      <fov_marker left="0" top="0" right="2047" bottom="1087"/>
      <transform x="0" y="-5000" z="1000" r11="1" r12="0" r13="0" r21="0" r22="0" r23="1"
                 r31="0" r32="-1" r33="0"/>
      <intrinsic focalLengthU="108800" focalLengthV="108800" centerPointU="65280"
                 centerPointV="34560" skew="0" sensorMinU="0" sensorMaxU="131071"
                 sensorMinV="0" sensorMaxV="69631" radialDistortion1="0"
                 radialDistortion2="0" radialDistortion3="0" tangentalDistortion1="0"
                 tangentalDistortion2="0"/>
    </camera>
    <camera active="0" serial="21325" model="Miqus M3"/>
  </cameras>
</calibration>
"""


@pytest.mark.parametrize("name,text", [("lab.xcp", _XCP), ("lab.qca.txt", _QCA)])
def test_conventions_of_a_hand_written_camera(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    rig = read_calibration(tmp_path / name)
    assert len(rig) == 1
    np.testing.assert_allclose(rig.centers[0], [0, -5, 1], atol=1e-12)
    np.testing.assert_allclose(rig.axes[0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rig.K[0], [[1700, 0, 1020], [0, 1700, 540], [0, 0, 1]])
    uv, depth = rig.project(np.array([[0, 0, 1.0], [0, 0, 2.0], [1, 0, 1.0]]))
    np.testing.assert_allclose(uv[0, 0], [1020, 540], atol=1e-9)  # on the axis
    assert uv[0, 1, 1] < 540 and abs(uv[0, 1, 0] - 1020) < 1e-9  # above: up in the image
    assert uv[0, 2, 0] > 1020 and abs(uv[0, 2, 1] - 540) < 1e-9  # +x: right
    np.testing.assert_allclose(depth[0], 5.0)
    if name.endswith(".xcp"):
        assert rig.image_error[0] == 0.15
    else:
        assert np.isnan(rig.image_error[0])  # avg-residual is millimetres in 3D


def test_vicon_lens_to_opencv_on_a_grid():
    K = np.array([[1800.0, 0, 1024.3], [0, 1800.0, 544.1], [0, 0, 1]])
    size = (2048, 1088)
    grid = image_grid(size, 57)  # another grid than the fit's
    for centre, w, tol in [((1024.3, 544.1), (-2e-8, 3e-15, 0), 2e-3),
                           ((1024.3, 544.1), (2e-8, 0, 0), 2e-3),
                           ((1027.0, 540.0), (-2e-8, 0, 0), 0.05)]:
        dist, worst = vicon_to_opencv(K, size, centre, w)
        assert worst < tol
        err = np.linalg.norm(undistort_pixels(grid, K, dist) - vicon_undistort(grid, centre, w),
                             axis=1)
        assert err.max() < tol
        # the correction is not small: a wrong model would miss by pixels
        assert np.linalg.norm(vicon_undistort(grid, centre, w) - grid, axis=1).max() > 5


def test_opencv_lens_to_vicon_on_a_grid():
    K = np.array([[1800.0, 0, 1024.3], [0, 1800.0, 544.1], [0, 0, 1]])
    dist = np.array([-0.06, 0.01, 0, 0, 0.002])
    centre, w, aspect, worst = opencv_to_vicon(K, dist, (2048, 1088))
    assert worst < 2e-3 and aspect == 1
    grid = image_grid((2048, 1088), 57)
    err = np.linalg.norm(vicon_undistort(grid, centre, w) - undistort_pixels(grid, K, dist),
                         axis=1)
    assert err.max() < 2e-3


def _edit(text, old, new):
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("name,text,message", [
    ("a.xcp", _XCP[:200], r"a\.xcp, line \d+: XML syntax error"),
    ("a.xcp", _edit(_XCP, "<Cameras", "<Things").replace("</Cameras>", "</Things>"),
     r"line 2: <Things> is not a Vicon calibration"),
    ("a.xcp", _edit(_XCP, 'POSITION="0 -5000 1000"', 'POSITION="0 -5000"'),
     r"line 6, camera '2107123': <KeyFrame> POSITION must be 3 numbers"),
    ("a.xcp", _edit(_XCP, 'FOCAL_LENGTH="1700"', 'FOCAL_LENGTH="abc"'),
     r"line 6, camera '2107123': <KeyFrame> FOCAL_LENGTH must be numbers"),
    ("a.xcp", _edit(_XCP, 'ORIENTATION="0.7071067811865476 0 0', 'ORIENTATION="0.9 0 0'),
     r"<KeyFrame> ORIENTATION must be a unit quaternion"),
    ("a.xcp", _edit(_XCP, ' PRINCIPAL_POINT="1020 540"', ""),
     r"<KeyFrame> has no PRINCIPAL_POINT attribute"),
    ("a.xcp", _edit(_XCP, 'FOCAL_LENGTH="1700"', 'FOCAL_LENGTH="-1"'), r"FOCAL_LENGTH must be > 0"),
    ("a.xcp", _edit(_XCP, 'SENSOR_SIZE="2048 1088"', 'SENSOR_SIZE="2048 inf"'),
     r"line 3, camera '2107123': <Camera> SENSOR_SIZE must be finite"),
    ("a.xcp", _edit(_XCP, "ThreeParameter 1020 540 0 0 0", "ThreeParameter 1020"),
     r"VICON_RADIAL2 must be a model name and cx cy w1 w2"),
    ("a.qca.txt", _edit(_QCA, 'r22="0"', 'r22="0.5"'),
     r"line 6, camera '21324': <transform> r11 .. r33 must be a rotation matrix"),
    ("a.qca.txt", _edit(_QCA, ' focalLengthU="108800"', ""),
     r"line 8, camera '21324': <intrinsic> has no focalLengthU attribute"),
    ("a.qca.txt", _edit(_QCA, "<calibration", "<calib").replace("</calibration>", "</calib>"),
     r"<calib> is not a Qualisys calibration"),
    ("a.qca.txt", _edit(_QCA, 'right="2047"', 'right="-5"'), r"<fov_marker> must span whole pixels"),
    ("a.qca.txt", _edit(_QCA, 'active="1"', 'active="0"'), r"<cameras> holds no active <camera>"),
])
def test_malformed_files_fail_in_one_line(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(FormatError, match=message) as info:
        read_calibration(tmp_path / name)
    assert "\n" not in str(info.value) and str(tmp_path / name) in str(info.value)
    result = CliRunner().invoke(main, ["calibration", "convert", str(tmp_path / name),
                                       str(tmp_path / "out.toml")])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("distmocap convert: error: ")
    assert not (tmp_path / "out.toml").exists()


def test_convert_cli_and_reconstruct_take_vendor_files(tmp_path):
    rig = _rig(distortion=True)
    write_qca(tmp_path / "lab.qca.txt", rig)
    out = tmp_path / "lab.toml"
    result = CliRunner().invoke(main, ["calibration", "convert", str(tmp_path / "lab.qca.txt"),
                                       str(out)])
    assert result.exit_code == 0, result.output
    assert "read 8 cameras" in result.output and "wrote" in result.output
    _same_projections(rig, read_calibration(out), distorted=True, tol=1e-6)
    result = CliRunner().invoke(main, ["calibration", "convert", str(out),
                                       str(tmp_path / "again.xcp")])
    assert result.exit_code == 0, result.output
    assert "within" in result.output
    back = read_calibration(tmp_path / "again.xcp")
    assert np.isnan(back.image_error).all()  # a .qca.txt carries no image error
    _same_projections(rig, back, distorted=False, tol=1e-6)
