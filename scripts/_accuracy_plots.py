"""Accuracy plots for docs/bench/ (``python scripts/results.py --plots``), drawn from the records
the accuracy sections wrote (docs/bench/*.json), with the commit that made them in the caption:

- ``accuracy-noise.png``: thesis-256, missed markers and ghosts per frame against the centroid
  noise, centralized and tree (``tree-accuracy.json``, scripts/tree_results.py), and the
  thesis's own figures (§5.8, Tables 5.17-5.21, its distributed version);
- ``accuracy-views.png``: missed and ghosts in % of the reconstructable markers against the
  views per marker, ring rigs (every camera sees the middle) against a ceiling grid, at each
  noise level, defaults only (``ring-rigs.json``, ``results.py --rings``).

Scoring: ``distmocap evaluate``'s (15 mm, a marker seen by at least 3 cameras is
reconstructable).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

import _common as common

NOISE_PLOT = "accuracy-noise.png"
VIEWS_PLOT = "accuracy-views.png"


def _load(name: str):
    path = common.BENCH_DIR / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def noise_series(records) -> dict:
    """mode -> sigma -> (missed per frame, ghosts per frame), means over frames and seeds."""
    acc = defaultdict(lambda: defaultdict(list))
    for r in records:
        acc[r.get("mode", "centralized")][r["sigma"]].append((r["a_missed"], r["a_ghosts"]))
    return {mode: {s: tuple(np.mean(v, axis=0)) for s, v in sorted(by.items())}
            for mode, by in acc.items()}


def views_series(records) -> dict:
    """(mode, sigma) -> list of (scene, views per marker, missed %, ghosts %), defaults only
    (``given = "auto"``)."""
    acc = defaultdict(list)
    for r in records:
        if r.get("given") != "auto":
            continue
        acc[(r["mode"], r["sigma"], r["scene"])].append(r)
    out = defaultdict(list)
    for (mode, sigma, scene), rs in sorted(acc.items(), key=lambda kv: str(kv[0])):
        rec = sum(x["reconstructable"] for x in rs)
        out[(mode, sigma)].append((scene, float(np.mean([x["views"] for x in rs])),
                                   100.0 * sum(x["a_missed"] for x in rs) / max(rec, 1),
                                   100.0 * sum(x["a_ghosts"] for x in rs) / max(rec, 1)))
    return dict(out)


def plot_noise(thesis: dict, out_dir: Path) -> Path | None:
    """`thesis`: sigma -> (missed, ghosts) per frame of the thesis's tables."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    data = _load("tree-accuracy")
    if data is None:
        return None
    series = noise_series(data["records"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharex=True)
    styles = {"centralized": ("C0", "o", "centralized (this repository)"),
              "tree": ("C1", "s", "tree (this repository)")}
    for ax, k, what in zip(axes, (0, 1), ("missed markers per frame", "ghosts per frame")):
        for mode, by in series.items():
            c, m, label = styles.get(mode, ("C2", "^", mode))
            xs = list(by)
            ax.plot(xs, [by[s][k] for s in xs], marker=m, color=c, label=label)
        xs = sorted(thesis)
        ax.plot(xs, [thesis[s][k] for s in xs], "k--", marker="x",
                label="thesis §5.8 (distributed)")
        ax.set_xscale("log", base=2)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(bottom=0)
        ax.set_xticks(xs, [f"{s:g}" for s in xs])
        ax.set_xlabel("centroid noise, px (standard deviation per axis)")
        ax.set_title(what, fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"thesis-256 (256 ceiling cameras, 846 markers): accuracy against noise; "
                 f"{len(data['seeds'])} seeds, commit {data['commit']}", fontsize=10)
    fig.text(0.5, 0.005, "15 mm matches (distmocap evaluate); each run told the noise "
             "(camera_error_px = noise)", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    path = out_dir / NOISE_PLOT
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_views(out_dir: Path) -> Path | None:
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    data = _load("ring-rigs")
    if data is None:
        return None
    series = views_series(data["records"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharex=True)
    sigmas = sorted({s for _, s in series})
    colours = {s: f"C{i}" for i, s in enumerate(sigmas)}
    for ax, k, what in zip(axes, (2, 3), ("missed, % of reconstructable markers",
                                          "ghosts, % of reconstructable markers")):
        for (mode, sigma), rows in sorted(series.items()):
            rows = sorted(rows, key=lambda r: r[1])
            ring = [r for r in rows if r[0].startswith("ring")]
            ceiling = [r for r in rows if not r[0].startswith("ring")]
            ls = "-" if mode == "centralized" else ":"
            if ring:
                ax.plot([r[1] for r in ring], [r[k] for r in ring], ls, marker="o",
                        color=colours[sigma], label=f"rings, {mode}, {sigma:g} px")
            if ceiling:
                ax.plot([r[1] for r in ceiling], [r[k] for r in ceiling], linestyle="none",
                        marker="s" if mode == "centralized" else "D", markersize=8,
                        color=colours[sigma], label=f"ceiling grid, {mode}, {sigma:g} px")
            for r in rows:
                if mode == "centralized" and k == 2:
                    ax.annotate(r[0], (r[1], r[k]), fontsize=7, xytext=(3, 3),
                                textcoords="offset points")
        ax.axhline(0.5, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("views per marker (mean cameras that see a marker)")
        ax.set_title(what, fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", ncol=1)
    fig.suptitle(f"Ring rigs (16-64 cameras around C3D subjects) and a 256-camera ceiling grid, "
                 f"default parameters; commit {data['commit']}", fontsize=10)
    fig.text(0.5, 0.005, "15 mm matches; dashed line: the 0.5 % target (issue 18); "
             "camera_error_px = \"auto\"", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    path = out_dir / VIEWS_PLOT
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_plots(thesis: dict, out_dir: Path = common.BENCH_DIR) -> list:
    return [p for p in (plot_noise(thesis, out_dir), plot_views(out_dir)) if p is not None]
