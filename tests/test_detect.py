"""IR images to centroids: the detection kernels, the image/video reader, `distmocap centroids`.

Images are rendered from known positions (`distmocap.scene.images.render_spots`: blurred disks
plus sensor noise and static reflections), so the true centroid of every marker is known.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ring_rig
from distmocap.cli import EXIT_USER_ERROR, main
from distmocap.detect import (DetectionParams, always_on_mask, auto_threshold, detect_blobs,
                              to_gray)
from distmocap.io.calibration import write_calibration
from distmocap.io.centroids import CentroidWriter
from distmocap.scene.images import render_spots

try:
    import imageio.v3 as iio
except ImportError:              # the kernels' tests run without it
    iio = None
needs_imageio = pytest.mark.skipif(iio is None, reason="the video extra (imageio) is not "
                                   "installed: pip install -e '.[test]'")

W, H = 320, 240
BACKGROUND = 12.0
NOISE = 2.0
PEAK = 200.0
REFLECTION_UV = (250.3, 60.8)


def grid_spots(rng, spacing=40.0, jitter=5.0):
    """Sub-pixel spot centres on a jittered grid (no two blobs touch): (K, 2) px."""
    gx, gy = np.meshgrid(np.arange(30.0, W - 20, spacing), np.arange(30.0, H - 20, spacing))
    base = np.column_stack([gx.ravel(), gy.ravel()])
    return base + rng.uniform(-jitter, jitter, base.shape)


def moving_spots(rng, t):
    """Frame t of markers that move 8.6 px a frame (a grid drifting by (7, 5) px), clear of the
    reflection: (K, 2) px."""
    uv = grid_spots(rng, jitter=1.0) + np.array([7.0, 5.0]) * t - 10.0
    return uv[np.hypot(*(uv - REFLECTION_UV).T) > 25]


def nearest_error(truth, found):
    """Distance of every truth point to its nearest found point, px."""
    if len(found) == 0:
        return np.full(len(truth), np.inf)
    return np.linalg.norm(truth[:, None] - found[None], axis=2).min(axis=1)


def frame_with_reflection(rng, uv, reflection=REFLECTION_UV):
    """Markers at uv plus one bright static reflection (a bigger, brighter disk)."""
    spots = np.vstack([uv, reflection])
    radius = np.r_[np.full(len(uv), 2.5), 5.0]
    peak = np.r_[np.full(len(uv), PEAK), 250.0]
    return render_spots((W, H), spots, radius, peak, blur_px=1.0, background=BACKGROUND,
                        noise_sigma=NOISE, rng=rng)


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------------------------------
# kernels


def test_centroid_error_below_a_tenth_of_a_pixel_and_the_masked_reflection_is_gone(rng):
    mask = np.zeros((H, W), dtype=np.uint8)
    yy, xx = np.mgrid[0:H, 0:W]
    mask[(xx - REFLECTION_UV[0]) ** 2 + (yy - REFLECTION_UV[1]) ** 2 <= 10 ** 2] = 255
    errors = []
    for _ in range(8):
        uv = grid_spots(rng)
        uv = uv[np.hypot(*(uv - REFLECTION_UV).T) > 25]       # markers clear of the reflection
        image = frame_with_reflection(rng, uv)
        unmasked = detect_blobs(image)
        assert len(unmasked) == len(uv) + 1                   # the reflection is a blob ...
        blobs = detect_blobs(image, mask=mask > 0)
        assert len(blobs) == len(uv)                          # ... and masked, it is not
        err = nearest_error(uv, blobs.uv)
        assert np.isfinite(err).all() and (err < 0.5).all()   # every marker found
        assert nearest_error(blobs.uv, uv).max() < 0.5        # nothing else found
        errors.append(err)
    rms = np.sqrt(np.mean(np.concatenate(errors) ** 2))
    assert rms <= 0.1, rms


@pytest.mark.parametrize("radius_px, blur_px", [(1.2, 0.7), (2.5, 1.0), (4.0, 1.5)])
def test_centroid_error_over_marker_sizes(rng, radius_px, blur_px):
    errors = []
    for _ in range(4):
        uv = grid_spots(rng)
        image = render_spots((W, H), uv, radius_px, PEAK, blur_px=blur_px, background=BACKGROUND,
                             noise_sigma=NOISE, rng=rng, dtype=np.uint16)
        blobs = detect_blobs(image)
        assert len(blobs) == len(uv)
        errors.append(nearest_error(uv, blobs.uv))
    assert np.sqrt(np.mean(np.concatenate(errors) ** 2)) <= 0.1


def test_weighting_above_the_threshold_is_unbiased_on_a_bright_background():
    # the same spot on a background of 100 instead of 0: subtracting the threshold keeps the
    # flat background out of the weights (weighting by raw grey levels would pull the centroid
    # to the blob's pixel-grid centre)
    uv = np.array([[100.37, 80.81]])
    for background in (0.0, 100.0):
        image = render_spots((W, H), uv, 2.0, 120.0, blur_px=1.0, background=background,
                             dtype=np.float64)
        blobs = detect_blobs(image, DetectionParams(threshold=background + 10.0))
        assert np.abs(blobs.uv - uv).max() < 0.02


def test_always_on_mask_removes_a_static_reflection_but_no_moving_marker(rng):
    frames, truth = [], []
    for t in range(8):
        uv = moving_spots(rng, t)
        truth.append(uv)
        frames.append(frame_with_reflection(rng, uv))
    mask = always_on_mask(frames[:5], DetectionParams(), grow_px=2)
    assert mask[round(REFLECTION_UV[1]), round(REFLECTION_UV[0])]
    assert mask.sum() < 400                                   # the reflection, not the markers
    for image, uv in zip(frames, truth):
        blobs = detect_blobs(image, mask=mask)
        assert len(blobs) == len(uv)
        assert nearest_error(blobs.uv, uv).max() < 0.5


def test_filters_reject_a_streak_a_big_blob_and_a_hot_pixel():
    marker = np.array([[60.2, 60.7]])
    image = render_spots((W, H), marker, 2.5, PEAK, dtype=np.float64)
    streak = render_spots((W, H), np.column_stack([np.linspace(150, 190, 41), np.full(41, 50.0)]),
                          1.5, PEAK / 4, dtype=np.float64)
    big = render_spots((W, H), [[120.0, 170.0]], 30.0, PEAK, dtype=np.float64)
    speck = render_spots((W, H), [[250.0, 200.0]], 1.5, 60.0, dtype=np.float64)  # 9 px, 71
    image = image + np.minimum(streak, PEAK) + big + speck
    image[200, 300] = PEAK                                    # one hot pixel
    blobs = detect_blobs(image, DetectionParams(threshold=20.0, max_area_px=500,
                                                min_intensity=200.0))
    assert len(blobs) == 1 and np.abs(blobs.uv - marker).max() < 0.05
    assert (blobs.too_small, blobs.too_large, blobs.too_dim, blobs.not_round) == (1, 1, 1, 1)
    assert blobs.intensity[0] > 500
    lenient = detect_blobs(image, DetectionParams(threshold=20.0, min_area_px=1,
                                                  max_area_px=10_000, min_roundness=0.0))
    assert len(lenient) == 5
    streak_roundness = lenient.roundness.min()
    assert 0.0 < streak_roundness < 0.2                       # about 4 px wide, 43 long


def test_roundness_and_area_of_known_shapes():
    image = np.zeros((20, 30))
    image[5, 5] = 1.0                                          # one pixel: round
    image[10:13, 10:13] = 1.0                                  # 3x3 square: round
    image[15, 10:20] = 1.0                                     # 1x10 bar
    blobs = detect_blobs(image, DetectionParams(threshold=0.5, min_area_px=1, min_roundness=0))
    assert blobs.area_px.tolist() == [1, 9, 10]
    # a w x h rectangle of pixel squares has variances (w^2)/12 and (h^2)/12
    np.testing.assert_allclose(blobs.roundness, [1.0, 1.0, 1 / 10], rtol=1e-12)
    np.testing.assert_allclose(blobs.uv, [[5, 5], [11, 11], [14.5, 15]])
    assert blobs.threshold == 0.5


def test_auto_threshold_is_median_plus_k_robust_sigmas(rng):
    flat = np.full((64, 64), 10, dtype=np.uint8)
    assert auto_threshold(flat, 6.0) == 16.0                   # sigma floored at 1 grey level
    noisy = rng.normal(50.0, 3.0, (400, 400))
    noisy[100:110, 100:110] = 250.0                            # a marker does not move it
    assert auto_threshold(noisy, 5.0) == pytest.approx(50.0 + 5 * 3.0, abs=0.6)
    assert auto_threshold(np.zeros((8, 8)), 6.0) == 0.0        # float: no floor


def test_kernels_leave_their_inputs_alone_and_check_shapes(rng):
    image = frame_with_reflection(rng, grid_spots(rng))
    image.setflags(write=False)
    before = image.copy()
    detect_blobs(image)
    always_on_mask([image, image])
    np.testing.assert_array_equal(image, before)
    with pytest.raises(ValueError, match=r"image must be \(H, W\)"):
        detect_blobs(np.zeros((4, 4, 4, 4)))
    with pytest.raises(ValueError, match="mask must be"):
        detect_blobs(image, mask=np.zeros((3, 3), bool))
    with pytest.raises(ValueError, match="max_area_px"):
        DetectionParams(min_area_px=10, max_area_px=5)
    empty = detect_blobs(np.zeros((10, 10)), DetectionParams(threshold=1.0))
    assert empty.uv.shape == (0, 2) and len(empty) == 0


def test_to_gray():
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert to_gray(gray) is gray
    rgb = np.repeat(gray[..., None], 3, axis=2)
    np.testing.assert_array_equal(to_gray(rgb), gray)
    assert to_gray(rgb).dtype == np.uint8
    colour = np.zeros((2, 2, 4))
    colour[..., 0] = 1.0
    np.testing.assert_allclose(to_gray(colour), 0.299)
    with pytest.raises(ValueError):
        to_gray(np.zeros((2, 2, 2)))


def test_centroid_writer_extra_columns(tmp_path):
    out = tmp_path / "c.csv"
    with CentroidWriter(out, ["a", "b"], extra_columns=("area_px", "intensity")) as w:
        w.write(3, np.array([0, 1]), np.array([[1.5, 2.0], [3.0, 4.25]]),
                (np.array([7, 9]), np.array([0.5, 1.0])))
    assert out.read_text() == ("frame,camera,x,y,area_px,intensity\n"
                               "3,a,1.5,2.0,7,0.5\n3,b,3.0,4.25,9,1.0\n")
    with pytest.raises(ValueError, match="binary"):
        CentroidWriter(tmp_path / "c.dmcb", ["a"], extra_columns=("area_px",))
    with CentroidWriter(tmp_path / "d.csv", ["a"], extra_columns=("area_px",)) as w:
        with pytest.raises(ValueError, match="extra must hold 1"):
            w.write(0, np.array([0]), np.zeros((1, 2)))
        w.abort()


# ------------------------------------------------------------------------------------------------
# `distmocap centroids`


def write_frames(folder: Path, frames, name="frame_{:04d}.png", first=0):
    folder.mkdir(parents=True, exist_ok=True)
    for i, image in enumerate(frames):
        iio.imwrite(folder / name.format(first + i), image)
    return folder


def invoke(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def one_line_error(result, *needles):
    assert result.exit_code == EXIT_USER_ERROR, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert str(needle) in lines[0], lines[0]
    return lines[0]


def spread_markers(rng, rig, n, min_px=14.0):
    """n points near the rig's target whose images lie min_px apart, and 8 px inside the
    image, in every camera: (n, 3) metres."""
    X = np.empty((0, 3))
    uv = np.empty((len(rig), 0, 2))
    for _ in range(100 * n):
        x = rng.uniform([-0.35, -0.35, 0.7], [0.35, 0.35, 1.3], (1, 3))
        u, depth = rig.project(x)
        inside = (u[..., 0] > 8) & (u[..., 0] < W - 8) & (u[..., 1] > 8) & (u[..., 1] < H - 8)
        if (depth > 0).all() and inside.all() and (
                not uv.shape[1] or np.linalg.norm(uv - u, axis=2).min() > min_px):
            X, uv = np.vstack([X, x]), np.concatenate([uv, u], axis=1)
            if len(X) == n:
                return X
    raise AssertionError(f"could not place {n} markers {min_px} px apart")


@needs_imageio
def test_rendered_rig_to_centroids_to_reconstruct_within_a_few_mm(tmp_path, rng):
    rig = ring_rig(4, radius=3.0, height=2.0, focal_px=300.0, size=(W, H),
                   dist=[-0.05, 0.01, 0.0, 0.0, 0.0])
    cal = tmp_path / "cal.toml"
    write_calibration(cal, rig)
    T, M = 3, 5
    truth = [spread_markers(rng, rig, M) for _ in range(T)]
    args = ["centroids", "--calibration", str(cal), "--out", str(tmp_path / "c.csv"),
            "--mask-frames", "0"]
    for c, name in enumerate(rig.names):
        frames = []
        for X in truth:
            uv, _ = rig.project(X, cams=[c])                   # distorted pixels, as a camera
            frames.append(render_spots((W, H), uv[0], 2.0, PEAK, blur_px=1.0,
                                       background=BACKGROUND, noise_sigma=NOISE, rng=rng))
        args += ["--video", f"{name}={write_frames(tmp_path / name, frames)}"]
    result = invoke(args)
    assert result.exit_code == 0, result.output
    assert f"{T} frames, {T * M * len(rig)} centroids" in result.output
    rows = read_rows(tmp_path / "c.csv")
    assert len(rows) == T * M * len(rig)

    result = invoke(["reconstruct", "--calibration", str(cal), "--centroids",
                     str(tmp_path / "c.csv"), "--out", str(tmp_path / "r.csv"), "--quiet"])
    assert result.exit_code == 0, result.output
    recon = read_rows(tmp_path / "r.csv")
    for t, X in enumerate(truth):
        P = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in recon
                      if int(r["frame"]) == t])
        assert len(P) == M, (t, P)
        assert nearest_error(X, P).max() < 0.003                # metres: within 3 mm


@needs_imageio
def test_single_camera_folder_numbers_from_names_and_sizes(tmp_path, rng):
    truth = {5: grid_spots(rng), 7: grid_spots(rng)}
    folder = tmp_path / "cam"
    folder.mkdir()
    for frame, uv in truth.items():
        image = render_spots((W, H), uv, 2.5, PEAK, background=BACKGROUND, noise_sigma=NOISE,
                             rng=rng, dtype=np.uint16)
        iio.imwrite(folder / f"take_cam3_{frame:06d}.tif", image)
    (folder / "notes.txt").write_text("not an image")
    out = tmp_path / "c.csv"
    result = invoke(["centroids", "--video", str(folder), "--camera", "cam_3", "--out",
                     str(out), "--sizes", "--json"])
    assert result.exit_code == 0, result.output
    rows = read_rows(out)
    assert list(rows[0]) == ["frame", "camera", "x", "y", "area_px", "intensity", "roundness"]
    assert {int(r["frame"]) for r in rows} == {5, 7}
    assert {r["camera"] for r in rows} == {"cam_3"}
    for frame, uv in truth.items():
        found = np.array([[float(r["x"]), float(r["y"])] for r in rows
                          if int(r["frame"]) == frame])
        assert len(found) == len(uv)
        assert np.sqrt(np.mean(nearest_error(uv, found) ** 2)) <= 0.1
    assert all(int(r["area_px"]) >= 2 and 0.5 <= float(r["roundness"]) <= 1 for r in rows)


@needs_imageio
def test_names_without_numbers_are_frames_in_sorted_order(tmp_path, rng):
    uv = np.array([[50.0, 50.0]])
    image = render_spots((W, H), uv, 2.5, PEAK)
    folder = tmp_path / "cam"
    folder.mkdir()
    for name in ("b.png", "a.png", "c.png"):
        iio.imwrite(folder / name, image)
    out = tmp_path / "c.csv"
    assert invoke(["centroids", "--video", str(folder), "--camera", "c0", "--out",
                   str(out)]).exit_code == 0
    assert [int(r["frame"]) for r in read_rows(out)] == [0, 1, 2]


@needs_imageio
def test_mask_options_from_the_command_line(tmp_path, rng):
    frames, truth = [], []
    for t in range(6):
        uv = moving_spots(rng, t)
        truth.append(uv)
        frames.append(frame_with_reflection(rng, uv))
    folder = write_frames(tmp_path / "cam", frames)
    out = tmp_path / "c.csv"

    def found_reflection(rows):
        return any(abs(float(r["x"]) - REFLECTION_UV[0]) < 3 and
                   abs(float(r["y"]) - REFLECTION_UV[1]) < 3 for r in rows)

    assert invoke(["centroids", "--video", f"c0={folder}", "--out", str(out)]).exit_code == 0
    assert found_reflection(read_rows(out))
    result = invoke(["centroids", "--video", f"c0={folder}", "--out", str(out), "--mask-frames",
                     "4"])
    assert result.exit_code == 0, result.output
    rows = read_rows(out)
    assert not found_reflection(rows)
    assert len(rows) == sum(len(uv) for uv in truth)
    mask = np.zeros((H, W), np.uint8)
    mask[40:80, 230:270] = 255
    iio.imwrite(tmp_path / "mask.png", mask)
    result = invoke(["centroids", "--video", f"c0={folder}", "--out", str(out), "--mask",
                     f"c0={tmp_path / 'mask.png'}"])
    assert result.exit_code == 0, result.output
    assert not found_reflection(read_rows(out))
    assert len(read_rows(out)) == sum(len(uv) for uv in truth)


@needs_imageio
def test_mp4_round_trip(tmp_path, rng):
    pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg (the video codec) is missing")
    w, h = 160, 128                                    # multiples of 16: no resize by ffmpeg
    truth, frames = [], []
    for t in range(6):
        uv = np.array([[40.3 + 2.1 * t, 50.7], [110.2, 30.4 + 1.3 * t], [80.6, 100.1]])
        truth.append(uv)
        frames.append(render_spots((w, h), uv, 2.5, PEAK, background=BACKGROUND,
                                   noise_sigma=NOISE, rng=rng))
    video = tmp_path / "cam.mp4"
    iio.imwrite(video, np.stack(frames), fps=25, codec="libx264", quality=10)
    out = tmp_path / "c.csv"
    result = invoke(["centroids", "--video", str(video), "--camera", "cam_0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = read_rows(out)
    errors = []
    for t, uv in enumerate(truth):
        found = np.array([[float(r["x"]), float(r["y"])] for r in rows if int(r["frame"]) == t])
        assert len(found) == len(uv), (t, found)
        errors.append(nearest_error(uv, found))
    assert np.sqrt(np.mean(np.concatenate(errors) ** 2)) <= 0.1


# ------------------------------------------------------------------------------------------------
# malformed input: one line naming the file, exit 1


@needs_imageio
def test_missing_input_empty_folder_and_unreadable_image(tmp_path, rng):
    out = str(tmp_path / "c.csv")
    missing = tmp_path / "nope.mp4"
    one_line_error(invoke(["centroids", "--video", str(missing), "--camera", "c", "--out", out]),
                   missing, "no such file")
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(invoke(["centroids", "--video", f"c={empty}", "--out", out]),
                   empty, "no image files")
    folder = write_frames(tmp_path / "cam", [render_spots((W, H), [[50, 50]], 2.5, PEAK)] * 2)
    (folder / "frame_0002.png").write_bytes(b"not a png at all" * 10)
    one_line_error(invoke(["centroids", "--video", f"c={folder}", "--out", out]),
                   folder / "frame_0002.png", "cannot read the image")
    bad_video = tmp_path / "bad.mp4"
    bad_video.write_bytes(b"garbage" * 100)
    one_line_error(invoke(["centroids", "--video", f"c={bad_video}", "--out", out]),
                   bad_video, "cannot read the video")
    one_line_error(invoke(["centroids", "--video", str(tmp_path / "x.txt"), "--camera", "c",
                           "--out", out]), "x.txt")
    assert not Path(out).exists()                       # nothing half-written


@needs_imageio
def test_inputs_checked_against_the_calibration(tmp_path):
    rig = ring_rig(2, size=(W, H), focal_px=300.0)
    cal = tmp_path / "cal.toml"
    write_calibration(cal, rig)
    out = str(tmp_path / "c.csv")
    small = write_frames(tmp_path / "small", [np.zeros((H // 2, W // 2), np.uint8)])
    one_line_error(invoke(["centroids", "--video", f"cam_9={small}", "--calibration", str(cal),
                           "--out", out]), "cam_9", "not in the calibration")
    one_line_error(invoke(["centroids", "--video", f"cam_001={small}", "--calibration",
                           str(cal), "--out", out]),
                   "frame_0000.png", "frame 0", "camera 'cam_001'", "160x120",
                   f"calibration says {W}x{H}")


@needs_imageio
def test_command_line_mistakes(tmp_path):
    folder = write_frames(tmp_path / "cam", [np.zeros((H, W), np.uint8)] * 2)
    out = str(tmp_path / "c.csv")
    one_line_error(invoke(["centroids", "--video", str(folder), "--out", out]), "NAME=PATH")
    one_line_error(invoke(["centroids", "--video", str(folder), "--video", str(folder),
                           "--camera", "c", "--out", out]), "--camera names one camera")
    one_line_error(invoke(["centroids", "--video", f"a={folder}", "--video", f"a={folder}",
                           "--out", out]), "'a' more than once")
    one_line_error(invoke(["centroids", "--video", f"a={folder}", "--mask", f"b={folder}",
                           "--out", out]), "camera 'b' has no --video")
    one_line_error(invoke(["centroids", "--video", f"a={folder}", "--min-area-px", "9",
                           "--max-area-px", "3", "--out", out]), "max_area_px")
    one_line_error(invoke(["centroids", "--video", f"a={folder}", "--mask-frames", "5",
                           "--out", out]), str(folder), "fewer than the 5")
    one_line_error(invoke(["centroids", "--video", f"a={folder}", "--sizes", "--out",
                           str(tmp_path / "c.dmcb")]), "holds no sizes")
    result = invoke(["centroids", "--video", f"a={folder}", "--threshold", "bright",
                     "--out", out])
    assert result.exit_code == 2 and "neither 'auto' nor a grey level" in result.output


@needs_imageio
def test_without_the_video_extra_one_line_says_what_to_install(tmp_path, monkeypatch):
    folder = write_frames(tmp_path / "cam", [np.zeros((H, W), np.uint8)])
    video = tmp_path / "cam.mp4"
    video.write_bytes(b"\0" * 64)
    out = str(tmp_path / "c.csv")
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)     # import fails
    one_line_error(invoke(["centroids", "--video", f"c={video}", "--out", out]),
                   "imageio-ffmpeg", "pip install 'distmocap[video]'")
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    one_line_error(invoke(["centroids", "--video", f"c={folder}", "--out", out]),
                   "needs imageio", "pip install 'distmocap[video]'")
