"""`distmocap batch` on a 2-worker dask LocalCluster on 127.0.0.1: outputs identical to
one-process runs, whole captures and chunks alike; a failing capture named, the others done."""

from __future__ import annotations

import csv
import json
import shutil

import pytest
from click.testing import CliRunner

from conftest import ring_scene_toml
from distmocap.batch import find_captures, plan_tasks
from distmocap.cli import EXIT_USER_ERROR, main
from distmocap.errors import ConfigError

pytest.importorskip("distributed")


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def points_and_statuses(folder):
    """The points file and the frame log without its timing column."""
    with open(folder / "recon.frames.csv", newline="") as fh:
        log = [(r["frame"], r["status"], r["n_centroids"], r["n_points"], r["reason"])
               for r in csv.DictReader(fh)]
    return (folder / "recon.csv").read_bytes(), log


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Two captures (one with a gap of frames), and their one-process reconstructions."""
    d = tmp_path_factory.mktemp("archive")
    for k, frames in ((1, 9), (2, 7)):
        (d / f"s{k}.toml").write_text(ring_scene_toml(frames=frames, seed=k, cameras=8,
                                                      noise_px=0.2))
        r = invoke("generate", "--config", d / f"s{k}.toml", "--out", d / "caps" / f"take{k}")
        assert r.exit_code == 0, r.output
    # take1 lacks frames 4 and 5: the frame log says "empty", chunk boundaries or not
    cen = d / "caps" / "take1" / "centroids.csv"
    lines = cen.read_text().splitlines(keepends=True)
    cen.write_text("".join(l for l in lines if l.split(",")[0] not in ("4", "5")))
    for k in (1, 2):
        cap = d / "caps" / f"take{k}"
        (d / "one" / f"take{k}").mkdir(parents=True)
        r = invoke("reconstruct", "--calibration", cap / "calibration.toml", "--centroids",
                   cap / "centroids.csv", "--out", d / "one" / f"take{k}" / "recon.csv",
                   "--quiet")
        assert r.exit_code == 0, r.output
    return d


@pytest.mark.parametrize("chunk", [None, 2], ids=["whole", "chunks-of-2"])
def test_batch_outputs_are_those_of_one_process_runs(archive, tmp_path, chunk):
    out = tmp_path / "out"
    r = invoke("batch", archive / "caps" / "take*", "--out", out, "--workers", 2,
               *(["--chunk-frames", chunk] if chunk else []))
    assert r.exit_code == 0, r.output
    for k in (1, 2):
        assert points_and_statuses(out / f"take{k}") == \
            points_and_statuses(archive / "one" / f"take{k}")
        summary = json.loads((out / f"take{k}" / "summary.json").read_text())
        assert summary["chunks"] == (1 if not chunk else -(-7 // chunk))  # 7 frames in each file
        assert summary["evaluation"]["frames"] == (9 if k == 1 else 7)
        assert not (out / f"take{k}" / "parts").exists()
    log = points_and_statuses(out / "take1")[1]
    assert [s for f, s, *_ in log if f in ("4", "5")] == ["empty", "empty"]
    table = r.output.splitlines()
    assert any(line.startswith("take1") and line.endswith("ok") for line in table)


def test_a_failing_capture_is_named_and_the_others_finish(archive, tmp_path):
    caps = tmp_path / "caps"
    shutil.copytree(archive / "caps", caps)
    bad = caps / "take2" / "centroids.csv"
    text = bad.read_text().splitlines(keepends=True)
    text[5] = "3,nosuchcamera,1.0,2.0\n"
    bad.write_text("".join(text))
    r = invoke("batch", caps / "take1", caps / "take2", "--out", tmp_path / "out",
               "--workers", 2, "--json")
    assert r.exit_code == EXIT_USER_ERROR
    rows = {row["name"]: row for row in json.loads(r.stdout)}
    assert rows["take1"]["error"] is None and rows["take1"]["ok"] == 7
    assert "nosuchcamera" in rows["take2"]["error"] and "line 6" in rows["take2"]["error"]
    assert r.stderr.strip().splitlines() == ["distmocap batch: error: 1 of 2 captures failed: "
                                             "take2"]


def test_captures_and_tasks_are_found_and_split(archive, tmp_path):
    caps = find_captures([archive / "caps" / "take*"])
    assert [c.name for c in caps] == ["take1", "take2"]
    assert caps[0].truth is not None
    tasks = plan_tasks(caps, tmp_path, chunk_frames=3)
    assert [(t.start, t.stop) for t in tasks["take1"]] == [(0, 3), (3, 6), (6, None)]
    assert [(t.start, t.stop) for t in tasks["take2"]] == [(0, 3), (3, 6), (6, None)]
    for bad, needle in [([tmp_path / "nothing*"], "no capture matches"),
                        ([tmp_path / "missing"], "capture not found"),
                        ([archive / "caps" / "take1", archive / "caps" / "take1"],
                         "two captures are named 'take1'")]:
        with pytest.raises(ConfigError, match=needle):
            find_captures(bad)


def test_batch_refuses_what_it_cannot_do_in_one_line(archive, tmp_path):
    for text, extra, needle in [
        ('[run]\nmode = "distributed"\n', (), "the distributed mode is the live ZeroMQ runtime"),
        ("[tracking]\nenabled = true\n", ("--chunk-frames", 3), "trajectories link frames"),
        ("seed = 3\n", (), "a batch config holds job tables only"),
    ]:
        cfg = tmp_path / "job.toml"
        cfg.write_text(text)
        r = invoke("batch", archive / "caps" / "take1", "--config", cfg, "--out",
                   tmp_path / "o", *extra)
        assert r.exit_code == EXIT_USER_ERROR, r.output
        assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
