"""Drawings to files: PNG through matplotlib, one self-contained interactive HTML through plotly.

Both renderers draw every layer of a `Drawing` with its colours, in world metres with equal axes
(a ring looks round), and a legend of the layers' names. The HTML file carries plotly.js inside
it: it opens in a browser without a network or a server, and the view turns with the mouse.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import DistmocapError
from .drawing import Drawing

__all__ = ["render", "render_png", "render_html", "FORMATS"]

FORMATS = (".png", ".html")


def _bounds(drawing: Drawing):
    xyz = np.concatenate([layer.xyz for layer in drawing.layers if len(layer.xyz)])
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    pad = np.maximum(0.02 * (hi - lo), 0.05)
    return lo - pad, hi + pad


def render_png(drawing: Drawing, path, size_px=(1600, 1200), dpi=150) -> None:
    """Draw `drawing` into the PNG file `path` (`size_px`: width, height in pixels)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig = plt.figure(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi)
    try:
        ax = fig.add_subplot(projection="3d")
        for layer in drawing.layers:
            x, y, z = layer.xyz.T
            if layer.kind == "points":
                ax.scatter(x, y, z, s=layer.size ** 2, c=layer.color, depthshade=False,
                           label=layer.name, linewidths=0)
            elif isinstance(layer.color, str):
                ax.plot(x, y, z, color=layer.color, linewidth=layer.size, label=layer.name)
            else:
                _plot_coloured_lines(ax, layer)
        lo, hi = _bounds(drawing)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(hi - lo))  # one metre is as long on every axis
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_title(drawing.title, fontsize=9)
        ax.legend(loc="upper left", fontsize=7, markerscale=1.5, bbox_to_anchor=(-0.1, 1.0))
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)


def _plot_coloured_lines(ax, layer) -> None:
    """Polylines of one colour each (the colour of their first row), one legend entry."""
    xyz = layer.xyz
    gaps = np.flatnonzero(~np.isfinite(xyz[:, 0]))
    start, labelled = 0, False
    for end in gaps:
        if end > start:
            ax.plot(*xyz[start:end].T, color=layer.color[start], linewidth=layer.size,
                    label=None if labelled else layer.name)
            labelled = True
        start = end + 1


def render_html(drawing: Drawing, path) -> None:
    """Draw `drawing` into one self-contained interactive HTML file `path` (plotly.js inside)."""
    import plotly.io as pio

    traces = []
    for layer in drawing.layers:
        x, y, z = (np.where(np.isfinite(v), v, None) for v in layer.xyz.T)
        trace = {"type": "scatter3d", "name": layer.name, "x": list(x), "y": list(y),
                 "z": list(z), "hoverinfo": "name+x+y+z"}
        color = layer.color if isinstance(layer.color, str) else list(layer.color)
        if layer.kind == "points":
            trace.update(mode="markers", marker={"size": layer.size, "color": color})
        else:
            trace.update(mode="lines", line={"width": layer.size, "color": color},
                         connectgaps=False)
        traces.append(trace)
    lo, hi = _bounds(drawing)
    axes = {f"{a}axis": {"title": {"text": f"{a} (m)"}, "range": [float(lo[i]), float(hi[i])]}
            for i, a in enumerate("xyz")}
    figure = {"data": traces,
              "layout": {"title": {"text": drawing.title},
                         "scene": {**axes, "aspectmode": "data"},
                         "legend": {"itemsizing": "constant"},
                         "margin": {"l": 0, "r": 0, "t": 40, "b": 0}}}
    pio.write_html(figure, file=str(path), include_plotlyjs=True, full_html=True,
                   validate=False, auto_open=False)


def render(drawing: Drawing, path) -> Path:
    """Draw `drawing` into `path`, PNG or HTML by its extension (atomically: a temporary file
    renamed into place); a one-line error for any other extension."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise DistmocapError(f"{path}: unknown picture format {path.suffix or '(no extension)'!r}"
                             f" (expected {' or '.join(FORMATS)})")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{suffix}")
    try:
        (render_png if suffix == ".png" else render_html)(drawing, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise DistmocapError(f"{path}: cannot write: {exc.strerror or exc}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
