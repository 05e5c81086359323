"""End-to-end tests of the `distmocap` command line (docs/cli.md, design/contracts.md).

Most tests drive the click group in-process with `click.testing.CliRunner`; a few run the real
``distmocap`` console script in a subprocess to check exit codes, signals and that no Python
traceback ever reaches a user. Every scene here is tiny (a 5 x 5 x 3 m room, 8 cameras on a wall
ring, one person, 3 frames) so that the whole file runs in seconds.
"""

from __future__ import annotations

import copy
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest
import tomli_w
from click.testing import CliRunner

import distmocap
from conftest import ring_scene_toml
from distmocap.cli import EXIT_INTERNAL_ERROR, EXIT_INTERRUPTED, EXIT_USER_ERROR, main

TINY_SCENE = ring_scene_toml()

GENERATED = ("calibration.toml", "centroids.csv", "truth.csv")
EVALUATE_KEYS = {"truth", "reconstructable", "found", "missed", "ghosts", "rms_mm"}


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def invoke(*args):
    """Run the click group in-process; stdout and stderr are kept apart."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def assert_ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    assert "Traceback" not in result.output
    return result


def stderr_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def assert_user_error(result, command: str, *needles: str, code: int = EXIT_USER_ERROR) -> str:
    """Exit `code`, exactly one line on stderr ('distmocap CMD: error: ...') holding `needles`,
    nothing on stdout, no traceback, no exception escaping the command."""
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    assert result.exit_code == code, (result.exit_code, result.output)
    lines = stderr_lines(result.stderr)
    assert len(lines) == 1, lines
    line = lines[0]
    assert "Traceback" not in result.output
    assert line.startswith(f"distmocap {command}: error: "), line
    for needle in needles:
        assert needle in line, (needle, line)
    return line


def assert_usage_error(result, option: str):
    """A bad command-line value: click's usage error (exit 2) naming the option, no traceback."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    last = stderr_lines(result.stderr)[-1]
    assert last.startswith("Error:") and option in last, last


def write_config(path: Path, text: str = TINY_SCENE, extra: str = "", replace=()) -> Path:
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + extra)
    return path


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def columns(path: Path, names) -> list[tuple]:
    return [tuple(r[n] for n in names) for r in read_csv(path)]


def leftovers(folder: Path) -> list[str]:
    """Hidden temporary files of the atomic writers."""
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith("."))


def header_line(text: str, table: str) -> int:
    return text.splitlines().index(f"[{table}]") + 1


def edit_calibration(src: Path, dst: Path, edit) -> tuple[Path, dict]:
    doc = tomllib.loads(src.read_text())
    doc = copy.deepcopy(doc)
    edit(doc)
    dst.write_text(tomli_w.dumps(doc))
    return dst, doc


def edit_centroids(src: Path, dst: Path, row: int, field: int, value: str):
    """Replace one field of data row `row` (0-based, negative from the end); returns the file,
    the 1-based line number of that row and its fields."""
    lines = src.read_text().splitlines()
    index = row + 1 if row >= 0 else len(lines) + row
    fields = lines[index].split(",")
    fields[field] = value
    lines[index] = ",".join(fields)
    dst.write_text("\n".join(lines) + "\n")
    return dst, index + 1, fields


def console_script() -> list[str]:
    """The installed ``distmocap`` entry point (beside this Python, else on PATH)."""
    exe = Path(sys.executable).parent / "distmocap"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("distmocap")
    if found is None:
        pytest.fail("the distmocap console script is not installed (pip install -e .)")
    return [found]


def run_script(*args, cwd=None, timeout=60):
    env = dict(os.environ)
    env.pop("PYTHONWARNINGS", None)
    return subprocess.run(console_script() + [str(a) for a in args], capture_output=True,
                          check=False, text=True, cwd=cwd, timeout=timeout, env=env)


# --------------------------------------------------------------------------------------------
# fixtures: one tiny generated capture and one reconstruction of it, shared by the module
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    base = tmp_path_factory.mktemp("tiny")
    cfg = write_config(base / "scene.toml")
    out = base / "gen"
    result = assert_ok(invoke("generate", "--config", cfg, "--out", out, "--json"))
    stats = json.loads(result.stdout)
    return SimpleNamespace(base=base, config=cfg, dir=out, stats=stats,
                           calibration=out / "calibration.toml",
                           centroids=out / "centroids.csv", truth=out / "truth.csv")


@pytest.fixture(scope="module")
def recon(tiny):
    out = tiny.base / "recon" / "out.csv"
    out.parent.mkdir()
    result = assert_ok(invoke("reconstruct", "--calibration", tiny.calibration,
                              "--centroids", tiny.centroids, "--out", out, "--json"))
    return SimpleNamespace(path=out, summary=json.loads(result.stdout))


def reconstruct_args(tiny, out, *more):
    return ("reconstruct", "--calibration", tiny.calibration, "--centroids", tiny.centroids,
            "--out", out, "--quiet", *more)


# --------------------------------------------------------------------------------------------
# generate
# --------------------------------------------------------------------------------------------


def test_generate_writes_files_and_prints_statistics(tiny, tmp_path):
    result = assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path / "g"))
    for name in GENERATED:
        assert (tmp_path / "g" / name).is_file(), name
    text = result.stdout
    for label in ("frames", "cameras", "views per marker", "centroids/camera", "centroids"):
        assert label in text, label
    assert "cameras            8" in text
    assert f"wrote {tmp_path / 'g'}" in text
    truth = read_csv(tmp_path / "g" / "truth.csv")
    assert sorted({int(r["frame"]) for r in truth}) == [0, 1, 2]
    cal = tomllib.loads((tmp_path / "g" / "calibration.toml").read_text())
    assert len([t for t in cal.values() if isinstance(t, dict) and "name" in t]) == 8


def test_generate_json_is_one_object_matching_the_files(tiny):
    s = tiny.stats
    assert s["frames"] == 3 and s["cameras"] == 8 and s["people"] == 1
    centroids = read_csv(tiny.centroids)
    truth = read_csv(tiny.truth)
    assert s["centroids"] == len(centroids)
    assert s["markers_total"] == len(truth)
    assert s["seen_3plus"] == sum(int(r["n_views"]) >= 3 for r in truth)
    assert s["spurious"] == 0 and s["dropped"] == 0


def test_generate_json_prints_nothing_else(tiny, tmp_path):
    result = assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path, "--json"))
    assert result.stdout.count("\n") == 1
    assert json.loads(result.stdout) == tiny.stats


def test_generate_quiet_prints_nothing(tiny, tmp_path):
    result = assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path, "--quiet"))
    assert result.stdout == ""
    assert (tmp_path / "centroids.csv").is_file()


def test_generate_is_deterministic(tiny, tmp_path):
    assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path / "a", "--quiet"))
    for name in GENERATED:
        assert (tmp_path / "a" / name).read_bytes() == (tiny.dir / name).read_bytes(), name


def test_generate_seed_override(tiny, tmp_path):
    assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path / "s3", "--seed", 3,
                     "--quiet"))
    assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path / "s4", "--seed", 4,
                     "--quiet"))
    # the config's own seed is 3: overriding with 3 changes nothing, 4 changes the scene
    assert (tmp_path / "s3" / "centroids.csv").read_bytes() == tiny.centroids.read_bytes()
    assert (tmp_path / "s4" / "calibration.toml").read_bytes() != tiny.calibration.read_bytes()
    assert (tmp_path / "s4" / "truth.csv").read_bytes() != tiny.truth.read_bytes()


def test_generate_frames_override(tiny, tmp_path):
    result = assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path,
                              "--frames", 2, "--json"))
    assert json.loads(result.stdout)["frames"] == 2
    assert sorted({int(r["frame"]) for r in read_csv(tmp_path / "truth.csv")}) == [0, 1]
    assert sorted({int(r["frame"]) for r in read_csv(tmp_path / "centroids.csv")}) == [0, 1]
    # frame f does not depend on how many frames were generated
    two = [r for r in read_csv(tiny.truth) if int(r["frame"]) < 2]
    assert read_csv(tmp_path / "truth.csv") == two


def test_generate_noise_override(tiny, tmp_path):
    assert_ok(invoke("generate", "--config", tiny.config, "--out", tmp_path, "--noise-px", 1.0,
                     "--quiet"))
    assert (tmp_path / "calibration.toml").read_bytes() == tiny.calibration.read_bytes()
    cols = ("frame", "marker", "x", "y", "z")
    assert columns(tmp_path / "truth.csv", cols) == columns(tiny.truth, cols)
    exact = {(r["frame"], r["camera"], r["x"], r["y"]) for r in read_csv(tiny.centroids)}
    noisy = {(r["frame"], r["camera"], r["x"], r["y"]) for r in read_csv(tmp_path /
                                                                         "centroids.csv")}
    assert len(noisy) > 0.9 * len(exact)
    assert not exact & noisy  # every coordinate moved


def test_generate_accepts_a_run_config(tiny, tmp_path):
    cfg = write_config(tmp_path / "run.toml", extra="\n[run]\nmode = \"centralized\"\n"
                       "[evaluation]\ntolerance_mm = 5.0\n")
    assert_ok(invoke("generate", "--config", cfg, "--out", tmp_path / "g", "--quiet"))
    assert (tmp_path / "g" / "centroids.csv").read_bytes() == tiny.centroids.read_bytes()


# --------------------------------------------------------------------------------------------
# reconstruct and evaluate
# --------------------------------------------------------------------------------------------


def test_reconstruct_csv_and_frame_log(tiny, recon):
    s = recon.summary
    assert (s["frames"], s["ok"], s["empty"], s["lost"]) == (3, 3, 0, 0)
    assert s["centroids"] == tiny.stats["centroids"]
    rows = read_csv(recon.path)
    assert s["points"] == len(rows) > 0
    assert list(rows[0]) == ["frame", "x", "y", "z", "n_rays", "residual_px", "cameras"]
    log = read_csv(recon.path.with_name("out.frames.csv"))
    assert list(log[0]) == ["frame", "status", "n_centroids", "n_points", "compute_ms", "reason",
                            "camera_error_px"]
    assert len({r["camera_error_px"] for r in log}) == 1 and float(log[0]["camera_error_px"]) > 0
    assert [int(r["frame"]) for r in log] == [0, 1, 2]
    assert {r["status"] for r in log} == {"ok"}
    assert sum(int(r["n_points"]) for r in log) == len(rows)
    assert sum(int(r["n_centroids"]) for r in log) == tiny.stats["centroids"]
    assert leftovers(recon.path.parent) == []


def test_reconstruct_prints_summary(tiny, tmp_path):
    out = tmp_path / "r.csv"
    result = assert_ok(invoke("reconstruct", "--calibration", tiny.calibration, "--centroids",
                              tiny.centroids, "--out", out))
    assert "frames: 3 (ok 3, empty 0, lost 0)" in result.stdout
    assert f"wrote {out}" in result.stdout


def test_evaluate_noise_free_scene_finds_everything(tiny, recon, tmp_path):
    per_frame = tmp_path / "frames.csv"
    result = assert_ok(invoke("evaluate", "--truth", tiny.truth, "--recon", recon.path,
                              "--json", "--per-frame", per_frame))
    ev = json.loads(result.stdout)
    assert EVALUATE_KEYS <= set(ev)
    assert ev["truth"] == tiny.stats["markers_total"]
    assert ev["reconstructable"] == tiny.stats["seen_3plus"]
    assert ev["missed"] == 0 and ev["ghosts"] == 0
    assert ev["found"] >= ev["reconstructable"]
    assert ev["rms_mm"] < 0.01
    rows = read_csv(per_frame)
    assert [int(r["frame"]) for r in rows] == [0, 1, 2]
    assert sum(int(r["missed"]) + int(r["ghosts"]) for r in rows) == 0


def test_evaluate_table_and_options(tiny, recon):
    result = assert_ok(invoke("evaluate", "--truth", tiny.truth, "--recon", recon.path))
    for label in ("truth markers", "reconstructable", "missed", "ghosts", "rms error"):
        assert label in result.stdout
    # every truth marker counts as reconstructable with --min-rays 1; those seen by fewer than
    # 3 cameras are not reconstructed, so they become missed
    ev = json.loads(assert_ok(invoke("evaluate", "--truth", tiny.truth, "--recon", recon.path,
                                     "--json", "--min-rays", 1)).stdout)
    seen_12 = tiny.stats["markers_total"] - tiny.stats["seen_3plus"]
    assert ev["reconstructable"] == tiny.stats["markers_total"]
    assert ev["missed"] == seen_12 > 0
    # --min-rays 5: only markers seen by 5 or more cameras count as reconstructable
    ev = json.loads(assert_ok(invoke("evaluate", "--truth", tiny.truth, "--recon", recon.path,
                                     "--json", "--min-rays", 5)).stdout)
    seen_5 = sum(int(r["n_views"]) >= 5 for r in read_csv(tiny.truth))
    assert ev["reconstructable"] == seen_5 < tiny.stats["seen_3plus"]
    assert ev["missed"] == 0 and ev["found"] == tiny.stats["seen_3plus"]


def test_reconstruct_c3d_and_evaluate(tiny, tmp_path):
    out = tmp_path / "out.c3d"
    result = assert_ok(invoke("reconstruct", "--calibration", tiny.calibration, "--centroids",
                              tiny.centroids, "--out", out, "--json", "--rate-hz", 50))
    s = json.loads(result.stdout)
    assert (s["frames"], s["ok"]) == (3, 3)
    assert out.is_file()
    log = read_csv(tmp_path / "out.frames.csv")
    assert [(int(r["frame"]), r["status"]) for r in log] == [(0, "ok"), (1, "ok"), (2, "ok")]
    # 8 cameras: beyond the C3D camera mask, so the contributions go to a sidecar
    assert len(read_csv(tmp_path / "out.cameras.csv")) == s["points"]
    ev = json.loads(assert_ok(invoke("evaluate", "--truth", tiny.truth, "--recon", out,
                                     "--json")).stdout)
    assert ev["missed"] == 0 and ev["ghosts"] == 0 and ev["rms_mm"] < 0.01
    assert leftovers(tmp_path) == []


def test_binary_centroid_stream(tiny, recon, tmp_path):
    cfg = write_config(tmp_path / "scene.toml", extra='\n[output]\ncentroid_format = "dmcb"\n')
    assert_ok(invoke("generate", "--config", cfg, "--out", tmp_path / "g", "--quiet"))
    stream = tmp_path / "g" / "centroids.dmcb"
    assert stream.is_file() and not (tmp_path / "g" / "centroids.csv").exists()
    out = tmp_path / "out.csv"
    s = json.loads(assert_ok(invoke("reconstruct", "--calibration", tmp_path / "g" /
                                    "calibration.toml", "--centroids", stream, "--out", out,
                                    "--json")).stdout)
    assert s["centroids"] == tiny.stats["centroids"]
    cols = ("frame", "x", "y", "z", "n_rays")
    assert columns(out, cols) == columns(recon.path, cols)
    # a truncated stream is a one-line error naming the file and the frame
    cut = tmp_path / "cut.dmcb"
    cut.write_bytes(stream.read_bytes()[:-40])
    assert_user_error(invoke(*reconstruct_args(tiny, tmp_path / "cut.csv")[:3], "--centroids",
                             cut, "--out", tmp_path / "cut.csv"), "reconstruct", str(cut))
    assert not (tmp_path / "cut.csv").exists()


def test_reconstruct_config_parameters_apply(tiny, tmp_path, recon):
    cfg = tmp_path / "recon.toml"
    cfg.write_text("[reconstruction]\nmin_rays_out = 6\n\n[evaluation]\ntolerance_mm = 3.0\n")
    out = tmp_path / "out.csv"
    assert_ok(invoke(*reconstruct_args(tiny, out, "--config", cfg)))
    rows = read_csv(out)
    assert rows and all(int(r["n_rays"]) >= 6 for r in rows)
    assert len(rows) < recon.summary["points"]


def test_reconstruct_gap_in_frames_is_logged_empty(tiny, tmp_path):
    src = tiny.centroids.read_text().splitlines()
    kept = [src[0]] + [line for line in src[1:] if not line.startswith("1,")]
    cen = tmp_path / "gap.csv"
    cen.write_text("\n".join(kept) + "\n")
    out = tmp_path / "out.csv"
    s = json.loads(assert_ok(invoke("reconstruct", "--calibration", tiny.calibration,
                                    "--centroids", cen, "--out", out, "--json")).stdout)
    assert (s["frames"], s["ok"], s["empty"]) == (3, 2, 1)
    log = read_csv(tmp_path / "out.frames.csv")
    assert [(r["frame"], r["status"]) for r in log] == [("0", "ok"), ("1", "empty"), ("2", "ok")]
    assert log[1]["reason"]


def test_reconstruct_lost_frame_is_logged_and_run_continues(tiny, tmp_path, monkeypatch):
    from distmocap.reconstruct.centralized import CentralizedReconstructor
    original = CentralizedReconstructor.reconstruct

    def flaky(self, cent):
        if len(cent) and cent.frame[0] == 1:
            raise ValueError("synthetic failure in frame 1")
        return original(self, cent)

    monkeypatch.setattr(CentralizedReconstructor, "reconstruct", flaky)
    out = tmp_path / "out.csv"
    s = json.loads(assert_ok(invoke("reconstruct", "--calibration", tiny.calibration,
                                    "--centroids", tiny.centroids, "--out", out,
                                    "--json")).stdout)
    assert (s["frames"], s["ok"], s["lost"]) == (3, 2, 1)
    log = read_csv(tmp_path / "out.frames.csv")
    assert [r["status"] for r in log] == ["ok", "lost", "ok"]
    assert "synthetic failure" in log[1]["reason"]
    assert {int(r["frame"]) for r in read_csv(out)} == {0, 2}


# --------------------------------------------------------------------------------------------
# run
# --------------------------------------------------------------------------------------------


def check_run_outputs(out: Path, frames: int, recon_name="recon.csv"):
    for name in (recon_name, "recon.frames.csv", "evaluation.csv", "summary.json", "show.html"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    rec, ev = summary["reconstruction"], summary["evaluation"]
    assert (rec["frames"], rec["ok"], rec["lost"]) == (frames, frames, 0)
    assert ev["missed"] == 0 and ev["ghosts"] == 0
    assert EVALUATE_KEYS <= set(ev)
    log = read_csv(out / "recon.frames.csv")
    assert [int(r["frame"]) for r in log] == list(range(frames))
    evaluation = read_csv(out / "evaluation.csv")
    assert [int(r["frame"]) for r in evaluation] == list(range(frames))
    assert leftovers(out) == []
    return summary


def test_run_scene_config(tmp_path):
    out = tmp_path / "results"
    cfg = write_config(tmp_path / "job.toml", extra=f"""
[run]
mode = "centralized"
out_dir = "{out.as_posix()}"

[reconstruction]
camera_error_px = 0.25
min_rays = 3

[evaluation]
tolerance_mm = 10.0
min_rays = 3
""")
    result = assert_ok(invoke("run", "--config", cfg, "--quiet"))
    for name in GENERATED:
        assert (out / name).is_file(), name
    summary = check_run_outputs(out, 3)
    assert summary["mode"] == "centralized"
    assert summary["scene"]["cameras"] == 8
    assert summary["evaluation"]["tolerance_mm"] == 10.0
    assert "[3/3] evaluate" in result.stdout


def test_run_reuses_the_capture_of_the_same_scene_and_only_then(tmp_path):
    out = tmp_path / "results"
    cfg = write_config(tmp_path / "job.toml", extra=f"""
[run]
out_dir = "{out.as_posix()}"
""")
    first = assert_ok(invoke("run", "--config", cfg, "--quiet"))
    assert "reused" not in first.stdout
    before = {n: (out / n).stat().st_mtime_ns for n in GENERATED}
    second = assert_ok(invoke("run", "--config", cfg, "--quiet"))
    assert "reused" in second.stdout.splitlines()[0]
    assert {n: (out / n).stat().st_mtime_ns for n in GENERATED} == before
    assert json.loads((out / "summary.json").read_text())["scene_reused"] is True
    # the last line names what this run wrote: not the reused capture
    last = second.stdout.strip().splitlines()[-1]
    assert "recon.csv" in last and "summary.json" in last and "truth.csv" not in last
    # a touched capture file, or another scene, is generated again
    (out / "truth.csv").write_text((out / "truth.csv").read_text())
    assert "reused" not in assert_ok(invoke("run", "--config", cfg, "--quiet")).stdout
    other = write_config(tmp_path / "job.toml", extra=f"""
[run]
out_dir = "{out.as_posix()}"
""", replace=[("seed = 3", "seed = 4")])
    third = assert_ok(invoke("run", "--config", other, "--quiet"))
    assert "reused" not in third.stdout
    assert json.loads((out / "summary.json").read_text())["scene_reused"] is False


def test_run_c3d_output(tmp_path):
    out = tmp_path / "results"
    cfg = write_config(tmp_path / "job.toml", extra=f"""
[run]
out_dir = "{out.as_posix()}"
output_format = "c3d"
""")
    assert_ok(invoke("run", "--config", cfg, "--quiet"))
    check_run_outputs(out, 3, recon_name="recon.c3d")


def test_run_default_out_dir_is_relative_to_cwd(tmp_path, monkeypatch):
    cfg = write_config(tmp_path / "conf" / "mine.toml", replace=[("frames = 3", "frames = 2")])
    monkeypatch.chdir(tmp_path)
    assert_ok(invoke("run", "--config", cfg, "--quiet"))
    check_run_outputs(tmp_path / "distmocap-out" / "mine", 2)


def test_run_capture_config(tiny, recon, tmp_path):
    job = tmp_path / "jobs" / "capture.toml"
    rel = os.path.relpath(tiny.dir, job.parent)
    out = tmp_path / "results"
    write_config(job, text=f"""
[capture]
calibration = "{rel}/calibration.toml"
centroids = "{rel}/centroids.csv"
truth = "{rel}/truth.csv"
rate_hz = 50.0

[run]
out_dir = "{out.as_posix()}"
""")
    assert_ok(invoke("run", "--config", job, "--quiet"))
    summary = check_run_outputs(out, 3)
    assert "scene" not in summary
    assert not (out / "centroids.csv").exists()  # recorded files are read, not copied
    # the same input and parameters as `distmocap reconstruct`: the same points
    cols = ("frame", "x", "y", "z", "n_rays")
    assert columns(out / "recon.csv", cols) == columns(recon.path, cols)


def test_run_capture_without_truth_skips_evaluation(tiny, tmp_path):
    out = tmp_path / "results"
    job = write_config(tmp_path / "capture.toml", text=f"""
[capture]
calibration = "{tiny.calibration.as_posix()}"
centroids = "{tiny.centroids.as_posix()}"

[run]
out_dir = "{out.as_posix()}"
""")
    result = assert_ok(invoke("run", "--config", job, "--quiet"))
    assert "no truth" in result.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert "evaluation" not in summary and summary["reconstruction"]["ok"] == 3
    assert not (out / "evaluation.csv").exists()


# --------------------------------------------------------------------------------------------
# bad input: one line naming the file (and line, frame, camera, key), exit 1, no traceback
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["generate", "reconstruct-calibration",
                                     "reconstruct-centroids", "reconstruct-config",
                                     "evaluate-truth", "evaluate-recon", "run"])
def test_missing_files(command, tiny, recon, tmp_path):
    missing = tmp_path / "does-not-exist.file"
    out = tmp_path / "out.csv"
    args = {
        "generate": ("generate", "--config", missing, "--out", tmp_path / "g"),
        "reconstruct-calibration": ("reconstruct", "--calibration", missing, "--centroids",
                                    tiny.centroids, "--out", out),
        "reconstruct-centroids": ("reconstruct", "--calibration", tiny.calibration,
                                  "--centroids", missing, "--out", out),
        "reconstruct-config": reconstruct_args(tiny, out, "--config", missing),
        "evaluate-truth": ("evaluate", "--truth", missing, "--recon", recon.path),
        "evaluate-recon": ("evaluate", "--truth", tiny.truth, "--recon", missing),
        "run": ("run", "--config", missing),
    }[command]
    line = assert_user_error(invoke(*args), args[0], str(missing))
    assert "not found" in line
    assert not out.exists() and not (tmp_path / "g").exists()


def test_directory_instead_of_file(tiny, tmp_path):
    assert_user_error(invoke("reconstruct", "--calibration", tiny.calibration, "--centroids",
                             tmp_path, "--out", tmp_path / "o.csv"),
                      "reconstruct", str(tmp_path), "directory")
    assert_user_error(invoke("run", "--config", tmp_path), "run", str(tmp_path), "directory")


def _nan_translation(doc):
    doc["cam_1"]["translation"][0] = float("nan")


def _singular_matrix(doc):
    doc["cam_1"]["matrix"] = [[1000.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0.0, 0.0, 0.0]]


def _zero_focal(doc):
    doc["cam_1"]["matrix"] = [[0.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0.0, 0.0, 1.0]]


def _rotation_matrix(doc):
    doc["cam_1"]["rotation"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("edit, words", [
    (_nan_translation, ("translation", "finite")),
    (_singular_matrix, ("matrix",)),
    (_zero_focal, ("fx",)),
    (_rotation_matrix, ("rotation",)),
])
def test_malformed_calibration_names_line_and_camera(edit, words, tiny, tmp_path):
    cal, doc = edit_calibration(tiny.calibration, tmp_path / "cal.toml", edit)
    out = tmp_path / "out.csv"
    line = assert_user_error(
        invoke("reconstruct", "--calibration", cal, "--centroids", tiny.centroids, "--out", out),
        "reconstruct", str(cal), f"line {header_line(cal.read_text(), 'cam_1')}",
        f"camera '{doc['cam_1']['name']}'", *words)
    assert line
    assert not out.exists() and not (tmp_path / "out.frames.csv").exists()


def test_duplicate_camera_names(tiny, tmp_path):
    def dup(doc):
        doc["cam_5"]["name"] = doc["cam_2"]["name"]

    cal, doc = edit_calibration(tiny.calibration, tmp_path / "cal.toml", dup)
    assert_user_error(
        invoke("reconstruct", "--calibration", cal, "--centroids", tiny.centroids, "--out",
               tmp_path / "out.csv"),
        "reconstruct", str(cal), "duplicate", repr(doc["cam_2"]["name"]), "[cam_2]", "[cam_5]")


def test_calibration_toml_syntax_error(tiny, tmp_path):
    cal = tmp_path / "cal.toml"
    cal.write_text('[cam_0]\nname = "a"\nsize = [2048, 2048\n')
    assert_user_error(invoke("reconstruct", "--calibration", cal, "--centroids", tiny.centroids,
                             "--out", tmp_path / "out.csv"), "reconstruct", str(cal), "line")


def test_centroid_row_with_unknown_camera(tiny, tmp_path):
    # in the last frame, so that earlier frames are already written when the error comes
    cen, lineno, fields = edit_centroids(tiny.centroids, tmp_path / "bad.csv", -1, 1, "cam_999")
    out = tmp_path / "out.csv"
    assert_user_error(
        invoke("reconstruct", "--calibration", tiny.calibration, "--centroids", cen, "--out",
               out, "--quiet"),
        "reconstruct", str(cen), f"line {lineno}", f"frame {fields[0]}", "camera 'cam_999'",
        "unknown camera")
    # atomic writes: nothing with the final names, no temporary files left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_centroid_x_not_a_number(tiny, tmp_path):
    cen, lineno, fields = edit_centroids(tiny.centroids, tmp_path / "bad.csv", 5, 2, "abc")
    assert_user_error(
        invoke("reconstruct", "--calibration", tiny.calibration, "--centroids", cen, "--out",
               tmp_path / "out.csv"),
        "reconstruct", str(cen), f"line {lineno}", f"frame {fields[0]}",
        f"camera '{fields[1]}'", "x", "'abc'")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_centroid_nan_coordinate(tiny, tmp_path):
    cen, lineno, _ = edit_centroids(tiny.centroids, tmp_path / "bad.csv", 7, 3, "nan")
    assert_user_error(
        invoke("reconstruct", "--calibration", tiny.calibration, "--centroids", cen, "--out",
               tmp_path / "out.csv"),
        "reconstruct", str(cen), f"line {lineno}", "y", "finite")


@pytest.mark.parametrize("quiet", [(), ("--quiet",)], ids=["progress", "quiet"])
def test_empty_centroid_file(quiet, tiny, tmp_path):
    # the message must name the whole header, with or without the progress bar's frame count
    cen = tmp_path / "empty.csv"
    cen.write_text("")
    assert_user_error(invoke("reconstruct", "--calibration", tiny.calibration, "--centroids",
                             cen, "--out", tmp_path / "out.csv", *quiet),
                      "reconstruct", str(cen), "line 1", "'frame,camera,x,y'")


def test_malformed_truth_and_recon(tiny, recon, tmp_path):
    truth = tmp_path / "truth.csv"
    truth.write_text("frame,marker,x,y,z,n_views\n0,m1,0.1,0.2,zz,3\n")
    assert_user_error(invoke("evaluate", "--truth", truth, "--recon", recon.path), "evaluate",
                      str(truth), "line 2", "frame 0", "z")
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d file at all")
    assert_user_error(invoke("evaluate", "--truth", tiny.truth, "--recon", bad), "evaluate",
                      str(bad))


@pytest.mark.parametrize("old, new, needles", [
    ("noise_px = 0.0", "noise_pz = 0.0", ("detection.noise_pz", "did you mean 'noise_px'")),
    ("seed = 3", "sed = 3", ("'sed'", "did you mean 'seed'")),
    ("inset = 0.2", "inset = 0.2\nheigth = 2.0", ("rigs[0].heigth", "did you mean 'height'")),
])
def test_config_unknown_key(old, new, needles, tmp_path):
    cfg = write_config(tmp_path / "scene.toml", replace=[(old, new)])
    assert_user_error(invoke("generate", "--config", cfg, "--out", tmp_path / "g"), "generate",
                      str(cfg), "unknown key", *needles)
    assert not (tmp_path / "g").exists()


def test_config_misspelled_required_key_is_named(tmp_path):
    """A typo in a required key must name the typo, not only 'count: Field required'."""
    cfg = write_config(tmp_path / "scene.toml", replace=[("count = 8", "cuont = 8")])
    assert_user_error(invoke("generate", "--config", cfg, "--out", tmp_path / "g"), "generate",
                      str(cfg), "rigs[0].cuont", "did you mean 'count'")


@pytest.mark.parametrize("extra, needles", [
    ("\n[reconstruction]\nsampson_pz = 1.0\n",
     ("reconstruction.sampson_pz", "did you mean 'sampson_px'")),
    ("\n[run]\nmdoe = \"centralized\"\n", ("run.mdoe", "did you mean 'mode'")),
    ("\n[evaluation]\ntolerance = 3.0\n", ("evaluation.tolerance", "did you mean 'tolerance_mm'")),
])
def test_run_config_unknown_key(extra, needles, tmp_path):
    cfg = write_config(tmp_path / "job.toml", extra=extra)
    assert_user_error(invoke("run", "--config", cfg), "run", str(cfg), "unknown key", *needles)


def test_run_config_misspelled_table(tmp_path):
    cfg = write_config(tmp_path / "job.toml", extra="\n[reconstrucion]\nmin_rays = 3\n")
    assert_user_error(invoke("run", "--config", cfg), "run", str(cfg), "reconstrucion",
                      "did you mean 'reconstruction'")


@pytest.mark.parametrize("old, new, needles", [
    ("noise_px = 0.0", "noise_px = -1.0", ("detection.noise_px", "greater than or equal to 0")),
    ("noise_px = 0.0", "noise_px = nan", ("detection.noise_px", "finite")),
    ("focal_px = 1000.0", "focal_px = inf", ("cameras.focal_px", "finite")),
    ("frames = 3", "frames = 0", ("frames",)),
    ("frames = 3", 'frames = "3"', ("frames",)),
])
def test_config_bad_values(old, new, needles, tmp_path):
    cfg = write_config(tmp_path / "scene.toml", replace=[(old, new)])
    assert_user_error(invoke("generate", "--config", cfg, "--out", tmp_path / "g"), "generate",
                      str(cfg), *needles)
    assert not (tmp_path / "g").exists()


@pytest.mark.parametrize("table, needles", [
    ("[reconstruction]\nsampson_px = nan\n", ("reconstruction.sampson_px", "finite")),
    ("[reconstruction]\nsampson_px = -1.0\n", ("reconstruction.sampson_px", "greater than 0")),
    ("[reconstruction]\nvolume = [0.0, 0.0, 0.0, 1.0, 1.0]\n", ("reconstruction.volume",)),
    ("[reconstruction]\nmin_rays = 1\n", ("reconstruction.min_rays",)),
])
def test_reconstruction_config_bad_values(table, needles, tiny, tmp_path):
    cfg = tmp_path / "recon.toml"
    cfg.write_text(table)
    out = tmp_path / "out.csv"
    assert_user_error(invoke(*reconstruct_args(tiny, out, "--config", cfg)), "reconstruct",
                      str(cfg), *needles)
    assert not out.exists()


def test_run_config_bad_evaluation_value(tmp_path):
    cfg = write_config(tmp_path / "job.toml", extra="\n[evaluation]\ntolerance_mm = -1.0\n")
    assert_user_error(invoke("run", "--config", cfg), "run", str(cfg), "evaluation.tolerance_mm")


def test_config_not_toml_or_not_utf8(tmp_path):
    cfg = tmp_path / "scene.toml"
    cfg.write_text("[room\nsize = [1.0, 1.0, 1.0]\n")
    assert_user_error(invoke("generate", "--config", cfg, "--out", tmp_path / "g"), "generate",
                      str(cfg), "TOML")
    cfg.write_bytes(b"\xff\xfe[room]\n")
    assert_user_error(invoke("run", "--config", cfg), "run", str(cfg), "UTF-8")


def test_config_missing_base(tmp_path):
    cfg = write_config(tmp_path / "scene.toml", text='base = "nope.toml"\nframes = 2\n')
    assert_user_error(invoke("generate", "--config", cfg, "--out", tmp_path / "g"), "generate",
                      str(cfg), "base", "nope.toml")


def test_capture_config_errors(tiny, tmp_path):
    cfg = write_config(tmp_path / "capture.toml", text=f"""
[capture]
calibration = "{tiny.calibration.as_posix()}"
centroids = "nope.csv"
""")
    assert_user_error(invoke("run", "--config", cfg), "run", str(cfg), "capture.centroids",
                      "nope.csv")
    cfg = write_config(tmp_path / "capture2.toml", text=f"""seed = 1
[capture]
calibration = "{tiny.calibration.as_posix()}"
centroids = "{tiny.centroids.as_posix()}"
""")
    assert_user_error(invoke("run", "--config", cfg), "run", str(cfg), "seed")
    assert_user_error(invoke("generate", "--config", cfg, "--out", tmp_path / "g"), "generate",
                      str(cfg))


@pytest.mark.parametrize("args, option", [
    (("generate", "--noise-px", "-1"), "--noise-px"),
    (("generate", "--frames", "0"), "--frames"),
    (("generate", "--seed", "x"), "--seed"),
    (("evaluate", "--tolerance-mm", "-1"), "--tolerance-mm"),
    (("evaluate", "--min-rays", "0"), "--min-rays"),
    (("reconstruct", "--rate-hz", "0"), "--rate-hz"),
    (("reconstruct", "--mode", "quantum"), "--mode"),
])
def test_bad_option_values_are_usage_errors(args, option, tiny, recon, tmp_path):
    common = {
        "generate": ("--config", tiny.config, "--out", tmp_path / "g"),
        "evaluate": ("--truth", tiny.truth, "--recon", recon.path),
        "reconstruct": ("--calibration", tiny.calibration, "--centroids", tiny.centroids,
                        "--out", tmp_path / "o.csv"),
    }[args[0]]
    assert_usage_error(invoke(*args, *common), option)
    assert not (tmp_path / "g").exists() and not (tmp_path / "o.csv").exists()


def test_missing_required_option_is_usage_error(tiny):
    assert_usage_error(invoke("reconstruct", "--calibration", tiny.calibration, "--out", "x.csv"),
                       "--centroids")


# --------------------------------------------------------------------------------------------
# outputs that cannot be written: pre-flight, nothing left behind
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["csv", "c3d"])
def test_reconstruct_output_folder_missing(ext, tiny, tmp_path):
    out = tmp_path / "nowhere" / f"out.{ext}"
    assert_user_error(invoke(*reconstruct_args(tiny, out)), "reconstruct", str(out))
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("ext", ["csv", "c3d"])
def test_reconstruct_output_under_a_file(ext, tiny, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / f"out.{ext}"
    assert_user_error(invoke(*reconstruct_args(tiny, out)), "reconstruct", str(out))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_reconstruct_output_is_a_directory(tiny, tmp_path):
    out = tmp_path / "out.csv"
    out.mkdir()
    assert_user_error(invoke(*reconstruct_args(tiny, out)), "reconstruct", str(out))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    assert list(out.iterdir()) == []


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root can write into read-only folders")
def test_reconstruct_output_folder_read_only(tiny, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert_user_error(invoke(*reconstruct_args(tiny, ro / "out.csv")), "reconstruct",
                          str(ro / "out.csv"))
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_reconstruct_keeps_an_existing_output_on_error(tiny, recon, tmp_path):
    out = tmp_path / "out.csv"
    out.write_text("previous\n")
    (tmp_path / "out.frames.csv").write_text("previous log\n")
    cen, _, _ = edit_centroids(tiny.centroids, tmp_path / "bad.csv", -1, 1, "cam_999")
    assert_user_error(invoke("reconstruct", "--calibration", tiny.calibration, "--centroids",
                             cen, "--out", out), "reconstruct", str(cen))
    assert out.read_text() == "previous\n"
    assert (tmp_path / "out.frames.csv").read_text() == "previous log\n"
    assert leftovers(tmp_path) == []


def test_generate_output_under_a_file(tiny, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_user_error(invoke("generate", "--config", tiny.config, "--out", blocker / "sub"),
                      "generate", str(blocker / "sub"))
    assert_user_error(invoke("generate", "--config", tiny.config, "--out", blocker),
                      "generate", str(blocker))
    assert blocker.read_text() == "x"


def test_run_out_dir_under_a_file(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cfg = write_config(tmp_path / "job.toml",
                       extra=f'\n[run]\nout_dir = "{(blocker / "sub").as_posix()}"\n')
    assert_user_error(invoke("run", "--config", cfg), "run", str(blocker / "sub"))


def test_evaluate_per_frame_output_folder_missing(tiny, recon, tmp_path):
    per_frame = tmp_path / "nowhere" / "frames.csv"
    assert_user_error(invoke("evaluate", "--truth", tiny.truth, "--recon", recon.path,
                             "--per-frame", per_frame), "evaluate", str(per_frame))


# --------------------------------------------------------------------------------------------
# modes not available yet, internal errors, interrupts
# --------------------------------------------------------------------------------------------


def test_internal_error_is_one_line_exit_3(tiny, tmp_path, monkeypatch):
    import distmocap.pipeline

    def boom(*args, **kwargs):
        raise RuntimeError("kaboom\nsecond line of the message")

    monkeypatch.setattr(distmocap.pipeline, "stream_file", boom)
    result = invoke(*reconstruct_args(tiny, tmp_path / "out.csv"))
    assert result.exit_code == EXIT_INTERNAL_ERROR == 3
    lines = stderr_lines(result.stderr)
    assert len(lines) == 1, lines
    assert lines[0].startswith("distmocap reconstruct: internal error: RuntimeError: kaboom")
    assert "--debug" in lines[0] and "second line" not in lines[0]
    # --debug lets the exception (and so the traceback) through
    result = invoke("--debug", *reconstruct_args(tiny, tmp_path / "out.csv"))
    assert isinstance(result.exception, RuntimeError)


def test_debug_shows_user_errors_as_exceptions(tiny, tmp_path):
    from distmocap.errors import DistmocapError
    result = invoke("--debug", "run", "--config", tmp_path / "nope.toml")
    assert isinstance(result.exception, DistmocapError)


def test_keyboard_interrupt_exit_130(tiny, tmp_path, monkeypatch):
    import distmocap.pipeline

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(distmocap.pipeline, "stream_file", interrupted)
    result = invoke(*reconstruct_args(tiny, tmp_path / "out.csv"))
    assert result.exit_code == EXIT_INTERRUPTED == 130
    lines = stderr_lines(result.stderr)
    assert len(lines) == 1 and lines[0].startswith("distmocap reconstruct: interrupted")


# --------------------------------------------------------------------------------------------
# help and version
# --------------------------------------------------------------------------------------------


def test_every_command_has_help_mentioning_its_options():
    top = assert_ok(invoke("--help")).stdout
    assert main.commands
    for name, command in main.commands.items():
        assert name in top
        text = assert_ok(invoke(name, "--help")).stdout
        assert f"{name} [OPTIONS]" in text.splitlines()[0]
        for param in command.params:
            for opt in param.opts:
                if opt.startswith("--"):
                    assert opt in text, (name, opt)
        assert len(text.splitlines()) > 4


def test_contract_commands_exist():
    """design/contracts.md names these commands."""
    missing = {"generate", "plan", "reconstruct", "evaluate", "run"} - set(main.commands)
    assert not missing, f"commands of the CLI contract not implemented: {sorted(missing)}"


def test_version():
    result = assert_ok(invoke("--version"))
    assert distmocap.__version__ in result.stdout


# --------------------------------------------------------------------------------------------
# the real console script
# --------------------------------------------------------------------------------------------


def test_console_script_help():
    p = run_script("--help")
    assert p.returncode == 0, p.stderr
    for name in main.commands:
        assert name in p.stdout
    p = run_script("--version")
    assert p.returncode == 0 and distmocap.__version__ in p.stdout


def test_console_script_end_to_end(tmp_path):
    cfg = write_config(tmp_path / "scene.toml", replace=[("frames = 3", "frames = 2")])
    p = run_script("generate", "--config", cfg, "--out", "gen", "--quiet", cwd=tmp_path)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    p = run_script("reconstruct", "--calibration", "gen/calibration.toml", "--centroids",
                   "gen/centroids.csv", "--out", "out.c3d", "--quiet", cwd=tmp_path)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    p = run_script("evaluate", "--truth", "gen/truth.csv", "--recon", "out.c3d", "--json",
                   cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    ev = json.loads(p.stdout)
    assert ev["missed"] == 0 and ev["ghosts"] == 0 and ev["truth"] > 0


def test_console_script_user_errors(tiny, tmp_path):
    cal, _ = edit_calibration(tiny.calibration, tmp_path / "cal.toml", _nan_translation)
    cfg = write_config(tmp_path / "scene.toml", replace=[("noise_px", "noise_pz")])
    cases = [
        ("reconstruct", "--calibration", tmp_path / "nope.toml", "--centroids", tiny.centroids,
         "--out", tmp_path / "o.csv"),
        ("reconstruct", "--calibration", cal, "--centroids", tiny.centroids, "--out",
         tmp_path / "o.csv"),
        ("generate", "--config", cfg, "--out", tmp_path / "g"),
        ("run", "--config", cfg),
    ]
    for args in cases:
        p = run_script(*args)
        assert p.returncode == EXIT_USER_ERROR, (args, p.stderr)
        assert "Traceback" not in p.stderr
        lines = stderr_lines(p.stderr)
        assert len(lines) == 1 and lines[0].startswith(f"distmocap {args[0]}: error: "), lines
        assert p.stdout == ""
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "g").exists()


@pytest.fixture(scope="module")
def long_capture(tmp_path_factory):
    """300 frames of the tiny scene: a few seconds of reconstruction, time to interrupt it."""
    base = tmp_path_factory.mktemp("long")
    cfg = write_config(base / "scene.toml")
    assert_ok(invoke("generate", "--config", cfg, "--out", base, "--frames", 300, "--quiet"))
    return base


def _interrupt(long_capture, out: Path, sig) -> subprocess.CompletedProcess:
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        console_script() + ["reconstruct", "--calibration", str(long_capture /
                            "calibration.toml"), "--centroids", str(long_capture /
                            "centroids.csv"), "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not leftovers(out.parent) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)  # a few frames into the output
        assert proc.poll() is None, "finished before it could be interrupted: make it longer"
        assert leftovers(out.parent), "no temporary output file while running"
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


@pytest.mark.parametrize("ext", ["csv", "c3d"])
def test_ctrl_c_exit_130_and_no_output(ext, long_capture, tmp_path):
    out = tmp_path / "run" / f"out.{ext}"
    p = _interrupt(long_capture, out, signal.SIGINT)
    assert p.returncode == EXIT_INTERRUPTED, p.stderr
    lines = stderr_lines(p.stderr)
    assert len(lines) == 1 and lines[0].startswith("distmocap reconstruct: interrupted")
    assert "Traceback" not in p.stderr
    # atomic writes: neither the output, its frame log nor a temporary file survives
    assert list(out.parent.iterdir()) == []


def test_sigterm_exit_143_and_no_output(long_capture, tmp_path):
    out = tmp_path / "run" / "out.csv"
    p = _interrupt(long_capture, out, signal.SIGTERM)
    assert p.returncode == 128 + signal.SIGTERM, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr
    assert list(out.parent.iterdir()) == [], "SIGTERM left files behind"


# --------------------------------------------------------------------------------------------
# tree mode
# --------------------------------------------------------------------------------------------


def test_reconstruct_tree_mode_with_plan_and_stats(tiny, tmp_path):
    plan = tmp_path / "plan.json"
    assert_ok(invoke("plan", "--calibration", str(tiny.calibration), "--out",
                     str(plan)))
    out = tmp_path / "tree.csv"
    stats = tmp_path / "stats.json"
    assert_ok(invoke(*reconstruct_args(tiny, out, "--mode", "tree", "--plan", str(plan),
                                       "--stats", str(stats))))
    data = json.loads(stats.read_text())
    assert "eq. 3.1" in data["table"] and "2D deleted" in data["table"]
    assert data["frames"] and data["eq31_s_mean"] > 0
    assert all("levels" in f for f in data["frames"])
    ev = json.loads(assert_ok(invoke("evaluate", "--truth", str(tiny.truth), "--recon",
                                     str(out), "--json")).stdout)
    assert ev["missed"] == 0 and ev["ghosts"] == 0


def test_reconstruct_tree_mode_plans_itself_and_rejects_a_foreign_plan(tiny, tmp_path):
    out = tmp_path / "tree.csv"
    assert_ok(invoke(*reconstruct_args(tiny, out, "--mode", "tree")))
    assert out.exists()
    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"format": "distmocap-plan", "version": 1,
                                   "camera_names": ["x", "y"], "strategy": "affinity",
                                   "seed": None, "parameters": {}, "costs": None,
                                   "nodes": [{"id": 0, "level": 1,
                                              "children": [["camera", "x"], ["camera", "y"]],
                                              "cost": 0.0}]}))
    result = invoke(*reconstruct_args(tiny, tmp_path / "t2.csv", "--mode", "tree", "--plan",
                                      str(foreign)))
    assert result.exit_code == 1
    assert len(stderr_lines(result.stderr)) == 1 and "foreign.json" in result.stderr


def test_stats_needs_tree_mode(tiny, tmp_path):
    result = invoke(*reconstruct_args(tiny, tmp_path / "o.csv", "--stats",
                                      str(tmp_path / "s.json")))
    assert result.exit_code == 1 and "--mode tree" in result.stderr


def test_run_tree_mode_writes_plan_and_level_table(tmp_path):
    cfg = write_config(tmp_path / "job.toml", extra=f'\n[run]\nmode = "tree"\n'
                       f'out_dir = "{(tmp_path / "out").as_posix()}"\n')
    result = assert_ok(invoke("run", "--config", cfg))
    assert "per level" in result.stdout
    assert (tmp_path / "out" / "plan.json").exists()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["levels"]["eq31_s_mean"] > 0
    assert summary["evaluation"]["ghosts"] == 0


def test_reconstruct_distributed_equals_tree_and_writes_metrics(tiny, tmp_path):
    plan = tmp_path / "plan.json"
    assert_ok(invoke("plan", "--calibration", str(tiny.calibration), "--out", str(plan)))
    tree = tmp_path / "tree.csv"
    dist = tmp_path / "dist.csv"
    metrics = tmp_path / "metrics.json"
    assert_ok(invoke(*reconstruct_args(tiny, tree, "--mode", "tree", "--plan", str(plan))))
    assert_ok(invoke(*reconstruct_args(tiny, dist, "--mode", "distributed", "--plan", str(plan),
                                       "--metrics", str(metrics))))
    assert dist.read_bytes() == tree.read_bytes()
    log = (tmp_path / "dist.frames.csv").read_text().splitlines()
    assert len(log) == 1 + tiny.stats["frames"] and all(",ok," in row for row in log[1:])
    data = json.loads(metrics.read_text())
    assert data and "frames" in data
    # by default a fixed batch of one frame (adaptive batching needs latency_budget_ms)
    assert not data["batching"]["adaptive"] and data["batching"]["batches"] >= 1


def test_reconstruct_refuses_a_fixed_batch_with_a_latency_budget(tiny, tmp_path):
    cfg = tmp_path / "both.toml"
    cfg.write_text("[runtime]\nbatch_frames = 4\nlatency_budget_ms = 50\n")
    result = invoke(*reconstruct_args(tiny, tmp_path / "o.csv", "--mode", "distributed",
                                      "--config", str(cfg)))
    assert result.exit_code == 1
    lines = stderr_lines(result.stderr)
    assert len(lines) == 1 and "both.toml" in lines[0] and "not both" in lines[0], lines


# --------------------------------------------------------------------------------------------
# keys and the worker's start-up checks
# --------------------------------------------------------------------------------------------


def test_keys_writes_a_pair_zmq_reads_and_keeps_existing_files(tmp_path):
    import zmq.auth

    out = tmp_path / "keys"
    r = assert_ok(invoke("keys", "--name", "worker1", "--out", out))
    public, secret = out / "worker1.key", out / "worker1.key_secret"
    assert r.output.strip() == (f"wrote {public} (public) and {secret} (secret, mode 0600)")
    assert oct(secret.stat().st_mode & 0o777) == "0o600"
    assert oct(public.stat().st_mode & 0o777) == "0o644"
    pub, sec = zmq.auth.load_certificate(secret)
    assert zmq.auth.load_certificate(public) == (pub, None) and len(sec) == 40
    assert sorted(p.name for p in out.iterdir()) == ["worker1.key", "worker1.key_secret"]
    before = secret.read_bytes()
    r = invoke("keys", "--name", "worker1", "--out", out)
    assert r.exit_code == EXIT_USER_ERROR
    assert stderr_lines(r.output) == [f"distmocap keys: error: keys: {public} exists; give "
                                      "--force to replace it"]
    assert secret.read_bytes() == before
    assert_ok(invoke("keys", "--name", "worker1", "--out", out, "--force"))
    assert secret.read_bytes() != before
    for args, words in ((["--name", "../x", "--out", out], "must be a plain file name"),
                        (["--name", "a", "--out", public / "sub"],
                         f"keys --out: cannot create {public / 'sub'}: Not a directory")):
        r = invoke("keys", *args)
        assert r.exit_code == EXIT_USER_ERROR and words in r.output, r.output
        assert len(stderr_lines(r.output)) == 1
    assert_ok(invoke("keys", "--name", "a", "--out", tmp_path / "f" / "g"))  # made on the way
    assert (tmp_path / "f" / "g" / "a.key_secret").is_file()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_keys_into_a_read_only_folder_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        r = invoke("keys", "--name", "a", "--out", ro)
    finally:
        ro.chmod(0o700)
    assert r.exit_code == EXIT_USER_ERROR
    assert stderr_lines(r.output) == [f"distmocap keys: error: keys --out: cannot write in {ro}: "
                                      "Permission denied"]


def test_worker_beyond_loopback_needs_keys_or_insecure(tmp_path):
    r = invoke("worker", "--listen", "tcp://0.0.0.0:7100")
    assert r.exit_code == EXIT_USER_ERROR
    (line,) = stderr_lines(r.output)
    assert line.startswith("distmocap worker: error: worker --listen tcp://0.0.0.0:7100: other "
                           "hosts can reach it and it has no keys; make them with `distmocap "
                           "keys --name worker --out keys`")
    assert "--insecure" in line
    assert_ok(invoke("keys", "--name", "w", "--out", tmp_path))
    for args, words in (
            (["--secret-key", tmp_path / "w.key_secret"], "--secret-key and --authorized go "
                                                          "together"),
            (["--secret-key", tmp_path / "w.key", "--authorized", tmp_path],
             f"worker --secret-key: {tmp_path / 'w.key'}: holds no secret key"),
            (["--secret-key", tmp_path / "none", "--authorized", tmp_path],
             f"worker --secret-key: {tmp_path / 'none'}: key file not found"),
            (["--secret-key", tmp_path / "w.key_secret", "--authorized", tmp_path / "empty"],
             "worker --authorized: "),
            (["--allow-program", "os.system"], "worker --allow-program: no program "
                                               "'os.system'")):
        (tmp_path / "empty").mkdir(exist_ok=True)
        r = invoke("worker", "--listen", "tcp://127.0.0.1:7100", *args)
        assert r.exit_code == EXIT_USER_ERROR, r.output
        (line,) = stderr_lines(r.output)
        assert words in line, line
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "x.key").write_text("not a certificate\n")
    r = invoke("worker", "--secret-key", tmp_path / "w.key_secret", "--authorized",
               tmp_path / "bad")
    assert r.exit_code == EXIT_USER_ERROR
    assert stderr_lines(r.output) == [f"distmocap worker: error: worker --authorized: "
                                      f"{tmp_path / 'bad' / 'x.key'}: not a key file of "
                                      "`distmocap keys` (No public key found in "
                                      f"{tmp_path / 'bad' / 'x.key'})"]
    r = invoke("worker", "--ports", "70000-80000")
    assert r.exit_code == 2 and "--ports" in r.output


def test_run_reads_runtime_keys_relative_to_its_config(tmp_path):
    from distmocap.runtime.keys import make_keys

    out = tmp_path / "results"
    make_keys("coordinator", tmp_path / "conf" / "keys")
    runtime = f"""
[run]
mode = "distributed"
out_dir = "{out.as_posix()}"

[runtime]
transport = "tcp"
port_base = {{port}}
preload_kernels = false
secret_key = "keys/{{secret}}"
"""
    from test_multihost import free_port_base

    port = free_port_base(16)  # the tiny scene's plan has fewer nodes
    # a missing file is named where the config says it is, in one line
    cfg = write_config(tmp_path / "conf" / "job.toml",
                       extra=runtime.format(port=port, secret="none.key_secret"))
    r = invoke("run", "--config", cfg, "--quiet")
    assert r.exit_code == EXIT_USER_ERROR
    assert stderr_lines(r.output)[-1] == (f"distmocap run: error: runtime.secret_key: "
                                          f"{tmp_path / 'conf' / 'keys' / 'none.key_secret'}: "
                                          "key file not found")
    # the coordinator's own key: its local nodes' tcp sockets use CURVE, same result
    cfg = write_config(tmp_path / "conf" / "job.toml",
                       extra=runtime.format(port=port, secret="coordinator.key_secret"))
    assert_ok(invoke("run", "--config", cfg, "--quiet"))
    check_run_outputs(out, 3)
