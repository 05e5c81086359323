"""Pictures of captures and reconstructions (`distmocap show`).

`draw` turns a rig (and a plan, a frame's points, a truth, tracks) into a `Drawing`, a list of
layers of 3D points and lines; `render` writes it as a PNG (matplotlib) or as one self-contained
interactive HTML file (plotly). `show_files` does both from the files a run reads and writes.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import DistmocapError
from .drawing import PLAN_GROUPS, TRACK_WINDOW, Drawing, Layer, draw, plan_groups
from .render import FORMATS, render, render_html, render_png

__all__ = ["Drawing", "Layer", "draw", "plan_groups", "render", "render_png", "render_html",
           "show_files", "FORMATS", "PLAN_GROUPS", "TRACK_WINDOW"]


def _frames_from(frames, first: int | None, count: int) -> list:
    """Frames `first` .. `first + count - 1` of an iterator in frame order (from its first frame
    when `first` is None); stops reading after them."""
    kept = []
    for f in frames:
        if first is None:
            first = f.frame
        if f.frame >= first + count:
            break
        if f.frame >= first:
            kept.append(f)
    return kept


def show_files(out, calibration, plan=None, recon=None, truth=None, frame: int | None = None,
               tolerance_m: float = 0.015, min_rays: int = 3) -> Drawing:
    """Draw what the files hold into `out` (.png or .html) and return the drawing.

    `frame`: the frame shown (default: the reconstruction's first frame, else the truth's). A
    frame that neither the reconstruction nor the truth holds is a one-line error.
    """
    from ..io.calibration import read_calibration
    from ..io.truth import iter_truth
    from ..pipeline import open_recon
    from ..plan.tree import Plan

    if Path(out).suffix.lower() not in FORMATS:
        raise DistmocapError(f"{out}: unknown picture format {Path(out).suffix or '(none)'!r} "
                             f"(expected {' or '.join(FORMATS)})")
    rig = read_calibration(calibration)
    the_plan = None
    if plan is not None:
        the_plan = Plan.read(plan)
        the_plan.check_against(rig)
    recon_frames = None
    if recon is not None:
        recon_frames = _frames_from(open_recon(recon), frame, TRACK_WINDOW)
        if frame is None and recon_frames:
            frame = recon_frames[0].frame
    truth_frame = None
    if truth is not None:
        truth_frames = _frames_from(iter_truth(truth), frame, 1)
        if frame is None and truth_frames:
            frame = truth_frames[0].frame
        truth_frame = next((t for t in truth_frames if t.frame == frame), None)
    if recon is not None or truth is not None:
        held = [str(p) for p, fs in ((recon, recon_frames), (truth, [truth_frame]))
                if p is not None and any(f is not None and f.frame == frame for f in fs)]
        if not held:
            given = " nor ".join(str(p) for p in (recon, truth) if p is not None)
            raise DistmocapError(f"frame {frame} is in neither {given}" if recon and truth
                                 else f"{given}: no frame {frame}")
    drawing = draw(rig, the_plan, recon_frames, truth_frame, frame, tolerance_m=tolerance_m,
                   min_rays=min_rays)
    render(drawing, out)
    return drawing
