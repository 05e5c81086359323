"""What a run of the process tree cost: compute and communication per node, level and frame.

Nodes record one row per batch (`distmocap.runtime.node.RECORD_COLUMNS`, nanoseconds on the
host's monotonic clock, which every process of one host shares) and send them in ``stats``
messages; the coordinator records every frame's way from the source to the sink. `RunMetrics`
holds both and derives:

- per node and per level: compute, encode, decode (wall time, and CPU time of the node's
  thread: with many nodes per core the wall time also holds the wait for a core), wait for the
  slower child, time blocked in send, transport latency and bytes of each input edge (sender's
  ``t_send_ns`` to receipt);
- per frame: end-to-end latency (the frame entering the coordinator to its result at the sink);
- per run: throughput (frames/s), CPU time and memory of every process, start-up time, and the
  thesis's eq. 3.1 compute time: the sum over levels of the slowest node of the level (per
  frame), i.e. the compute time of a tree whose levels run in parallel with no communication.

`to_dict` is what ``--metrics out.json`` saves; `summary_table` is the per-level table printed at
the end of a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .node import RECORD_COLUMNS

__all__ = ["NodeFailure", "NodeMetrics", "RunMetrics"]

_MS = 1e-6  # ns -> ms


def _stats(values) -> dict:
    """mean, p50, p95, max of an array (None when empty)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"mean": None, "p50": None, "p95": None, "max": None}
    return {"mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max())}


@dataclass
class NodeFailure:
    """A node that died, hung, raised or was refused.

    Attributes
    ----------
    node, pid, level : int (pid None when it never started)
    returncode : int or None, exit status (negative: killed by signal -returncode)
    reason : str, one line ("killed by signal SIGKILL", "hung: no heartbeat for 1.2 s", ...)
    last_words : str or None, the node's own report ("RuntimeError: ...") if it sent one
    lost_frames : int, frames in flight at the failure, reported lost
    restarted : bool
    t_ns : int, when the coordinator noticed (the run clock)
    host : str, where it ran ("local" or a worker's name; named in `describe` when remote)
    """

    node: int
    pid: int | None
    level: int
    reason: str
    returncode: int | None = None
    last_words: str | None = None
    lost_frames: int = 0
    restarted: bool = False
    t_ns: int = 0
    host: str = "local"

    def describe(self) -> str:
        pid = f"pid {self.pid}, " if self.pid else ""
        where = f", on worker {self.host}" if self.host != "local" else ""
        text = f"node {self.node} ({pid}level {self.level}{where}) {self.reason}"
        if self.last_words and self.last_words not in self.reason:
            text += f"; its last words: {self.last_words}"
        return text

    def to_dict(self) -> dict:
        return {"node": self.node, "pid": self.pid, "level": self.level, "reason": self.reason,
                "returncode": self.returncode, "last_words": self.last_words,
                "lost_frames": self.lost_frames, "restarted": self.restarted,
                "host": self.host}


@dataclass
class NodeMetrics:
    """What one node reported.

    Attributes
    ----------
    node, level : int
    senders : tuple, who sends to it (-1 the coordinator's source, else child node ids)
    pids : list of int, one per start (restarts append)
    ready_ns : list of int, when the coordinator got each READY
    stats : dict, the node's latest counters (cumulative) and, after STOP, its CPU and memory
    exit_codes : list of int, one per process that ended
    host : str, where it ran ("local" or a worker's name)
    """

    node: int
    level: int
    senders: tuple
    host: str = "local"
    pids: list = field(default_factory=list)
    ready_ns: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    exit_codes: list = field(default_factory=list)
    _chunks: list = field(default_factory=list)
    _table: dict | None = None
    _finals: list = field(default_factory=list)

    def add(self, stats: dict, table: dict) -> None:
        """Merge one stats message (counters replace, table rows append)."""
        self.stats.update(stats)
        if stats.get("final"):
            self._finals.append(dict(stats))
        if table:
            self._chunks.append({k: np.asarray(table[k]) for k in RECORD_COLUMNS if k in table})
            self._table = None

    @property
    def table(self) -> dict:
        """Per-batch records, column name -> (B,) int64 ndarray."""
        if self._table is None:
            self._table = {k: np.concatenate([c[k] for c in self._chunks if k in c])
                           if self._chunks else np.zeros(0, np.int64) for k in RECORD_COLUMNS}
        return self._table

    @property
    def cpu_s(self) -> float:
        """CPU time of every process of this node (each restart too), seconds."""
        return float(sum(f.get("cpu_user_s", 0.0) + f.get("cpu_sys_s", 0.0)
                         for f in self._finals))

    def memory(self) -> dict:
        """Memory of the last process, KiB (maxrss, and rss/pss/uss where the OS tells)."""
        last = self._finals[-1] if self._finals else {}
        return {k: last[k] for k in ("maxrss_kb", "rss_kb", "pss_kb", "uss_kb") if k in last}

    def per_frame(self, column: str) -> np.ndarray:
        """A duration column of the processed (not lost) batches, per frame, ns."""
        t = self.table
        ok = t["lost"] == 0
        n = np.maximum(t["n_frames"][ok], 1)
        return t[column][ok] / n

    def summary(self) -> dict:
        t = self.table
        ok = t["lost"] == 0
        frames = int(t["n_frames"][ok].sum())
        wait = (t["t_ready_ns"] - t["t_first_ns"])[ok] / np.maximum(t["n_frames"][ok], 1)
        edges = []
        for slot, sender in enumerate(self.senders[:2]):
            b = t[f"in{slot}_bytes"][ok]
            lat = t[f"in{slot}_transport_ns"][ok]
            edges.append({"from": "source" if sender == -1 else int(sender), "to": self.node,
                          "bytes_per_frame": float(b.sum() / frames) if frames else None,
                          "transport_ms": {k: (v * _MS if v is not None else None)
                                           for k, v in _stats(lat[lat >= 0]).items()}})
        ms = {name: {k: (v * _MS if v is not None else None)
                     for k, v in _stats(self.per_frame(col)).items()}
              for name, col in (("compute", "compute_ns"), ("encode", "encode_ns"),
                                ("decode", "decode_ns"), ("send", "send_ns"),
                                ("compute_cpu", "compute_cpu_ns"), ("encode_cpu", "encode_cpu_ns"),
                                ("decode_cpu", "decode_cpu_ns"))}
        ms["wait"] = {k: (v * _MS if v is not None else None) for k, v in _stats(wait).items()}
        return {"node": self.node, "level": self.level, "host": self.host,
                "pids": list(self.pids),
                "batches": int(ok.sum()), "frames": frames,
                "lost_batches": int((~ok).sum()), "ms_per_frame": ms, "edges": edges,
                "bytes_out_per_frame": float(t["out_bytes"][ok].sum() / frames) if frames
                else None,
                "counters": {k: v for k, v in self.stats.items()
                             if k not in ("cpu_user_s", "cpu_sys_s") and not k.endswith("_kb")},
                "cpu_s": self.cpu_s, "memory_kb": self.memory(),
                "exit_codes": list(self.exit_codes)}


class RunMetrics:
    """Metrics of one coordinator's run(s).

    Parameters
    ----------
    topology : distmocap.runtime.topology.Topology
    """

    def __init__(self, topology):
        self.n_levels = topology.n_levels
        self.nodes = {p.id: NodeMetrics(p.id, p.level, p.senders, p.host)
                      for p in topology.nodes}
        self.startup_s: float | None = None
        self.startup_phases: dict = {}
        self.forkserver: dict = {}
        self.hosts: dict = {}  # worker name -> address, pid, clock offset and round trip, bye
        self.coordinator: dict = {}
        self.failures: list = []
        self.errors: list = []
        self.bad_messages = 0
        self.late_results = 0
        self.max_in_flight = 0
        self._frame: list = []
        self._status: list = []
        self._t_in: list = []
        self._t_out: list = []
        self._reasons: dict = {}
        self.t_first_ns: int | None = None
        self.t_last_ns: int | None = None
        self._batching: dict = {"adaptive": False, "budget_ms": None, "credit_window": None}
        self._batch_frames: list = []  # frames of every batch sent, in send order
        self._batch_window: list = []  # the credit window when it was sent, frames

    # -- recording ---------------------------------------------------------------------------

    def frame_done(self, frame: int, ok: bool, t_in_ns: int, t_out_ns: int,
                   reason: str | None = None) -> None:
        self._frame.append(frame)
        self._status.append(ok)
        self._t_in.append(t_in_ns)
        self._t_out.append(t_out_ns)
        if reason is not None:
            self._reasons[frame] = reason
        if self.t_first_ns is None or t_in_ns < self.t_first_ns:
            self.t_first_ns = t_in_ns
        if self.t_last_ns is None or t_out_ns > self.t_last_ns:
            self.t_last_ns = t_out_ns

    def batching_mode(self, adaptive: bool, budget_ms: float, credit_window: int) -> None:
        self._batching = {"adaptive": bool(adaptive), "budget_ms": float(budget_ms),
                          "credit_window": int(credit_window)}

    def batch_sent(self, n_frames: int, window: int) -> None:
        self._batch_frames.append(int(n_frames))
        self._batch_window.append(int(window))

    # -- derived -----------------------------------------------------------------------------

    def batching(self) -> dict:
        """What the run chose: adaptive or fixed, the budget, and over the batches sent the frames
        per message and the batches in flight (credit window / batch size): median, min, max,
        and the first and last; the p95 latency against the budget."""
        b = np.asarray(self._batch_frames, dtype=float)
        k = np.asarray(self._batch_window, dtype=float) / np.maximum(b, 1)

        def spread(v):
            if not len(v):
                return {"median": None, "min": None, "max": None, "first": None, "last": None}
            return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
                    "first": float(v[0]), "last": float(v[-1])}

        p95 = _stats(self.frames["latency_s"])["p95"]
        out = dict(self._batching, batches=len(b), batch_frames=spread(b),
                   batches_in_flight=spread(np.floor(k)),
                   p95_latency_ms=p95 * 1e3 if p95 is not None else None)
        budget = out["budget_ms"]
        out["budget_met"] = None if not out["adaptive"] or p95 is None \
            else bool(p95 * 1e3 <= budget)
        return out

    def batching_line(self) -> str:
        """One line of the summary: what the batching chose."""
        d = self.batching()
        bf, bk = d["batch_frames"], d["batches_in_flight"]
        if bf["median"] is None:
            return "batching: no batch sent"
        sizes = (f"frames per message median {bf['median']:g} ({bf['min']:g}-{bf['max']:g}, "
                 f"last {bf['last']:g}), batches in flight median {bk['median']:g} "
                 f"({bk['min']:g}-{bk['max']:g}) over {d['batches']} batches")
        if not d["adaptive"]:
            return f"batching: fixed, {sizes}"
        p95 = d["p95_latency_ms"]
        verdict = "-" if p95 is None else ("met" if d["budget_met"] else "missed")
        p95_text = "-" if p95 is None else f"{p95:.0f}"
        return (f"batching: adaptive, budget {d['budget_ms']:g} ms: {sizes}; p95 latency "
                f"{p95_text} ms, budget {verdict}")

    @property
    def frames(self) -> dict:
        """Per frame: frame (T,), ok (T,) bool, latency_s (T,) (NaN for lost frames)."""
        ok = np.asarray(self._status, dtype=bool)
        lat = (np.asarray(self._t_out, dtype=float) - np.asarray(self._t_in, dtype=float)) * 1e-9
        lat[~ok] = np.nan
        return {"frame": np.asarray(self._frame, dtype=np.int64), "ok": ok, "latency_s": lat}

    @property
    def n_ok(self) -> int:
        return int(np.count_nonzero(self._status))

    @property
    def n_lost(self) -> int:
        return len(self._status) - self.n_ok

    def throughput_fps(self) -> float | None:
        """Frames reconstructed per second, first frame in to last result out."""
        if self.t_first_ns is None or self.t_last_ns is None or self.t_last_ns <= self.t_first_ns:
            return None
        return self.n_ok / ((self.t_last_ns - self.t_first_ns) * 1e-9)

    def _level_nodes(self, level):
        return [m for m in self.nodes.values() if m.level == level]

    def eq31_compute_s(self) -> float | None:
        """Thesis eq. 3.1: per frame, the sum over levels of the slowest node's compute time;
        mean over the frames every level processed, seconds per frame."""
        per_level = []
        for level in range(1, self.n_levels + 1):
            keys, vals = [], []
            for m in self._level_nodes(level):
                t = m.table
                ok = t["lost"] == 0
                keys.append(t["key"][ok])
                vals.append(t["compute_ns"][ok] / np.maximum(t["n_frames"][ok], 1))
            keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
            if not len(keys):
                return None
            uniq, inv = np.unique(keys, return_inverse=True)
            slowest = np.full(len(uniq), -np.inf)
            np.maximum.at(slowest, inv, np.concatenate(vals))
            per_level.append((uniq, slowest))
        if not per_level:
            return None
        common = per_level[0][0]
        for uniq, _ in per_level[1:]:
            common = np.intersect1d(common, uniq)
        if not len(common):
            return None
        total = sum(slowest[np.searchsorted(uniq, common)] for uniq, slowest in per_level)
        return float(np.mean(total)) * 1e-9

    def cpu_s(self) -> dict:
        """CPU seconds: nodes (all processes, restarts too), fork server, coordinator, total;
        of the nodes' CPU, what their steps (``nodes_step``) and their encoding and decoding
        (``nodes_wire``) took on the node's thread (the rest: the event loop, sockets,
        heartbeats, ZeroMQ's I/O thread, start-up)."""
        nodes = sum(m.cpu_s for m in self.nodes.values())
        step = sum(float(m.table["compute_cpu_ns"].sum()) for m in self.nodes.values()) * 1e-9
        wire = sum(float(m.table["encode_cpu_ns"].sum() + m.table["decode_cpu_ns"].sum())
                   for m in self.nodes.values()) * 1e-9
        fs = self.forkserver.get("cpu_user_s", 0.0) + self.forkserver.get("cpu_sys_s", 0.0)
        for host in self.hosts.values():  # the workers' fork servers
            bye = host.get("bye", {})
            fs += bye.get("cpu_user_s", 0.0) + bye.get("cpu_sys_s", 0.0)
        co = self.coordinator.get("cpu_s", 0.0)
        return {"nodes": nodes, "nodes_step": step, "nodes_wire": wire, "forkserver": fs,
                "coordinator": co, "total": nodes + fs + co}

    def memory_mb(self) -> dict:
        """Memory of all processes, MiB: the sum of peak RSS (counts pages the fork server
        shares with every node once per process: an upper bound), the sum of PSS at the end
        (shared pages split among their sharers: the real footprint), and per node the mean
        USS (its private pages) and PSS."""
        mems = [m.memory() for m in self.nodes.values()]
        peak = sum(x.get("maxrss_kb", 0) for x in mems) + self.forkserver.get("maxrss_kb", 0) \
            + self.coordinator.get("maxrss_kb", 0)
        pss = [x["pss_kb"] for x in mems if "pss_kb" in x]
        uss = [x["uss_kb"] for x in mems if "uss_kb" in x]
        out = {"peak_rss_sum": peak / 1024.0}
        if pss:
            out["nodes_pss_sum"] = sum(pss) / 1024.0
            out["node_pss_mean"] = float(np.mean(pss)) / 1024.0
        if uss:
            out["node_uss_mean"] = float(np.mean(uss)) / 1024.0
        return out

    def level_summary(self) -> list:
        """Per level: nodes, compute (mean node, slowest node; wall, and the mean node's CPU),
        wait, encode+decode (wall and CPU), transport latency into the level, bytes per frame
        into the level (all edges), per frame."""
        rows = []
        for level in range(1, self.n_levels + 1):
            ms = self._level_nodes(level)
            comp = [m.per_frame("compute_ns") for m in ms]
            means = [c.mean() for c in comp if len(c)]
            cpu = [c.mean() for c in (m.per_frame("compute_cpu_ns") for m in ms) if len(c)]
            coding = np.concatenate([m.per_frame("encode_ns") + m.per_frame("decode_ns")
                                     for m in ms]) if ms else np.zeros(0)
            coding_cpu = np.concatenate([m.per_frame("encode_cpu_ns")
                                         + m.per_frame("decode_cpu_ns")
                                         for m in ms]) if ms else np.zeros(0)
            waits, lats, in_bytes, frames = [], [], 0.0, 0
            for m in ms:
                t = m.table
                ok = t["lost"] == 0
                n = np.maximum(t["n_frames"][ok], 1)
                waits.append((t["t_ready_ns"] - t["t_first_ns"])[ok] / n)
                for slot in range(min(2, len(m.senders))):
                    lat = t[f"in{slot}_transport_ns"][ok]
                    lats.append(lat[lat >= 0])
                    in_bytes += float(np.clip(t[f"in{slot}_bytes"][ok], 0, None).sum())
                frames = max(frames, int(t["n_frames"][ok].sum()))
            wait = np.concatenate(waits) if waits else np.zeros(0)
            lat = np.concatenate(lats) if lats else np.zeros(0)
            rows.append({
                "level": level, "nodes": len(ms),
                "compute_ms": float(np.mean(means)) * _MS if means else None,
                "compute_slowest_ms": float(np.max(means)) * _MS if means else None,
                "compute_cpu_ms": float(np.mean(cpu)) * _MS if cpu else None,
                "wait_ms": float(wait.mean()) * _MS if len(wait) else None,
                "coding_ms": float(coding.mean()) * _MS if len(coding) else None,
                "coding_cpu_ms": float(coding_cpu.mean()) * _MS if len(coding_cpu) else None,
                "transport_ms": float(lat.mean()) * _MS if len(lat) else None,
                "transport_p95_ms": float(np.percentile(lat, 95)) * _MS if len(lat) else None,
                "bytes_per_frame": in_bytes / frames if frames else None,
            })
        return rows

    def to_dict(self) -> dict:
        """Everything, JSON-able (``--metrics out.json``)."""
        f = self.frames
        lat = f["latency_s"]
        return {
            "frames": {"total": len(self._frame), "ok": self.n_ok, "lost": self.n_lost,
                       "frame": f["frame"].tolist(), "ok_mask": f["ok"].tolist(),
                       "latency_ms": [None if math.isnan(x) else x * 1e3 for x in lat.tolist()],
                       "lost_reasons": {str(k): v for k, v in self._reasons.items()}},
            "latency_ms": {k: (v * 1e3 if v is not None else None)
                           for k, v in _stats(lat).items()},
            "throughput_fps": self.throughput_fps(),
            "startup_s": self.startup_s,
            "startup_phases_s": dict(self.startup_phases),
            "eq31_compute_ms": (self.eq31_compute_s() or 0.0) * 1e3
            if self.eq31_compute_s() is not None else None,
            "cpu_s": self.cpu_s(),
            "memory_mb": self.memory_mb(),
            "max_in_flight": self.max_in_flight,
            "batching": self.batching(),
            "bad_messages": self.bad_messages,
            "late_results": self.late_results,
            "failures": [x.to_dict() for x in self.failures],
            "errors": list(self.errors),
            "levels": self.level_summary(),
            "nodes": [m.summary() for m in sorted(self.nodes.values(), key=lambda m: m.node)],
            "forkserver": dict(self.forkserver),
            "hosts": {name: dict(h) for name, h in self.hosts.items()},
        }

    def summary_table(self, detailed: bool = False) -> str:
        """Per level: compute, communication and bytes per frame, plus the run's totals.

        The columns: the level's nodes; a node's step per frame (the mean node, and the slowest
        node), wall time; how long a node waited for its slower child per message; the wire
        (encode + decode) per frame; transport of a message into the level (mean, p95); bytes
        into the level per frame. `detailed` adds the CPU time of the step and of the wire (less
        than their wall times when the nodes wait for a core)."""

        def num(v, fmt="{:.3f}"):
            return "-" if v is None else fmt.format(v)

        head = ["level", "nodes", "step ms/frame", "slowest step ms/frame", "wait ms/frame",
                "wire ms/frame", "transport ms", "transport p95 ms", "KiB in/frame"]
        if detailed:
            head[3:3] = ["step CPU ms/frame"]
            head[7:7] = ["wire CPU ms/frame"]
        rows = [tuple(head)]
        for r in self.level_summary():
            row = [str(r["level"]), str(r["nodes"]), num(r["compute_ms"]),
                   num(r["compute_slowest_ms"]), num(r["wait_ms"]), num(r["coding_ms"]),
                   num(r["transport_ms"]), num(r["transport_p95_ms"]),
                   num(r["bytes_per_frame"] and r["bytes_per_frame"] / 1024, "{:.1f}")]
            if detailed:
                row[3:3] = [num(r["compute_cpu_ms"])]
                row[7:7] = [num(r["coding_cpu_ms"])]
            rows.append(tuple(row))
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
        lat = _stats(self.frames["latency_s"])
        eq31 = self.eq31_compute_s()
        fps = self.throughput_fps()
        cpu = self.cpu_s()
        mem = self.memory_mb()
        lines.append(
            f"frames {self.n_ok} ok, {self.n_lost} lost; "
            f"throughput {num(fps, '{:.1f}')} frames/s; latency mean "
            f"{num(lat['mean'] and lat['mean'] * 1e3, '{:.2f}')} ms, p95 "
            f"{num(lat['p95'] and lat['p95'] * 1e3, '{:.2f}')} ms; critical path (thesis eq. "
            f"3.1: the slowest step of each level, summed) {num(eq31 and eq31 * 1e3, '{:.3f}')}"
            " ms/frame")
        lines.append(
            f"start-up {num(self.startup_s, '{:.2f}')} s; CPU {cpu['total']:.2f} s (nodes "
            f"{cpu['nodes']:.2f}: steps {cpu['nodes_step']:.2f}, wire {cpu['nodes_wire']:.2f}; "
            f"coordinator {cpu['coordinator']:.2f}); memory: nodes PSS "
            f"{num(mem.get('nodes_pss_sum'), '{:.0f}')} "
            f"MiB, per node USS {num(mem.get('node_uss_mean'), '{:.1f}')} MiB")
        lines.append(self.batching_line())
        for name, h in self.hosts.items():
            n = sum(1 for m in self.nodes.values() if m.host == name)
            rtt = h.get("clock_rtt_ns")
            lines.append(f"host {name} ({h.get('address')}, {h.get('host')}): {n} nodes; clock "
                         f"offset {h.get('clock_offset_ns', 0) / 1e6:+.3f} ms (+/- "
                         f"{num(rtt and rtt / 2e6, '{:.3f}')} ms)")
        if self.failures:
            lines.append(f"failures: {len(self.failures)} (first: "
                         f"{self.failures[0].describe()})")
        return "\n".join(lines)
