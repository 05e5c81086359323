"""The ``[runtime]`` table of a run config (`RuntimeConfig`, its ``[[runtime.workers]]``,
`WorkerConfig`) and the watchdog timings a run of many nodes uses (`scaled_for`).

What each setting means for sockets and hosts is described in `distmocap.runtime.topology` and
docs/runtime.md.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from ..config import StrictModel, invalid

__all__ = ["LOCAL", "NODES_PER_CORE_AT_DEFAULTS", "SCALED_TIMINGS", "RuntimeConfig",
           "WorkerConfig", "scaled_for", "usable_cores"]

DEFAULT_LATENCY_BUDGET_MS = 100.0
"""``runtime.latency_budget_ms`` when it is not set."""
LOCAL = "local"
"""Host name of the nodes the coordinator's own fork server runs."""
_TCP_ADDRESS = re.compile(r"tcp://(?P<host>[A-Za-z0-9_.\-]+|\[[0-9A-Fa-f:.]+\]):(?P<port>\d{1,5})")


class WorkerConfig(StrictModel):
    """``[[runtime.workers]]``: one host running ``distmocap worker``."""

    name: str | None = Field(None, min_length=1, max_length=64, description="Name in "
                                "messages and metrics (default w1, w2, ...).")
    address: str = Field(description="The worker's --listen endpoint as the coordinator reaches "
                         "it, tcp://host:port.")
    advertise: str | None = Field(None, min_length=1, description="Address the other hosts "
                                     "connect to for nodes on this worker (default: the host of "
                                     "address).")
    nodes: list[int] = Field(default_factory=list, description="Plan node ids placed on this "
                             "worker (the others are placed by runtime.placement).")
    public_key: str | None = Field(None, min_length=1, description="The worker's public key "
                                   "file (NAME.key of `distmocap keys`; relative to the config "
                                   "file); required when runtime.secret_key is set.")

    @model_validator(mode="after")
    def _address(self):
        m = _TCP_ADDRESS.fullmatch(self.address)
        if m is None or not 0 < int(m["port"]) <= 65535:
            raise invalid(f"address must be tcp://host:port, got {self.address!r}")
        if any(n < 0 for n in self.nodes) or len(set(self.nodes)) != len(self.nodes):
            raise invalid("nodes must be distinct node ids >= 0")
        return self

    @property
    def connect_host(self) -> str:
        """What other hosts connect to for nodes on this worker."""
        return self.advertise or _TCP_ADDRESS.fullmatch(self.address)["host"]


class RuntimeConfig(StrictModel):
    """``[runtime]``: processes, sockets, flow control and failure handling of the process tree."""

    transport: Literal["ipc", "tcp"] = Field(
        "ipc", description="Data and control sockets: ipc:// paths on one host or tcp:// ports.")
    bind: Literal["receiver", "sender"] = Field(
        "receiver", description="Which end of a data edge binds: the receiver (a node binds its "
        "PULL, its children connect) or the sender (a node binds its PUSH, its parent connects).")
    host: str = Field("127.0.0.1", min_length=1, description="Address the coordinator's (and "
                      "local nodes') tcp sockets bind (transport = \"tcp\").")
    advertise: str | None = Field(None, min_length=1, description="Address nodes connect to "
                                     "for the coordinator's and local nodes' sockets (default: "
                                     "host; set it when host is 0.0.0.0).")
    workers: list[WorkerConfig] = Field(default_factory=list, description="Hosts that run the "
                                        "nodes (distmocap worker); none: every node runs here.")
    placement: Literal["subtrees", "round_robin"] = Field(
        "subtrees", description="Nodes not named by a worker's nodes list: whole subtrees per "
        "worker (few edges cross hosts, every level balanced) or each level's nodes dealt "
        "round-robin across workers.")
    worker_timeout_s: float = Field(30.0, gt=0, description="Time for each worker to answer "
                                    "and to set up at start, seconds.")
    port_base: int = Field(0, ge=0, le=65535, description="tcp port of node 0; node i binds "
                           "port_base + i (required with transport = \"tcp\").")
    coordinator_port: int = Field(0, ge=0, le=65535, description="tcp port of the coordinator's "
                                  "sink (control +1, source of node i +2+i); 0 binds ephemeral "
                                  "ports, handed to the nodes at start.")
    ipc_dir: str | None = Field(None, description="Folder of the per-run ipc socket folder "
                                   "(default: the system temp folder).")
    hwm: int = Field(16, ge=1, description="High-water mark of every data socket, messages.")
    credit_window: int = Field(32, ge=1, description="Most frames in flight between source and "
                               "sink (sent, not yet back); with adaptive batching the most the "
                               "coordinator may choose.")
    batch_frames: int | None = Field(None, ge=1, description="Frames per data message, fixed "
                                     "(the credit window is then credit_window); 1 when "
                                     "neither it nor latency_budget_ms is set.")
    latency_budget_ms: float | None = Field(None, gt=0, le=3_600_000, description="Adaptive "
                                            "batching (batch_frames unset): the coordinator "
                                            "chooses frames per message and batches in flight "
                                            "of the highest throughput whose latency (source to "
                                            "sink, p95) stays within this; when none can, the "
                                            "least latency, ms (unset: fixed batches).")
    reorder_frames: int = Field(64, ge=1, description="Most batches a node holds while waiting "
                                "for its other child; beyond it the oldest is lost (a gap).")
    policy: Literal["every_frame", "latency"] = Field(
        "every_frame", description="every_frame: back-pressure, the source waits for credit, no "
        "frame is dropped. latency: a frame that finds the credit window full is dropped "
        "(reported lost), so latency stays bounded for a live source.")
    on_step_error: Literal["fail", "lose_frames"] = Field(
        "fail", description="A node whose step raises: fail (its last words end the run or "
        "restart it) or lose_frames (the batch is reported lost and the node goes on).")
    max_restarts: int = Field(3, ge=0, description="Node restarts allowed per run before a "
                              "failure ends it with NodeFailed (the frames in flight when a "
                              "node fails are reported lost either way).")
    heartbeat_interval_s: float = Field(0.25, gt=0, le=3600, description="Heartbeat period of "
                                        "nodes and coordinator, seconds.")
    heartbeat_timeout_s: float = Field(1.0, gt=0, description="A node process without a "
                                       "heartbeat this long is hung (treated as dead) if it is "
                                       "stopped, or neither runs nor gains CPU time for as long "
                                       "again; one that runs (starved of CPU, compiling) is "
                                       "given step_timeout_s (docs/runtime.md, Liveness), "
                                       "seconds.")
    step_timeout_s: float = Field(60.0, gt=0, description="A node whose loop has not moved "
                                  "this long (one step that never ends), or that runs without "
                                  "a heartbeat this long, is treated as hung, seconds.")
    stall_timeout_s: float = Field(30.0, gt=0, description="Frames in flight with no result "
                                   "or lost notice at the sink for this long are reported lost "
                                   "(a last resort: the run never hangs), seconds.")
    coordinator_timeout_s: float = Field(10.0, gt=0, le=3600, description="A node that hears "
                                         "nothing from its coordinator this long exits, "
                                         "seconds.")
    ready_timeout_s: float = Field(30.0, gt=0, description="Time for every node to report "
                                   "READY, seconds.")
    send_timeout_s: float = Field(1.0, gt=0, description="A send blocked this long is logged "
                                  "(every_frame) or its frames lost (latency), seconds.")
    stop_timeout_s: float = Field(3.0, gt=0, description="Time for nodes to exit after STOP "
                                  "before they are killed, seconds.")
    linger_ms: int = Field(100, ge=0, description="Linger of every socket on close, ms.")
    max_message_bytes: int = Field(16 * 2**20, ge=1024, description="Largest message a socket "
                                   "accepts (ZMQ_MAXMSGSIZE) and the decoder's size limit, "
                                   "bytes.")
    stats_interval_s: float = Field(5.0, gt=0, description="How often nodes send their timing "
                                    "records to the coordinator, seconds (and at STOP).")

    node_nice: int = Field(10, ge=0, le=19, description="Niceness added to every node process, "
                           "so that the coordinator (source, sink, watchdog) keeps its share "
                           "of the cores when hundreds of nodes saturate them.")
    preload_kernels: bool = Field(True, description="Import and warm (compile) the "
                                  "reconstruction kernels in the fork server before it forks "
                                  "nodes.")
    secret_key: str | None = Field(None, min_length=1, description="The coordinator's key "
                                   "file (NAME.key_secret of `distmocap keys`; relative to the "
                                   "config file): every tcp socket of the run is encrypted and "
                                   "authenticated with CURVE (docs/runtime.md, \"Several "
                                   "hosts\"). Needs public_key on every worker.")

    @model_validator(mode="after")
    def _consistent(self):
        if self.transport == "tcp" and self.port_base == 0:
            raise invalid("port_base must be set (> 0) with transport = \"tcp\": node i binds "
                          "port_base + i")
        if self.batch_frames is None and self.latency_budget_ms is None:
            # adaptive batching is asked for by a budget; by default one frame per message
            object.__setattr__(self, "batch_frames", 1)
        if self.batch_frames is not None and self.latency_budget_ms is not None:
            raise invalid("set batch_frames (a fixed batch) or latency_budget_ms (adaptive "
                          "batching), not both")
        if self.batch_frames is not None and self.batch_frames > self.credit_window:
            raise invalid(f"batch_frames ({self.batch_frames}) must be <= credit_window "
                          f"({self.credit_window})")
        if self.workers:
            if self.transport != "tcp":
                raise invalid("workers need transport = \"tcp\" (nodes on other hosts)")
            names = self.worker_names
            if len(set(names)) != len(names) or LOCAL in names:
                raise invalid(f"worker names must be distinct and not {LOCAL!r}, got {names}")
            if self.connect_host in ("0.0.0.0", "*", "::"):
                raise invalid(f"host = {self.host!r} binds every interface: set advertise to "
                              "the address the workers reach this machine at")
        keyed = [n for n, w in zip(self.worker_names, self.workers) if w.public_key]
        if self.secret_key is not None:
            if self.transport != "tcp":
                raise invalid("secret_key encrypts tcp sockets: set transport = \"tcp\" (ipc "
                              "sockets stay on this host, in a folder only this user reads)")
            bare = [n for n, w in zip(self.worker_names, self.workers) if not w.public_key]
            if bare:
                raise invalid(f"secret_key is set but worker {bare[0]!r} has no public_key: "
                              "give every worker its public key file")
        elif keyed:
            raise invalid(f"worker {keyed[0]!r} has a public_key but secret_key (the "
                          "coordinator's key file) is not set")
        if self.heartbeat_timeout_s <= self.heartbeat_interval_s:
            raise invalid(f"heartbeat_timeout_s ({self.heartbeat_timeout_s}) must be > "
                          f"heartbeat_interval_s ({self.heartbeat_interval_s})")
        return self

    @property
    def adaptive(self) -> bool:
        """Batching chosen during the run (latency_budget_ms set)."""
        return self.batch_frames is None

    @property
    def budget_ms(self) -> float:
        """The latency budget of adaptive batching, ms."""
        return self.latency_budget_ms if self.latency_budget_ms is not None \
            else DEFAULT_LATENCY_BUDGET_MS

    @property
    def connect_host(self) -> str:
        """What nodes connect to for the coordinator's sockets."""
        return self.advertise or self.host

    def relative_to(self, folder) -> RuntimeConfig:
        """This config with its key files (``secret_key``, each worker's ``public_key``) taken
        relative to `folder` (the config file's), as the other paths of a config are."""
        base = Path(folder)

        def at(p):
            return None if p is None else str(base / p)

        if self.secret_key is None and not any(w.public_key for w in self.workers):
            return self
        workers = [w.model_copy(update={"public_key": at(w.public_key)}) for w in self.workers]
        return self.model_copy(update={"secret_key": at(self.secret_key), "workers": workers})

    @property
    def worker_names(self) -> tuple:
        return tuple(w.name or f"w{i + 1}" for i, w in enumerate(self.workers))


NODES_PER_CORE_AT_DEFAULTS = 128
"""Up to this many node processes per core the default watchdog timings hold (measured: a
255-node plan on 2 cores). Beyond it `scaled_for` stretches the defaults that were not set."""
SCALED_TIMINGS = ("heartbeat_interval_s", "heartbeat_timeout_s", "coordinator_timeout_s",
                  "stall_timeout_s")


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the platform tells it), >= 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def scaled_for(config: RuntimeConfig, n_nodes: int, cores: int | None = None) -> RuntimeConfig:
    """The config a run of `n_nodes` processes on `cores` cores uses.

    Every node sends a heartbeat each ``heartbeat_interval_s`` and the coordinator decodes them
    all: with more than `NODES_PER_CORE_AT_DEFAULTS` nodes per core that traffic, and the time
    hundreds of processes wait for a core, outgrow the default timings (a 1023-node plan on 2
    cores: 4,000 heartbeats per second and nodes that gave their coordinator up). The timings in
    `SCALED_TIMINGS` that the config did not set explicitly grow in proportion to nodes per
    core; explicit values are kept as they are.
    """
    cores = max(1, usable_cores() if cores is None else cores)
    factor = n_nodes / cores / NODES_PER_CORE_AT_DEFAULTS
    if factor <= 1.0:
        return config
    update = {k: getattr(config, k) * factor for k in SCALED_TIMINGS
              if k not in config.model_fields_set}
    if "heartbeat_interval_s" in update:  # never at or past an explicit heartbeat timeout
        timeout = update.get("heartbeat_timeout_s", config.heartbeat_timeout_s)
        update["heartbeat_interval_s"] = min(update["heartbeat_interval_s"], timeout / 4)
    return config.model_copy(update=update) if update else config
