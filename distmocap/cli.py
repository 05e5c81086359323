"""The `distmocap` command line: a thin click layer over the library.

Each command parses its options, calls the library, and turns a `DistmocapError` into a one-line
message with a non-zero exit code. Internal errors are reported in one line too (``--debug``
shows the traceback).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import sys
from pathlib import Path

import click

from . import __version__
from .errors import DistmocapError
from .interrupt import Interrupted
from .interrupt import install as install_signal_handlers

log = logging.getLogger("distmocap")

EXIT_USER_ERROR = 1
EXIT_INTERNAL_ERROR = 3
EXIT_INTERRUPTED = 130


def _report_errors(fn):
    """Run a command body; user errors and crashes become one line on stderr and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = click.get_current_context()
        debug = ctx.find_root().params.get("debug", False)
        try:
            return fn(*args, **kwargs)
        except DistmocapError as exc:
            if debug:
                raise
            click.echo(f"distmocap {ctx.info_name}: error: {exc}", err=True)
            ctx.exit(EXIT_USER_ERROR)
        except Interrupted as exc:
            click.echo(f"distmocap {ctx.info_name}: interrupted ({exc}); no output written",
                       err=True)
            ctx.exit(exc.exit_code)
        except KeyboardInterrupt:
            click.echo(f"distmocap {ctx.info_name}: interrupted; no output written", err=True)
            ctx.exit(EXIT_INTERRUPTED)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except BrokenPipeError:
            # the reader of our output went away (e.g. `| head`): nothing more to say
            sys.stderr = open(os.devnull, "w")
            ctx.exit(0)
        except Exception as exc:  # noqa: BLE001 - the promise is: never a traceback
            if isinstance(exc.__context__, (KeyboardInterrupt, Interrupted)):
                # a signal landed inside a compiled kernel (numba wraps it in SystemError)
                click.echo(f"distmocap {ctx.info_name}: interrupted; no output written",
                           err=True)
                ctx.exit(getattr(exc.__context__, "exit_code", EXIT_INTERRUPTED))
            if debug:
                raise
            msg = str(exc).splitlines()[0] if str(exc) else ""
            click.echo(f"distmocap {ctx.info_name}: internal error: {type(exc).__name__}: {msg} "
                       "(rerun with --debug for the traceback)", err=True)
            ctx.exit(EXIT_INTERNAL_ERROR)

    return wrapper


def _existing_file(path: str, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise DistmocapError(f"{p}: {what} file not found")
    if p.is_dir():
        raise DistmocapError(f"{p}: is a directory, expected a {what} file")
    return p


def _writable_parent(path) -> Path:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise DistmocapError(f"{p}: cannot write: folder {parent} does not exist")
    return p


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="distmocap")
@click.option("--debug", is_flag=True, help="Show Python tracebacks for errors.")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(debug, verbose):
    """distmocap: reconstruct 3D marker positions from many calibrated cameras.

    Generate synthetic captures, plan the reconstruction tree, reconstruct (centralized,
    in-process tree, or distributed over one OS process per tree node) and evaluate against
    ground truth. File formats: docs/formats.md.
    """
    install_signal_handlers()
    level = logging.WARNING - 10 * verbose
    logging.basicConfig(level=max(level, logging.DEBUG), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    # what a user waits for (a first run's kernel compile): plain lines, at every verbosity
    status = logging.getLogger("distmocap.status")
    if not status.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("      %(message)s"))
        status.addHandler(handler)
    status.setLevel(logging.INFO)
    status.propagate = False


@main.command()
@click.option("--config", "config_path", required=True, metavar="SCENE.toml",
              help="Scene config (see configs/ and docs/scenarios.md).")
@click.option("--out", "out_dir", required=True, metavar="DIR",
              help="Output folder: calibration.toml, centroids.csv, truth.csv.")
@click.option("--frames", type=click.IntRange(min=1), default=None,
              help="Override the number of frames of the scene.")
@click.option("--noise-px", type=click.FloatRange(min=0), default=None,
              help="Override the Gaussian centroid noise sigma in pixels.")
@click.option("--seed", type=int, default=None, help="Override the scene's random seed.")
@click.option("--quiet", is_flag=True, help="No progress bar and no statistics.")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as one JSON object.")
@_report_errors
def generate(config_path, out_dir, frames, noise_px, seed, quiet, as_json):
    """Generate a synthetic capture: calibration, 2D centroids and 3D ground truth.

    Deterministic by seed. Prints the scene statistics (views per marker, centroids per camera,
    markers seen by at least 3 cameras).
    """
    from .jobs import load_scene_for_generate
    from .scene.scenarios import write_scene

    cfg = load_scene_for_generate(_existing_file(config_path, "scene config"),
                                  frames=frames, noise_px=noise_px, seed=seed)
    stats = write_scene(cfg, Path(out_dir), progress=not quiet and not as_json)
    if as_json:
        click.echo(json.dumps(stats.to_dict()))
    elif not quiet:
        click.echo(stats.format())
        click.echo(f"wrote {out_dir}")


@main.command()
@click.option("--calibration", "calibration_path", required=True, metavar="CAL.toml",
              help="Camera calibration: anipose-compatible TOML, Vicon .xcp or Qualisys .qca.txt.")
@click.option("--out", "out_path", required=True, metavar="PLAN.json",
              help="The plan file to write (JSON, see docs/plan.md).")
@click.option("--strategy", type=click.Choice(["affinity", "random"]), default="affinity",
              show_default=True, help="Pair cameras by affinity (thesis ch. 4) or at random.")
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Seed of the random strategy (default: a fresh one, recorded in the plan).")
@click.option("--voxel-m", type=click.FloatRange(min=0, min_open=True), default=0.25,
              show_default=True, help="Voxel edge of the shared-volume grid, metres.")
@click.option("--angle-weight", type=click.FloatRange(min=0), default=0.25, show_default=True,
              help="Weight of the angle cost.")
@click.option("--volume-weight", type=click.FloatRange(min=0), default=0.75, show_default=True,
              help="Weight of the shared-volume cost.")
@click.option("--show", is_flag=True, help="Also print the tree, level by level.")
@_report_errors
def plan(calibration_path, out_path, strategy, seed, voxel_m, angle_weight, volume_weight, show):
    """Plan the reconstruction tree: which cameras meet in which node.

    Level 1 pairs the cameras with the best affinity (shared volume and the angle between their
    optical axes); each higher level pairs the groups of the level below, up to the root. An odd
    group out at a level goes up unchanged. Prints a summary (and the tree with --show).
    """
    import time

    from .io.calibration import read_calibration
    from .plan.affinity import make_plan

    rig = read_calibration(_existing_file(calibration_path, "calibration"))
    _writable_parent(out_path)
    t0 = time.perf_counter()
    result = make_plan(rig, strategy, seed=seed, angle_weight=angle_weight,
                       volume_weight=volume_weight, voxel_m=voxel_m)
    elapsed = time.perf_counter() - t0
    result.write(out_path)
    if show:
        click.echo(result.show())
    click.echo(result.summary(elapsed))
    click.echo(f"wrote {out_path}")


@main.command()
@click.option("--truth", "truth_path", required=True, metavar="TRUTH.csv",
              help="Ground truth CSV (frame,marker,x,y,z,n_views).")
@click.option("--recon", "recon_path", required=True, metavar="OUT.csv|OUT.c3d",
              help="Reconstruction to score (CSV or C3D).")
@click.option("--tolerance-mm", type=click.FloatRange(min=0, min_open=True), default=15.0,
              show_default=True, help="Largest distance at which a point matches a marker.")
@click.option("--min-rays", type=click.IntRange(min=1), default=3, show_default=True,
              help="A truth marker is reconstructable when seen by at least this many cameras.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--per-frame", "per_frame", default=None, metavar="FRAMES.csv",
              help="Also write one row per frame to this CSV.")
@_report_errors
def evaluate(truth_path, recon_path, tolerance_mm, min_rays, as_json, per_frame):
    """Score a reconstruction against ground truth: found, missed, ghosts, RMS error.

    Per frame, reconstructed points are assigned one-to-one to truth markers within the
    tolerance (optimal assignment). Missed = reconstructable markers left unmatched;
    ghosts = reconstructed points left unmatched.
    """
    from .evaluate import evaluate as run_evaluation
    from .io.truth import iter_truth
    from .pipeline import open_recon

    if per_frame:
        _writable_parent(per_frame)
    truth = iter_truth(_existing_file(truth_path, "truth"))
    recon = open_recon(_existing_file(recon_path, "reconstruction"))
    result = run_evaluation(truth, recon, tolerance_m=tolerance_mm / 1000.0, min_rays=min_rays,
                            truth_name=str(truth_path), recon_name=str(recon_path))
    if per_frame:
        result.write_per_frame_csv(per_frame)
    if as_json:
        click.echo(json.dumps(result.to_dict()))
    else:
        click.echo(result.summary_table())


@main.command()
@click.option("--calibration", "calibration_path", required=True, metavar="CAL.toml",
              help="The rig (TOML, Vicon .xcp or Qualisys .qca.txt): camera positions, view "
                   "directions and frusta, capture volume.")
@click.option("--plan", "plan_path", default=None, metavar="PLAN.json",
              help="Colour the cameras by the plan's subtrees.")
@click.option("--recon", "recon_path", default=None, metavar="OUT.csv|OUT.c3d",
              help="Draw a frame's points (and trajectories, when the file has tracks).")
@click.option("--truth", "truth_path", default=None, metavar="TRUTH.csv",
              help="Draw the frame's markers; with --recon: found, missed and ghosts.")
@click.option("--frame", type=click.IntRange(min=0), default=None,
              help="The frame shown (default: the first of --recon, else of --truth).")
@click.option("--tolerance-mm", type=click.FloatRange(min=0, min_open=True), default=15.0,
              show_default=True, help="Largest distance at which a point matches a marker.")
@click.option("--out", "out_path", required=True, metavar="X.png|X.html",
              help="The picture: PNG, or one self-contained interactive HTML file.")
@_report_errors
def show(calibration_path, plan_path, recon_path, truth_path, frame, tolerance_mm, out_path):
    """Draw a rig, a plan, a frame's points against the truth, and trajectories.

    What is given decides what is drawn; the extension of --out picks PNG or HTML (a 3D view
    that turns with the mouse, readable without a network).
    """
    from .show import show_files

    _writable_parent(out_path)
    drawing = show_files(out_path, _existing_file(calibration_path, "calibration"),
                         plan=plan_path and _existing_file(plan_path, "plan"),
                         recon=recon_path and _existing_file(recon_path, "reconstruction"),
                         truth=truth_path and _existing_file(truth_path, "truth"),
                         frame=frame, tolerance_m=tolerance_mm / 1000.0)
    click.echo(f"{drawing.title}: " + ", ".join(
        f"{layer.name}" for layer in drawing.layers if layer.kind == "points"))
    click.echo(f"wrote {out_path}")


@main.command()
@click.option("--calibration", "calibration_path", required=True, metavar="CAL.toml",
              help="Camera calibration: anipose-compatible TOML, Vicon .xcp or Qualisys .qca.txt.")
@click.option("--centroids", "centroids_path", default=None, metavar="CENTROIDS.csv",
              help="2D centroids: CSV (frame,camera,x,y) or the .dmcb binary stream.")
@click.option("--listen-cameras", "listen", default=None, metavar="tcp://ADDR:PORT",
              help="Instead of --centroids: live cameras PUSH their centroids to a socket bound "
                   "here (docs/formats.md, live camera stream; `distmocap replay` plays a file "
                   "so); timeouts and keys: the [capture] table of --config. Ends when every "
                   "camera sent its end of stream, or on Ctrl-C.")
@click.option("--max-latency-ms", "max_latency_ms", type=click.FloatRange(min=0, min_open=True),
              default=None, metavar="MS",
              help="With --listen-cameras: a frame older than this when its turn comes, while a "
                   "newer one is there, is dropped and logged lost (default 1000, or "
                   "[capture] max_latency_ms).")
@click.option("--out", "out_path", required=True, metavar="OUT.csv|OUT.c3d|OUT.trc",
              help="Reconstructed points; the extension chooses CSV, C3D or TRC. A frame "
                   "log OUT.frames.csv is written beside it.")
@click.option("--mode", type=click.Choice(["centralized", "tree", "distributed"]),
              default="centralized", show_default=True, help="Reconstruction algorithm/runtime.")
@click.option("--plan", "plan_path", default=None, metavar="PLAN.json",
              help="Affinity plan (tree and distributed modes).")
@click.option("--config", "config_path", default=None, metavar="RECON.toml",
              help="Settings: the [reconstruction], [runtime] (distributed mode), [tracking] "
                   "(with --track) and [output] (live stream) tables of this file.")
@click.option("--rate-hz", type=click.FloatRange(min=0, min_open=True), default=100.0,
              show_default=True, help="Frame rate written into C3D output.")
@click.option("--stats", "stats_path", default=None, metavar="STATS.json",
              help="Tree mode: also write the per-level statistics (thesis Table 5.2) here.")
@click.option("--metrics", "metrics_path", default=None, metavar="METRICS.json",
              help="Distributed mode: also write the runtime's measurements here (compute, "
                   "communication, bytes, latency, throughput, memory).")
@click.option("--quiet", is_flag=True, help="No progress bar and no summary.")
@click.option("--track", is_flag=True, help="Link the points into trajectories (a track "
              "column, bridged gaps, short-lived points to OUT.rejected.csv; settings: the "
              "[tracking] table of --config, docs/tracking.md).")
@click.option("--publish", "publish_endpoint", default=None, metavar="tcp://ADDR:PORT",
              help="Also send every frame as it is written on a ZeroMQ PUB socket bound here "
                   "(docs/formats.md, live points stream; keys and queue: the [output] table "
                   "of --config).")
@click.option("--detail", is_flag=True, help="Distributed mode: the per-level table with the "
              "CPU time of the steps and of the wire too.")
@click.option("--json", "as_json", is_flag=True, help="Print the run summary as JSON.")
@_report_errors
def reconstruct(calibration_path, centroids_path, listen, max_latency_ms, out_path, mode,
                plan_path, config_path, rate_hz, stats_path, metrics_path, track,
                publish_endpoint, detail, quiet, as_json):
    """Reconstruct 3D markers from calibrated 2D centroids, frame by frame.

    Every frame is accounted for in OUT.frames.csv: ok, empty (no centroids in the input) or
    lost (with the reason).
    """
    from .io.files import write_json
    from .io.calibration import read_calibration
    from .jobs import plan_for, reconstruct_capture
    from .reconstruct.params import load_reconstruction_params

    rig = read_calibration(_existing_file(calibration_path, "calibration"))
    params = load_reconstruction_params(
        _existing_file(config_path, "reconstruction config") if config_path else None)
    if centroids_path is None and listen is None:
        raise click.UsageError("Missing option '--centroids' (or --listen-cameras ENDPOINT)")
    if centroids_path is not None and listen is not None:
        raise DistmocapError("give --centroids FILE or --listen-cameras ENDPOINT, not both")
    if max_latency_ms is not None and listen is None:
        raise DistmocapError("--max-latency-ms goes with --listen-cameras")
    if centroids_path is not None:
        _existing_file(centroids_path, "centroids")
    if stats_path is not None:
        if mode != "tree":
            raise DistmocapError("--stats holds the tree's per-level statistics: use it with "
                                 "--mode tree")
        _writable_parent(stats_path)
    if metrics_path is not None:
        if mode != "distributed":
            raise DistmocapError("--metrics holds the process runtime's measurements: use it "
                                 "with --mode distributed")
        _writable_parent(metrics_path)
    tracking = _tracking_params(config_path) if track else None
    if plan_path is not None and mode == "centralized":
        raise DistmocapError("--plan is used by the tree and distributed modes, not by "
                             "--mode centralized")
    runtime = _runtime_config(config_path) if mode == "distributed" else None
    publish = _publish_config(config_path, publish_endpoint)
    plan = None
    if mode in ("tree", "distributed"):
        plan = plan_for(rig, _existing_file(plan_path, "plan") if plan_path else None)
    if listen is not None:
        from .runtime.cameras import LiveSource
        live = _live_config(config_path, listen)
        if max_latency_ms is not None:
            live = live.model_copy(update={"max_latency_ms": max_latency_ms})
        with LiveSource(live, rig.names, "--listen-cameras") as src:
            if not quiet and not as_json:
                click.echo(f"listening for the cameras on {listen} (Ctrl-C ends the run)",
                           err=True)
            done = reconstruct_capture(mode, rig, src, out_path, params, plan, runtime,
                                       rate_hz, False, tracking, publish)
    else:
        done = reconstruct_capture(mode, rig, centroids_path, out_path, params, plan, runtime,
                                   rate_hz, not quiet and not as_json, tracking, publish)
    summary, metrics, levels = done.summary, done.metrics, done.levels
    if stats_path is not None:
        write_json(stats_path, levels.to_dict())
    if metrics_path is not None and metrics is not None:
        write_json(metrics_path, metrics.to_dict())
    if as_json:
        d = summary.to_dict()
        if levels is not None:
            d["eq31_s_mean"] = levels.to_dict()["eq31_s_mean"]
        click.echo(json.dumps(d))
    elif not quiet:
        click.echo(summary.format())
        if levels is not None:
            click.echo(levels.table())
        if metrics is not None:
            click.echo(metrics.summary_table(detailed=detail))
        click.echo(f"wrote {out_path}")
    if done.failure is not None:
        raise done.failure


def _config_table(config_path, name: str, model, ignore=()):
    """The [name] table of a --config file as `model` (its defaults without a file or a
    table), without the keys `ignore` (another model's); a `name` that is not a table is a
    one-line error."""
    from .config import load_toml, parse_model

    doc = load_toml(config_path) if config_path else {}
    table = doc.get(name, {})
    if not isinstance(table, dict):
        raise DistmocapError(f"{config_path}: {name} must be a table")
    table = {k: v for k, v in table.items() if k not in ignore}
    return parse_model(table, model, source=str(config_path or "defaults"), prefix=f"{name}.")


def _runtime_config(config_path):
    """The [runtime] table of a --config file, key paths relative to the file."""
    from .runtime.config import RuntimeConfig

    config = _config_table(config_path, "runtime", RuntimeConfig)
    return config.relative_to(Path(config_path).parent) if config_path else config


def _publish_config(config_path, endpoint):
    """The [output] table of a --config file (key paths relative to it), publishing on
    `endpoint` when given (--publish); None when nothing is published."""
    from .runtime.publish import PublishConfig
    from .scene.scenarios import OutputConfig

    # a run config's [output] also holds the scene's keys (what `generate` writes)
    config = _config_table(config_path, "output", PublishConfig,
                           ignore=tuple(OutputConfig.model_fields))
    if config_path:
        config = config.relative_to(Path(config_path).parent)
    if endpoint is not None:
        config = config.model_copy(update={"publish": endpoint})
    return config if config.publish else None


def _live_config(config_path, endpoint):
    """The live camera settings of the [capture] table of a --config file (key paths relative
    to it), listening on `endpoint`."""
    from .runtime.cameras import LiveConfig

    config = _config_table(config_path, "capture", LiveConfig,
                           ignore=("calibration", "centroids", "truth", "rate_hz"))
    if config_path:
        config = config.relative_to(Path(config_path).parent)
    return config.model_copy(update={"source": endpoint})


def _tracking_params(config_path):
    """The [tracking] table of a --config file, switched on."""
    from .track.params import TrackingParams

    return _config_table(config_path, "tracking", TrackingParams).model_copy(
        update={"enabled": True})


@main.command()
@click.option("--config", "config_path", required=True, metavar="RUN.toml",
              help="The job: a scene (or a [capture] table) plus [run], [reconstruction] and "
                   "[evaluation] tables. Try configs/demo.toml.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.option("--detail", is_flag=True, help="Distributed mode: the per-level table with the "
              "CPU time of the steps and of the wire too.")
@click.option("--listen-cameras", "listen", default=None, metavar="tcp://ADDR:PORT",
              help="Reconstruct live cameras that PUSH their centroids to a socket bound here "
                   "(instead of the capture's centroid file; settings: the [capture] table). "
                   "Ends when every camera sent its end of stream, or on Ctrl-C.")
@click.option("--max-latency-ms", "max_latency_ms", type=click.FloatRange(min=0, min_open=True),
              default=None, metavar="MS",
              help="Live cameras: a frame older than this when its turn comes, while a newer "
                   "one is there, is dropped and logged lost (default 1000, or [capture] "
                   "max_latency_ms).")
@_report_errors
def run(config_path, quiet, detail, listen, max_latency_ms):
    """Run the whole job one config describes: generate (or read) -> reconstruct -> evaluate.

    Results go to the [run] out_dir (default distmocap-out/<config name>/): calibration,
    centroids and truth (when generated), recon.csv, its frame log, evaluation.csv, show.html
    (a 3D view of the result) and summary.json.
    """
    from .jobs import run_job

    run_job(_existing_file(config_path, "run config"), echo=click.echo, progress=not quiet,
            detailed=detail, listen=listen, max_latency_ms=max_latency_ms)


@main.command()
@click.option("--centroids", "centroids_path", required=True, metavar="CENTROIDS.csv",
              help="The recorded capture: CSV or .dmcb.")
@click.option("--calibration", "calibration_path", required=True, metavar="CAL.toml",
              help="Its calibration (the camera names).")
@click.option("--to", "endpoint", required=True, metavar="tcp://HOST:PORT",
              help="Where the run listens for cameras ([capture] source, --listen-cameras).")
@click.option("--rate-hz", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="Frames per second; 0: as fast as the receiver takes them.")
@click.option("--cameras", default=None, metavar="NAME,NAME",
              help="Play only these cameras (e.g. one camera server's); default every camera.")
@click.option("--secret-key", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="CURVE: this sender's key pair (NAME.key_secret; its public key in the "
                   "run's capture.authorized folder).")
@click.option("--server-key", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="CURVE: the run's public key (the .key of its capture.secret_key).")
@_report_errors
def replay(centroids_path, calibration_path, endpoint, rate_hz, cameras, secret_key,
           server_key):
    """Play a recorded capture as live cameras: one sender per camera, each PUSHing one
    message per frame (docs/formats.md, live camera stream), then its end of stream.

    At the capture's frame rate with --rate-hz (as fast as possible without); Ctrl-C stops
    it and still sends the end of stream, so the run ends cleanly on what it received.

    \b
    Example (two terminals):
      distmocap run --config configs/demo.toml --listen-cameras tcp://127.0.0.1:7300
      distmocap replay --centroids distmocap-out/demo/centroids.csv \\
          --calibration distmocap-out/demo/calibration.toml --to tcp://127.0.0.1:7300
    """
    import threading

    from .interrupt import Interrupted
    from .io.calibration import read_calibration
    from .runtime.replay import replay as play

    rig = read_calibration(_existing_file(calibration_path, "calibration"))
    _existing_file(centroids_path, "centroids")
    names = [n.strip() for n in cameras.split(",") if n.strip()] if cameras else None
    stop = threading.Event()
    try:
        done = play(centroids_path, rig, endpoint, rate_hz, names, secret_key, server_key,
                    stop)
    except Interrupted:
        click.echo("distmocap replay: interrupted; end of stream sent", err=True)
        return
    sent = sum(done["messages"].values())
    click.echo(f"replayed {done['frames']} frames of {done['cameras']} cameras to {endpoint}: "
               f"{sent} messages in {done['wall_s']:.1f} s")


@main.command()
@click.argument("captures", nargs=-1, required=True, metavar="CAPTURE...")
@click.option("--config", "config_path", default=None, metavar="JOB.toml",
              help="Job tables for every capture: [run] (mode centralized or tree, "
                   "output_format, plan), [reconstruction], [tracking], [evaluation].")
@click.option("--out", "out_dir", default="distmocap-out/batch", show_default=True,
              metavar="DIR", help="Outputs: DIR/NAME/ per capture.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:8786",
              help="A running dask scheduler (default: a LocalCluster on this machine).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="LocalCluster worker processes (default: the usable cores).")
@click.option("--chunk-frames", type=click.IntRange(min=1), default=None,
              help="Split captures longer than this into tasks of this many frames.")
@click.option("--rate-hz", type=click.FloatRange(min=0, min_open=True), default=100.0,
              show_default=True, help="Frame rate of the captures (C3D/TRC output, tracking).")
@click.option("--tls-ca-file", default=None, metavar="CA.pem",
              help="tls:// scheduler: the cluster's CA certificate (with --tls-cert).")
@click.option("--tls-cert", default=None, metavar="CERT.pem",
              help="tls:// scheduler: this client's certificate and key (one PEM file).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON list, a row per capture.")
@_report_errors
def batch(captures, config_path, out_dir, scheduler, workers, chunk_frames, rate_hz,
          tls_ca_file, tls_cert, as_json):
    """Reconstruct many recorded captures (or chunks of long ones) in parallel on dask.

    A CAPTURE is a folder holding calibration.toml, centroids.csv (or .dmcb) and optionally
    truth.csv, or a centroid file with calibration.toml beside it; glob patterns work. Each
    capture's outputs go to OUT/NAME/; a capture that fails is named, the others go on (exit
    status 1 when any failed). Needs the batch extra: pip install 'distmocap[batch]'.
    """
    from .batch import batch_table, find_captures, reports_json, run_batch

    if config_path is not None:
        _existing_file(config_path, "batch config")
    security = None
    if tls_ca_file or tls_cert:
        if not (tls_ca_file and tls_cert):
            raise DistmocapError("--tls-ca-file and --tls-cert go together")
        from distributed.security import Security
        security = Security(tls_ca_file=str(_existing_file(tls_ca_file, "CA")),
                            tls_client_cert=str(_existing_file(tls_cert, "certificate")),
                            require_encryption=True)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    reports = run_batch(config_path, find_captures(captures), out_dir, scheduler, workers,
                        chunk_frames, security, rate_hz,
                        echo=(lambda *a: None) if as_json else click.echo)
    if as_json:
        click.echo(reports_json(reports))
    else:
        click.echo(batch_table(reports))
        click.echo(f"wrote {out_dir}/")
    failed = [r.name for r in reports if r.error]
    if failed:
        raise DistmocapError(f"{len(failed)} of {len(reports)} captures failed: "
                             f"{', '.join(failed)}")


def _port_range(ctx, param, value):
    lo, sep, hi = (value or "").partition("-")
    if not sep or not lo.isdigit() or not hi.isdigit() or not 1 <= int(lo) <= int(hi) <= 65535:
        raise click.BadParameter(f"{value!r} is not LO-HI, two tcp ports (e.g. 5600-5999)")
    return int(lo), int(hi)


@main.command()
@click.option("--listen", default="tcp://0.0.0.0:7100", show_default=True,
              metavar="tcp://ADDR:PORT", help="Where coordinators reach this worker (the "
              "address of a [[runtime.workers]] entry). Beyond loopback it needs --secret-key "
              "and --authorized, or --insecure.")
@click.option("--secret-key", type=click.Path(dir_okay=False), metavar="FILE",
              help="This worker's key file (NAME.key_secret of `distmocap keys`): every socket "
                   "of its share of a run is encrypted and authenticated (CURVE).")
@click.option("--authorized", type=click.Path(file_okay=False), metavar="DIR",
              help="Folder of the public keys (*.key) of the coordinators this worker serves; "
                   "no other peer completes a handshake.")
@click.option("--insecure", is_flag=True, help="Listen beyond loopback without keys (anyone "
              "who reaches the port can run distmocap's node programs here): a trusted "
              "network only.")
@click.option("--bind-host", default="*", show_default=True, metavar="ADDR",
              help="Address the nodes here bind their data sockets to (* = every interface).")
@click.option("--ports", default="1024-65535", show_default=True, metavar="LO-HI",
              callback=_port_range, help="The tcp ports the nodes here may bind (a run's node "
              "i binds runtime.port_base + i).")
@click.option("--max-nodes", type=click.IntRange(min=1), default=4096, show_default=True,
              help="Most nodes of a run alive at once here; further spawns are refused.")
@click.option("--once", is_flag=True, help="Exit after one run.")
@click.option("--allow-program", "allow_programs", multiple=True, metavar="NAME",
              help="Also run this registered node program (repeatable; default: reconstruct, "
                   "concat, empty; `fault` injects faults, for tests).")
@click.option("--clock-skew-ms", type=float, default=0.0, show_default=True,
              help="Pretend this host's clock is off by this much (tests the coordinator's "
                   "clock offset estimate).")
@_report_errors
def worker(listen, secret_key, authorized, insecure, bind_host, ports, max_nodes, once,
           allow_programs, clock_skew_ms):
    """Host a share of a distributed run's tree nodes on this machine.

    Waits for a coordinator (a run whose [runtime] lists this worker in [[runtime.workers]]),
    forks the nodes it is given from a preloaded fork server, reports their exits, and ends the
    run's processes when the coordinator says so or goes silent. One run at a time; it then
    waits for the next (or exits with --once). SIGTERM or Ctrl-C stop it (exit 0).

    With --secret-key and --authorized only the listed coordinators are served and every
    socket between hosts is encrypted (docs/runtime.md, "Several hosts"). Without keys it
    listens on loopback only, unless --insecure. Every message is checked before use; a bad
    one is refused with one logged line and the worker goes on.

    \b
    Example:
      distmocap keys --name worker1 --out keys
      distmocap worker --listen tcp://0.0.0.0:7100 \\
          --secret-key keys/worker1.key_secret --authorized keys/coordinators
    """
    import signal as _signal

    from .runtime import wire
    from .runtime.node import DEFAULT_WORKER_PROGRAMS
    from .runtime.worker import Worker

    if clock_skew_ms:
        wire.set_host_clock_skew(int(clock_skew_ms * 1e6))
    logging.getLogger("distmocap.runtime.worker").setLevel(logging.INFO)
    programs = tuple(dict.fromkeys(DEFAULT_WORKER_PROGRAMS + tuple(allow_programs)))
    w = Worker(listen, bind_host=bind_host, once=once, programs=programs,
               secret_key=secret_key, authorized=authorized, insecure=insecure,
               max_nodes=max_nodes, ports=ports)
    for sig in (_signal.SIGTERM, _signal.SIGINT):
        _signal.signal(sig, w.request_stop)
    w.serve(ready=lambda ep: click.echo(f"distmocap worker: listening on {ep} (pid "
                                        f"{os.getpid()})"
                                        f"{' with CURVE keys' if w.keys else ''}", err=True))
    click.echo(f"distmocap worker: stopped after {w.runs} run(s)", err=True)


@main.command()
@click.option("--name", required=True, metavar="NAME", help="The key pair's name: "
              "NAME.key (public) and NAME.key_secret (secret).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              metavar="DIR", help="Folder to write them to (made if missing).")
@click.option("--force", is_flag=True, help="Replace existing key files of that name.")
@_report_errors
def keys(name, out_dir, force):
    """Make a CURVE key pair for a coordinator or a worker of a distributed run.

    Writes DIR/NAME.key (the public key: give it to the peers) and DIR/NAME.key_secret (the
    secret key, mode 0600: it stays on its host). A coordinator names its secret file in
    [runtime] secret_key and each worker's public file in [[runtime.workers]] public_key; a
    worker takes its own secret file (--secret-key) and a folder of the coordinators' public
    files (--authorized).

    \b
    Example:
      distmocap keys --name coordinator --out keys
      distmocap keys --name worker1 --out keys
    """
    from .runtime.keys import make_keys

    public, secret = make_keys(name, out_dir, force=force)
    click.echo(f"wrote {public} (public) and {secret} (secret, mode 0600)")


def _threshold(ctx, param, value):
    if value is None or value.strip().lower() == "auto":
        return None
    try:
        level = float(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is neither 'auto' nor a grey level") from None
    if level != level or level in (float("inf"), float("-inf")):
        raise click.BadParameter(f"{value!r} is not a finite grey level")
    return level


@main.command()
@click.option("--video", "videos", multiple=True, required=True, metavar="[NAME=]CAM.mp4|DIR",
              help="A camera's input: a video file or a folder of images (frame numbers: "
                   "docs/formats.md). Repeat as NAME=PATH, one per camera; a single plain PATH "
                   "takes its name from --camera.")
@click.option("--camera", default=None, metavar="NAME",
              help="The camera name of a single plain --video (its calibration name).")
@click.option("--out", "out_path", required=True, metavar="CENTROIDS.csv|.dmcb",
              help="The centroid file to write: every camera's centroids, frame by frame.")
@click.option("--calibration", "calibration_path", default=None, metavar="CAL.toml",
              help="Check that every camera is in this calibration and that its images have "
                   "the calibration's size.")
@click.option("--threshold", default="auto", show_default=True, callback=_threshold,
              metavar="auto|LEVEL", help="Grey level a marker pixel exceeds; auto: per image, "
              "the median plus --k-sigma robust noise sigmas.")
@click.option("--k-sigma", type=click.FloatRange(min=0, min_open=True), default=6.0,
              show_default=True, help="Noise sigmas above the background (--threshold auto).")
@click.option("--min-area-px", type=click.IntRange(min=1), default=2, show_default=True,
              help="Smallest blob kept, pixels.")
@click.option("--max-area-px", type=click.IntRange(min=1), default=2000, show_default=True,
              help="Largest blob kept, pixels.")
@click.option("--min-roundness", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="Smallest minor/major axis ratio of a blob kept (1: round).")
@click.option("--min-intensity", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="Smallest sum of (grey level - threshold) of a blob kept: drops dim specks "
                   "such as a lossy video codec's ringing beside markers; 0 keeps all.")
@click.option("--mask", "masks", multiple=True, metavar="[NAME=]MASK.png",
              help="A camera's mask image: its non-zero pixels are ignored (static "
                   "reflections). NAME=PATH per camera; a plain PATH with --camera.")
@click.option("--mask-frames", type=click.IntRange(min=0), default=0, show_default=True,
              help="Also mask what is bright in every one of each camera's first N frames "
                   "(reflections, lamps; a marker that does not move in them too).")
@click.option("--mask-grow-px", type=click.IntRange(min=0), default=2, show_default=True,
              help="Grow the --mask-frames mask by this many pixels.")
@click.option("--sizes", is_flag=True, help="Also write the columns area_px, intensity and "
              "roundness (CSV only; readers ignore them).")
@click.option("--quiet", is_flag=True, help="No summary.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
@_report_errors
def centroids(videos, camera, out_path, calibration_path, threshold, k_sigma, min_area_px,
              max_area_px, min_roundness, min_intensity, masks, mask_frames, mask_grow_px, sizes,
              quiet, as_json):
    """Find the markers in IR camera images or videos: one centroid file of all the cameras.

    Per image: pixels above the threshold, not masked, form 8-connected blobs; a blob's
    centroid is weighted by its grey levels minus the threshold; blobs outside the area range,
    dimmer than --min-intensity or less round than --min-roundness are dropped. The cameras'
    centroids are merged by frame number into the centroid CSV (frame,camera,x,y) that
    `distmocap reconstruct` reads.
    Needs the video extra: pip install 'distmocap[video]'.

    \b
    Example:
      distmocap centroids --video cam_000=take01/cam_000.mp4 \\
          --video cam_001=take01/cam_001/ --calibration cal.toml --out take01.csv
      distmocap reconstruct --calibration cal.toml --centroids take01.csv --out take01.c3d
    """
    from .centroiding import find_centroids, parse_inputs
    from .detect import DetectionParams
    from .io.calibration import read_calibration

    inputs = parse_inputs(videos, camera, masks)
    try:
        params = DetectionParams(threshold=threshold, k_sigma=k_sigma, min_area_px=min_area_px,
                                 max_area_px=max_area_px, min_roundness=min_roundness,
                                 min_intensity=min_intensity)
    except ValueError as exc:
        raise DistmocapError(str(exc)) from None
    rig = None
    if calibration_path is not None:
        rig = read_calibration(_existing_file(calibration_path, "calibration"))
    _writable_parent(out_path)
    report = find_centroids(inputs, out_path, params, rig, mask_frames=mask_frames,
                            mask_grow_px=mask_grow_px, sizes=sizes)
    if as_json:
        click.echo(json.dumps(report.to_dict()))
    elif not quiet:
        click.echo(report.format())
        click.echo(f"wrote {out_path}")


@main.group()
def calibration():
    """Camera calibrations: convert between formats (see docs/formats.md)."""


@calibration.command("convert")
@click.argument("in_path", metavar="IN")
@click.argument("out_path", metavar="OUT")
@_report_errors
def calibration_convert(in_path, out_path):
    """Convert the calibration IN to OUT, each format chosen by its file name.

    IN and OUT are anipose-compatible TOML, Vicon .xcp or Qualisys .qca.txt. Lens models are
    converted by a fit over each image where they differ (Vicon's radial model and OpenCV's);
    a camera converted worse than 0.05 px gets a warning. Camera order and names are kept.

    \b
    Example:
      distmocap calibration convert lab.xcp lab.toml
    """
    from .io.calibration import calibration_kind, read_calibration, write_any_calibration

    rig = read_calibration(_existing_file(in_path, "calibration"))
    _writable_parent(out_path)
    worst = write_any_calibration(out_path, rig)
    known = int(sum(1 for e in rig.image_error if e == e))
    note = f", {known} with an image error" if known else ""
    lens = f"; lens model written within {worst:.2g} px" if worst > 0 else ""
    click.echo(f"read {len(rig)} cameras from {in_path} ({calibration_kind(in_path)}{note}); "
               f"wrote {out_path} ({calibration_kind(out_path)}){lens}")


if __name__ == "__main__":  # pragma: no cover
    main()
