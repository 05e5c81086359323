"""The main job: one config file describes a whole run (``distmocap run --config RUN.toml``).

A run config is a scene config (docs/scenarios.md: room, rigs, subjects, detection, ...) with job
tables beside it, or job tables with a ``[capture]`` table naming recorded files instead of a
scene. Job tables:

- ``[run]``: mode (centralized, tree, distributed), output folder, output format;
- ``[capture]``: calibration, centroids and optional truth files of a recorded capture (relative
  to the config file), used instead of generating a scene;
- ``[reconstruction]``: reconstruction parameters (docs/reconstruction.md);
- ``[evaluation]``: tolerance and min_rays of the evaluation against truth.

The job runs generate (or read) -> reconstruct -> evaluate (when truth exists) -> summary, and
writes everything into the output folder. `generate` accepts a run config too (it uses the scene
part).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from pydantic import Field, model_validator

from .config import StrictModel, parse_model
from .errors import ConfigError
from .io.files import write_json
from .reconstruct.params import ReconstructionParams
from .runtime.cameras import LiveConfig
from .runtime.publish import PublishConfig
from .runtime.config import RuntimeConfig
from .track.params import TrackingParams

__all__ = ["JOB_TABLES", "RunTable", "CaptureTable", "EvaluationTable", "JobConfig",
           "LevelStats", "Reconstruction", "load_job", "load_job_tables",
           "load_scene_for_generate", "plan_for", "reconstruct_capture", "run_job"]

JOB_TABLES = ("run", "capture", "reconstruction", "evaluation", "runtime", "tracking",
              "output")
#: ``[output]`` is shared: the scene's keys (what `generate` writes) stay with the scene, the
#: live points stream's keys (`PublishConfig`) go to the job
SHARED_TABLES = ("output",)


class RunTable(StrictModel):
    """``[run]``: what to run and where the results go."""

    mode: Literal["centralized", "tree", "distributed"] = Field(
        "centralized", description="Reconstruction algorithm and runtime.")
    out_dir: Optional[str] = Field(
        None, description="Output folder (relative to the current directory). Default "
        "distmocap-out/<config name>.")
    output_format: Literal["csv", "c3d", "trc"] = Field(
        "csv", description="Reconstruction file: recon.csv, recon.c3d or recon.trc (OpenSim).")
    plan: Optional[str] = Field(
        None, description="Plan file for the tree mode (relative to the config file). Default: "
        "made from the calibration with plan_strategy and written to the output folder.")
    plan_strategy: Literal["affinity", "random"] = Field(
        "affinity", description="How the tree mode's plan pairs cameras when no plan file is "
        "given.")
    plan_seed: Optional[int] = Field(
        None, ge=0, description="Seed of the random plan strategy.")


class CaptureTable(LiveConfig):
    """``[capture]``: recorded files to reconstruct instead of a generated scene, or live
    cameras (``source``, with the keys of `LiveConfig`)."""

    calibration: str = Field(description="Calibration TOML (relative to the config file).")
    centroids: Optional[str] = Field(None, description="Centroid CSV or .dmcb stream (relative "
                                     "to the config); or source (live cameras).")
    truth: Optional[str] = Field(None, description="Ground truth CSV, if any (relative to the "
                                 "config file).")
    rate_hz: float = Field(100.0, gt=0, description="Frame rate of the capture (C3D output).")

    @model_validator(mode="after")
    def _one_input(self):
        if (self.centroids is None) == (self.source is None):
            raise ValueError("give centroids (a file) or source (live cameras), one of them")
        return self


class EvaluationTable(StrictModel):
    """``[evaluation]``: scoring against truth."""

    tolerance_mm: float = Field(15.0, gt=0, description="Largest distance of a match, mm.")
    min_rays: int = Field(3, ge=1, description="A truth marker seen by at least this many "
                          "cameras is reconstructable.")


class JobConfig(StrictModel):
    """The job tables of a run config."""

    run: RunTable = Field(default_factory=RunTable, description="What to run, where to write.")
    capture: Optional[CaptureTable] = Field(None, description="Recorded files (instead of a "
                                            "scene).")
    reconstruction: ReconstructionParams = Field(default_factory=ReconstructionParams,
                                                 description="Reconstruction parameters.")
    evaluation: EvaluationTable = Field(default_factory=EvaluationTable,
                                        description="Evaluation against truth.")
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig,
                                   description="The process runtime of the distributed mode "
                                   "(docs/runtime.md).")
    tracking: TrackingParams = Field(default_factory=TrackingParams,
                                     description="Trajectories (docs/tracking.md); in "
                                     "distmocap run on by default when the capture has a frame "
                                     "rate, off with enabled = false.")
    output: PublishConfig = Field(default_factory=PublishConfig,
                                  description="The live points stream (docs/formats.md); on "
                                  "with publish = ENDPOINT.")


def _split(path: Path):
    """The merged document of a config file (``base`` chains resolved), split into scene keys
    and job keys. A top-level key that is neither is an error, with a suggestion from both."""
    import difflib

    from .scene.scenarios import SceneConfig, load_with_base
    doc = load_with_base(path, ())
    job = {k: doc.pop(k) for k in JOB_TABLES if k in doc and k not in SHARED_TABLES}
    output = doc.get("output")
    if isinstance(output, dict):
        mine = {k: output.pop(k) for k in list(output) if k in PublishConfig.model_fields}
        if mine:
            job["output"] = mine
        if not output:
            del doc["output"]
    known = list(SceneConfig.model_fields) + list(JOB_TABLES)
    for key in doc:
        if key not in SceneConfig.model_fields:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{path}: unknown key {key!r}{hint}")
    return doc, job


def load_job(path):
    """Read a run config: returns (scene config or None, JobConfig)."""
    from .scene.scenarios import parse_scene_config
    path = Path(path)
    scene_doc, job_doc = _split(path)
    job = parse_model(job_doc, JobConfig, source=str(path))
    if job.capture is not None:
        if scene_doc:
            extra = ", ".join(sorted(scene_doc))
            raise ConfigError(f"{path}: a config with [capture] describes no scene; "
                              f"remove: {extra}")
        return None, job
    if not scene_doc:
        raise ConfigError(f"{path}: no scene (room, rigs, subjects, ...) and no [capture] table")
    return parse_scene_config(scene_doc, source=str(path)), job


def load_job_tables(path) -> JobConfig:
    """The job tables of a batch config (`distmocap batch`): a run config without a scene and
    without [capture] (the captures are given on the command line); None: the defaults."""
    if path is None:
        return JobConfig()
    path = Path(path)
    scene_doc, job_doc = _split(path)
    if scene_doc:
        raise ConfigError(f"{path}: a batch config holds job tables only (the captures are "
                          f"given on the command line); remove: {', '.join(sorted(scene_doc))}")
    job = parse_model(job_doc, JobConfig, source=str(path))
    if job.capture is not None:
        raise ConfigError(f"{path}: [capture]: a batch config names no capture (they are given "
                          "on the command line)")
    return job


def load_scene_for_generate(path, frames=None, noise_px=None, seed=None):
    """The scene of a scene or run config, with command-line overrides applied."""
    from .scene.scenarios import merge_config, parse_scene_config
    path = Path(path)
    scene_doc, job_doc = _split(path)
    parse_model(job_doc, JobConfig, source=str(path))  # job tables must be valid too
    if not scene_doc:
        raise ConfigError(f"{path}: no scene to generate (a [capture] config names recorded "
                          "files)")
    over = {}
    if frames is not None:
        over["frames"] = frames
    if seed is not None:
        over["seed"] = seed
    if noise_px is not None:
        over["detection"] = {"noise_px": noise_px}
    return parse_scene_config(merge_config(scene_doc, over), source=str(path))


@dataclass
class Reconstruction:
    """What `reconstruct_capture` did: the run summary, the distributed runtime's metrics (else
    None), the tree mode's per-level statistics (else None), the failure that ended a
    distributed run early (its frames done are written; else None) and the seconds the mode
    took to set up (reconstructor, visibility grid, runtime objects)."""

    summary: object
    metrics: object = None
    levels: object = None
    failure: Exception | None = None
    setup_s: float = 0.0


def _say_if_compiling() -> None:
    """Tell the user when the kernels are about to compile (the first run after an install):
    the camera error's measurement, or the first frame, compiles them in this process, and the
    fork server then finds them cached."""
    import logging

    from .runtime.preload import COMPILING_NOTICE, kernel_cache_missing
    if kernel_cache_missing():
        logging.getLogger("distmocap.status").info(COMPILING_NOTICE)


def reconstruct_capture(mode, rig, centroids, out, params, plan=None, runtime=None,
                        rate_hz=100.0, progress=True, tracking=None,
                        publish=None) -> Reconstruction:
    """Reconstruct a centroid file in any mode: the one dispatcher of `distmocap run` and
    `distmocap reconstruct` (`pipeline.make_stream`, `pipeline.stream_file`); `publish`: a
    PublishConfig (the live points stream) or None. `centroids` may be a
    `runtime.cameras.LiveSource` (live cameras) instead of a file.

    The camera error is resolved first (`reconstruct.camera_error.resolve_camera_error` on
    the file's first frames; a live source's first frames with centroids are received and
    held back until it is measured, then reconstructed first), so that every mode runs on the
    same numbers; the summary's ``camera_error`` says what was measured and used."""
    from . import pipeline
    from .errors import NodeFailed

    from .reconstruct.camera_error import first_frames, resolve_camera_error

    t0 = time.perf_counter()
    _say_if_compiling()
    # camera_error_px: "auto" measured (a configured value checked) on the first frames, the
    # same resolved parameters for every mode
    if isinstance(centroids, (str, Path)):
        first = first_frames(rig, centroids)
    else:
        from .reconstruct.camera_error import AUTO_FRAMES
        from .reconstruct.frame import centroids_from_frame
        first = [centroids_from_frame(f.frame, f.cam, f.uv, rig)
                 for f in centroids.first_frames(AUTO_FRAMES)]
    params, camera_error = resolve_camera_error(params, rig, first)
    stream, points_filter = pipeline.make_stream(mode, rig, params, plan, runtime)
    levels = LevelStats() if mode == "tree" else None
    setup_s = time.perf_counter() - t0
    try:
        summary, metrics = pipeline.stream_file(rig, centroids, out, stream, rate_hz, progress,
                                                tracking, points_filter=points_filter,
                                                on_result=levels, publish=publish,
                                                camera_error=camera_error.to_dict(rig.names))
    except NodeFailed as exc:  # the frames done are written: report them, then fail
        if getattr(exc, "summary", None) is None:
            raise
        return Reconstruction(exc.summary, exc.metrics, levels, exc, setup_s)
    return Reconstruction(summary, metrics, levels, None, setup_s)


def plan_for(rig, plan_path=None, strategy="affinity", seed=None):
    """The plan of a tree run: read (and checked against the rig) or made."""
    from .plan.tree import Plan
    if plan_path is not None:
        plan = Plan.read(plan_path)
        plan.check_against(rig)
        return plan
    from .plan.affinity import make_plan
    return make_plan(rig, strategy=strategy, seed=seed)


class LevelStats:
    """Collects the tree mode's per-frame statistics (`on_result` of `reconstruct_file`)."""

    def __init__(self):
        self.frames = []

    def __call__(self, result):
        st = result.stats
        self.frames.append({"frame": result.frame, "levels": st["levels"],
                            "eq31_s": st["eq31_s"], "nodes_s": st["nodes_s"]})

    def table(self) -> str:
        from .reconstruct.tree import level_table
        return level_table(self.frames) if self.frames else "(no frame reconstructed)"

    def to_dict(self) -> dict:
        import numpy as np
        eq31 = [f["eq31_s"] for f in self.frames]
        return {"frames": self.frames,
                "eq31_s_mean": float(np.mean(eq31)) if eq31 else None,
                "table": self.table()}


CAPTURE_RECORD = "capture.json"
"""In a run's output folder: which scene its generated capture is, and the files' sizes and
modification times when it was written (`_reusable_capture`)."""


def _capture_files(out_dir: Path) -> dict:
    names = ("calibration.toml", "centroids.csv", "centroids.dmcb", "truth.csv")
    return {n: [st.st_size, st.st_mtime_ns] for n in names
            if (p := out_dir / n).is_file() and (st := p.stat())}


def _remember_capture(scene, out_dir: Path, stats) -> None:
    from .scene.scenarios import scene_key
    write_json(out_dir / CAPTURE_RECORD, {"key": scene_key(scene), "stats": stats.to_dict(),
                                          "files": _capture_files(out_dir)})


def _reusable_capture(scene, out_dir: Path):
    """The statistics of the capture already in `out_dir` when it is exactly what `scene`
    would generate (the same `scene_key`, its files untouched since), else None."""
    import json

    from .scene.scenarios import SceneStats, scene_key
    try:
        record = json.loads((out_dir / CAPTURE_RECORD).read_text())
        if record["key"] != scene_key(scene) or record["files"] != _capture_files(out_dir):
            return None
        return SceneStats(**record["stats"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_job(path, echo=print, progress=True, detailed=False, listen=None,
            max_latency_ms=None) -> dict:
    """Run the job a config describes; returns the summary (also written as summary.json).
    `detailed`: the distributed mode's per-level table with its CPU columns. `listen`: an
    endpoint for live cameras (``--listen-cameras``), instead of the capture's centroids (the
    generated scene's, or ``[capture]``'s); `max_latency_ms`: the live source's bound instead
    of ``[capture] max_latency_ms``."""
    from .evaluate import evaluate
    from .io.calibration import read_calibration
    from .io.truth import iter_truth
    from .pipeline import open_recon, recon_outputs

    path = Path(path)
    scene, job = load_job(path)
    out_dir = Path(job.run.out_dir) if job.run.out_dir else Path("distmocap-out") / path.stem
    if job.capture is not None:
        for what in ("calibration", "centroids", "truth"):
            name = getattr(job.capture, what)
            if name is not None and not (path.parent / name).is_file():
                raise ConfigError(f"{path}: capture.{what}: file not found: "
                                  f"{path.parent / name}")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{path}: run.out_dir: cannot create {out_dir}: "
                          f"{exc.strerror or exc}") from None
    summary = {"config": str(path), "mode": job.run.mode, "out_dir": str(out_dir)}
    t0 = time.perf_counter()
    written = []  # names of the files this run writes, for its last line
    if scene is not None:
        from .scene.scenarios import write_scene
        reused = _reusable_capture(scene, out_dir)
        if reused is not None:
            echo(f"[1/3] generate: {path.name}: the capture in {out_dir} is this scene's "
                 "(same config and generator): reused")
            stats = reused
        else:
            echo(f"[1/3] generate: {path.name} -> {out_dir}")
            stats = write_scene(scene, out_dir, progress=progress)
            _remember_capture(scene, out_dir, stats)
            written += ["calibration.toml", f"centroids.{scene.output.centroid_format}",
                        "truth.csv", CAPTURE_RECORD]
        echo("      " + stats.format().replace("\n", "\n      "))
        summary["scene"] = stats.to_dict()
        summary["scene_reused"] = reused is not None
        calibration = out_dir / "calibration.toml"
        centroids = out_dir / f"centroids.{scene.output.centroid_format}"
        truth = out_dir / "truth.csv"
        rate_hz = scene.rate_hz
    else:
        cap = job.capture
        base = path.parent
        calibration = base / cap.calibration
        centroids = base / cap.centroids if cap.centroids else None
        truth = base / cap.truth if cap.truth else None
        rate_hz = cap.rate_hz
        echo(f"[1/3] capture: {centroids or cap.source}")
    # tracking: on unless switched off, when the frame rate is known (a scene has one; a
    # recorded capture when its [capture] table gives it)
    tracking = job.tracking.resolved(scene is not None
                                     or "rate_hz" in job.capture.model_fields_set)
    rig = read_calibration(calibration)
    live = None
    if listen is not None or (job.capture is not None and job.capture.source is not None):
        base = job.capture if job.capture is not None else LiveConfig()
        live = LiveConfig(**{k: getattr(base, k) for k in LiveConfig.model_fields})
        if listen is not None:
            live = live.model_copy(update={"source": listen})
        if max_latency_ms is not None:
            live = live.model_copy(update={"max_latency_ms": float(max_latency_ms)})
    elif max_latency_ms is not None:
        raise ConfigError("--max-latency-ms: this run reads no live cameras (--listen-cameras or "
                          "[capture] source)")
        live = live.relative_to(path.parent)
    recon_path = out_dir / f"recon.{job.run.output_format}"
    echo(f"[2/3] reconstruct ({job.run.mode}, {len(rig)} cameras) -> {recon_path}")
    plan = None
    if job.run.mode in ("tree", "distributed"):
        plan = plan_for(rig, path.parent / job.run.plan if job.run.plan else None,
                        job.run.plan_strategy, job.run.plan_seed)
        if job.run.plan is None:
            plan.write(out_dir / "plan.json")
            written.append("plan.json")
        echo(f"      plan: {plan.strategy}, {plan.n_levels} levels, {len(plan.nodes)} nodes")
    if live is not None:
        from .runtime.cameras import LiveSource
        with LiveSource(live, rig.names, "--listen-cameras" if listen else "capture.source") \
                as source:
            echo(f"      listening for the cameras on {live.source} (Ctrl-C ends the run)")
            done = reconstruct_capture(job.run.mode, rig, source, recon_path,
                                       job.reconstruction, plan,
                                       job.runtime.relative_to(path.parent), rate_hz, False,
                                       tracking, job.output.relative_to(path.parent))
    else:
        done = reconstruct_capture(job.run.mode, rig, centroids, recon_path,
                                   job.reconstruction, plan,
                                   job.runtime.relative_to(path.parent), rate_hz, progress,
                                   tracking, job.output.relative_to(path.parent))
    run, metrics, levels, failure = done.summary, done.metrics, done.levels, done.failure
    written += [p.name for p in recon_outputs(recon_path, rig, tracking)]
    summary["setup_s"] = done.setup_s
    echo("      " + run.format().replace("\n", "\n      "))
    if metrics is not None:
        echo("      " + metrics.summary_table(detailed).replace("\n", "\n      "))
        write_json(out_dir / "metrics.json", metrics.to_dict())
        written.append("metrics.json")
    summary["reconstruction"] = run.to_dict()
    if levels is not None:
        echo("      per level (thesis Table 5.2):")
        echo("      " + levels.table().replace("\n", "\n      "))
        summary["levels"] = levels.to_dict()
    if job.run.output_format == "trc":
        echo("[3/3] evaluate: a TRC file is not read back; skipped (output_format csv or c3d "
             "to evaluate)")
    elif truth is not None and Path(truth).exists():
        echo("[3/3] evaluate against truth")
        result = evaluate(iter_truth(truth), open_recon(recon_path),
                          tolerance_m=job.evaluation.tolerance_mm / 1000.0,
                          min_rays=job.evaluation.min_rays, truth_name=str(truth),
                          recon_name=str(recon_path))
        result.write_per_frame_csv(out_dir / "evaluation.csv")
        written.append("evaluation.csv")
        echo("      " + result.summary_table().replace("\n", "\n      "))
        summary["evaluation"] = result.to_dict()
    else:
        echo("[3/3] evaluate: no truth, skipped")
    if recon_path.suffix != ".trc" and recon_path.exists():
        from .show import show_files
        plan_file = path.parent / job.run.plan if job.run.plan else out_dir / "plan.json"
        show_files(out_dir / "show.html", calibration,
                   plan=plan_file if plan is not None else None, recon=recon_path,
                   truth=truth if truth is not None and Path(truth).exists() else None,
                   tolerance_m=job.evaluation.tolerance_mm / 1000.0,
                   min_rays=job.evaluation.min_rays)
        written.append("show.html")
    summary["wall_s"] = time.perf_counter() - t0
    if failure is not None:
        summary["failure"] = str(failure).splitlines()[0]
    write_json(out_dir / "summary.json", summary, indent=2)
    written.append("summary.json")
    echo(f"wrote {out_dir}/: {', '.join(sorted(written))}")
    if failure is not None:
        raise failure  # a non-zero exit: the run ended early (its output says what it did)
    return summary
