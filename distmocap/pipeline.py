"""Streaming a capture through a reconstructor: files in, files out, every frame accounted for.

`stream_file` is the one loop of every mode: it reads a centroid file frame by frame, runs the
frames through the mode's stream (`make_stream`: an in-process reconstructor behind
`distmocap.reconstruct.stream.LocalStream`, or the distributed runtime's `Coordinator`), writes
the points (CSV, C3D or TRC by the output's extension) and a *frame log* beside the output
(``OUT.frames.csv``: one row per frame, ``frame,status,n_centroids,n_points,compute_ms,reason``).
A frame is ``ok`` (reconstructed, maybe
with zero points), ``empty`` (a frame number between the first and the last that the input does
not hold: no camera reported anything) or ``lost`` (the reconstructor failed on it; the reason
says why). Nothing is dropped silently.

Outputs are written atomically: on an error or Ctrl-C no file carries the final name.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import interrupt
from .errors import DistmocapError, NodeFailed
from .geometry.camera import Rig
from .io.centroids import count_frames, iter_centroids
from .io.recon import ReconFrame, ReconWriter
from .reconstruct.frame import centroids_from_frame
from .reconstruct.frame import Hypotheses
from .reconstruct.stream import LocalStream

log = logging.getLogger(__name__)

__all__ = ["open_recon_writer", "open_recon", "recon_outputs", "FrameLog", "RunSummary",
           "make_reconstructor", "make_stream", "reconstruct_file", "stream_file",
           "reconstruct_file_distributed", "recon_frame", "frame_log_path"]

FRAME_LOG_COLUMNS = ("frame", "status", "n_centroids", "n_points", "compute_ms", "reason",
                     "camera_error_px")


def frame_log_path(out) -> Path:
    """``OUT.frames.csv`` beside the output ``OUT.csv`` / ``OUT.c3d``."""
    out = Path(out)
    return out.with_name(out.stem + ".frames.csv")


OUTPUT_SUFFIXES = (".csv", ".c3d", ".trc")
"""Reconstruction outputs by extension: the CSV, C3D, TRC (OpenSim)."""


def open_recon_writer(path, rig: Rig, rate_hz: float = 100.0, tracking=None,
                      with_tracks: bool = False, publisher=None):
    """A reconstruction writer chosen by the extension.

    ``.c3d``: C3D in mm; for rigs of more than 7 cameras (beyond the C3D camera mask) the
    contributing cameras also go to the sidecar ``OUT.cameras.csv``. ``.trc``: OpenSim's TRC
    (mm; meant for tracked points: one marker per trajectory). ``.csv``: the reconstruction CSV
    with the ``cameras`` column. Any other extension: a one-line error.

    `tracking` (`TrackingParams`, enabled): the points go through a tracker first
    (`TrackingWriter`): the CSV gains the ``track`` column and the bridged samples, the points
    of short-lived trajectories go to ``OUT.rejected.csv``; a C3D file gets one point slot per
    trajectory. `with_tracks`: the writer itself takes tracked frames (the ``track`` column).
    `publisher` (`distmocap.runtime.publish.PointsPublisher` or None): every frame written is
    also published, as written (after the tracker: with its tracks).
    """
    path = Path(path)
    if publisher is not None:
        try:
            writer = open_recon_writer(path, rig, rate_hz, tracking, with_tracks)
        except BaseException:
            publisher.abort()
            raise
        if isinstance(writer, TrackingWriter):
            writer.writer = _Tee(writer.writer, publisher)
            return writer
        return _Tee(writer, publisher)
    if tracking is not None and tracking.enabled:
        writer = open_recon_writer(path, rig, rate_hz, with_tracks=True)
        try:
            rejected = ReconWriter(rejected_path(path), with_cameras=True)
        except BaseException:
            writer.abort()
            raise
        return TrackingWriter(writer, rejected, tracking.tracker(rate_hz))
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise DistmocapError(f"{path}: unknown output format {path.suffix or '(no extension)'!r}"
                             f": the extension chooses it, one of {', '.join(OUTPUT_SUFFIXES)}")
    if suffix == ".trc":
        from .io.trc import TRCReconWriter
        return TRCReconWriter(path, rate_hz)
    if suffix == ".c3d":
        from .io.c3d import MAX_MASK_CAMERAS, C3DReconWriter
        c3d = C3DReconWriter(path, rig.names, rate_hz=rate_hz)
        if len(rig) <= MAX_MASK_CAMERAS:
            return c3d
        try:
            side = ReconWriter(path.with_name(path.stem + ".cameras.csv"), with_cameras=True,
                               with_tracks=with_tracks)
        except BaseException:
            c3d.abort()
            raise
        return _Tee(c3d, side)
    return ReconWriter(path, with_cameras=True, with_tracks=with_tracks)


class _Tee:
    """Writes every frame to several writers; closes or aborts them all."""

    def __init__(self, *writers):
        self.writers = writers

    def write(self, frame):
        for w in self.writers:
            w.write(frame)

    def close(self):
        for w in self.writers:
            w.close()

    def abort(self):
        for w in self.writers:
            w.abort()


def recon_outputs(out, rig: Rig, tracking=None) -> list:
    """The files a reconstruction into `out` writes: the output, its frame log, and the
    sidecars of `open_recon_writer` (the cameras of a C3D output of more than 7 cameras, the
    points tracking rejected)."""
    from .io.c3d import MAX_MASK_CAMERAS
    out = Path(out)
    files = [out, frame_log_path(out)]
    if out.suffix.lower() == ".c3d" and len(rig) > MAX_MASK_CAMERAS:
        files.append(out.with_name(out.stem + ".cameras.csv"))
    if tracking is not None and tracking.enabled:
        files.append(rejected_path(out))
    return files


def rejected_path(out) -> Path:
    """``OUT.rejected.csv`` beside the output: the points tracking rejected."""
    out = Path(out)
    return out.with_name(out.stem + ".rejected.csv")


class TrackingWriter:
    """A reconstruction writer behind a tracker (docs/tracking.md): `write` takes a frame's
    points as they are reconstructed, the frames go to the CSV once final (``lag_frames``
    later, at `close` for the last ones) with each point's ``track`` (trajectories numbered
    0, 1, ... in the order they first appear: C3D slot ``T0001`` is trajectory 0), the bridged
    samples (``n_rays`` 0: across a gap, or in place of a spike) and without the rejected
    points and the spikes, which go to the rejected writer.

    Attributes
    ----------
    stats : dict, trajectories written, points kept, rejected (short-lived), spikes (replaced
        by an interpolated sample) and bridged (across gaps), the lag in frames
        and the latency it adds, the point error the tracker measured (at `close`)
    tracker_s : float, thread CPU time spent inside the tracker (the writing excluded)
    """

    def __init__(self, writer, rejected, tracker):
        self.writer, self.rejected, self.tracker = writer, rejected, tracker
        self._held: dict = {}
        self.stats = {"lag_frames": tracker.lag_frames,
                      "added_latency_ms": 1000.0 * tracker.lag_frames / tracker.rate_hz,
                      "tracks": 0, "points": 0, "rejected": 0, "bridged": 0, "spikes": 0}
        self._number: dict = {}  # tracker id -> trajectory number, in order of appearance
        self.tracker_s = 0.0

    def _track(self, step, *args):
        """The frames a tracker step (`push` or `flush`) made final, written."""
        t0 = time.thread_time()
        finals = step(*args)
        self.tracker_s += time.thread_time() - t0
        for final in finals:
            self._emit(final)

    def write(self, frame: ReconFrame):
        self._held[frame.frame] = frame
        self._track(self.tracker.push, frame.frame, frame.X)

    def _emit(self, final):
        rec = self._held.pop(final.frame)
        gone = final.rejected | final.spike
        keep = ~gone
        n_bridged = len(final.bridged_track)
        cams = rec.cameras or ((),) * len(rec)
        ids = np.concatenate([final.track[keep], final.bridged_track])
        number = np.fromiter((self._number.setdefault(t, len(self._number))
                              for t in ids.tolist()), np.int64, len(ids))
        self.writer.write(ReconFrame(
            rec.frame, np.concatenate([rec.X[keep], final.bridged_X]),
            np.concatenate([rec.n_rays[keep], np.zeros(n_bridged, np.int64)]),
            np.concatenate([rec.residual_px[keep], np.zeros(n_bridged)]),
            tuple(c for c, k in zip(cams, keep) if k) + ((),) * n_bridged,
            number))
        self.rejected.write(ReconFrame(rec.frame, rec.X[gone], rec.n_rays[gone],
                                       rec.residual_px[gone],
                                       tuple(c for c, g in zip(cams, gone) if g)))
        self.stats["points"] += int(keep.sum())
        self.stats["rejected"] += int(final.rejected.sum())
        self.stats["spikes"] += int(final.spike.sum())
        self.stats["bridged"] += n_bridged - int(final.spike.sum())

    def close(self):
        self._track(self.tracker.flush)
        self.stats["tracks"] = len(self._number)
        self.stats["point_error_mm"] = 1000.0 * self.tracker.point_error_m
        self.writer.close()
        self.rejected.close()

    def abort(self):
        self.writer.abort()
        self.rejected.abort()


def open_recon(path):
    """Frames of a reconstruction file (C3D by its extension, else the CSV), as `ReconFrame`."""
    if Path(path).suffix.lower() == ".trc":
        raise DistmocapError(f"{path}: TRC files are written, not read back: evaluate the "
                             "reconstruction's CSV or C3D")
    if Path(path).suffix.lower() == ".c3d":
        from .io.c3d import iter_recon_c3d
        return iter_recon_c3d(path)
    from .io.recon import iter_recon
    return iter_recon(path)


def recon_frame(frame: int, points: Hypotheses, rig: Rig) -> ReconFrame:
    """The output record of a frame's points (positions, ray counts, residuals, camera names)."""
    cams = tuple(points.cameras_of(h, rig.names) for h in range(len(points)))
    rms = np.where(np.isfinite(points.rms_px), points.rms_px, 0.0)
    return ReconFrame(frame, points.X, points.n_rays.astype(np.int64), rms, cams)


class FrameLog:
    """The per-frame status file (CSV, written atomically beside the output)."""

    def __init__(self, path, camera_error_px: float | None = None):
        from .io.files import AtomicFile
        self.path = Path(path)
        self.camera_error = "" if camera_error_px is None else f"{camera_error_px:.4g}"
        self._out = AtomicFile(self.path)
        self._out.write((",".join(FRAME_LOG_COLUMNS) + "\n").encode())
        self.counts = {"ok": 0, "empty": 0, "lost": 0}

    def write(self, frame: int, status: str, n_centroids: int = 0, n_points: int = 0,
              compute_ms: float = 0.0, reason: str = ""):
        reason = reason.replace(",", ";").replace("\n", " ")
        self._out.write(f"{frame},{status},{n_centroids},{n_points},{compute_ms:.3f},{reason},"
                        f"{self.camera_error}\n".encode())
        self.counts[status] = self.counts.get(status, 0) + 1

    def close(self):
        self._out.commit()

    def abort(self):
        self._out.abort()


@dataclass
class RunSummary:
    """What a reconstruction run did."""

    frames: int = 0
    ok: int = 0
    empty: int = 0
    lost: int = 0
    points: int = 0
    centroids: int = 0
    dropped_centroids: int = 0
    compute_s: float = 0.0
    wall_s: float = 0.0
    lost_frames: list = field(default_factory=list)
    failure: str | None = None  # why a distributed run ended early (its frames: lost)
    tracking: dict | None = None  # TrackingWriter.stats when the points were tracked
    publish: dict | None = None  # PointsPublisher.stats when the points were published live
    camera_error: dict | None = None  # camera_error.CameraError.to_dict of the run
    live: dict | None = None  # runtime.cameras.LiveSource.summary when read from live cameras

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["ms_per_frame"] = 1000.0 * self.compute_s / max(self.ok, 1)
        d["lost_frames"] = self.lost_frames[:100]
        return d

    def format(self) -> str:
        per = 1000.0 * self.compute_s / max(self.ok, 1)
        lines = [f"frames: {self.frames} (ok {self.ok}, empty {self.empty}, lost {self.lost})",
                 f"points: {self.points} ({self.points / max(self.ok, 1):.1f} per frame)",
                 f"compute: {per:.1f} ms per frame, wall {self.wall_s:.1f} s"]
        if self.camera_error:
            lines.append(camera_error_line(self.camera_error))
        if self.dropped_centroids:
            lines.append(f"dropped centroids (not undistortable): {self.dropped_centroids}")
        if self.tracking:
            t = self.tracking
            lines.append(f"tracking: {t['tracks']} trajectories, {t['bridged']} bridged samples, "
                         f"{t['rejected']} short-lived points rejected, {t['spikes']} "
                         f"spikes replaced, lag {t['lag_frames']} "
                         f"frames ({t['added_latency_ms']:g} ms), point error "
                         f"{t['point_error_mm']:.2f} mm")
        if self.publish:
            p = self.publish
            lines.append(f"published: {p['frames']} frames on {p['endpoint']}, {p['dropped']} "
                         "dropped (a subscriber's queue full)")
        if self.live:
            v = self.live
            lines.append(f"live cameras on {v['endpoint']}: {v['frames']} frames assembled "
                         f"({v['incomplete_frames']} with cameras missing) from "
                         f"{v['messages']} messages, {v['refused']} refused ({v['late']} late)"
                         f", ended by {v['ended_by']}" +
                         (f"; silent: {', '.join(v['silent'])}" if v['silent'] else "") +
                         (f"; latency from the last camera's message to the frame written "
                          f"p50 {v['latency_ms']['p50']:.1f} ms, p95 {v['latency_ms']['p95']:.1f}"
                          " ms" if v.get("latency_ms") else ""))
        if self.failure:
            lines.append(f"ended early: {self.failure}")
        if self.lost_frames:
            lines.append("lost: " + ", ".join(f"{f} ({r})" for f, r in self.lost_frames[:5]) +
                         (" ..." if len(self.lost_frames) > 5 else ""))
        return "\n".join(lines)


def camera_error_line(d: dict) -> str:
    """The summary's line about the camera error (`camera_error.CameraError.to_dict`)."""
    used, measured, configured = d["camera_error_px"], d["measured_px"], d["configured_px"]
    if measured is None:
        return (f"camera error: {used:.3g} px (not measurable: {d['points']} well-supported "
                f"points in the first frames)")
    cams = [v for v, r in zip(d["per_camera_px"].values(), d["rays_per_camera"].values()) if r]
    spread = f"; cameras {min(cams):.3g}-{max(cams):.3g} px" if cams else ""
    text = f"{measured:.3g} px measured ({d['points']} points in {d['frames']} frames{spread})"
    if configured is not None:
        text = f"{configured:.3g} px configured, {text}"
        if used != configured:
            text = f"{used:.3g} px used, {text}"
    elif used > measured:
        text = f"{used:.3g} px used (the smallest \"auto\" uses), {text}"
    run = d.get("run")
    if run and run.get("rig_px") is not None:
        text += f"; over the run {run['rig_px']:.3g} px ({run['points']} points)"
        if run.get("drift_frame") is not None:
            text += f", {run['drift_px']:.3g} px from frame {run['drift_frame']}"
    return f"camera error: {text}"


def reconstruct_file(rig: Rig, centroids_path, out_path, reconstructor, rate_hz: float = 100.0,
                     progress: bool = True, on_result=None, tracking=None) -> RunSummary:
    """Reconstruct every frame of a centroid file and write the points and the frame log.

    Parameters
    ----------
    rig : Rig
    centroids_path : centroid CSV or binary stream
    out_path : ``.csv``, ``.c3d`` or ``.trc``
    reconstructor : object with ``reconstruct(Centroids) -> FrameResult``
    progress : show a progress bar (only on a terminal)
    on_result : callable(FrameResult) or None, called for every reconstructed frame (e.g. to
        collect the tree's per-level statistics)
    tracking : TrackingParams or None, link the points into trajectories (`TrackingWriter`)
    """
    summary, _ = stream_file(rig, centroids_path, out_path, LocalStream(reconstructor),
                             rate_hz, progress, tracking, on_result=on_result)
    return summary


def stream_file(rig: Rig, centroids_path, out_path, stream, rate_hz: float = 100.0,
                progress: bool = True, tracking=None, on_outcome=None, points_filter=None,
                on_result=None, publish=None, frame_slice=None,
                camera_error: dict | None = None):
    """The one loop of every mode: read a centroid file (or live cameras) frame by frame,
    run it through a stream (`distmocap.reconstruct.stream`: `LocalStream` or the distributed `Coordinator`),
    write every outcome in frame order (points, frame log, summary), account for every frame.

    The frame log's ``compute_ms`` is the reconstruction's time of the frame where the stream
    measures it (in-process), else the frame's latency (through the process tree); the
    summary's ``compute_s`` is their sum, or the wall time when the stream measured none.

    When the stream fails (`NodeFailed`: a node died with no restart left), the frames done are
    kept, the frames the run never reached are written empty and logged lost, the outputs are
    committed and the failure is raised with ``.summary`` and ``.metrics`` set (for the
    caller's reports).

    Parameters
    ----------
    centroids_path : a centroid file, or a frame source: an iterable of frames (``frame``,
        ``cam``, ``uv`` and ``missing``, the names of the cameras that did not report it; e.g.
        `distmocap.runtime.cameras.LiveSource`), which then handles Ctrl-C itself (it ends,
        and the run commits the frames it gave), and whose ``summary()`` goes into the
        summary's ``live``; a frame with cameras missing is logged ``ok`` with the reason
        ``cameras missing: NAME ...``; an item with a ``reason`` and no ``cam`` (a
        `DroppedFrame`: the source did not hand it over) is logged lost with that reason; an
        item with ``waiting`` set (`cameras.WAITING`) goes to the stream as None (no frame yet)
    stream : context manager with ``run(frames) -> iterator of FrameOutcome``
    on_outcome : callable(FrameOutcome) or None, called for every outcome
    points_filter : callable(Hypotheses) -> Hypotheses or None, applied to each frame's points
    on_result : callable(FrameResult) or None, called with the in-process reconstructor's
        result of every frame (e.g. the tree's per-level statistics)
    publish : PublishConfig or None; with ``publish`` set, every frame written is also sent
        on the live points stream (`distmocap.runtime.publish`), the summary's ``publish``
        says how many were sent and dropped
    frame_slice : (start, stop) or None: only the file's frames ``start`` to ``stop - 1`` in
        file order (stop None: to the end), written and logged exactly as a run over the whole
        file writes them (a gap before the slice's first frame is logged empty; a gap after
        its last frame is left to the next slice): slices of one file, concatenated in order,
        are the whole file's outputs
    camera_error : dict or None, what `camera_error.resolve_camera_error` found (into the
        summary, and its ``camera_error_px`` into every row of the frame log)

    Returns
    -------
    summary : RunSummary
    metrics : the stream's ``metrics`` (the distributed runtime's RunMetrics), else None
    """
    t_start = time.perf_counter()
    out_path = Path(out_path)
    summary = RunSummary(camera_error=camera_error)
    monitor = None  # the camera error measured on every frame's points as the run goes
    if camera_error and camera_error.get("camera_error_px"):
        from .reconstruct.camera_error import CameraErrorMonitor
        monitor = CameraErrorMonitor(rig, camera_error["camera_error_px"],
                                     camera_error.get("outlier_px", float("inf")))
    live = not isinstance(centroids_path, (str, Path))
    if live:
        if frame_slice is not None:
            raise ValueError("frame_slice needs a centroid file")
        # a live source that says when it has no frame yet (`LiveSource.with_waiting`)
        waiting = getattr(centroids_path, "with_waiting", None)
        frames, total = (waiting() if waiting is not None else iter(centroids_path)), None
        check = _no_check  # the source ends on Ctrl-C; the run then commits what it has
    else:
        frames = iter_centroids(centroids_path, rig)  # checks the header before any writing
        total = count_frames(centroids_path) if progress else None
        check = interrupt.check
    before = None  # the frame number just before the slice
    if frame_slice is not None:
        start, stop = frame_slice
        for cf in itertools.islice(frames, start):
            before = cf.frame
        frames = itertools.islice(frames, None if stop is None else max(stop - start, 0))
        if total is not None:
            total = max(0, min(total, stop if stop is not None else total) - start)
    n_in = {}
    missing = {}  # frame -> the cameras a live source did not have for it
    arrived = {}  # frame -> monotonic time of its last camera message (a live source)
    latency = []  # seconds from a frame's last camera message to its outcome written
    measured = False  # a frame's compute time came with its outcome

    not_handed = {}  # frame -> why a live source did not hand it over (logged lost in order)

    def source():
        for cf in frames:
            check()
            if getattr(cf, "waiting", False):  # a live source with no frame yet
                yield None
                continue
            if getattr(cf, "cam", None) is None:
                not_handed[cf.frame] = cf.reason
                continue
            cent = centroids_from_frame(cf.frame, cf.cam, cf.uv, rig)
            n_in[cf.frame] = (len(cf.cam), len(cf.cam) - len(cent))
            if live and cf.missing:
                missing[cf.frame] = "cameras missing: " + " ".join(cf.missing)
            if live and getattr(cf, "last_s", None) is not None:
                arrived[cf.frame] = cf.last_s
            yield cf.frame, cent

    failure = None
    with _outputs(out_path, rig, rate_hz, summary, total if progress else None,
                  tracking, publish, camera_error and camera_error["camera_error_px"]) as out:
        out.last = before

        def account(f, status, k, dropped, points, ms, reason=""):
            out.writer.write(recon_frame(f, points, rig))
            out.flog.write(f, status, k, len(points), ms, reason)
            summary.frames += 1
            summary.centroids += k
            summary.dropped_centroids += dropped
            if status == "ok":
                summary.ok += 1
                summary.points += len(points)
                if monitor is not None:
                    drift = monitor.observe(f, points)
                    if drift is not None:
                        log.warning("%s", drift)
            else:
                summary.lost += 1
                summary.lost_frames.append((f, reason))

        def account_dropped(before=None):
            """The frames the source dropped, up to `before` (None: all), logged lost."""
            for d in sorted(not_handed):
                if before is not None and d >= before:
                    break
                out.next_frame(d)
                account(d, "lost", 0, 0, Hypotheses.empty(), 0.0, not_handed.pop(d))
                out.tick()

        try:
            # a live source ends the stream on Ctrl-C itself: nothing else raises for it
            with interrupt.delegated() if live else contextlib.nullcontext(), stream:
                for outcome in stream.run(source()):
                    check()
                    f = outcome.frame
                    account_dropped(before=f)
                    out.next_frame(f)
                    k, dropped = n_in.pop(f, (0, 0))
                    if outcome.ok:
                        points = outcome.hypotheses
                        if points_filter is not None:
                            points = points_filter(points)
                        took = outcome.compute_s if outcome.compute_s is not None \
                            else (outcome.latency_s or 0.0)
                        account(f, "ok", k, dropped, points, 1000.0 * took,
                                missing.pop(f, ""))
                        if outcome.compute_s is not None:
                            measured = True
                            summary.compute_s += outcome.compute_s
                    else:
                        missing.pop(f, None)
                        account(f, "lost", k, dropped, Hypotheses.empty(), 0.0,
                                (outcome.reason or "lost").splitlines()[0])
                    if f in arrived:
                        latency.append(time.monotonic() - arrived.pop(f))
                    if on_outcome is not None:
                        on_outcome(outcome)
                    if on_result is not None and outcome.result is not None:
                        on_result(outcome.result)
                    out.tick()
            account_dropped()
        except NodeFailed as exc:
            # the frames done before the failure are kept; the frames the run never reached
            # are written empty and logged lost, so that every frame is accounted for
            failure = exc
            reason = f"not reconstructed: the run ended early ({str(exc).splitlines()[0]})"
            for cf in (() if live else frames):  # a live source's later frames never came
                out.next_frame(cf.frame)
                account(cf.frame, "lost", len(cf.cam), 0, Hypotheses.empty(), 0.0, reason)
                out.tick()
    metrics = getattr(stream, "metrics", None)
    if monitor is not None:
        summary.camera_error = dict(camera_error, run=monitor.to_dict(rig.names))
    if live and hasattr(centroids_path, "summary"):
        summary.live = centroids_path.summary()
        summary.live["latency_ms"] = (
            {"p50": 1000.0 * float(np.percentile(latency, 50)),
             "p95": 1000.0 * float(np.percentile(latency, 95))} if latency else None)
    summary.wall_s = time.perf_counter() - t_start
    if not measured:
        summary.compute_s = summary.wall_s
    if failure is not None:
        summary.failure = str(failure).splitlines()[0]
        failure.summary, failure.metrics = summary, metrics
        raise failure
    return summary, metrics


def _no_check():
    pass


class _Outputs:
    """The open outputs of a run: points writer, frame log, progress bar, frame gaps."""

    def __init__(self, writer, flog, bar, rig, summary):
        self.writer, self.flog, self.bar = writer, flog, bar
        self.rig, self.summary = rig, summary
        self.last = None

    def next_frame(self, frame: int):
        """Account for the frame numbers the input skipped before `frame` (logged empty)."""
        if self.last is not None and frame > self.last + 1:
            for f in range(self.last + 1, frame):
                _write_empty(self.writer, self.flog, self.rig, f, self.summary)
        self.last = frame if self.last is None else max(self.last, frame)

    def tick(self):
        if self.bar is not None:
            self.bar.update(1)


@contextlib.contextmanager
def _outputs(out_path, rig, rate_hz, summary, total=None, tracking=None, publish=None,
             camera_error_px=None):
    """Open the points writer and the frame log; commit both on success, abort both (no file
    left with a final name) on any exception or interrupt. Signals are deferred to the frame
    loop's `interrupt.check()` inside the block. `total` frames: a progress bar. `publish`: a
    PublishConfig (the live points stream, when its ``publish`` is set)."""
    publisher = None
    if publish is not None and publish.publish:
        from .runtime.publish import PointsPublisher
        publisher = PointsPublisher(publish, rate_hz)
    writer = open_recon_writer(out_path, rig, rate_hz, tracking, publisher=publisher)
    try:
        flog = FrameLog(frame_log_path(out_path), camera_error_px)
    except BaseException:
        writer.abort()
        raise
    bar = None
    try:
        if total is not None:
            from tqdm import tqdm
            bar = tqdm(total=total, unit="frame", disable=None, leave=False)
        with interrupt.deferred():
            yield _Outputs(writer, flog, bar, rig, summary)
        if bar is not None:
            bar.close()
        writer.close()
        flog.close()
        if isinstance(writer, TrackingWriter):
            summary.tracking = dict(writer.stats)
        if publisher is not None:
            summary.publish = publisher.stats
    except BaseException:
        writer.abort()
        flog.abort()
        raise


def _write_empty(writer, flog, rig, frame, summary):
    writer.write(recon_frame(frame, Hypotheses.empty(), rig))
    flog.write(frame, "empty", reason="no centroids in input")
    summary.frames += 1
    summary.empty += 1


def reconstruct_file_distributed(rig: Rig, centroids_path, out_path, plan, params,
                                 runtime=None, rate_hz: float = 100.0, progress: bool = True,
                                 on_outcome=None, tracking=None):
    """Stream a centroid file through the process tree (one OS process per plan node).

    The same outputs and frame log as `reconstruct_file`; the points of every frame are exactly
    those of the in-process tree mode for the same plan and frames. A frame the runtime could
    not finish (a node died with it in flight, the latency policy dropped it) is written empty
    and logged ``lost`` with the runtime's reason.

    Parameters
    ----------
    plan : Plan (checked against the rig)
    params : ReconstructionParams; ``camera_error_px = "auto"`` is measured on the file's first
        frames (`reconstruct.camera_error.resolve_camera_error`)
    runtime : RuntimeConfig or None for the defaults
    tracking : TrackingParams or None (as in `reconstruct_file`)

    Returns
    -------
    summary : RunSummary
    metrics : RunMetrics of the run (compute, communication, bytes, latency, memory)
    """
    from .reconstruct.camera_error import first_frames, resolve_camera_error

    params, camera_error = resolve_camera_error(params, rig, first_frames(rig, centroids_path))
    stream, points_filter = make_stream("distributed", rig, params, plan, runtime)
    return stream_file(rig, centroids_path, out_path, stream, rate_hz, progress, tracking,
                       on_outcome, points_filter, camera_error=camera_error.to_dict(rig.names))


def make_reconstructor(mode: str, rig: Rig, params, plan=None):
    """The in-process reconstructor of the centralized or tree mode; the tree mode runs `plan`
    (a Plan, checked against the rig)."""
    if mode == "centralized":
        from .reconstruct.centralized import CentralizedReconstructor
        return CentralizedReconstructor(rig, params)
    if mode == "tree":
        from .reconstruct.tree import TreeReconstructor
        return TreeReconstructor(rig, plan, params)
    raise ValueError(f"unknown in-process mode {mode!r}")


def make_stream(mode: str, rig: Rig, params, plan=None, runtime=None) -> tuple:
    """The stream of a mode (`distmocap.reconstruct.stream`) and the filter of its points:
    `LocalStream` over the in-process reconstructor (no filter: it returns its points), or the
    distributed runtime's `Coordinator` (``runtime``: a RuntimeConfig or None), whose root
    hands up every hypothesis: the points are those with at least ``params.rays_out`` rays, as
    the in-process tree's. `params` must be resolved (a camera error in pixels)."""
    params.require_resolved()
    if mode == "distributed":
        from .runtime.coordinator import Coordinator
        program = ("reconstruct", {"params": params.model_dump(mode="json")})
        return (Coordinator(rig, plan, program, runtime),
                lambda points: points.take(points.n_rays >= params.rays_out))
    return LocalStream(make_reconstructor(mode, rig, params, plan)), None
