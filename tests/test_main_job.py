"""The main job as a new user runs it: from a cold kernel cache and on a machine that is doing
something else, a node killed without restarts, outputs left behind by killed runs."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from click.testing import CliRunner
from conftest import ring_scene_toml

from distmocap.cli import main
from distmocap.errors import NodeFailed
from distmocap.io.files import remove_stale_temps
from distmocap.io.calibration import read_calibration
from distmocap.jobs import plan_for
from distmocap.pipeline import reconstruct_file_distributed
from distmocap.reconstruct.params import ReconstructionParams
from distmocap.runtime.topology import RuntimeConfig

REPO = Path(__file__).resolve().parents[1]
DISTMOCAP = [sys.executable, "-m", "distmocap.cli"]


def demo_config(tmp_path: Path, frames: int) -> Path:
    """configs/demo.toml as it is, with fewer frames and its output in `tmp_path`."""
    text = (REPO / "configs" / "demo.toml").read_text()
    assert "\nframes = 400\n" in text and "\n[run]\n" in text
    text = text.replace("\nframes = 400\n", f"\nframes = {frames}\n")
    text = text.replace("\n[run]\n", f'\n[run]\nout_dir = "{(tmp_path / "out").as_posix()}"\n')
    path = tmp_path / "demo.toml"
    path.write_text(text)
    return path


def cache_entries(cache: Path | list) -> dict:
    """Every numba cache file (in folder `cache` and below, or in the folders of a list) and its
    size: a new compile adds or grows one."""
    folders = [cache] if isinstance(cache, Path) else cache
    return {str(p): p.stat().st_size for d in folders if d.exists()
            for p in d.rglob("*.nb[ic]")}


def kernel_index_paths() -> list:
    """Where numba looks for the cache index of every cached kernel of distmocap in this
    environment (NUMBA_CACHE_DIR, else the package's __pycache__ folders), found or not."""
    import importlib

    from numba.core.registry import CPUDispatcher

    for name in ("distmocap.reconstruct.kernels", "distmocap.geometry.volume",
                 "distmocap.assignment", "distmocap.geometry.triangulate"):
        importlib.import_module(name)
    paths = set()
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith("distmocap."):
            continue
        for obj in list(vars(module).values()):
            cache = getattr(obj, "_cache", None) if isinstance(obj, CPUDispatcher) else None
            index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
            if index is not None:
                paths.add(Path(index))
    assert len(paths) > 20, paths  # numba's cache layout is not public: it still holds
    return sorted(paths)


def session_cache_folders() -> list:
    """The folders of the numba cache of distmocap's kernels that this session's processes
    use."""
    return sorted({p.parent for p in kernel_index_paths()})


class CpuHogs:
    """Two CPU-bound loops on the machine's cores for at most `limit_s` (they end by
    themselves if the test dies)."""

    def __init__(self, n: int = 2, limit_s: float = 400.0):
        code = f"import time\nend = time.monotonic() + {limit_s}\nwhile time.monotonic() < end: pass"
        self.procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait(10)


@pytest.mark.first  # tests/conftest.py: first in the session, while the session's cache is cold
@pytest.mark.timeout(900)
def test_demo_succeeds_from_a_cold_cache_and_warm_while_two_cpu_hogs_run(tmp_path):
    cfg = demo_config(tmp_path, frames=40)
    if not cache_entries(session_cache_folders()):
        # a fresh checkout (CI): the kernels compile into the cache that every later test and
        # subprocess of the session loads, as a new user's first run fills theirs
        cache = session_cache_folders()
        env = dict(os.environ)
    else:  # an earlier run filled the session's cache: a cache of its own, cold
        cache = tmp_path / "numba-cache"
        env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    assert cache_entries(cache) == {}
    runs = []
    with CpuHogs(2):
        for what in ("cold", "warm"):
            before = cache_entries(cache)
            t0 = time.monotonic()
            proc = subprocess.run([*DISTMOCAP, "run", "--config", str(cfg)], env=env,
                                  capture_output=True, text=True, timeout=800, cwd=tmp_path)
            runs.append((what, time.monotonic() - t0, proc))
            assert proc.returncode == 0, f"{what} run: {proc.stderr[-3000:]}"
            assert "hung" not in proc.stderr and "no message from the coordinator" \
                not in proc.stderr, proc.stderr[-3000:]
            log = (tmp_path / "out" / "recon.frames.csv").read_text().splitlines()
            assert len(log) == 41 and all(",ok," in row for row in log[1:]), log[:3]
            if what == "cold":
                assert "compiling the reconstruction kernels" in proc.stderr
            else:
                # nothing was compiled anywhere in the warm run: the fork server's warm-up
                # covers every kernel signature the nodes and the coordinator use
                assert cache_entries(cache) == before
                assert "compiling" not in proc.stderr
    print({what: round(s, 1) for what, s, _ in runs})


def tiny_capture(tmp_path: Path, frames: int = 12):
    scene = tmp_path / "scene.toml"
    scene.write_text(ring_scene_toml(frames=frames))
    out = tmp_path / "gen"
    result = CliRunner().invoke(main, ["generate", "--config", str(scene), "--out", str(out),
                                       "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def a_node_of_this_run() -> psutil.Process:
    """A node process of the run in progress: a child of the newest fork server started by
    this process."""
    servers = [p for p in psutil.Process().children()
               if "distmocap.runtime.forkserver" in " ".join(p.cmdline()) and p.children()]
    return max(servers, key=lambda p: p.create_time()).children()[0]


def node_killer(killed: list, at_frame: int = 3, pause_s: float = 0.0):
    """An `on_outcome` that SIGKILLs one node of the run when frame `at_frame` comes out (its
    pid goes into `killed`), then waits `pause_s`."""
    def kill(outcome):
        if outcome.frame == at_frame and not killed:
            victim = a_node_of_this_run()
            victim.kill()
            killed.append(victim.pid)
            time.sleep(pause_s)
    return kill


def test_a_killed_node_without_restarts_keeps_the_finished_frames_and_logs_every_frame(
        tmp_path):
    cap = tiny_capture(tmp_path, frames=12)
    rig = read_calibration(cap / "calibration.toml")
    plan = plan_for(rig)
    runtime = RuntimeConfig(max_restarts=0, credit_window=2, ipc_dir=str(tmp_path))
    killed = []
    kill_a_node = node_killer(killed, pause_s=0.5)  # its exit notice comes before more frames

    out = tmp_path / "recon.csv"
    with pytest.raises(NodeFailed, match=r"was killed by SIGKILL") as err:
        reconstruct_file_distributed(rig, cap / "centroids.csv", out, plan,
                                     ReconstructionParams(), runtime, progress=False,
                                     on_outcome=kill_a_node)
    assert killed
    summary = err.value.summary
    assert summary.frames == 12 and 4 <= summary.ok < 12 and summary.lost == 12 - summary.ok
    assert summary.failure and "SIGKILL" in summary.failure
    # the output and the frame log are written: the frames done before the failure with their
    # points, every other frame lost with its reason
    rows = out.read_text().splitlines()
    assert len(rows) > 1
    log = [row.split(",") for row in (tmp_path / "recon.frames.csv").read_text().splitlines()]
    header, log = log[0], log[1:]
    status = [dict(zip(header, row))["status"] for row in log]
    assert [int(dict(zip(header, row))["frame"]) for row in log] == list(range(12))
    n_ok = status.count("ok")
    assert n_ok >= 4 and status == ["ok"] * n_ok + ["lost"] * (12 - n_ok)
    reasons = {dict(zip(header, row))["reason"] for row in log[n_ok:]}
    assert reasons and all("SIGKILL" in r for r in reasons), reasons
    assert not list(tmp_path.glob(".recon.csv.*"))


def test_one_killed_node_does_not_end_a_run_at_the_default_restarts(tmp_path):
    cap = tiny_capture(tmp_path, frames=12)
    rig = read_calibration(cap / "calibration.toml")
    runtime = RuntimeConfig(credit_window=2, ipc_dir=str(tmp_path))
    assert runtime.max_restarts >= 1
    killed = []
    kill_a_node = node_killer(killed)

    summary, metrics = reconstruct_file_distributed(
        rig, cap / "centroids.csv", tmp_path / "recon.csv", plan_for(rig),
        ReconstructionParams(), runtime, progress=False, on_outcome=kill_a_node)
    assert killed and summary.frames == 12 and summary.ok + summary.lost == 12
    assert summary.ok >= 10 and summary.failure is None
    assert [f.restarted for f in metrics.failures] == [True]


def test_stale_temporary_outputs_of_a_killed_run_are_removed_and_live_ones_kept(tmp_path):
    out = tmp_path / "recon.csv"
    stale = [tmp_path / ".recon.csv.0123456789ab.tmp", tmp_path / ".recon.csv.aabbccddeeff.spool",
             tmp_path / ".recon.csv.aabbccddeeff.frames"]
    for p in stale:
        p.write_bytes(b"left by a SIGKILLed run")
    other = tmp_path / ".other.csv.0123456789ab.tmp"
    other.write_bytes(b"not ours")
    # a writer that is alive holds a lock on its temporary file: kept
    from distmocap.io.files import create_temp
    fd = create_temp(out, "feedfacecafe", "tmp")
    try:
        removed = remove_stale_temps(out)
        assert sorted(removed) == sorted(stale)
        assert (tmp_path / ".recon.csv.feedfacecafe.tmp").exists() and other.exists()
    finally:
        os.close(fd)
    assert remove_stale_temps(out) == [tmp_path / ".recon.csv.feedfacecafe.tmp"]


@pytest.mark.parametrize("fmt", ["csv", "c3d"])
def test_outputs_are_written_with_the_umask_and_clean_up_after_a_killed_run(tmp_path, fmt):
    cap = tiny_capture(tmp_path, frames=3)
    out = tmp_path / f"recon.{fmt}"
    (tmp_path / f".recon.{fmt}.0123456789ab.tmp").write_bytes(b"stale")
    old = os.umask(0o022)
    try:
        result = CliRunner().invoke(main, ["reconstruct", "--calibration",
                                           str(cap / "calibration.toml"), "--centroids",
                                           str(cap / "centroids.csv"), "--out", str(out),
                                           "--quiet"])
    finally:
        os.umask(old)
    assert result.exit_code == 0, result.output
    assert out.stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "recon.frames.csv").stat().st_mode & 0o777 == 0o644
    assert not list(tmp_path.glob(f".recon.{fmt}.*")), list(tmp_path.iterdir())
