"""scripts/bench.py, section modes: the plots (matplotlib)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np


from _bench_base import MODE_SHORT, MODES, _exp, _num, _pct
from _bench_modes_report import SERIES_METRICS, _by, _main_variant, _mode_name


def require_matplotlib():
    """matplotlib with the Agg backend, or exit with a one-line message."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("bench.py: the plots of the modes section need matplotlib, which is "
                         "not installed: pip install -e \".[bench]\" (or run with --no-plots)")
    return plt


def _log_x(ax, xs):
    """Log x axis ticked at the measured x values, written plainly (8, 16, ... 1024)."""
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator(sorted({float(x) for x in xs if x})))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))


def _plain_log_y(ax):
    """Log y axis labelled 1, 2, 5, 10, 20, ... rather than in scientific notation."""
    from matplotlib.ticker import FuncFormatter

    def minor(v, _pos):
        if v <= 0:
            return ""
        mant = round(v / 10 ** math.floor(math.log10(v)))
        return f"{v:g}" if mant in (2, 5) else ""

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(minor))


_STYLE = {"centralized": ("tab:blue", "o"), "parallel": ("tab:cyan", "s"),
          "tree": ("tab:green", "^"), "distributed": ("tab:red", "D")}


def plot_modes(records, variants, summary, out_dir, workers, commit=None) -> list:
    """The PNG plots of the modes section into `out_dir`; returns their paths. `commit`: the
    revision whose measurements they draw, written in a corner of each."""
    plt = require_matplotlib()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    by = _by(records)
    paths = []
    label = {m: _mode_name(m, workers) for m in MODES}

    def save(fig, name):
        path = out_dir / name
        if commit:
            fig.text(0.99, 0.005, f"measured at {commit}", fontsize=6, ha="right",
                     color="grey")
        fig.tight_layout(rect=(0, 0.04, 1, 1))
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    g = summary["growth"]
    # throughput and per-frame time against cameras: wall rings and ceiling grids apart (they
    # are different rigs, not one series), legends beside the axes
    ring, ceil = g["cameras_ring"], g["cameras_ceiling"]
    rigs = [(s, name) for s, name in ((ring, "wall rings around the thesis-256 people"),
                                      (ceil, "ceiling grids, thesis §5.5"))
            if len(s["x"]) >= 1]
    if sum(len(s["x"]) for s, _ in rigs) >= 2:
        fig, axes = plt.subplots(2, len(rigs), figsize=(6.2 * len(rigs) + 2.6, 7.6),
                                 squeeze=False)
        for j, (s, name) in enumerate(rigs):
            a1, a2 = axes[0][j], axes[1][j]
            for mode in MODES:
                col, mk = _STYLE[mode]
                xs = [x for n, x in zip(s["variants"], s["x"]) if (n, mode) in by]
                ys = [by[(n, mode)]["fps"] for n in s["variants"] if (n, mode) in by]
                a1.plot(xs, ys, marker=mk, color=col, label=label[mode])
            a1.set(xlabel="cameras", ylabel="frames / s", title=f"Throughput: {name}")
            _log_x(a1, s["x"])
            _plain_log_y(a1)
            for lab, text, col, ls in (
                    ("centralized compute", "centralized, compute", "tab:blue", "-"),
                    ("tree eq. 3.1", "tree, critical path", "tab:green", "-"),
                    ("distributed eq. 3.1", "distributed, critical path", "tab:red", "-"),
                    ("distributed wall", "distributed, wall time", "tab:red", ":"),
                    ("thesis eq. 3.1", "thesis, critical path (C++)", "black", "--")):
                f = s["fits"].get(lab)
                if not f:
                    continue
                pts = [(x, y) for x, y in zip(s["x"], f["ms"]) if y]
                if pts:
                    a2.plot(*zip(*pts), color=col, ls=ls, marker=".", label=text)
            a2.set(xlabel="cameras", ylabel="ms per frame", title=f"Time per frame: {name}")
            _log_x(a2, s["x"])
            _plain_log_y(a2)
        axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        axes[1][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.text(0.01, 0.005, "critical path = the thesis's eq. 3.1: per level the slowest "
                 "node's time, summed over the levels (the tree's time with a core per node "
                 "and no communication)", fontsize=7)
        save(fig, "bench-cameras.png")
    mk_s = g["markers"]
    if len(mk_s["x"]) >= 2:
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        for (lab, _, _), col, ls in zip(SERIES_METRICS, ("tab:blue", "tab:cyan", "tab:green",
                                                         "tab:olive", "tab:red", "tab:pink"),
                                        ("-", "-", "-", "--", "-", "--")):
            f = mk_s["fits"][lab]
            pts = [(x, y) for x, y in zip(mk_s["x"], f["ms"]) if y]
            if pts:
                ax.plot(*zip(*pts), color=col, ls=ls, marker="o", ms=4,
                        label=f"{lab.replace('eq. 3.1', 'critical path')} "
                              f"(b = {_exp(f['exponent'])})")
        th = mk_s["fits"].get("thesis eq. 3.1")
        if th:
            pts = [(x, y) for x, y in zip(mk_s["x"], th["ms"]) if y]
            if pts:
                ax.plot(*zip(*pts), color="black", ls=":", marker="x",
                        label=f"thesis critical path, C++ (b = {_exp(th['exponent'])})")
        x0, x1 = min(mk_s["x"]), max(mk_s["x"])
        ref = [y for y in mk_s["fits"]["centralized compute"]["ms"] if y]
        if ref:
            y0 = ref[0]
            ax.plot([x0, x1], [y0, y0 * x1 / x0], color="grey", lw=0.8, ls="-.",
                    label="linear (b = 1)")
        ax.set(xlabel="markers (256 cameras)",
               ylabel="ms per frame", title="Time per frame against markers")
        _log_x(ax, mk_s["x"])
        _plain_log_y(ax)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.set_size_inches(10, 4.5)
        fig.text(0.01, 0.005, "b: the growth exponent of a least-squares fit time ~ markers^b "
                 "(b = 1: linear); critical path: the thesis's eq. 3.1 (per level the slowest "
                 "node, summed)", fontsize=7)
        save(fig, "bench-markers.png")
    main = _main_variant(variants)
    d = by.get((main.name, "distributed")) if main else None
    if d and d["levels"]:
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        lv = d["levels"]
        L = [x["level"] for x in lv]
        parts = (("compute (slowest node)", "batch_compute_slowest_ms", "tab:green"),
                 ("wait for the slower child", "batch_wait_ms", "tab:gray"),
                 ("encode + decode", "batch_coding_ms", "tab:orange"),
                 ("transport", "transport_ms", "tab:red"))
        bottom = np.zeros(len(L))
        for name, key, col in parts:
            vals = np.array([x.get(key) or 0.0 for x in lv])
            ax.bar(L, vals, bottom=bottom, color=col, label=name)
            bottom += vals
        for x, s, top in zip(L, [x["comm_share"] for x in lv], bottom):
            ax.text(x, top, _pct(s), ha="center", va="bottom", fontsize=7)
        ax.set(xlabel="level", ylabel="ms per batch",
               title=f"{main.name}, distributed: what one batch of {d['batch_frames']} frames "
                     "spends at each level")
        ax.title.set_fontsize(9)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.set_size_inches(10, 4.2)
        fig.text(0.01, 0.005, f"Labels: communication (encode + decode + transport) as a share "
                 f"of the mean end-to-end latency, {_num(d['latency_ms']['mean'], 0)} ms. The "
                 "bars are not a breakdown of that latency: each level's slowest node and its "
                 "mean wait for a child overlap in time with the other levels' work (the tree "
                 "is a pipeline), and all share 2 cores.", fontsize=7, wrap=True)
        save(fig, "bench-levels.png")
    mem_rows = [(by[(v.name, "distributed")], v) for v in variants
                if (v.name, "distributed") in by and "cameras" in v.groups]
    if mem_rows:
        mem_rows.sort(key=lambda t: t[0]["cameras"])
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        xs = [r["cameras"] for r, _ in mem_rows]
        a1.plot(xs, [r["memory"].get("node_uss_mean") for r, _ in mem_rows], "o-",
                label="node USS (private)")
        a1.plot(xs, [r["memory"].get("node_pss_mean") for r, _ in mem_rows], "s-",
                label="node PSS")
        a1.set(xlabel="cameras", ylabel="MiB", title="Memory per node process")
        _log_x(a1, xs)
        a1.set_ylim(bottom=0)
        a1.legend(fontsize=8)
        for mode in MODES:
            col, mk = _STYLE[mode]
            pts = [(by[(v.name, mode)]["cameras"], by[(v.name, mode)]["memory"].get(
                "footprint_mb", by[(v.name, mode)]["memory"].get("peak_rss_mb")))
                for _, v in mem_rows if (v.name, mode) in by]
            if pts:
                a2.plot(*zip(*pts), marker=mk, color=col, label=label[mode])
        a2.set(xlabel="cameras", ylabel="MiB",
               title="Memory of a mode (footprint or peak RSS)")
        _log_x(a2, xs)
        _plain_log_y(a2)
        a2.legend(fontsize=8)
        save(fig, "bench-memory.png")
    noise = [v for v in variants if "noise" in v.groups]
    plans = [v for v in variants if "plans" in v.groups]
    if len(noise) >= 2 or len(plans) >= 2:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        if len(noise) >= 2:
            noise.sort(key=lambda v: v.sigma)
            for mode in MODES:
                col, mk = _STYLE[mode]
                pts = [(v.sigma, by[(v.name, mode)]["fps"]) for v in noise if (v.name, mode) in by]
                if pts:
                    axes[0].plot(*zip(*pts), marker=mk, color=col, label=label[mode])
            axes[0].set(xlabel="noise sigma (px)",
                        ylabel="frames / s", title="Throughput against noise (thesis-256)")
            _log_x(axes[0], [v.sigma for v in noise])
            _plain_log_y(axes[0])
            axes[0].legend(fontsize=8)
        if len(plans) >= 2:
            width = 0.8 / len(plans)
            for j, v in enumerate(plans):
                vals = [by[(v.name, m)]["fps"] if (v.name, m) in by else 0.0 for m in MODES]
                axes[1].bar(np.arange(len(MODES)) + j * width, vals, width,
                            label=v.name if v.strategy == "random" else f"{v.name} (affinity)")
            axes[1].set_xticks(np.arange(len(MODES)) + width * (len(plans) - 1) / 2)
            axes[1].set_xticklabels([MODE_SHORT[m].format(w=workers) for m in MODES])
            axes[1].set(ylabel="frames / s", title="Affinity against a random plan")
            axes[1].legend(fontsize=8)
        save(fig, "bench-noise-plans.png")
    return paths
