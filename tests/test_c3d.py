"""Tests of distmocap.io.c3d: what we write reads back through py-c3d and ezc3d; reading real and
malformed files."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from types import SimpleNamespace

import c3d as pyc3d
import numpy as np
import pytest

from distmocap.errors import C3DFormatError, DistmocapError
from distmocap.io.c3d import C3DReconWriter, iter_recon_c3d, read_c3d_points

DATA = Path(__file__).parent / "data"
SHARED = Path("/work/shared/data")
CAMS = ("cam_a", "cam_b", "cam_c", "cam_d")


def frame(f, X, residual_px=None, cameras=None):
    X = np.asarray(X, dtype=float).reshape(-1, 3)
    return SimpleNamespace(frame=f, X=X, n_rays=np.full(len(X), 2),
                           residual_px=None if residual_px is None else np.asarray(residual_px),
                           cameras=cameras)


def pyc3d_frames(path):
    """(first frame, labels, rate, points (T, M, 5)) through py-c3d directly."""
    with open(path, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = pyc3d.Reader(h)
        pts = np.array([p for _, p, _ in r.read_frames(check_nan=False)])
        labels = [s.strip() for s in r.point_labels]
        k = 2
        while r.get(f"POINT:LABELS{k}") is not None:
            labels += [s.strip() for s in r.get(f"POINT:LABELS{k}").string_array]
            k += 1
        return r.first_frame, labels, r.point_rate, float(r.point_scale), pts, r


def raw_point_words(path, r):
    """The (T, M, 4) float32 words of the data section of a float-format file we wrote."""
    start = (r.header.data_block - 1) * 512
    T, M = r.frame_count, r.point_used
    return np.fromfile(path, dtype="<f4", count=T * M * 4, offset=start).reshape(T, M, 4)


@pytest.fixture
def recon(tmp_path):
    """A 4-camera reconstruction with a gap, a NaN point, varying point counts and residuals."""
    rng = np.random.default_rng(7)
    frames = []
    for f, n in [(10, 5), (11, 3), (12, 6), (15, 4)]:
        X = rng.uniform([-3, -3, 0], [3, 3, 2.5], (n, 3))
        res = rng.uniform(0.05, 1.5, n)
        cams = [tuple(c for c in CAMS if rng.random() < 0.6) or ("cam_a",) for _ in range(n)]
        frames.append(frame(f, X, res, cams))
    frames[1].X[1] = np.nan  # frame 11, point 1 -> invalid
    frames[2].residual_px[4] = np.nan  # unknown residual -> stored as 0
    path = tmp_path / "recon.c3d"
    with C3DReconWriter(path, CAMS, rate_hz=120.0) as w:
        for fr in frames:
            w.write(fr)
    return path, frames


def expected_masks(cams):
    return np.array([sum(1 << CAMS.index(c) for c in cs) for cs in cams])


def test_written_file_reads_back_with_pyc3d(recon):
    path, frames = recon
    first, labels, rate, scale, pts, r = pyc3d_frames(path)
    assert first == 11  # distmocap frame 10 is C3D frame 11 (1-based)
    assert pts.shape == (6, 6, 5)  # frames 10..15 (12, 13, 14 empty), 6 slots = max per frame
    assert labels == [f"M{i:04d}" for i in range(1, 7)]
    assert rate == pytest.approx(120.0)
    assert r.get("POINT:UNITS").string_value.strip() == "mm"
    assert scale < 0
    step = abs(scale)
    for fr in frames:
        t = fr.frame - 10
        n = len(fr.X)
        ok = np.isfinite(fr.X).all(axis=1)
        np.testing.assert_array_equal(pts[t, :n][ok, :3], (fr.X[ok] * 1000).astype(np.float32))
        res_in = fr.residual_px[ok]
        res_out = pts[t, :n][ok, 3]
        known = np.isfinite(res_in)
        assert np.all(np.abs(res_out[known] - res_in[known]) <= step / 2 + 1e-6)
        assert np.all(res_out[~known] == 0)
        np.testing.assert_array_equal(pts[t, :n][ok, 4], expected_masks(fr.cameras)[ok])
        assert np.all(pts[t, :n][~ok, 3] == -1)
        assert np.all(pts[t, n:, 3] == -1)  # unused slots invalid
    assert np.all(pts[3:5, :, 3] == -1)  # frames 13 and 14 (the gap) hold only invalid slots
    # invalid slots hold X = Y = Z = 0 and no NaN anywhere in the data section
    words = raw_point_words(path, r)
    assert np.isfinite(words).all()
    assert np.all(words[words[..., 3] < 0][:, :3] == 0)


def test_written_file_reads_back_with_ezc3d(recon):
    ezc3d = pytest.importorskip("ezc3d")
    path, frames = recon
    c = ezc3d.c3d(str(path))
    P = c["data"]["points"]  # (4, M, T)
    assert P.shape == (4, 6, 6)
    assert c["header"]["points"]["first_frame"] == 10  # ezc3d reports 0-based
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(120.0)
    assert c["parameters"]["POINT"]["LABELS"]["value"] == [f"M{i:04d}" for i in range(1, 7)]
    step = abs(c["parameters"]["POINT"]["SCALE"]["value"][0])
    res = c["data"]["meta_points"]["residuals"][0]  # (M, T)
    masks = c["data"]["meta_points"]["camera_masks"]  # (7, M, T)
    for fr in frames:
        t = fr.frame - 10
        n = len(fr.X)
        ok = np.isfinite(fr.X).all(axis=1)
        np.testing.assert_array_equal(P[:3, :n, t].T[ok], (fr.X[ok] * 1000).astype(np.float32))
        assert np.isnan(P[:3, :n, t].T[~ok]).all() and np.isnan(P[:3, n:, t]).all()
        assert np.all(res[:n, t][~ok] < 0) and np.all(res[n:, t] < 0)
        # residual and mask: ezc3d <= 1.7.2 swaps the two bytes of the 4th word (ezc3d #386);
        # accept the spec decoding or exactly that swap.
        steps = np.rint(res[:n, t][ok] / step)
        bits = (masks[:, :n, t][:, ok] * (1 << np.arange(7))[:, None]).sum(axis=0)
        want_mask = expected_masks(fr.cameras)[ok]
        r_in = fr.residual_px[ok]
        want_steps = np.where(np.isfinite(r_in),
                              np.clip(np.rint(np.nan_to_num(r_in) / step), 1, 255), 0)
        spec = np.array_equal(bits, want_mask) and np.array_equal(steps, want_steps)
        swapped = np.array_equal(bits, want_steps) and np.array_equal(steps, want_mask)
        assert spec or swapped


def test_read_c3d_points_round_trip(recon):
    path, frames = recon
    p = read_c3d_points(path)
    assert p.positions.shape == (6, 6, 3) and p.frame_count == 6
    assert p.first_frame == 11 and p.rate_hz == pytest.approx(120.0)
    assert p.units == "mm" and p.residual_units == "px" and p.camera_names == CAMS
    assert p.labels == [f"M{i:04d}" for i in range(1, 7)]
    assert p.valid.sum() == 5 + 2 + 6 + 4
    assert not p.valid[3].any() and not p.valid[4].any()
    for fr in frames:
        t = fr.frame - 10
        ok = np.isfinite(fr.X).all(axis=1)
        n = len(fr.X)
        np.testing.assert_array_equal(p.valid[t, :n], ok)
        np.testing.assert_allclose(p.positions[t, :n][ok], fr.X[ok], rtol=0, atol=2e-7 * 3)
        assert np.isnan(p.positions[t][~p.valid[t]]).all()
        np.testing.assert_array_equal(p.camera_mask[t, :n][ok], expected_masks(fr.cameras)[ok])
    assert np.all(p.residual[~p.valid] == -1)


def test_iter_recon_c3d_round_trip(recon):
    path, frames = recon
    out = list(iter_recon_c3d(path))
    assert [f.frame for f in out] == [10, 11, 12, 13, 14, 15]
    by_frame = {f.frame: f for f in out}
    assert len(by_frame[13].X) == 0 and len(by_frame[14].X) == 0
    step = 1e-9
    for fr in frames:
        got = by_frame[fr.frame]
        ok = np.isfinite(fr.X).all(axis=1)
        np.testing.assert_allclose(got.X, fr.X[ok], atol=1e-6)
        want_cams = [tuple(c for c in CAMS if c in cs) for cs, k in zip(fr.cameras, ok) if k]
        assert list(got.cameras) == want_cams
        np.testing.assert_array_equal(got.n_rays, [len(c) for c in want_cams])
        r_in = fr.residual_px[ok]
        known = np.isfinite(r_in)
        step = max(step, np.max(np.abs(got.residual_px[known] - r_in[known])))
        assert np.all(got.residual_px[~known] == 0)
    assert step < 0.1  # quantised to |POINT:SCALE| px steps


def test_more_than_7_cameras_writes_no_mask(tmp_path):
    cams = [f"c{i}" for i in range(8)]
    path = tmp_path / "eight.c3d"
    with C3DReconWriter(path, cams) as w:
        w.write(frame(0, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], [0.3, 0.4],
                      [("c0", "c7"), ("c1", "c2", "c3")]))
    p = read_c3d_points(path)
    assert p.camera_mask.max() == 0 and p.camera_names == ()
    (fr,) = list(iter_recon_c3d(path))
    assert fr.cameras is None and list(fr.n_rays) == [0, 0]
    np.testing.assert_allclose(fr.residual_px, [0.3, 0.4], atol=0.01)


def test_camera_indices_are_accepted(tmp_path):
    path = tmp_path / "idx.c3d"
    with C3DReconWriter(path, CAMS) as w:
        w.write(frame(0, [[0.1, 0.2, 0.3]], [0.3], [(0, 3)]))
    assert read_c3d_points(path).camera_mask[0, 0] == 0b1001


def test_300_labels(tmp_path):
    path = tmp_path / "many.c3d"
    rng = np.random.default_rng(1)
    X = rng.uniform(-2, 2, (300, 3))
    with C3DReconWriter(path, CAMS) as w:
        w.write(frame(0, X, np.full(300, 0.5)))
        w.write(frame(1, X[:10]))
    want = [f"M{i:04d}" for i in range(1, 301)]
    _, labels, _, _, pts, r = pyc3d_frames(path)
    assert len(r.point_labels) == 255  # LABELS holds 255, LABELS2 the rest (c3d.org)
    assert labels == want and pts.shape == (2, 300, 5)
    p = read_c3d_points(path)
    assert p.labels == want
    np.testing.assert_allclose(p.positions[0], X, atol=1e-6)
    assert p.valid[1].sum() == 10
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(path))
    P = c["parameters"]["POINT"]
    assert P["LABELS"]["value"] + P["LABELS2"]["value"] == want
    assert c["data"]["points"].shape == (4, 300, 2)
    np.testing.assert_allclose(c["data"]["points"][:3, :, 0].T, X * 1000, rtol=1e-6)


def test_long_capture_frame_count(tmp_path):
    # 70001 frames of 1 point: > 65535 frames and not a whole number of 512-byte blocks
    T = 70_001
    path = tmp_path / "long.c3d"
    with C3DReconWriter(path, ["a", "b"], rate_hz=200.0) as w:
        for f in range(T):
            if f % 1000 != 7:  # some frames missing: they become empty frames
                w.write(frame(f, [[0.001 * (f % 1000), 0.5, 1.0]], [0.25]))
    p = read_c3d_points(path)
    assert p.frame_count == T and p.rate_hz == pytest.approx(200.0)
    assert p.valid.sum() == T - 70  # frames 7, 1007, ..., 69007 missing
    np.testing.assert_allclose(p.positions[T - 1, 0], [0.0, 0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(p.positions[12345, 0], [0.345, 0.5, 1.0], atol=1e-6)
    with open(path, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = pyc3d.Reader(h)
        assert r.frame_count == T
        assert sum(1 for _ in r.read_frames(copy=False)) == T
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(path))
    assert c["data"]["points"].shape == (4, 1, T)
    assert np.isnan(c["data"]["points"][0, 0, 7])
    assert c["data"]["points"][0, 0, T - 1] == pytest.approx(0.0)
    assert c["data"]["points"][0, 0, 12345] == pytest.approx(345.0, abs=1e-3)


def test_nan_and_inf_input_never_written(tmp_path):
    path = tmp_path / "nan.c3d"
    X = np.array([[np.nan, 0, 1], [0.1, np.inf, 1], [0.2, 0.3, 1.0], [1e40, 0, 0]])
    with C3DReconWriter(path, CAMS) as w:
        w.write(frame(0, X, [0.1, 0.2, np.inf, 0.3]))
    first, labels, rate, scale, pts, r = pyc3d_frames(path)
    words = raw_point_words(path, r)
    assert np.isfinite(words).all()
    assert words[0, :, 3].tolist()[:2] == [-1.0, -1.0] and words[0, 3, 3] == -1.0
    p = read_c3d_points(path)
    assert p.valid[0].tolist() == [False, False, True, False]
    assert p.residual[0, 2] == 0.0  # infinite residual = unknown


def test_residual_quantisation(tmp_path):
    path = tmp_path / "res.c3d"
    res = np.array([0.0, 0.013, 0.5, 2.0, 50.0])
    with C3DReconWriter(path, CAMS) as w:
        w.write(frame(3, np.eye(5, 3) + 0.1, res))
    p = read_c3d_points(path)
    _, _, _, scale, pts, _ = pyc3d_frames(path)
    step = abs(scale)
    assert step == pytest.approx(50.0 / 255, rel=1e-6)  # enlarged so that 50 px fits the byte
    got = p.residual[0]
    assert got[0] == pytest.approx(step)  # 0 px is stored as one step: 0 means "not measured"
    np.testing.assert_allclose(got[2:], res[2:], atol=step / 2 + 1e-6)
    assert np.all(got > 0)


def test_scale_follows_coordinate_range(tmp_path):
    path = tmp_path / "range.c3d"
    with C3DReconWriter(path, CAMS) as w:
        w.write(frame(0, [[8.0, -1.0, 0.5], [0.0, 0.0, 0.0001]], [0.5, 0.5]))
    _, _, _, scale, _, _ = pyc3d_frames(path)
    assert abs(scale) == pytest.approx(8000.0 / 32000, rel=1e-6)  # spec: max coordinate / 32000


def test_no_points_at_all(tmp_path):
    path = tmp_path / "empty.c3d"
    with C3DReconWriter(path, CAMS) as w:
        for f in range(3):
            w.write(frame(f, np.zeros((0, 3))))
    p = read_c3d_points(path)
    assert p.positions.shape == (3, 1, 3) and not p.valid.any()
    assert [len(f.X) for f in iter_recon_c3d(path)] == [0, 0, 0]
    ezc3d = pytest.importorskip("ezc3d")
    assert ezc3d.c3d(str(path))["data"]["points"].shape == (4, 1, 3)


def test_failure_leaves_no_file(tmp_path):
    path = tmp_path / "out.c3d"
    path.write_bytes(b"previous content")
    with pytest.raises(RuntimeError):
        with C3DReconWriter(path, CAMS) as w:
            w.write(frame(0, [[0.1, 0.2, 0.3]]))
            raise RuntimeError("reconstruction failed")
    assert path.read_bytes() == b"previous content"
    assert sorted(os.listdir(tmp_path)) == ["out.c3d"]  # no spool or temp file left

    other = tmp_path / "new.c3d"
    with pytest.raises(C3DFormatError, match="no frames"):
        with C3DReconWriter(other, CAMS):
            pass
    assert not other.exists()
    assert sorted(os.listdir(tmp_path)) == ["out.c3d"]


def test_writer_input_errors(tmp_path):
    path = tmp_path / "bad.c3d"
    with C3DReconWriter(path, CAMS) as w:
        w.write(frame(5, [[0.1, 0.2, 0.3]]))
        with pytest.raises(ValueError, match="ascending"):
            w.write(frame(5, [[0.1, 0.2, 0.3]]))
        with pytest.raises(ValueError, match="unknown camera 'nope'"):
            w.write(frame(6, [[0.1, 0.2, 0.3]], cameras=[("nope",)]))
        with pytest.raises(ValueError, match=r"X must be \(N, 3\)"):
            w.write(SimpleNamespace(frame=7, X=np.zeros((2, 2))))
        with pytest.raises(ValueError, match="residual_px must be >= 0"):
            w.write(frame(8, [[0.1, 0.2, 0.3]], [-1.0]))
        w.write(frame(9, [[0.1, 0.2, 0.3]]))
    assert read_c3d_points(path).frame_count == 5  # frames 5..9
    with pytest.raises(C3DFormatError, match="first frame 70000") as e:
        with C3DReconWriter(tmp_path / "late.c3d", CAMS) as w:
            w.write(frame(70_000, [[0.1, 0.2, 0.3]]))
    assert e.value.frame == 70_000
    assert not (tmp_path / "late.c3d").exists()
    with pytest.raises(DistmocapError, match="cannot write here"):
        C3DReconWriter(tmp_path / "missing_dir" / "x.c3d", CAMS)
    with pytest.raises(ValueError, match="unique"):
        C3DReconWriter(tmp_path / "dup.c3d", ["a", "a"])


# ---------------------------------------------------------------------------------------------
# reading files written by others


def test_real_capture_integer_format():
    path = DATA / "pyc3d_my-motion.c3d"
    p = read_c3d_points(path)
    assert p.positions.shape == (450, 26, 3)
    assert p.rate_hz == pytest.approx(50.0) and p.first_frame == 1 and p.units == "mm"
    assert len(p.labels) == 26 and p.labels[:3] == ["RFT1", "RFT2", "RFT3"]
    per_frame = p.valid.sum(axis=1)
    assert per_frame.min() == 19 and per_frame.max() == 26
    assert per_frame.mean() == pytest.approx(25.5, abs=0.01)
    assert 1 - p.valid.mean() == pytest.approx(0.0193, abs=0.0005)
    mm = p.positions[p.valid] * 1000
    np.testing.assert_allclose(mm.min(axis=0), [-239, -77, 29], atol=1)
    np.testing.assert_allclose(mm.max(axis=0), [474, 2484, 967], atol=1)
    assert np.median(p.residual[p.valid]) > 0
    assert p.camera_mask[p.valid].max() > 0 and p.camera_mask.max() < 128
    frames = list(iter_recon_c3d(path))
    assert [f.frame for f in frames] == list(range(450))
    assert sum(len(f.X) for f in frames) == p.valid.sum()
    assert frames[0].cameras is None and frames[0].n_rays.max() > 0
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(path))
    np.testing.assert_array_equal(~np.isnan(c["data"]["points"][0]).T, p.valid)
    np.testing.assert_allclose(c["data"]["points"][:3].transpose(2, 1, 0)[p.valid], mm, atol=1e-3)


@pytest.mark.parametrize("name, markers, frames, rate, first", [
    ("cmu_85_02.c3d", 41, 810, 120.0, 1),
    ("c3dparser_AUC_CB_Dynamic0003.c3d", 23, 207, 120.0, 102),
])
def test_shared_real_captures(name, markers, frames, rate, first):
    path = SHARED / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    p = read_c3d_points(path)
    assert p.positions.shape == (frames, markers, 3)
    assert p.rate_hz == pytest.approx(rate) and p.first_frame == first
    assert p.valid.all()
    assert [f.frame for f in iter_recon_c3d(path)][:2] == [first - 1, first]


# ---------------------------------------------------------------------------------------------
# malformed input


def _good_file(tmp_path) -> Path:
    path = tmp_path / "good.c3d"
    rng = np.random.default_rng(5)
    with C3DReconWriter(path, CAMS) as w:
        for f in range(200):
            w.write(frame(f, rng.uniform(-1, 1, (8, 3)), np.full(8, 0.4)))
    return path


def _assert_one_line_error(path, exc):
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(str(path))
    assert exc.value.path == str(path)


@pytest.mark.parametrize("seed", range(5))
def test_garbage_bytes(tmp_path, seed):
    rng = np.random.default_rng(seed)
    path = tmp_path / "garbage.c3d"
    data = bytearray(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    path.write_bytes(bytes(data))
    with pytest.raises(C3DFormatError) as e:
        read_c3d_points(path)
    _assert_one_line_error(path, e)
    # garbage that passes the header checks reaches the library, whose failure is wrapped
    data[0], data[1], data[512 + 3] = 2, 0x50, 84
    path.write_bytes(bytes(data))
    with pytest.raises(C3DFormatError) as e:
        read_c3d_points(path)
    _assert_one_line_error(path, e)


def test_empty_and_missing_file(tmp_path):
    path = tmp_path / "empty.c3d"
    path.write_bytes(b"")
    with pytest.raises(C3DFormatError, match="shorter than the 512-byte header") as e:
        read_c3d_points(path)
    _assert_one_line_error(path, e)
    with pytest.raises(C3DFormatError, match="cannot open"):
        read_c3d_points(tmp_path / "nope.c3d")


@pytest.mark.parametrize("source", ["ours", "real"])
def test_truncated_at_half(tmp_path, source):
    good = _good_file(tmp_path) if source == "ours" else DATA / "pyc3d_my-motion.c3d"
    data = good.read_bytes()
    path = tmp_path / "half.c3d"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(C3DFormatError, match="truncated") as e:
        read_c3d_points(path)
    _assert_one_line_error(path, e)
    with pytest.raises(C3DFormatError, match="truncated"):
        next(iter_recon_c3d(path))  # detected before the first frame


def test_truncated_in_parameters(tmp_path):
    data = (DATA / "pyc3d_my-motion.c3d").read_bytes()
    path = tmp_path / "short.c3d"
    path.write_bytes(data[:700])
    with pytest.raises(C3DFormatError, match="truncated: the parameter section") as e:
        read_c3d_points(path)
    _assert_one_line_error(path, e)


@pytest.mark.parametrize("byte", [0, 83, 87, 255])
def test_wrong_processor_byte(tmp_path, byte):
    data = bytearray(_good_file(tmp_path).read_bytes())
    data[(data[0] - 1) * 512 + 3] = byte
    path = tmp_path / "proc.c3d"
    path.write_bytes(bytes(data))
    with pytest.raises(C3DFormatError, match=f"processor type byte {byte}") as e:
        read_c3d_points(path)
    _assert_one_line_error(path, e)


def test_bit_flips_give_format_error_or_data(tmp_path):
    # Random corruption of header and parameters: either a clean C3DFormatError or a result,
    # never another exception.
    good = bytearray(_good_file(tmp_path).read_bytes())
    rng = np.random.default_rng(0)
    path = tmp_path / "flip.c3d"
    data_start = (good[0] - 1) * 512 + 512 * good[(good[0] - 1) * 512 + 2]
    outcomes = set()
    for _ in range(60):
        data = bytearray(good)
        for pos in rng.integers(0, data_start, 3):
            data[pos] ^= 1 << int(rng.integers(0, 8))
        path.write_bytes(bytes(data))
        try:
            read_c3d_points(path)
            outcomes.add("ok")
        except C3DFormatError as e:
            assert "\n" not in str(e)
            outcomes.add("error")
    assert "error" in outcomes


def _pyc3d_file(path, units, xyz):
    w = pyc3d.Writer(point_rate=60.0, point_scale=-0.01, point_units=units)
    w.set_point_labels(["A", "B"])
    pts = np.zeros((2, 5), np.float32)
    pts[:, :3] = xyz
    pts[:, 3] = 0.02
    w.add_frames([(pts, np.zeros((0, 0)))] * 2)
    with open(path, "wb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w.write(h)


@pytest.mark.parametrize("units, factor", [("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)])
def test_units_converted_to_metres(tmp_path, units, factor):
    path = tmp_path / f"{units}.c3d"
    _pyc3d_file(path, units, [[100.0, 200.0, 300.0], [1.0, 2.0, 3.0]])
    p = read_c3d_points(path)
    np.testing.assert_allclose(p.positions[0], np.array([[100, 200, 300], [1, 2, 3]]) * factor)
    assert p.units == units and p.residual_units == units and p.labels == ["A", "B"]


def test_unknown_units_and_origin_points(tmp_path):
    path = tmp_path / "in.c3d"
    _pyc3d_file(path, "in", [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    with pytest.raises(C3DFormatError, match="POINT:UNITS 'in'"):
        read_c3d_points(path)
    path = tmp_path / "zero.c3d"
    _pyc3d_file(path, "mm", [[0.0, 0.0, 0.0], [0.0, 0.0, 5.0]])
    p = read_c3d_points(path)
    assert p.valid[:, 0].tolist() == [False, False]  # exactly (0, 0, 0) counts as invalid
    assert p.valid[:, 1].tolist() == [True, True]


def test_recon_csv_to_c3d_and_back(tmp_path):
    # ReconFrames read from a reconstruction CSV go through the C3D writer and come back equal.
    from distmocap.io.recon import ReconFrame, ReconWriter, iter_recon

    rng = np.random.default_rng(2)
    frames = []
    for f in [0, 1, 4]:
        n = int(rng.integers(1, 6))
        cams = tuple(tuple(c for c in CAMS if rng.random() < 0.7) or ("cam_b",) for _ in range(n))
        frames.append(ReconFrame(f, rng.uniform(-2, 2, (n, 3)), np.array([len(c) for c in cams]),
                                 rng.uniform(0.1, 0.9, n), cams))
    csv_path = tmp_path / "recon.csv"
    with ReconWriter(csv_path, with_cameras=True) as w:
        for fr in frames:
            w.write(fr)
    c3d_path = tmp_path / "recon.c3d"
    with C3DReconWriter(c3d_path, CAMS, rate_hz=100.0) as w:
        for fr in iter_recon(csv_path):
            w.write(fr)
    back = {f.frame: f for f in iter_recon_c3d(c3d_path)}
    assert sorted(back) == [0, 1, 2, 3, 4] and len(back[2]) == 0 and len(back[3]) == 0
    for fr in frames:
        got = back[fr.frame]
        assert isinstance(got, ReconFrame)
        np.testing.assert_allclose(got.X, fr.X, atol=1e-6)
        np.testing.assert_array_equal(got.n_rays, fr.n_rays)
        assert got.cameras == fr.cameras
        np.testing.assert_allclose(got.residual_px, fr.residual_px, atol=0.04)
