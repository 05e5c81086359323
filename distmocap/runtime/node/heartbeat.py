"""The node's heartbeat thread and its memory figures."""

from __future__ import annotations

import logging
import resource
import threading
from typing import TYPE_CHECKING

import zmq

from .. import wire
from ..zmqio import send_parts
from .spec import identity_of

if TYPE_CHECKING:
    from .process import NodeProcess

logger = logging.getLogger("distmocap.runtime.node")


# ------------------------------------------------------------------------------------------------
# the node process

def memory_kb() -> dict:
    """Memory of this process in KiB: peak RSS, and (Linux) current RSS, PSS and USS."""
    out = {"maxrss_kb": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)}
    try:
        with open("/proc/self/smaps_rollup") as fh:
            vals = {}
            for line in fh:
                parts = line.split()
                if len(parts) >= 2 and parts[0].endswith(":") and parts[1].isdigit():
                    vals[parts[0][:-1]] = int(parts[1])
        out["rss_kb"] = vals.get("Rss", 0)
        out["pss_kb"] = vals.get("Pss", 0)
        out["uss_kb"] = vals.get("Private_Clean", 0) + vals.get("Private_Dirty", 0)
    except OSError:
        pass
    return out


class _Heartbeat(threading.Thread):
    """The node's heartbeat: a thread with its own DEALER that says "alive" every interval and
    how far the node loop got (``seq`` = loop iterations), so that the coordinator tells a
    stopped or dead process (no heartbeat: `heartbeat_timeout_s`) from a long step (heartbeats,
    ``seq`` still: `step_timeout_s`), even on saturated cores where a step's wall time grows."""

    def __init__(self, node: NodeProcess):
        super().__init__(name=f"heartbeat-{node.node}", daemon=True)
        self.proc = node
        self.stop = threading.Event()
        self.sent = 0

    def run(self):
        p = self.proc
        sock = p.net.ctx.socket(zmq.DEALER)
        sock.linger = 0
        sock.setsockopt(zmq.ROUTING_ID, identity_of(p.node, heartbeat=True))
        sock.sndhwm = 16
        p.net.connect(sock, p.spec.control_endpoint)
        try:
            interval = p.config.heartbeat_interval_s
            while True:
                try:
                    send_parts(sock, wire.encode_control("heartbeat", p.node, seq=p.progress))
                    self.sent += 1
                except zmq.Again:
                    pass
                if self.stop.wait(interval):
                    return
        finally:
            sock.close(linger=0)
