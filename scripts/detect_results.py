"""`distmocap centroids` on rendered IR images: centroid error, masks, video, 3D round trip.

Markers are rendered as blurred disks at known sub-pixel positions (`distmocap.scene.images`,
8-bit, background 12, noise sigma given) and detected with the default `DetectionParams`
(automatic threshold). Measured:

(a) centroid error (RMS and max, px) and found/spurious counts, over marker radius and noise;
(b) the same images through an mp4 (libx264 at imageio's quality 10 and 5) and read back;
(c) a static reflection in every frame: blobs left on it with no mask, an always-on mask from
    the first frames, and a mask image;
(d) a ring rig: images of every camera -> `distmocap centroids` -> `distmocap reconstruct`,
    the 3D error of the points (mm) against the truth;
(e) time of decoding a 2048 x 2048 PNG against detecting its markers, interleaved in one run
    (the ratio; absolute times drift on a shared machine).

Usage::

    python scripts/detect_results.py            # prints a markdown section
    python scripts/detect_results.py --quick
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import imageio.v3 as iio  # noqa: E402
from click.testing import CliRunner  # noqa: E402

from conftest import ring_rig  # noqa: E402
from distmocap.cli import main  # noqa: E402
from distmocap.detect import DetectionParams, always_on_mask, detect_blobs  # noqa: E402
from distmocap.io.calibration import write_calibration  # noqa: E402
from distmocap.scene.images import render_spots  # noqa: E402

W, H = 640, 480
BACKGROUND = 12.0
PEAK = 200.0


def grid(rng, w=W, h=H, spacing=40.0, jitter=5.0):
    gx, gy = np.meshgrid(np.arange(30.0, w - 20, spacing), np.arange(30.0, h - 20, spacing))
    base = np.column_stack([gx.ravel(), gy.ravel()])
    return base + rng.uniform(-jitter, jitter, base.shape)


def match(truth, found, radius=1.0):
    """Errors of the truth points found within radius px, and the spurious found count."""
    if len(found) == 0:
        return np.empty(0), 0
    d = np.linalg.norm(truth[:, None] - found[None], axis=2)
    err = d.min(axis=1)
    spurious = int((d.min(axis=0) > radius).sum())
    return err[err <= radius], spurious


def accuracy(rng, frames):
    rows = []
    for radius, blur in ((1.2, 0.7), (2.0, 1.0), (3.5, 1.2)):
        for noise in (1.0, 3.0, 6.0):
            errs, truth_n, spurious = [], 0, 0
            for _ in range(frames):
                uv = grid(rng)
                img = render_spots((W, H), uv, radius, PEAK, blur_px=blur, background=BACKGROUND,
                                   noise_sigma=noise, rng=rng)
                e, s = match(uv, detect_blobs(img).uv)
                errs.append(e)
                truth_n += len(uv)
                spurious += s
            e = np.concatenate(errs)
            rows.append((radius, blur, noise, truth_n, len(e), spurious,
                         float(np.sqrt(np.mean(e ** 2))), float(e.max())))
    return rows


def video(rng, frames, tmp):
    rows = []
    w, h = 320, 240
    truth = [grid(rng, w, h) for _ in range(frames)]
    images = np.stack([render_spots((w, h), uv, 2.0, PEAK, blur_px=1.0, background=BACKGROUND,
                                    noise_sigma=2.0, rng=rng) for uv in truth])
    for quality, min_intensity in ((10, 0.0), (5, 0.0), (5, 200.0)):
        path = tmp / f"q{quality}.mp4"
        iio.imwrite(path, images, fps=100, codec="libx264", quality=quality)
        params = DetectionParams(min_intensity=min_intensity)
        errs, spurious, n = [], 0, 0
        for uv, img in zip(truth, iio.imiter(path)):
            e, s = match(uv, detect_blobs(img[..., 0], params).uv)
            errs.append(e)
            spurious += s
            n += len(uv)
        e = np.concatenate(errs)
        rows.append((quality, min_intensity, path.stat().st_size // frames, n, len(e), spurious,
                     float(np.sqrt(np.mean(e ** 2))), float(e.max())))
    return rows


def reflections(rng, frames):
    refl = np.array([[300.4, 200.6], [500.2, 90.9]])
    truth, images = [], []
    for t in range(frames):
        uv = grid(rng, jitter=1.0) + np.array([7.0, 5.0]) * t - 10.0
        keep = (np.linalg.norm(uv[:, None] - refl[None], axis=2).min(axis=1) > 25) & \
            (uv[:, 0] < W - 8) & (uv[:, 1] < H - 8)            # markers drifting out leave
        uv = uv[keep]
        truth.append(uv)
        spots = np.vstack([uv, refl])
        images.append(render_spots((W, H), spots, np.r_[np.full(len(uv), 2.0), 6.0, 4.0],
                                   np.r_[np.full(len(uv), PEAK), 255.0, 240.0], blur_px=1.0,
                                   background=BACKGROUND, noise_sigma=2.0, rng=rng))
    yy, xx = np.mgrid[0:H, 0:W]
    drawn = np.zeros((H, W), bool)
    for u, v in refl:
        drawn |= (xx - u) ** 2 + (yy - v) ** 2 <= 12 ** 2
    out = []
    for name, mask in (("no mask", None),
                       ("always-on, first 5 frames", always_on_mask(images[:5])),
                       ("mask image (two 12 px disks)", drawn)):
        spurious, missed = 0, 0
        for uv, img in zip(truth, images):
            found = detect_blobs(img, mask=mask).uv
            e, s = match(uv, found)
            spurious += s
            missed += len(uv) - len(e)
        out.append((name, 0 if mask is None else int(mask.sum()), spurious, missed))
    return out


def apart(rng, rig, n, min_px=14.0, lo=(-0.5, -0.5, 0.5), hi=(0.5, 0.5, 1.5)):
    """n points in the box [lo, hi] whose images lie min_px apart in every camera: (n, 3)."""
    X = np.empty((0, 3))
    uv = np.empty((len(rig), 0, 2))
    for _ in range(100 * n):
        x = rng.uniform(lo, hi, (1, 3))
        u, depth = rig.project(x)
        if (depth > 0).all() and (not uv.shape[1] or
                                  np.linalg.norm(uv - u, axis=2).min() > min_px):
            X, uv = np.vstack([X, x]), np.concatenate([uv, u], axis=1)
            if len(X) == n:
                return X
    raise RuntimeError(f"could not place {n} points {min_px} px apart")


def round_trip(rng, frames, tmp):
    rig = ring_rig(8, radius=4.0, height=2.2, focal_px=500.0, size=(W, H),
                   dist=[-0.05, 0.01, 0.0, 0.0, 0.0])
    cal = tmp / "cal.toml"
    write_calibration(cal, rig)
    M = 12
    truth = [apart(rng, rig, M) for _ in range(frames)]
    args = ["centroids", "--calibration", str(cal), "--out", str(tmp / "c.csv"), "--quiet"]
    for c, name in enumerate(rig.names):
        folder = tmp / name
        folder.mkdir()
        for t, X in enumerate(truth):
            uv, _ = rig.project(X, cams=[c])
            iio.imwrite(folder / f"{t:05d}.png",
                        render_spots((W, H), uv[0], 2.0, PEAK, blur_px=1.0, background=BACKGROUND,
                                     noise_sigma=2.0, rng=rng))
        args += ["--video", f"{name}={folder}"]
    runner = CliRunner()
    res = runner.invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["reconstruct", "--calibration", str(cal), "--centroids",
                               str(tmp / "c.csv"), "--out", str(tmp / "r.csv"), "--quiet"],
                        catch_exceptions=False)
    assert res.exit_code == 0, res.output
    rec = np.loadtxt(tmp / "r.csv", delimiter=",", skiprows=1, usecols=(0, 1, 2, 3))
    errs, found = [], 0
    for t, X in enumerate(truth):
        P = rec[rec[:, 0] == t, 1:]
        d = np.linalg.norm(X[:, None] - P[None], axis=2)
        errs.append(d.min(axis=1) * 1000)
        found += len(P)
    e = np.concatenate(errs)
    return len(rig), M * frames, found, float(np.sqrt(np.mean(e ** 2))), float(e.max())


def timing(rng, rounds, tmp):
    uv = grid(rng, 2048, 2048, spacing=64.0)
    img = render_spots((2048, 2048), uv, 2.5, PEAK, blur_px=1.0, background=BACKGROUND,
                       noise_sigma=2.0, rng=rng)
    path = tmp / "big.png"
    iio.imwrite(path, img)
    decode, detect = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        im = iio.imread(path, plugin="pillow")
        t1 = time.perf_counter()
        detect_blobs(im, DetectionParams())
        t2 = time.perf_counter()
        decode.append(t1 - t0)
        detect.append(t2 - t1)
    return len(uv), float(np.median(decode)), float(np.median(detect))


def main_():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    frames = 3 if a.quick else 10
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        acc = accuracy(rng, frames)
        vid = video(rng, frames, tmp)
        refl = reflections(rng, max(frames, 6))
        rt = round_trip(rng, frames, tmp)
        tm = timing(rng, 3 if a.quick else 9, tmp)
    print(f"`python scripts/detect_results.py{' --quick' if a.quick else ''} --seed {a.seed}`: "
          f"{frames} frames a case, {W}x{H} 8-bit, background {BACKGROUND:g}, peak {PEAK:g}.\n")
    print("(a) centroid error, default parameters (auto threshold: median + 6 robust sigmas)\n")
    print("| radius px | blur px | noise | markers | found | spurious | RMS px | max px |")
    print("|---|---|---|---|---|---|---|---|")
    for r in acc:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]:.3f} | "
              f"{r[7]:.3f} |")
    print("\n(b) through mp4 (libx264, 320x240, radius 2 px, noise 2)\n")
    print("| quality | min_intensity | bytes/frame | markers | found | spurious | RMS px | "
          "max px |")
    print("|---|---|---|---|---|---|---|---|")
    for r in vid:
        print(f"| {r[0]} | {r[1]:g} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]:.3f} | "
              f"{r[7]:.3f} |")
    print("\n(c) two static reflections in every frame, markers moving 8.6 px a frame\n")
    print("| mask | masked px | spurious blobs | markers missed |")
    print("|---|---|---|---|")
    for r in refl:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} |")
    print(f"\n(d) ring of {rt[0]} cameras ({W}x{H}, f 500 px, k1 -0.05), images -> "
          f"`distmocap centroids` -> `distmocap reconstruct`: {rt[1]} markers, {rt[2]} points, "
          f"3D error RMS {rt[3]:.2f} mm, max {rt[4]:.2f} mm.\n")
    print(f"(e) 2048x2048 PNG with {tm[0]} markers, median of interleaved rounds: decode "
          f"{tm[1] * 1000:.0f} ms, detection {tm[2] * 1000:.0f} ms (detection/decode "
          f"{tm[2] / tm[1]:.2f}).")


if __name__ == "__main__":
    main_()
