"""Readers and writers of distmocap's files: calibration TOML, centroids (CSV and binary),
ground truth and reconstruction CSV. Round trips, streaming, atomic writes, and every bad input
becoming a one-line FormatError that names the file, the line or frame, and the camera."""

from __future__ import annotations

import logging
import os
import re
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import distmocap.io._tables as tables_mod
from distmocap.errors import DistmocapError, FormatError
from distmocap.geometry.camera import Rig, look_at
from distmocap.io.calibration import read_calibration, write_calibration
from distmocap.io.centroids import (BINARY_MAGIC, CentroidFrame, CentroidWriter, count_frames,
                                    iter_centroids)
from distmocap.io.recon import ReconFrame, ReconWriter, iter_recon
from distmocap.io.truth import TruthFrame, TruthWriter, iter_truth


# ------------------------------------------------------------------------------------------------
# Fixtures and helpers

def make_rig(n, rng):
    """A ring of n cameras looking at the origin, with distortion and some visibility ranges."""
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    position = np.c_[6 * np.cos(angle), 6 * np.sin(angle), rng.uniform(2, 4, n)]
    R, t = look_at(position, np.zeros((n, 3)))
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = rng.uniform(800, 1200, n)
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.99, 1.01, n)
    K[:, 0, 1] = rng.uniform(-0.5, 0.5, n)
    K[:, 0, 2] = rng.uniform(1000, 1050, n)
    K[:, 1, 2] = rng.uniform(1000, 1050, n)
    K[:, 2, 2] = 1.0
    dist = rng.normal(0, 0.05, (n, 5))
    d_min = np.where(np.arange(n) % 3 == 0, rng.uniform(0.1, 1, n), 0.0)
    d_max = np.where(np.arange(n) % 2 == 0, rng.uniform(5, 9, n), np.inf)
    names = [f"cam_{i:03d}" for i in range(n)]
    return Rig(names, np.full((n, 2), [2048, 1536]), K, dist, R, t, d_min, d_max)


@pytest.fixture
def rng():
    return np.random.default_rng(20110517)


@pytest.fixture
def rig(rng):
    return make_rig(5, rng)


@pytest.fixture(params=["default", "tiny"])
def block_bytes(request, monkeypatch):
    """Run CSV tests with the default read block and with 64-byte blocks (frames span blocks)."""
    if request.param == "tiny":
        monkeypatch.setattr(tables_mod, "_BLOCK_BYTES", 64)
    return request.param


def one_line(err) -> str:
    message = str(err.value) if hasattr(err, "value") else str(err)
    assert "\n" not in message and "\r" not in message, message
    return message


def assert_names(err, path, line=None, frame=None, camera=None):
    """The FormatError message is one line naming the file and the given line/frame/camera."""
    message = one_line(err)
    assert message.startswith(str(path)), message
    if line is not None:
        assert err.value.line == line and re.search(rf"\bline {line}\b", message), message
    if frame is not None:
        assert err.value.frame == frame and f"frame {frame}" in message, message
    if camera is not None:
        assert err.value.camera == camera and repr(camera) in message, message
    return message


def random_centroid_frames(rng, n_cameras, n_frames, empty=()):
    out = []
    numbers = np.cumsum(rng.integers(1, 4, n_frames)) + 10   # gaps in frame numbering
    for i, f in enumerate(numbers.tolist()):
        k = 0 if i in empty else int(rng.integers(1, 30))
        cam = rng.integers(0, n_cameras, k).astype(np.int32)          # unsorted, repeats
        uv = rng.uniform(-10, 2100, (k, 2)) * rng.choice([1.0, 1e-7, 1e5], (k, 1))
        out.append(CentroidFrame(f, cam, uv))
    return out


def write_centroids(path, names, frames):
    with CentroidWriter(path, names) as out:
        for fr in frames:
            out.write(fr.frame, fr.cam, fr.uv)


def assert_same_frames(got, want):
    assert [g.frame for g in got] == [w.frame for w in want]
    for g, w in zip(got, want):
        assert g.cam.dtype == np.int32 and g.uv.dtype == np.float64
        np.testing.assert_array_equal(g.cam, w.cam)
        assert np.array_equal(g.uv, w.uv)   # bit-exact


CAL_CAMERA = """\
[{table}]
name = "{name}"
size = [2048, 2048]
matrix = [[1000.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0.0, 0.0, 1.0]]
distortions = [0.0, 0.0, 0.0, 0.0, 0.0]
rotation = [0.0, 0.0, 0.0]
translation = [0.0, 0.0, 5.0]
"""


def calibration_text(n=3, replace=None, extra=""):
    """Calibration of n cameras; `replace` = (camera index, key line prefix, new line)."""
    tables = []
    for i in range(n):
        text = CAL_CAMERA.format(table=f"cam_{i}", name=f"c{i}")
        if replace is not None and replace[0] == i:
            lines = text.split("\n")
            lines = [replace[2] if line.startswith(replace[1]) else line for line in lines]
            if not any(line.startswith(replace[1]) for line in text.split("\n")):
                lines.insert(-1, replace[2])
            text = "\n".join(lines)
        tables.append(text)
    return "\n".join(tables) + extra


def header_line(text, table):
    return text.split("\n").index(f"[{table}]") + 1


# ------------------------------------------------------------------------------------------------
# Calibration

def test_calibration_round_trip_rig_file_rig(tmp_path, rng):
    rig = make_rig(7, rng)
    path = tmp_path / "cal.toml"
    write_calibration(path, rig)
    back = read_calibration(path)
    assert back.names == rig.names
    for key in ("size", "K", "dist", "t", "d_min", "d_max"):
        assert np.array_equal(getattr(back, key), getattr(rig, key)), key
    np.testing.assert_allclose(back.R, rig.R, rtol=0, atol=1e-15)


def test_calibration_round_trip_file_rig_file_is_exact(tmp_path, rng):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    write_calibration(a, make_rig(6, rng))
    write_calibration(b, read_calibration(a))
    assert a.read_bytes() == b.read_bytes()
    # and the floats written are the ones read (no loss in the rotation vector either)
    rig = read_calibration(a)
    np.testing.assert_array_equal(read_calibration(b).rvec, rig.rvec)


def test_calibration_optional_ranges_written_only_when_meaningful(tmp_path, rng):
    rig = make_rig(4, rng)
    path = tmp_path / "cal.toml"
    write_calibration(path, rig)
    text = path.read_text()
    assert text.count("d_min") == int((rig.d_min != 0).sum())
    assert text.count("d_max") == int(np.isfinite(rig.d_max).sum())


def test_calibration_twelve_cameras_keep_file_order(tmp_path):
    order = [0, 1, 10, 11, 2, 3, 4, 5, 6, 7, 8, 9]   # what a sort by table name would give
    text = "\n".join(CAL_CAMERA.format(table=f"cam_{i}", name=f"camera_{i}")
                     for i in range(12))
    path = tmp_path / "cal.toml"
    path.write_text(text)
    rig = read_calibration(path)
    assert rig.names == tuple(f"camera_{i}" for i in range(12))
    assert rig.names != tuple(f"camera_{i}" for i in order)
    # tables written in an arbitrary order stay in that order
    shuffled = [3, 11, 0, 10, 2, 7, 1, 9, 4, 8, 5, 6]
    path.write_text("\n".join(CAL_CAMERA.format(table=f"cam_{i}", name=f"camera_{i}")
                              for i in shuffled))
    assert read_calibration(path).names == tuple(f"camera_{i}" for i in shuffled)
    # and writing + reading keeps it
    out = tmp_path / "out.toml"
    write_calibration(out, read_calibration(path))
    assert read_calibration(out).names == tuple(f"camera_{i}" for i in shuffled)


def test_calibration_metadata_skipped_unknown_key_warned(tmp_path, caplog):
    text = "[metadata]\nadjusted = false\nerror = 0.5\n\n" + calibration_text(
        2, replace=(1, "rotation", "rotation = [0.0, 0.0, 0.0]\nfocal_mm = 8.0"))
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with caplog.at_level(logging.WARNING):
        rig = read_calibration(path)
    assert rig.names == ("c0", "c1")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert str(path) in warnings[0] and "cam_1" in warnings[0] and "focal_mm" in warnings[0]
    assert f"line {header_line(text, 'cam_1')}" in warnings[0]


def test_calibration_four_distortions_padded_and_ranges_read(tmp_path):
    text = calibration_text(2, replace=(0, "distortions", "distortions = [0.1, -0.2, 0.01, 0.02]"))
    text = text.replace('name = "c1"', 'name = "c1"\nd_min = 0.5\nd_max = 6.5')
    path = tmp_path / "cal.toml"
    path.write_text(text)
    rig = read_calibration(path)
    np.testing.assert_array_equal(rig.dist[0], [0.1, -0.2, 0.01, 0.02, 0.0])
    np.testing.assert_array_equal(rig.d_min, [0.0, 0.5])
    np.testing.assert_array_equal(rig.d_max, [np.inf, 6.5])
    np.testing.assert_array_equal(rig.t[1], [0, 0, 5])


BAD_CAMERA = [
    ("missing key", "translation", "", "missing key translation"),
    ("matrix shape", "matrix", "matrix = [[1000.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0]]",
     "matrix must be 3 rows"),
    ("matrix row shape", "matrix", "matrix = [[1000.0, 0.0], [0.0, 1000.0, 1024.0], [0, 0, 1]]",
     "matrix rows must be a list of 3 numbers"),
    ("matrix type", "matrix", 'matrix = "identity"', "matrix must be 3 rows"),
    ("nan translation", "translation", "translation = [0.0, nan, 5.0]",
     "translation must be finite"),
    ("inf matrix", "matrix", "matrix = [[inf, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0, 0, 1]]",
     "must be finite"),
    ("zero focal", "matrix", "matrix = [[0.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0, 0, 1]]",
     "fx, fy must be > 0"),
    ("negative focal", "matrix",
     "matrix = [[1000.0, 0.0, 1024.0], [0.0, -1000.0, 1024.0], [0, 0, 1]]", "fx, fy must be > 0"),
    ("bottom row", "matrix", "matrix = [[1000.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0, 0, 2]]",
     "[0, 0, 1]"),
    ("lower triangle", "matrix",
     "matrix = [[1000.0, 0.0, 1024.0], [3.0, 1000.0, 1024.0], [0, 0, 1]]", "[0, fy, cy]"),
    ("singular", "matrix", "matrix = [[1e-200, 0.0, 1.0], [0.0, 1e-200, 1.0], [0, 0, 1]]",
     "singular"),
    ("8 distortions", "distortions", "distortions = [0, 0, 0, 0, 0, 0, 0, 0]", "4 or 5"),
    ("3 distortions", "distortions", "distortions = [0, 0, 0]", "4 or 5"),
    ("string distortion", "distortions", 'distortions = [0, 0, 0, 0, "x"]', "5 numbers"),
    ("rotation matrix", "rotation", "rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
     "rotation (Rodrigues vector) must be a list of 3 numbers"),
    ("rotation 4", "rotation", "rotation = [0, 0, 0, 1]", "3 numbers"),
    ("bool translation", "translation", "translation = [true, 0.0, 5.0]", "3 numbers"),
    ("size zero", "size", "size = [0, 2048]", "two positive integers"),
    ("size float", "size", "size = [2048.0, 2048]", "two positive integers"),
    ("size three", "size", "size = [2048, 2048, 3]", "two positive integers"),
    ("d_min >= d_max", "translation", "translation = [0.0, 0.0, 5.0]\nd_min = 7.0\nd_max = 6.0",
     "d_min must be < d_max"),
    ("negative d_min", "translation", "translation = [0.0, 0.0, 5.0]\nd_min = -1.0",
     "d_min must be a finite number >= 0"),
    ("inf d_max", "translation", "translation = [0.0, 0.0, 5.0]\nd_max = inf",
     "d_max must be a finite number"),
]


@pytest.mark.parametrize("case,key,line,reason", BAD_CAMERA, ids=[c[0] for c in BAD_CAMERA])
def test_calibration_bad_camera(tmp_path, case, key, line, reason):
    text = calibration_text(3, replace=(1, key, line))
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    message = assert_names(err, path, line=header_line(text, "cam_1"), camera="c1")
    assert reason in message and "[cam_1]" in message


@pytest.mark.parametrize("name,reason", [('"a,b"', "contains ','"), ('" a"', "whitespace"),
                                         ('""', "must not be empty"), ("7", "must be a string"),
                                         ('"x;y"', "contains ';'")])
def test_calibration_bad_names(tmp_path, name, reason):
    text = calibration_text(2, replace=(1, "name", f"name = {name}"))
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    assert reason in assert_names(err, path, line=header_line(text, "cam_1"))


def test_calibration_duplicate_names_listed(tmp_path):
    text = calibration_text(4).replace('name = "c3"', 'name = "c1"')
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    message = assert_names(err, path, line=header_line(text, "cam_3"), camera="c1")
    assert "duplicate camera names" in message and "[cam_1], [cam_3]" in message


def test_calibration_toml_syntax_error_names_line(tmp_path):
    text = calibration_text(2).replace("rotation = [0.0, 0.0, 0.0]", "rotation = [0.0, 0.0 0.0]", 1)
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    bad_line = text.split("\n").index("rotation = [0.0, 0.0 0.0]") + 1
    assert "TOML syntax error" in assert_names(err, path, line=bad_line)
    # a table declared twice: TOML itself rejects it
    path.write_text(calibration_text(1) + "\n" + calibration_text(1))
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    assert "twice" in assert_names(err, path, line=9)


def test_calibration_inline_tables_named_by_their_line(tmp_path):
    cam = ('{{name = "{n}", size = [64, 48], matrix = [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]], '
           'distortions = [0, 0, 0, 0], rotation = [0, 0, 0], translation = [0, 0, {z}]}}')
    text = f"# rig\nb = {cam.format(n='B', z=1)}\na = {cam.format(n='A', z='nan')}\n"
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    assert "translation must be finite" in assert_names(err, path, line=3, camera="A")
    path.write_text(text.replace("nan", "2"))
    assert read_calibration(path).names == ("B", "A")


def test_calibration_file_level_errors(tmp_path):
    with pytest.raises(FormatError) as err:
        read_calibration(tmp_path / "nope.toml")
    assert "file not found" in assert_names(err, tmp_path / "nope.toml")
    path = tmp_path / "cal.toml"
    path.write_text("[metadata]\nadjusted = true\n")
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    assert "no camera tables" in assert_names(err, path)
    path.write_text('[[cam]]\nname = "a"\n')
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    assert "array of tables" in assert_names(err, path, line=1)
    path.write_bytes(b'[cam_0]\nname = "\xff"\n')
    with pytest.raises(FormatError) as err:
        read_calibration(path)
    assert "UTF-8" in assert_names(err, path, line=2)


def test_calibration_writer_refuses_what_the_reader_rejects(tmp_path, rng):
    rig = make_rig(3, rng)
    bad = Rig(rig.names, rig.size, rig.K, rig.dist, rig.R, rig.t * np.nan)
    path = tmp_path / "cal.toml"
    with pytest.raises(ValueError, match="translation must be finite"):
        write_calibration(path, bad)
    assert not path.exists() and list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------
# Centroids: round trips

@pytest.mark.parametrize("suffix", [".csv", ".dmcb"])
def test_centroids_round_trip(tmp_path, rng, rig, suffix, block_bytes):
    frames = random_centroid_frames(rng, len(rig), 40)
    path = tmp_path / f"c{suffix}"
    write_centroids(path, rig.names, frames)
    got = list(iter_centroids(path, rig))
    assert_same_frames(got, frames)
    assert count_frames(path) == 40
    assert not got[0].uv.flags.writeable and not got[0].cam.flags.writeable


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=2, max_size=40)
       .filter(lambda v: len(v) % 2 == 0))
def test_centroids_csv_floats_round_trip_exactly(tmp_path, rig, values):
    """Any finite float64 (subnormals, -0.0, 1e308) survives the CSV text bit for bit."""
    uv = np.array(values).reshape(-1, 2)
    path = tmp_path / "h.csv"
    with CentroidWriter(path, rig.names) as out:
        out.write(0, np.arange(len(uv)) % len(rig), uv)
    (frame,) = iter_centroids(path, rig)
    assert frame.uv.tobytes() == uv.tobytes()


def test_centroids_empty_frames_binary_only(tmp_path, rng, rig):
    frames = random_centroid_frames(rng, len(rig), 6, empty=(0, 3, 5))
    write_centroids(tmp_path / "c.dmcb", rig.names, frames)
    write_centroids(tmp_path / "c.csv", rig.names, frames)
    binary = list(iter_centroids(tmp_path / "c.dmcb", rig))
    assert_same_frames(binary, frames)
    assert [len(f) for f in binary].count(0) == 3 and binary[0].uv.shape == (0, 2)
    assert_same_frames(list(iter_centroids(tmp_path / "c.csv", rig)),
                       [f for f in frames if len(f)])


def test_centroids_indices_follow_the_rig_not_the_file(tmp_path, rng, rig):
    """The file's camera names are mapped onto the rig's indices (any order, any subset)."""
    file_names = [rig.names[i] for i in (4, 2, 0)]
    cam = np.array([0, 1, 2, 0], dtype=np.int32)
    uv = rng.uniform(0, 2048, (4, 2))
    for suffix in (".csv", ".dmcb"):
        path = tmp_path / f"c{suffix}"
        with CentroidWriter(path, file_names) as out:
            out.write(3, cam, uv)
        (frame,) = iter_centroids(path, rig)
        np.testing.assert_array_equal(frame.cam, [4, 2, 0, 4])
        assert np.array_equal(frame.uv, uv)


def test_centroids_detected_by_magic_not_extension(tmp_path, rng, rig):
    frames = random_centroid_frames(rng, len(rig), 3)
    write_centroids(tmp_path / "c.dmcb", rig.names, frames)
    os.rename(tmp_path / "c.dmcb", tmp_path / "capture.csv")
    assert (tmp_path / "capture.csv").read_bytes().startswith(BINARY_MAGIC)
    assert_same_frames(list(iter_centroids(tmp_path / "capture.csv", rig)), frames)
    write_centroids(tmp_path / "plain.txt", rig.names, frames)
    assert (tmp_path / "plain.txt").read_text().startswith("frame,camera,x,y\n")
    assert_same_frames(list(iter_centroids(tmp_path / "plain.txt", rig)), frames)


def test_centroids_csv_tolerances(tmp_path, rig, block_bytes):
    """Extra columns, CRLF, blank lines, a BOM, spaces around fields and leading zeros."""
    text = ("\ufeffframe,camera,x,y,radius,quality\r\n"
            "7,cam_001,1.5,2.5,3,good\r\n"
            "\r\n"
            "07, cam_003 , 10,-20.25,4,ok\r\n"
            "8,cam_000,1e3,2E-3,1,bad\r\n"
            + "0" * 60 + "9,cam_002,0,0,0,long frame field\r\n")
    path = tmp_path / "c.csv"
    path.write_bytes(text.encode())
    got = list(iter_centroids(path, rig))
    assert [g.frame for g in got] == [7, 8, 9]
    np.testing.assert_array_equal(got[0].cam, [1, 3])
    np.testing.assert_array_equal(got[0].uv, [[1.5, 2.5], [10, -20.25]])
    np.testing.assert_array_equal(got[1].uv, [[1000.0, 0.002]])
    assert count_frames(path) == 3


def test_centroids_header_only_is_zero_frames(tmp_path, rig):
    path = tmp_path / "c.csv"
    path.write_text("frame,camera,x,y\n")
    assert list(iter_centroids(path, rig)) == []
    assert count_frames(path) == 0
    with CentroidWriter(tmp_path / "e.dmcb", rig.names):
        pass
    assert list(iter_centroids(tmp_path / "e.dmcb", rig)) == []
    assert count_frames(tmp_path / "e.dmcb") == 0


def test_frame_spanning_many_blocks(tmp_path, rng, rig, monkeypatch):
    monkeypatch.setattr(tables_mod, "_BLOCK_BYTES", 100)
    frames = [CentroidFrame(f, rng.integers(0, 5, 300).astype(np.int32),
                            rng.uniform(0, 2048, (300, 2))) for f in (5, 2, 9)]
    write_centroids(tmp_path / "c.csv", rig.names, frames)
    assert_same_frames(list(iter_centroids(tmp_path / "c.csv", rig)), frames)


# ------------------------------------------------------------------------------------------------
# Centroids: streaming

def test_reader_is_lazy_bad_row_after_good_frames(tmp_path, rig, block_bytes):
    rows = [f"{f},cam_00{f % 5},{f}.5,2" for f in range(6) for _ in range(3)]
    rows.append("6,cam_000,oops,2")
    path = tmp_path / "c.csv"
    path.write_text("frame,camera,x,y\n" + "\n".join(rows) + "\n")
    it = iter_centroids(path, rig)
    got = []
    with pytest.raises(FormatError) as err:
        for frame in it:
            got.append(frame.frame)
    assert got == [0, 1, 2, 3, 4, 5]   # every complete frame came before the error
    assert "x is not a number: 'oops'" in assert_names(err, path, line=20, frame=6,
                                                        camera="cam_000")


def test_reader_streams_without_reading_the_whole_file(tmp_path, rng, rig, monkeypatch):
    """Damage the end of the file after the first frame was read: a streaming reader sees it."""
    monkeypatch.setattr(tables_mod, "_BLOCK_BYTES", 4096)
    frames = random_centroid_frames(rng, len(rig), 400)
    path = tmp_path / "c.csv"
    write_centroids(path, rig.names, frames)
    it = iter_centroids(path, rig)
    assert next(it).frame == frames[0].frame
    data = path.read_bytes()
    with open(path, "r+b") as f:   # same inode: the open reader sees the change
        f.seek(data.rindex(b"\n", 0, len(data) - 1) + 1)
        f.write(b"x" * (len(data) - f.tell() - 1))
    with pytest.raises(FormatError) as err:
        for _ in it:
            pass
    assert_names(err, path, line=data.count(b"\n"))


def test_binary_reader_streams(tmp_path, rng, rig):
    frames = random_centroid_frames(rng, len(rig), 50)
    path = tmp_path / "c.dmcb"
    write_centroids(path, rig.names, frames)
    it = iter_centroids(path, rig)
    assert next(it).frame == frames[0].frame
    with open(path, "r+b") as f:   # corrupt the last record's payload while the reader runs
        f.seek(os.path.getsize(path) - 40)
        f.write(b"\xff\xff\xff\xff")
    with pytest.raises(FormatError) as err:
        for _ in it:
            pass
    assert "CRC mismatch" in assert_names(err, path, frame=frames[-1].frame)


# ------------------------------------------------------------------------------------------------
# Centroids: bad CSV input

HEAD = "frame,camera,x,y\n"
BAD_CSV = [
    # (id, text after the header, line, frame, camera, reason)
    ("field count", "0,cam_000,1,2\n0,cam_001,1\n", 3, 0, "cam_001", "expected 4 fields"),
    ("too many fields", "0,cam_000,1,2\n0,cam_001,1,2,3\n", 3, 0, "cam_001", "got 5"),
    ("float frame", "0,cam_000,1,2\n1.5,cam_001,1,2\n", 3, None, "cam_001",
     "frame must be a non-negative integer, got '1.5'"),
    ("negative frame", "-1,cam_000,1,2\n", 2, None, "cam_000", "non-negative integer, got '-1'"),
    ("empty frame", "0,cam_000,1,2\n,cam_000,1,2\n", 3, None, "cam_000", "non-negative"),
    ("unknown camera", "0,cam_000,1,2\n0,cam_042,1,2\n", 3, 0, "cam_042", "unknown camera"),
    ("nan x", "0,cam_000,1,2\n1,cam_002,nan,2\n", 3, 1, "cam_002", "x must be finite"),
    ("inf y", "0,cam_000,1,2\n1,cam_002,1,-inf\n", 3, 1, "cam_002", "y must be finite"),
    ("overflow y", "0,cam_000,1,1e999\n", 2, 0, "cam_000", "y must be finite"),
    ("text y", "0,cam_000,1,2\n0,cam_001,1,two\n", 3, 0, "cam_001", "y is not a number: 'two'"),
    ("empty x", "0,cam_000,,2\n", 2, 0, "cam_000", "x is not a number"),
    ("not contiguous", "0,cam_000,1,2\n1,cam_000,1,2\n0,cam_001,1,2\n", 4, 0, "cam_001",
     "rows of frame 0 are not contiguous"),
    ("NUL", "0,cam_000,1,2\n0,cam_001,1\x00,2\n", 3, 0, "cam_001", "NUL"),
    ("blank-ish line", "0,cam_000,1,2\n   \n", 3, None, None, "expected 4 fields"),
]


@pytest.mark.parametrize("case,body,line,frame,camera,reason", BAD_CSV,
                         ids=[c[0] for c in BAD_CSV])
def test_centroids_bad_csv(tmp_path, rig, block_bytes, case, body, line, frame, camera, reason):
    path = tmp_path / "c.csv"
    path.write_text(HEAD + body)
    with pytest.raises(FormatError) as err:
        list(iter_centroids(path, rig))
    assert reason in assert_names(err, path, line=line, frame=frame, camera=camera)


def test_centroids_bad_line_number_after_many_blocks(tmp_path, rig, block_bytes):
    rows = [f"{f},cam_001,{f},1" for f in range(500)]
    rows[377] = "377,cam_001,1,2,3"
    path = tmp_path / "c.csv"
    path.write_text(HEAD + "\n\n".join(rows) + "\n")   # blank lines between rows
    with pytest.raises(FormatError) as err:
        list(iter_centroids(path, rig))
    assert_names(err, path, line=2 + 2 * 377, frame=377, camera="cam_001")


@pytest.mark.parametrize("text,reason", [
    ("", "empty file"),
    ("frame,cam,x,y\n0,cam_000,1,2\n", "expected the header 'frame,camera,x,y'"),
    ("camera,frame,x,y\n", "expected the header"),
    ("0,cam_000,1,2\n", "expected the header"),
    ("frame,camera,x\n", "expected the header"),
])
def test_centroids_bad_header(tmp_path, rig, text, reason):
    path = tmp_path / "c.csv"
    path.write_text(text)
    with pytest.raises(FormatError) as err:
        iter_centroids(path, rig)   # the header is checked before the first frame is asked for
    assert reason in assert_names(err, path, line=1)


def test_centroids_missing_file(tmp_path, rig):
    for call in (lambda p: iter_centroids(p, rig), count_frames):
        with pytest.raises(FormatError) as err:
            call(tmp_path / "none.csv")
        assert "file not found" in assert_names(err, tmp_path / "none.csv")
    with pytest.raises(FormatError) as err:
        iter_centroids(tmp_path, rig)
    assert "directory" in one_line(err)


# ------------------------------------------------------------------------------------------------
# Centroids: bad binary input

def binary_file(tmp_path, rig, rng, n=4):
    frames = random_centroid_frames(rng, len(rig), n)
    path = tmp_path / "c.dmcb"
    write_centroids(path, rig.names, frames)
    return path, frames, path.read_bytes()


def test_binary_every_truncation_is_detected(tmp_path, rng, rig):
    path, frames, data = binary_file(tmp_path, rig, rng)
    for cut in range(len(data)):
        path.write_bytes(data[:cut])
        with pytest.raises(FormatError) as err:
            list(iter_centroids(path, rig))
        message = one_line(err)
        assert str(path) in message
        if cut > 8:
            assert "truncated" in message, (cut, message)


def test_binary_truncation_reports_the_frame(tmp_path, rng, rig):
    path, frames, data = binary_file(tmp_path, rig, rng)
    path.write_bytes(data[:-16])   # exactly the end marker is missing
    got = []
    with pytest.raises(FormatError) as err:
        for f in iter_centroids(path, rig):
            got.append(f.frame)
    assert got == [f.frame for f in frames]
    assert "end marker is missing" in assert_names(err, path, frame=frames[-1].frame)
    path.write_bytes(data[:-30])   # inside the last record
    with pytest.raises(FormatError) as err:
        list(iter_centroids(path, rig))
    assert "truncated" in assert_names(err, path, frame=frames[-1].frame)
    with pytest.raises(FormatError, match="end marker"):
        count_frames(path)


def test_binary_every_byte_flip_is_detected(tmp_path, rng, rig):
    path, frames, data = binary_file(tmp_path, rig, rng, n=3)
    for i in range(len(data)):
        damaged = bytearray(data)
        damaged[i] ^= 0x5A
        path.write_bytes(bytes(damaged))
        with pytest.raises(FormatError) as err:
            list(iter_centroids(path, rig))
        one_line(err)


def test_binary_corrupt_record_names_frame(tmp_path, rng, rig):
    path, frames, data = binary_file(tmp_path, rig, rng)
    header = 8 + 2 + 2 + 4 + sum(2 + len(n) for n in rig.names) + 4
    second = header + 12 + 18 * len(frames[0]) + 4
    damaged = bytearray(data)
    damaged[second + 12 + 3] ^= 1   # a camera index of the second frame
    path.write_bytes(bytes(damaged))
    got = []
    with pytest.raises(FormatError) as err:
        for f in iter_centroids(path, rig):
            got.append(f.frame)
    assert got == [frames[0].frame]
    assert "CRC mismatch" in assert_names(err, path, frame=frames[1].frame)


def raw_binary(names, records, end=None, version=1):
    """A binary centroid file built by hand: records = [(frame, cam u16 list, xy list)]."""
    head = bytearray(struct.pack("<8sHHI", BINARY_MAGIC, version, 0, len(names)))
    for n in names:
        head += struct.pack("<H", len(n.encode())) + n.encode()
    out = bytearray(head + struct.pack("<I", zlib.crc32(head)))
    for frame, cam, xy in records:
        rec = struct.pack("<qI", frame, len(cam)) + np.array(cam, "<u2").tobytes()
        rec += np.array(xy, "<f8").tobytes()
        out += rec + struct.pack("<I", zlib.crc32(rec))
    tail = struct.pack("<qI", len(records) if end is None else end, 0xFFFFFFFF)
    return bytes(out + tail + struct.pack("<I", zlib.crc32(tail)))


@pytest.mark.parametrize("case,names,records,kw,frame,camera,reason", [
    ("nan", ["cam_000", "cam_001"], [(0, [0], [1, 2]), (1, [0, 1], [1, 2, np.nan, 3])], {},
     1, "cam_001", "must be finite"),
    ("camera index", ["cam_000"], [(0, [1], [1, 2])], {}, 0, None, "camera index 1 out of range"),
    ("negative frame", ["cam_000"], [(-3, [0], [1, 2])], {}, -3, None, "negative frame"),
    ("repeated frame", ["cam_000"], [(2, [0], [1, 2]), (3, [], []), (2, [0], [1, 2])], {}, 2,
     None, "appears twice"),
    ("end count", ["cam_000"], [(0, [0], [1, 2])], {"end": 5}, 0, None, "counts 5 frames"),
    ("unknown camera", ["cam_000", "cam_777"], [], {}, None, "cam_777", "not in the calibration"),
    ("duplicate camera", ["cam_000", "cam_000"], [], {}, None, "cam_000", "duplicate camera"),
    ("version", ["cam_000"], [], {"version": 9}, None, None, "version 9 is not supported"),
])
def test_binary_bad_content(tmp_path, rig, case, names, records, kw, frame, camera, reason):
    path = tmp_path / "c.dmcb"
    path.write_bytes(raw_binary(names, records, **kw))
    with pytest.raises(FormatError) as err:
        list(iter_centroids(path, rig))
    assert reason in assert_names(err, path, frame=frame, camera=camera)


def test_binary_data_after_end_marker(tmp_path, rig):
    path = tmp_path / "c.dmcb"
    path.write_bytes(raw_binary(["cam_000"], [(0, [0], [1, 2])]) + b"\x00")
    with pytest.raises(FormatError, match="after the end marker"):
        list(iter_centroids(path, rig))


# ------------------------------------------------------------------------------------------------
# Writers: atomicity and argument checks

@pytest.mark.parametrize("make", [
    lambda p, names: CentroidWriter(p.with_suffix(".csv"), names),
    lambda p, names: CentroidWriter(p.with_suffix(".dmcb"), names),
    lambda p, names: TruthWriter(p.with_suffix(".csv")),
    lambda p, names: ReconWriter(p.with_suffix(".csv"), with_cameras=True),
], ids=["centroids-csv", "centroids-binary", "truth", "recon"])
def test_writer_exception_leaves_no_file(tmp_path, rig, make):
    with pytest.raises(RuntimeError):
        with make(tmp_path / "out", rig.names) as out:
            target = out.path
            assert list(tmp_path.iterdir()) != []   # something is being written...
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []           # ...and nothing remains, final name or temp
    # an existing file with the final name is left untouched by a failed rewrite
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with make(tmp_path / "out", rig.names):
            raise RuntimeError("boom")
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]


def test_writer_final_name_appears_only_on_close(tmp_path, rng, rig):
    path = tmp_path / "c.csv"
    out = CentroidWriter(path, rig.names)
    out.write(0, [1], [[1.0, 2.0]])
    assert not path.exists()
    out.close()
    assert path.exists() and [p.name for p in tmp_path.iterdir()] == ["c.csv"]
    with pytest.raises(ValueError, match="closed"):
        out.write(1, [1], [[1.0, 2.0]])


def test_writer_unwritable_destination(tmp_path, rig):
    with pytest.raises(DistmocapError) as err:
        CentroidWriter(tmp_path / "missing" / "c.csv", rig.names)
    assert "cannot write" in one_line(err) and "missing" in one_line(err)
    with pytest.raises(DistmocapError, match="is a directory"):
        TruthWriter(tmp_path)
    with pytest.raises(DistmocapError, match="cannot write"):
        write_calibration(tmp_path / "missing" / "cal.toml", make_rig(2, np.random.default_rng(0)))


def test_centroid_writer_argument_checks(tmp_path, rig):
    with CentroidWriter(tmp_path / "c.dmcb", rig.names) as out:
        out.write(0, [0], [[1.0, 2.0]])
        with pytest.raises(ValueError, match="already written"):
            out.write(0, [1], [[1.0, 2.0]])
        with pytest.raises(ValueError, match="cam indices"):
            out.write(1, [len(rig)], [[1.0, 2.0]])
        with pytest.raises(ValueError, match="finite"):
            out.write(2, [0], [[np.nan, 2.0]])
        with pytest.raises(ValueError, match=r"uv must be \(2, 2\)"):
            out.write(3, [0, 1], [[1.0, 2.0]])
        with pytest.raises(ValueError, match="frame must be >= 0"):
            out.write(-1, [0], [[1.0, 2.0]])
        with pytest.raises(ValueError, match="integer camera indices"):
            out.write(4, [0.5], [[1.0, 2.0]])
    assert [f.frame for f in iter_centroids(tmp_path / "c.dmcb", rig)] == [0]
    with pytest.raises(ValueError, match="contains ','"):
        CentroidWriter(tmp_path / "x.csv", ["a,b"])
    with pytest.raises(ValueError, match="unique"):
        CentroidWriter(tmp_path / "x.csv", ["a", "a"])


# ------------------------------------------------------------------------------------------------
# Ground truth

def random_truth(rng, n_frames):
    out = []
    for f in range(n_frames):
        m = 0 if f % 4 == 2 else int(rng.integers(1, 12))
        markers = rng.choice(40, m, replace=False)
        out.append(TruthFrame(f * 2, [f"subject{i // 10}:m{i}" for i in markers],
                              rng.normal(0, 3, (m, 3)), rng.integers(0, 20, m)))
    return out


def test_truth_round_trip(tmp_path, rng, block_bytes):
    frames = random_truth(rng, 20)
    path = tmp_path / "truth.csv"
    with TruthWriter(path) as out:
        for f in frames:
            out.write(f)
    assert path.read_text().startswith("frame,marker,x,y,z,n_views\n")
    got = list(iter_truth(path))
    want = [f for f in frames if len(f)]   # a frame without markers has no rows
    assert [g.frame for g in got] == [w.frame for w in want]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.marker, w.marker)
        assert np.array_equal(g.X, w.X) and g.X.dtype == np.float64
        np.testing.assert_array_equal(g.n_views, w.n_views)
        assert g.n_views.dtype == np.int64 and not g.X.flags.writeable


@pytest.mark.parametrize("body,line,frame,reason", [
    ("0,m1,1,2,3,4\n0,m2,1,2,3,-1\n", 3, 0, "n_views must be a non-negative integer, got '-1'"),
    ("0,m1,1,2,3,4\n0,m2,1,2,3,2.5\n", 3, 0, "n_views must be a non-negative integer"),
    ("0,m1,1,2,nan,4\n", 2, 0, "z must be finite"),
    ("0,m1,1,2,3,4\n0,,1,2,3,4\n", 3, 0, "marker is empty"),
    ("0,m1,1,2,3,4\n0,m2,1,2,3,4\n0,m1,5,5,5,4\n", 4, 0, "marker 'm1' appears twice"),
    ("0,m1,1,2,3,4\n1,m1,1,2,3,4\n0,m2,1,2,3,4\n", 4, 0, "not contiguous"),
    ("0,m1,1,2,3\n", 2, 0, "expected 6 fields"),
    ("x,m1,1,2,3,4\n", 2, None, "frame must be a non-negative integer"),
])
def test_truth_bad_input(tmp_path, block_bytes, body, line, frame, reason):
    path = tmp_path / "truth.csv"
    path.write_text("frame,marker,x,y,z,n_views\n" + body)
    with pytest.raises(FormatError) as err:
        list(iter_truth(path))
    assert reason in assert_names(err, path, line=line, frame=frame)


def test_truth_header_and_writer_checks(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_text("frame,marker,x,y,z\n")
    with pytest.raises(FormatError) as err:
        iter_truth(path)
    assert "frame,marker,x,y,z,n_views" in assert_names(err, path, line=1)
    with TruthWriter(tmp_path / "t.csv") as out:
        with pytest.raises(ValueError, match="unique"):
            out.write(TruthFrame(0, ["a", "a"], np.zeros((2, 3)), [1, 1]))
        with pytest.raises(ValueError, match="contains ','"):
            out.write(TruthFrame(0, ["a,b"], np.zeros((1, 3)), [1]))
        with pytest.raises(ValueError, match=r"X must be \(1, 3\)"):
            TruthFrame(0, ["a"], np.zeros((1, 2)), [1])


# ------------------------------------------------------------------------------------------------
# Reconstruction

def random_recon(rng, n_frames, names):
    out = []
    for f in range(n_frames):
        n = 0 if f == 3 else int(rng.integers(1, 10))
        n_rays = rng.integers(2, 6, n)
        cameras = tuple(tuple(rng.choice(names, k, replace=False).tolist()) for k in n_rays)
        out.append(ReconFrame(100 + f, rng.normal(0, 3, (n, 3)), n_rays,
                              rng.exponential(0.3, n), cameras))
    return out


@pytest.mark.parametrize("with_cameras", [False, True])
def test_recon_round_trip(tmp_path, rng, rig, with_cameras, block_bytes):
    frames = random_recon(rng, 12, list(rig.names))
    path = tmp_path / "recon.csv"
    with ReconWriter(path, with_cameras=with_cameras) as out:
        for f in frames:
            out.write(f)
    header = path.read_text().split("\n")[0]
    assert header == "frame,x,y,z,n_rays,residual_px" + (",cameras" if with_cameras else "")
    got = list(iter_recon(path))
    want = [f for f in frames if len(f)]
    assert [g.frame for g in got] == [w.frame for w in want]
    for g, w in zip(got, want):
        assert np.array_equal(g.X, w.X) and np.array_equal(g.residual_px, w.residual_px)
        np.testing.assert_array_equal(g.n_rays, w.n_rays)
        assert g.cameras == (w.cameras if with_cameras else None)


def test_recon_cameras_column_parsing(tmp_path):
    path = tmp_path / "recon.csv"
    path.write_text("frame,x,y,z,n_rays,residual_px,cameras,note\n"
                    "4,1,2,3,2,0.5, a ; b ,x\n"
                    "4,1,2,3,0,0,,y\n")
    (frame,) = iter_recon(path)
    assert frame.cameras == (("a", "b"), ())
    np.testing.assert_array_equal(frame.n_rays, [2, 0])


@pytest.mark.parametrize("body,line,reason", [
    ("0,1,2,3,2,-0.5\n", 2, "residual_px must be >= 0"),
    ("0,1,2,3,2,nan\n", 2, "residual_px must be finite"),
    ("0,1,2,3,2.0,0.5\n", 2, "n_rays must be a non-negative integer"),
    ("0,1,2,3,2,0.5\n0,1,inf,3,2,0.5\n", 3, "y must be finite"),
    ("0,1,2,3,2,0.5\n1,1,2,3,2,0.5\n0,1,2,3,2,0.5\n", 4, "not contiguous"),
])
def test_recon_bad_input(tmp_path, block_bytes, body, line, reason):
    path = tmp_path / "recon.csv"
    path.write_text("frame,x,y,z,n_rays,residual_px\n" + body)
    with pytest.raises(FormatError) as err:
        list(iter_recon(path))
    assert reason in assert_names(err, path, line=line)
    path.write_text("frame,x,y,z,n_rays,residual_px,cameras\n0,1,2,3,2,0.5,a;;b\n")
    with pytest.raises(FormatError) as err:
        list(iter_recon(path))
    assert "empty camera name" in assert_names(err, path, line=2, frame=0)


def test_recon_writer_checks(tmp_path):
    frame = ReconFrame(0, np.zeros((1, 3)), [2], [0.1])
    assert frame.cameras is None
    with ReconWriter(tmp_path / "r.csv", with_cameras=True) as out:
        with pytest.raises(ValueError, match="has no cameras"):
            out.write(frame)
        out.write(ReconFrame(0, np.zeros((1, 3)), [2], [0.1], (("a", "b"),)))
        with pytest.raises(ValueError, match="already written"):
            out.write(ReconFrame(0, np.zeros((1, 3)), [2], [0.1], (("a", "b"),)))
    with pytest.raises(ValueError, match="must hold 1 tuples"):
        ReconFrame(0, np.zeros((1, 3)), [2], [0.1], ())
    with ReconWriter(tmp_path / "r2.csv") as out:
        with pytest.raises(ValueError, match="finite"):
            out.write(ReconFrame(0, [[np.nan, 0, 0]], [2], [0.1]))
