"""Batch reprocessing of recorded captures on dask.distributed (``distmocap batch``).

A lab's archive is many captures, or a few long ones. `run_batch` reconstructs them in parallel
on a dask.distributed cluster: a `LocalCluster` of one single-threaded worker process per usable
core on this machine by default (bound to loopback), or an existing scheduler. Each capture, or
each chunk of ``chunk_frames`` frames of one, is one task; a task runs the same loop as
``distmocap reconstruct`` (`pipeline.stream_file`) in the centralized or tree mode, so the points
are those of a one-process run: chunks are slices of the file in file order
(`stream_file`'s ``frame_slice``), written to part files that are concatenated in order.

The live tree stays on the ZeroMQ runtime: batch is for archives, and has no distributed mode.

A capture is a folder holding a calibration (``calibration.toml``), the centroids
(``centroids.csv`` or ``centroids.dmcb``) and, optionally, the ground truth (``truth.csv``), or
a centroid file with its calibration beside it. Its outputs go to ``OUT/NAME/`` (NAME: the
folder's name, or the centroid file's stem): ``recon.csv`` (or ``.c3d``, ``.trc``), the frame
log, ``evaluation.csv`` against the truth, ``summary.json``. A capture that fails is named with
its one-line reason; the others go on.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import ConfigError, DistmocapError

__all__ = ["Capture", "ChunkTask", "CaptureReport", "find_captures", "plan_tasks", "run_task",
           "run_batch", "batch_table"]

CENTROID_NAMES = ("centroids.csv", "centroids.dmcb")


@dataclass(frozen=True)
class Capture:
    """One recorded capture: its name (the output folder's) and its files."""

    name: str
    calibration: Path
    centroids: Path
    truth: Path | None = None


def _capture(path: Path) -> Capture:
    if path.is_dir():
        centroids = next((path / n for n in CENTROID_NAMES if (path / n).is_file()), None)
        if centroids is None:
            raise ConfigError(f"{path}: no {' or '.join(CENTROID_NAMES)} in this capture folder")
        name, folder = path.resolve().name, path
    elif path.is_file():
        centroids, name, folder = path, path.stem, path.parent
    else:
        raise ConfigError(f"{path}: capture not found (a folder, or a centroid file)")
    calibration = folder / "calibration.toml"
    if not calibration.is_file():
        raise ConfigError(f"{path}: no calibration.toml beside the centroids ({folder})")
    truth = folder / "truth.csv"
    return Capture(name, calibration, centroids, truth if truth.is_file() else None)


def find_captures(paths) -> list:
    """The captures named by `paths` (folders, centroid files, or glob patterns of them), in
    order; a pattern that matches nothing, or two captures of one name, is a one-line error."""
    captures = []
    for p in paths:
        hits = sorted(glob.glob(str(p))) if glob.has_magic(str(p)) else [str(p)]
        if not hits:
            raise ConfigError(f"{p}: no capture matches this pattern")
        captures.extend(_capture(Path(h)) for h in hits)
    if not captures:
        raise ConfigError("no capture given")
    seen = {}
    for c in captures:
        if c.name in seen:
            raise ConfigError(f"two captures are named {c.name!r} ({seen[c.name]} and "
                              f"{c.centroids}): their outputs would share a folder")
        seen[c.name] = c.centroids
    return captures


@dataclass(frozen=True)
class ChunkTask:
    """One task: frames ``start`` .. ``stop - 1`` (file order; stop None: to the end) of a
    capture, reconstructed into `out` (the capture's output, or a part file when chunked)."""

    capture: Capture
    index: int
    start: int
    stop: int | None
    out: Path
    chunks: int


def plan_tasks(captures, out_dir, output_format: str = "csv",
               chunk_frames: int | None = None) -> dict:
    """Capture name -> its tasks: one per capture, or one per `chunk_frames` frames of it."""
    from .io.centroids import count_frames

    tasks = {}
    for c in captures:
        folder = Path(out_dir) / c.name
        out = folder / f"recon.{output_format}"
        n = count_frames(c.centroids) if chunk_frames else 0
        if not chunk_frames or n <= chunk_frames:
            tasks[c.name] = [ChunkTask(c, 0, 0, None, out, 1)]
            continue
        starts = list(range(0, n, chunk_frames))
        tasks[c.name] = [ChunkTask(c, k, a, None if k == len(starts) - 1 else a + chunk_frames,
                                   folder / "parts" / f"part{k:05d}.csv", len(starts))
                         for k, a in enumerate(starts)]
    return tasks


def resolve_params(capture: Capture, params_json: dict) -> tuple:
    """The reconstruction parameters of a capture with its camera error resolved
    (`resolve_camera_error` on the file's first frames, as `distmocap reconstruct` does):
    (parameters as JSON, the camera error's report)."""
    from .io.calibration import read_calibration
    from .reconstruct.camera_error import first_frames, resolve_camera_error
    from .reconstruct.params import ReconstructionParams

    rig = read_calibration(capture.calibration)
    params, error = resolve_camera_error(ReconstructionParams.model_validate(params_json), rig,
                                         first_frames(rig, capture.centroids))
    return params.model_dump(mode="json"), error.to_dict(rig.names)


def run_task(task: ChunkTask, mode: str, params_json: dict, plan_json: dict | None,
             tracking_json: dict | None, rate_hz: float,
             camera_error: dict | None = None) -> dict:
    """Reconstruct one task's frames (on a dask worker); returns its run summary as a dict.

    `camera_error`: the report of the capture's resolved camera error, with `params_json`
    resolved already (the chunks of one capture share them); None: resolved here."""
    from .io.calibration import read_calibration
    from .pipeline import make_stream, stream_file
    from .plan.tree import Plan
    from .reconstruct.params import ReconstructionParams
    from .track.params import TrackingParams

    if camera_error is None:
        params_json, camera_error = resolve_params(task.capture, params_json)
    rig = read_calibration(task.capture.calibration)
    params = ReconstructionParams.model_validate(params_json)
    plan = None
    if mode == "tree":
        plan = Plan.from_dict(plan_json) if plan_json is not None else _plan(rig)
        plan.check_against(rig)
    tracking = TrackingParams.model_validate(tracking_json) if tracking_json else None
    task.out.parent.mkdir(parents=True, exist_ok=True)
    stream, points_filter = make_stream(mode, rig, params, plan)
    summary, _ = stream_file(rig, task.capture.centroids, task.out, stream, rate_hz,
                             progress=False, tracking=tracking, points_filter=points_filter,
                             frame_slice=(task.start, task.stop) if task.chunks > 1 else None,
                             camera_error=camera_error)
    return summary.to_dict()


def _plan(rig):
    from .plan.affinity import make_plan
    return make_plan(rig)


def _concatenate(parts, out: Path) -> None:
    """Part CSVs (each with the header) into one CSV at `out`, in order, atomically."""
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as dst:
            for k, part in enumerate(parts):
                with open(part, "rb") as src:
                    header = src.readline()
                    if k == 0:
                        dst.write(header)
                    shutil.copyfileobj(src, dst)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


def _merge_summaries(summaries) -> dict:
    total = dict(summaries[0])
    for s in summaries[1:]:
        for key in ("frames", "ok", "empty", "lost", "points", "centroids",
                    "dropped_centroids", "compute_s", "wall_s"):
            total[key] += s[key]
        total["lost_frames"] = (total["lost_frames"] + s["lost_frames"])[:100]
    if len(summaries) > 1 and total.get("camera_error"):
        # each chunk measured its own frames during its run: no one figure for the capture
        total["camera_error"] = {k: v for k, v in total["camera_error"].items() if k != "run"}
    total["ms_per_frame"] = 1000.0 * total["compute_s"] / max(total["ok"], 1)
    return total


@dataclass
class CaptureReport:
    """What the batch did with one capture."""

    name: str
    frames: int = 0
    ok: int = 0
    lost: int = 0
    missed: int | None = None
    ghosts: int | None = None
    reconstructable: int | None = None
    wall_s: float = 0.0
    error: str | None = None
    outputs: list = field(default_factory=list)


def _finish_capture(capture: Capture, tasks, summaries, evaluation) -> CaptureReport:
    """Assemble a capture's parts, score it against its truth, write its summary.json."""
    from .evaluate import evaluate
    from .io.files import write_json
    from .io.truth import iter_truth
    from .pipeline import frame_log_path, open_recon

    folder = tasks[0].out.parent if tasks[0].chunks == 1 else tasks[0].out.parent.parent
    out = folder / "recon.csv" if tasks[0].chunks > 1 else tasks[0].out
    if tasks[0].chunks > 1:
        _concatenate([t.out for t in tasks], out)
        _concatenate([frame_log_path(t.out) for t in tasks], frame_log_path(out))
        shutil.rmtree(tasks[0].out.parent, ignore_errors=True)
    summary = {"capture": capture.name, "centroids": str(capture.centroids),
               "calibration": str(capture.calibration), "chunks": len(tasks),
               "reconstruction": _merge_summaries(summaries)}
    report = CaptureReport(capture.name, summary["reconstruction"]["frames"],
                           summary["reconstruction"]["ok"], summary["reconstruction"]["lost"],
                           outputs=[out, frame_log_path(out)])
    if capture.truth is not None and out.suffix != ".trc":
        result = evaluate(iter_truth(capture.truth), open_recon(out),
                          tolerance_m=evaluation.tolerance_mm / 1000.0,
                          min_rays=evaluation.min_rays, truth_name=str(capture.truth),
                          recon_name=str(out))
        result.write_per_frame_csv(folder / "evaluation.csv")
        summary["evaluation"] = result.to_dict()
        report.missed, report.ghosts = result.missed, result.ghosts
        report.reconstructable = result.reconstructable
        report.outputs.append(folder / "evaluation.csv")
    write_json(folder / "summary.json", summary, indent=2)
    report.outputs.append(folder / "summary.json")
    return report


def _client(scheduler, workers, security):
    """A dask client: of `scheduler`, or of a new LocalCluster of `workers` processes.

    The LocalCluster listens on loopback, and only for its own: its scheduler, workers and
    client speak TLS with mutual authentication under a certificate authority made for this
    run (``Security.temporary``), so another user of the machine cannot submit work to it (a
    dask scheduler runs whatever a client sends). It has no dashboard.
    """
    import logging
    try:
        from distributed import Client, LocalCluster
        from distributed.security import Security
    except ImportError:
        raise ConfigError("distmocap batch runs on dask.distributed: pip install "
                          "'distmocap[batch]'") from None
    # dask's own INFO lines (scheduler, nannies, connections) are not this command's output
    if logging.getLogger("distmocap").getEffectiveLevel() > logging.INFO:
        logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler is not None:
        try:
            return Client(scheduler, security=security, timeout=30), None
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: cannot connect "
                              f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
                              ) from None
    try:
        security = Security.temporary()
    except ImportError:
        raise ConfigError("distmocap batch needs the cryptography package for its cluster's "
                          "TLS: pip install 'distmocap[batch]'") from None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           host="127.0.0.1", protocol="tls://", security=security,
                           dashboard_address=None, silence_logs=logging.CRITICAL)
    return Client(cluster, security=security), cluster


def run_batch(config_path, captures, out_dir, scheduler=None, workers=None,
              chunk_frames=None, security=None, rate_hz: float = 100.0, echo=print) -> list:
    """Reconstruct every capture (`find_captures`) with the job tables of `config_path` (or the
    defaults); returns a `CaptureReport` per capture, in the given order.

    `scheduler`: a dask scheduler address (``tcp://HOST:8786``, ``tls://...`` with `security`,
    a ``distributed.Security``), else a LocalCluster of `workers` processes (default: the usable
    cores). `chunk_frames`: split captures longer than this into tasks of this many frames.
    `rate_hz`: the captures' frame rate (C3D and TRC outputs, tracking).
    """
    from .jobs import load_job_tables
    from .runtime.config import usable_cores

    job = load_job_tables(config_path)
    mode = job.run.mode
    if mode == "distributed":
        raise ConfigError(f"{config_path}: run.mode: batch runs the centralized or the tree "
                          "mode on each task (the distributed mode is the live ZeroMQ runtime)")
    if chunk_frames and job.tracking.enabled:
        raise ConfigError("--chunk-frames with tracking: trajectories link frames across the "
                          "chunks; give whole captures to the tasks (no --chunk-frames)")
    if chunk_frames and job.run.output_format != "csv":
        raise ConfigError(f"--chunk-frames writes recon.csv (parts are concatenated); "
                          f"run.output_format is {job.run.output_format!r}")
    plan_json = None
    if job.run.plan is not None:
        from .plan.tree import Plan
        plan_json = Plan.read(Path(config_path).parent / job.run.plan).to_dict()
    tasks = plan_tasks(captures, out_dir, job.run.output_format, chunk_frames)
    client, cluster = _client(scheduler, workers or usable_cores(), security)
    reports = {}
    t0 = time.perf_counter()
    try:
        from distributed import as_completed

        futures = {}
        params_json = job.reconstruction.model_dump(mode="json")
        tracking_json = job.tracking.model_dump(mode="json") if job.tracking.enabled else None
        for c in captures:
            params_c, error_c = params_json, None
            if len(tasks[c.name]) > 1:  # the chunks of a capture share one resolution
                try:
                    params_c, error_c = resolve_params(c, params_json)
                except DistmocapError as exc:
                    reports[c.name] = CaptureReport(c.name, error=str(exc).splitlines()[0])
                    echo(f"  {c.name}: FAILED: {reports[c.name].error}")
                    continue
            for task in tasks[c.name]:
                fut = client.submit(run_task, task, mode, params_c, plan_json, tracking_json,
                                    rate_hz, error_c, pure=False)
                futures[fut] = task
        n_tasks = len(futures)
        echo(f"batch: {len(captures)} captures, {n_tasks} tasks on "
             f"{len(client.scheduler_info()['workers'])} workers ({mode} mode)")
        done = {c.name: {} for c in captures}
        for fut in as_completed(list(futures)):
            task = futures[fut]
            name = task.capture.name
            if name in reports:
                continue  # an earlier task of this capture failed
            try:
                done[name][task.index] = fut.result()
            except DistmocapError as exc:
                reports[name] = CaptureReport(name, error=str(exc).splitlines()[0])
            except Exception as exc:  # noqa: BLE001 - named per capture, the others go on
                reports[name] = CaptureReport(name, error=f"{type(exc).__name__}: "
                                              f"{str(exc).splitlines()[0] if str(exc) else ''}")
            if name in reports:
                echo(f"  {name}: FAILED: {reports[name].error}")
                continue
            if len(done[name]) == len(tasks[name]):
                try:
                    rep = _finish_capture(task.capture, tasks[name],
                                          [done[name][k] for k in range(len(tasks[name]))],
                                          job.evaluation)
                except DistmocapError as exc:
                    rep = CaptureReport(name, error=str(exc).splitlines()[0])
                rep.wall_s = time.perf_counter() - t0
                reports[name] = rep
                echo(f"  {name}: " + (f"FAILED: {rep.error}" if rep.error else
                                      f"{rep.ok} of {rep.frames} frames" +
                                      (f", {rep.missed} missed, {rep.ghosts} ghosts"
                                       if rep.missed is not None else "") +
                                      f" ({len(tasks[name])} task(s), {rep.wall_s:.1f} s)"))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [reports[c.name] for c in captures]


def batch_table(reports) -> str:
    """One row per capture: frames, lost, missed, ghosts, or why it failed."""
    rows = [("capture", "frames", "ok", "lost", "missed", "ghosts", "result")]
    for r in reports:
        rows.append((r.name, str(r.frames), str(r.ok), str(r.lost),
                     "-" if r.missed is None else str(r.missed),
                     "-" if r.ghosts is None else str(r.ghosts),
                     "failed: " + r.error if r.error else "ok"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) if i in (0, 6) else c.rjust(w)
                               for i, (c, w) in enumerate(zip(row, widths))).rstrip()
                     for row in rows)


def reports_json(reports) -> str:
    return json.dumps([{k: (str(v) if isinstance(v, Path) else v) for k, v in r.__dict__.items()
                        if k != "outputs"} for r in reports])
