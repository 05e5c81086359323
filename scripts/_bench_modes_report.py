"""scripts/bench.py, section modes: the summary and the results.md text of the measurements."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

import numpy as np


from _bench_base import (
    MODE_LABELS,
    MODES,
    RUNTIME_TIMEOUTS,
    SIGMA_PX,
    THESIS_CAMERAS,
    THESIS_MARKERS,
    THESIS_RATIO_256,
    _exp,
    _num,
    _pct,
    _ratio,
)


def _by(records) -> dict:
    return {(r["variant"], r["mode"]): r for r in records if "error" not in r}


def _slope(xs, ys):
    """Exponent b of y ~ x^b (least squares in log-log), or None with < 2 usable points."""
    pts = [(x, y) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def _ms_per_frame(rec):
    """Wall time per frame of a mode on this machine (1 / throughput), ms."""
    return 1000.0 / rec["fps"] if rec and rec.get("fps") else None


SERIES_METRICS = (
    ("centralized compute", "centralized", lambda r: r.get("compute_ms")),
    ("frame-parallel wall", "parallel", _ms_per_frame),
    ("tree one-core", "tree", lambda r: r.get("compute_ms")),
    ("tree eq. 3.1", "tree", lambda r: r.get("eq31_ms")),
    ("distributed wall", "distributed", _ms_per_frame),
    ("distributed eq. 3.1", "distributed", lambda r: r.get("eq31_ms")),
)
"""The per-frame times whose growth is fitted: (label, mode, value of a record in ms)."""


def _series(variants, by, group, pick):
    """(variant, x) of a group's series: cameras or markers, sorted by x."""
    out = []
    for v in variants:
        if group not in v.groups or not pick(v):
            continue
        rec = next((by[(v.name, m)] for m in MODES if (v.name, m) in by), None)
        if rec is None:
            continue
        x = rec["cameras"] if group == "cameras" else rec["markers"]
        out.append((v, x))
    return sorted(out, key=lambda t: t[1])


def _growth(variants, by, group, pick, thesis=None) -> dict:
    series = _series(variants, by, group, pick)
    xs = [x for _, x in series]
    fits = {}
    for label, mode, get in SERIES_METRICS:
        ys = [get(by[(v.name, mode)]) if (v.name, mode) in by else None for v, _ in series]
        fits[label] = {"exponent": _slope(xs, ys), "ms": ys}
    if thesis:
        tx = [x for x in xs if round(x) in thesis]
        fits["thesis eq. 3.1"] = {"exponent": _slope(tx, [thesis[round(x)] for x in tx]),
                                  "ms": [thesis[round(x)] * 1000.0 if round(x) in thesis
                                         else None for x in xs]}
    return {"variants": [v.name for v, _ in series], "x": xs, "fits": fits}


def summarize_modes(records, variants, workers) -> dict:
    """The figures of the section: ratios, growth exponents, per-level shares, memory."""
    by = _by(records)
    ratios = {}
    for v in variants:
        c, _, t, d = (by.get((v.name, m)) for m in MODES)
        fps = {m: (by[(v.name, m)]["fps"] if (v.name, m) in by else None) for m in MODES}

        def ratio(a, b):
            return a / b if a and b else None
        ratios[v.name] = {
            "fps": fps,
            "distributed_over_centralized": ratio(fps["distributed"], fps["centralized"]),
            "distributed_over_parallel": ratio(fps["distributed"], fps["parallel"]),
            "parallel_over_centralized": ratio(fps["parallel"], fps["centralized"]),
            "tree_over_centralized": ratio(fps["tree"], fps["centralized"]),
            "centralized_over_tree_eq31": ratio(c and c.get("compute_ms"),
                                                t and t.get("eq31_ms")),
            "centralized_over_distributed_eq31": ratio(c and c.get("compute_ms"),
                                                       d and d.get("eq31_ms")),
        }
    growth = {
        "cameras_ceiling": _growth(variants, by, "cameras",
                                   lambda v: not v.name.startswith("ring-"), THESIS_CAMERAS),
        "cameras_ring": _growth(variants, by, "cameras", lambda v: v.name.startswith("ring-")),
        "markers": _growth(variants, by, "markers", lambda v: True, THESIS_MARKERS),
    }
    memory = {}
    for v in variants:
        d = by.get((v.name, "distributed"))
        if d:
            mem = d["memory"]
            memory[v.name] = {"nodes": d["nodes"], "node_uss_mb": mem.get("node_uss_mean"),
                              "node_pss_mb": mem.get("node_pss_mean"),
                              "nodes_pss_sum_mb": mem.get("nodes_pss_sum"),
                              "footprint_mb": mem.get("footprint_mb")}
    return {"ratios": ratios, "growth": growth, "memory": memory,
            "failed": [f"{r['variant']} {r['mode']}: {r['error']}" for r in records
                       if "error" in r]}


# -- report --------------------------------------------------------------------------------------


def _mode_name(mode, workers):
    return MODE_LABELS[mode] + (f" ({workers} processes)" if mode == "parallel" else "")


def _main_variant(variants):
    """The variant of the headline figures: thesis-256 at 0.25 px, affinity plan."""
    for v in variants:
        if v.scenario == "thesis-256" and not v.overrides and v.strategy == "affinity" \
                and v.sigma == SIGMA_PX:
            return v
    return variants[0] if variants else None


def _levels_table(rec) -> str:
    rows = []
    for lv in rec["levels"]:
        rows.append([lv["level"], lv["nodes"], _num(lv["batch_compute_ms"]),
                     _num(lv.get("batch_compute_cpu_ms")),
                     _num(lv["batch_compute_slowest_ms"]), _num(lv["batch_wait_ms"]),
                     _num(lv["batch_coding_ms"]), _num(lv.get("transport_ms")),
                     _num(lv.get("transport_p95_ms")), _num(lv["batch_comm_ms"]),
                     _pct(lv["comm_share"]),
                     _num(lv["bytes_per_frame"] / 1024.0 if lv.get("bytes_per_frame") else None)])
    rows.append(["all", sum(lv["nodes"] for lv in rec["levels"]), "", "", "", "", "", "", "",
                 _num(rec["comm_ms"]), _pct(rec["comm_share"]), ""])
    return common.md_table(
        ["level", "nodes", "compute ms (mean node)", "CPU ms (mean node)", "slowest node ms",
         "wait ms",
         "enc+dec ms", "transport ms", "transport p95 ms", "communication ms",
         "share of latency", "KiB in / frame"], rows)


def report_modes(records, variants, summary, args, plots, load_start, load_end, elapsed):
    by = _by(records)
    w = args.workers
    main = _main_variant(variants)
    quick = " (quick run)" if args.quick else ""
    title = (f"## Distributed runtime against the centralized reconstructor, "
             f"{os.cpu_count()} cores{quick}")
    lines = [title, "", common.provenance()]
    lines.append(f"- processes: every process single-threaded "
                 f"(OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1), not pinned: the OS spreads them over "
                 f"the {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()} "
                 "cores this run may use")
    if load_start and load_end:
        lines.append(f"- load average (1 min): {load_start[0]:.1f} at the start, "
                     f"{load_end[0]:.1f} at the end; this section took {elapsed / 60:.1f} min")
    others = [r["others_cores"] for r in records if r.get("others_cores") is not None]
    if others:
        lines.append(
            f"- other programs on the machine used {np.mean(others):.2f} cores on average "
            f"during the measurements (at most {max(others):.2f} during one; /proc/stat busy "
            "time minus the measurement's own CPU time): "
            + ("quiet." if max(others) < 0.1 else
               "the 2-core modes had that much less; see the *others* column below.")
            + (f" A measurement disturbed by more than {args.busy_retry:g} cores was "
               "measured once more and the less disturbed kept "
               f"({sum('disturbed_attempt' in r for r in records)} of them)."
               if args.busy_retry is not None else ""))
    lines.append("")
    lines.append(
        "Four ways to reconstruct the same frames, measured one after the other in this run, "
        "each (scenario, mode) in a fresh process: **centralized** (`CentralizedReconstructor`, "
        f"one process); **frame-parallel** ({w} forked worker processes, each with its own "
        "`CentralizedReconstructor`; the parent hands each frame's centroid arrays over a pipe "
        "to whichever worker is free, one frame per worker at a time, and gets its points "
        "back); **tree** (`TreeReconstructor`, the plan's nodes one after the other in one "
        "process); **distributed** (`distmocap.runtime` `Coordinator` with `ReconstructProgram`: "
        "one OS process per tree node, ZeroMQ ipc, "
        f"`batch_frames` = {args.batch_frames} (at most half the frames of a scenario), "
        f"`credit_window` = {args.batches_in_flight} batch(es), other watchdog limits raised: "
        + ", ".join(f"`{k}` = {v:g}" for k, v in RUNTIME_TIMEOUTS.items()) + "). "
        f"Noise sigma = {SIGMA_PX:g} px unless named, `ReconstructionParams(camera_error_px="
        "sigma)`, affinity plan (`make_plan(rig, \"affinity\")`) unless named. Frames are "
        "generated before the clock starts; every mode undistorts them inside its timed work "
        "(`centroids_from_frame`).")
    lines.append("")
    lines.append(
        "Definitions. *Throughput* = frames reconstructed / (first frame in to last result "
        "out). *Latency* = a frame entering the mode (the call, the pipe, the coordinator) to "
        "its result. *Compute* per frame: centralized and tree, the wall time of a call "
        "(undistortion + reconstruction, one core); frame-parallel, the workers' call time; "
        "distributed, the sum over all nodes of their step time (wall time of `step`, which on "
        "2 saturated cores includes waiting for a core). *eq. 3.1* = per frame the sum over "
        "levels of the slowest node (thesis eq. 3.1: the tree's time with every node on its "
        "own core and no communication). *Communication* (ms in a frame's latency): "
        "frame-parallel, latency - worker compute (pickling, pipes); distributed, per level "
        "the encode + decode time of a node for one batch (`level_summary` enc+dec per frame x "
        "frames per batch) + the transport latency of a batch message into the level "
        "(sender's send to the receiver reading it, queueing included), summed over the "
        "levels; its **share of the end-to-end latency** = that sum / mean latency (the "
        "root-to-sink edge is not in the node tables and is left out). *CPU* per frame: "
        "user + system time of the mode's processes during the stream (distributed: all "
        "nodes' whole life + the coordinator during the stream; not the fork server's "
        "preparation, which is start-up). *Start-up*: building the reconstructor(s), forking "
        "the workers, or the coordinator's start (fork server, kernels, every node READY). "
        "*Memory*: peak RSS of the measuring process (it holds the pre-generated frames); "
        "footprint = sum of PSS of all the mode's processes (frame-parallel: parent and "
        "workers; distributed: nodes + fork server peak RSS + coordinator). Missed / ghosts: "
        "per frame, 15 mm, reconstructable = seen by >= 3 cameras.")
    lines.append("")
    lines += _headline(by, variants, summary, main, w)
    lines.append("")
    lines.append("### Throughput per scenario (frames/s, this machine)")
    lines.append("")
    rows = []
    for v in variants:
        r = summary["ratios"][v.name]
        any_rec = next((by[(v.name, m)] for m in MODES if (v.name, m) in by), None)
        if any_rec is None:
            continue
        d = by.get((v.name, "distributed"))
        rows.append([v.name, any_rec["cameras"], _num(any_rec["markers"], 0),
                     _num(any_rec["centroids"], 0), any_rec["frames"],
                     *[_num(r["fps"][m], 2) for m in MODES],
                     _ratio(r["distributed_over_centralized"]),
                     _ratio(r["distributed_over_parallel"]),
                     _ratio(r["parallel_over_centralized"]),
                     _ratio(r["centralized_over_tree_eq31"]),
                     _num(d["latency_ms"]["mean"], 0) if d else "-",
                     _pct(d["comm_share"]) if d else "-"])
    lines.append(common.md_table(
        ["scenario", "cameras", "markers", "centroids / frame", "frames", "centralized",
         f"frame-parallel x{w}", "tree", "distributed", "distr. / centr.",
         f"distr. / parallel x{w}", f"parallel x{w} / centr.",
         "centr. compute / tree eq. 3.1", "distr. latency ms", "distr. comm. share"], rows))
    lines.append("")
    notes = [f"- `{v.name}`: {v.note}" for v in variants if v.note]
    if notes:
        lines += notes + [""]
    if main is not None and (main.name, "distributed") in by:
        rec = by[(main.name, "distributed")]
        lines.append(f"### Distributed runtime, per level: {main.name}, {rec['frames']} frames, "
                     f"{rec['batch_frames']} frames per batch")
        lines.append("")
        lines.append(
            "Per batch (one message) at each level: compute of the mean and of the slowest "
            "node (wall time; CPU = the mean node's CPU time in its steps, without the waits "
            "for a core), wait for the slower child, encode + decode, transport of the message into "
            "the level; communication = enc+dec + transport; share = communication / mean "
            f"end-to-end latency ({_num(rec['latency_ms']['mean'], 0)} ms; p95 "
            f"{_num(rec['latency_ms']['p95'], 0)} ms). What the levels do not account for is "
            "waiting for a core (hundreds of processes on 2 cores), the joins and the "
            "coordinator.")
        lines.append("")
        lines.append(_levels_table(rec))
        lines.append("")
    lines += _growth_lines(summary)
    lines.append("")
    lines += _memory_lines(by, variants, summary)
    lines.append("")
    if plots:
        lines.append("### Plots")
        lines.append("")
        for p in plots:
            lines.append(f"![{p.stem}](bench/{p.name})")
        lines.append("")
    lines.append("<details><summary>Every measurement</summary>")
    lines.append("")
    rows = []
    for rec in records:
        if "error" in rec:
            rows.append([rec["variant"], _mode_name(rec["mode"], w), rec.get("frames", "-"),
                         f"FAILED: {rec['error']}"] + [""] * 15)
            continue
        mem = rec["memory"]
        rows.append([rec["variant"], _mode_name(rec["mode"], w),
                     f"{rec['frames_ok']} / {rec['frames']}", _num(rec.get("plan_s"), 2),
                     _num(rec["setup_s"], 2), _num(rec["compute_ms"]), _num(rec["eq31_ms"]),
                     _num(rec.get("comm_ms")), _num(rec.get("wire_cpu_ms")),
                     _num(rec["latency_ms"]["mean"]), _num(rec["latency_ms"]["p95"]),
                     _num(rec["fps"], 2), _num(rec["cpu_ms"]),
                     _num(mem.get("peak_rss_mb"), 0), _num(mem.get("footprint_mb"), 0),
                     _num(mem.get("node_uss_mean"), 1), _num(rec["points"], 1),
                     f"{rec['missed']:.1f} / {rec['ghosts']:.1f}",
                     _num(rec.get("others_cores"), 2)])
    lines.append(common.md_table(
        ["scenario", "mode", "frames ok", "plan s", "start-up s", "compute ms / frame",
         "eq. 3.1 ms", "communication ms", "wire CPU ms / frame", "latency ms", "p95 ms",
         "frames/s", "CPU ms / frame", "peak RSS MiB", "footprint MiB", "node USS MiB",
         "points", "missed / ghosts", "others (cores)"], rows))
    lines.append("")
    lines.append("wire CPU = sum over the nodes of the CPU time of encode + decode per frame "
                 "(compute ms is wall time, which on saturated cores holds the waits for a "
                 "core); others = cores "
                 "other programs used during the measurement. Per-level tables of every "
                 "distributed run:")
    lines.append("")
    for v in variants:
        rec = by.get((v.name, "distributed"))
        if rec is None or (main is not None and v.name == main.name):
            continue
        lines.append(f"{v.name} ({rec['frames']} frames, {rec['batch_frames']} per batch, "
                     f"latency {_num(rec['latency_ms']['mean'], 0)} ms):")
        lines.append("")
        lines.append(_levels_table(rec))
        lines.append("")
    lines.append("</details>")
    if summary["failed"]:
        lines.append("")
        lines.append("Failed measurements: " + "; ".join(summary["failed"]))
    return "\n".join(lines)


def _headline(by, variants, summary, main, w) -> list:
    if main is None:
        return []
    r = summary["ratios"][main.name]
    c, p, d = (by.get((main.name, m)) for m in ("centralized", "parallel", "distributed"))
    out = [f"### Figures ({main.name})", ""]
    if c and d:
        out.append(
            f"- **Throughput, distributed / centralized on {os.cpu_count()} cores: "
            f"{_ratio(r['distributed_over_centralized'])}** ({_num(d['fps'], 2)} against "
            f"{_num(c['fps'], 2)} frames/s); against the frame-parallel centralized on {w} "
            f"processes ({_num(p['fps'], 2) if p else '-'} frames/s): "
            f"{_ratio(r['distributed_over_parallel'])}. The thesis's simulated tree (eq. 3.1, "
            f"no communication) was {THESIS_RATIO_256:.1f}x faster than its centralized code "
            "at 256 cameras (§5.9); ours, the same comparison (centralized compute / tree "
            f"eq. 3.1 per frame): {_ratio(r['centralized_over_tree_eq31'])} in one process, "
            f"{_ratio(r['centralized_over_distributed_eq31'])} from the distributed run's "
            "node times.")
    if d:
        shares = ", ".join(f"L{lv['level']} {_pct(lv['comm_share'])}" for lv in d["levels"])
        out.append(f"- **Communication share of the end-to-end latency: "
                   f"{_pct(d['comm_share'])}** ({_num(d['comm_ms'], 0)} ms of a frame's "
                   f"{_num(d['latency_ms']['mean'], 0)} ms from source to sink, batches of "
                   f"{d['batch_frames']}); per level: {shares}.")
    g = summary["growth"]
    cam, mk = g["cameras_ceiling"], g["markers"]
    if len(cam["x"]) >= 2:
        f = cam["fits"]
        out.append(
            f"- **Time against cameras** ({', '.join(str(int(x)) for x in cam['x'])}, thesis "
            "§5.5 ceiling grids, 846 markers), exponent b of time ~ cameras^b: distributed "
            f"wall {_exp(f['distributed wall']['exponent'])}, tree eq. 3.1 "
            f"{_exp(f['tree eq. 3.1']['exponent'])}, centralized "
            f"{_exp(f['centralized compute']['exponent'])}; the thesis (eq. 3.1): "
            f"{_exp(f.get('thesis eq. 3.1', {}).get('exponent'))} (flat)."
            + _cpu_growth_note(by, cam))
    if len(mk["x"]) >= 2:
        f = mk["fits"]
        worst = max((v["exponent"] for k, v in f.items()
                     if v["exponent"] is not None and not k.startswith("thesis")), default=None)
        out.append(
            f"- **Time against markers** ({', '.join(str(int(x)) for x in mk['x'])} under 256 "
            f"cameras), exponent: distributed wall {_exp(f['distributed wall']['exponent'])}, "
            f"tree eq. 3.1 {_exp(f['tree eq. 3.1']['exponent'])}, centralized "
            f"{_exp(f['centralized compute']['exponent'])}; thesis "
            f"{_exp(f.get('thesis eq. 3.1', {}).get('exponent'))}. Largest of ours "
            f"{_exp(worst)}: "
            + ("**no worse than linear**." if worst is not None and worst <= 1.0 else
               "**worse than linear** (target: <= 1)."))
    if d:
        mem = d["memory"]
        out.append(f"- **Memory per node process**: {_num(mem.get('node_uss_mean'), 1)} MiB "
                   f"private (USS), {_num(mem.get('node_pss_mean'), 1)} MiB PSS, mean over "
                   f"{d['nodes']} nodes; all nodes {_num(mem.get('nodes_pss_sum'), 0)} MiB PSS; "
                   f"the whole distributed run {_num(mem.get('footprint_mb'), 0)} MiB against "
                   f"{_num(c['memory']['peak_rss_mb'], 0) if c else '-'} MiB peak RSS of the "
                   "centralized process.")
    return out


def _cpu_growth_note(by, series) -> str:
    """The distributed runtime's CPU per frame at the ends of a camera series."""
    ends = [by.get((series["variants"][i], "distributed")) for i in (0, -1)]
    if not all(ends):
        return ""
    a, b = ends
    return (f" The distributed runtime runs cameras - 1 node processes: its CPU per frame goes "
            f"from {_num(a['cpu_ms'], 0)} ms ({a['nodes']} nodes) to {_num(b['cpu_ms'], 0)} ms "
            f"({b['nodes']} nodes), the centralized reconstructor's from "
            f"{_num(by[(series['variants'][0], 'centralized')]['cpu_ms'], 0)} to "
            f"{_num(by[(series['variants'][-1], 'centralized')]['cpu_ms'], 0)} ms."
            if (series["variants"][0], "centralized") in by
            and (series["variants"][-1], "centralized") in by else "")


def _growth_lines(summary) -> list:
    g = summary["growth"]
    rows = []
    for key, title in (("cameras_ceiling", "cameras, ceiling grids (§5.5)"),
                       ("cameras_ring", "cameras, wall rings"),
                       ("markers", "markers, 256 cameras (§5.7)")):
        s = g[key]
        if len(s["x"]) < 2:
            continue
        xs = f"{int(s['x'][0])} - {int(s['x'][-1])}"
        labels = [lab for lab, _, _ in SERIES_METRICS] + ["thesis eq. 3.1"]
        rows.append([title, xs, *[_exp(s["fits"].get(lab, {}).get("exponent")) for lab in labels]])
    if not rows:
        return []
    out = ["### Growth with cameras and markers", "",
           ("Exponent b of a least-squares fit time ~ x^b in log-log over the series (1 = "
            "linear, 2 = quadratic); per-frame times as defined above, wall = 1 / throughput. "
            "The ring series keeps the markers and grows the centroids with the cameras "
            "(every camera sees most markers); the ceiling grids keep about 30 centroids per "
            "camera."), ""]
    out.append(common.md_table(
        ["series", "x", *[lab for lab, _, _ in SERIES_METRICS], "thesis eq. 3.1"], rows))
    out.append("")
    rows = []
    for key in ("cameras_ring", "cameras_ceiling", "markers"):
        s = g[key]
        for i, (name, x) in enumerate(zip(s["variants"], s["x"])):
            rows.append([name, _num(x, 0), *[_num(s["fits"][lab]["ms"][i])
                                             for lab, _, _ in SERIES_METRICS],
                         _num((s["fits"].get("thesis eq. 3.1") or {"ms": [None] * len(s["x"])})
                              ["ms"][i])])
    out.append("<details><summary>The times fitted (ms per frame)</summary>")
    out.append("")
    out.append(common.md_table(["scenario", "x", *[lab for lab, _, _ in SERIES_METRICS],
                                "thesis eq. 3.1"], rows))
    out.append("")
    out.append("</details>")
    return out


def _memory_lines(by, variants, summary) -> list:
    rows = []
    for v in variants:
        m = summary["memory"].get(v.name)
        if m is None:
            continue
        c = by.get((v.name, "centralized"))
        p = by.get((v.name, "parallel"))
        t = by.get((v.name, "tree"))
        rows.append([v.name, m["nodes"], _num(m["node_uss_mb"], 1), _num(m["node_pss_mb"], 1),
                     _num(m["nodes_pss_sum_mb"], 0), _num(m["footprint_mb"], 0),
                     _num(c["memory"]["peak_rss_mb"], 0) if c else "-",
                     _num(p["memory"]["footprint_mb"], 0) if p else "-",
                     _num(t["memory"]["peak_rss_mb"], 0) if t else "-"])
    if not rows:
        return []
    return ["### Memory", "",
            ("Distributed: per node process the mean USS (private pages) and PSS (shared "
             "pages split among their sharers) at the end of the run; all nodes' PSS; the "
             "run's footprint (nodes + fork server + coordinator). Others: peak RSS of the "
             "process, frame-parallel the PSS of parent and workers."), "",
            common.md_table(["scenario", "nodes", "node USS MiB", "node PSS MiB",
                             "all nodes PSS MiB", "distributed footprint MiB",
                             "centralized peak RSS MiB", "frame-parallel footprint MiB",
                             "tree peak RSS MiB"], rows)]


# -- plots -----------------------------------------------------------------------------------
