"""What a `distmocap worker` admits: the node specs it lets run, and the log of what it refuses.

`NodePolicy` is the worker's limits on one node (`check`): it binds a tcp port of the worker's
range (on every interface or the worker's ``--bind-host``) or an ipc path in the run's private
folder, connects only to tcp endpoints (or that folder), and carries CURVE keys exactly when the
worker has them. `Refusals` logs every refused message in one line, at most a few lines a
second (a flood of bad messages cannot fill the log).
"""

from __future__ import annotations

import logging
import os
import re
import time

__all__ = ["NodePolicy", "Refusals", "RUN_ID", "port_of"]

logger = logging.getLogger("distmocap.runtime.worker")

RUN_ID = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
"""What a run id of a coordinator's hello may be."""
_TCP = re.compile(r"tcp://(?P<host>\*|[A-Za-z0-9_.\-]{1,253}|\[[0-9A-Fa-f:.]{2,45}\]):"
                  r"(?P<port>\d{1,5})")


def port_of(endpoint: str) -> int | None:
    """The port of a ``tcp://host:port`` endpoint, None for any other."""
    m = _TCP.fullmatch(endpoint)
    return int(m["port"]) if m else None


class NodePolicy:
    """A worker's limits on the nodes it forks.

    Parameters
    ----------
    ports : (lo, hi), the tcp ports its nodes may bind (inclusive)
    bind_host : str, the address its nodes bind (``*``: every interface)
    keyed : bool, the worker has CURVE keys (then every spec must carry the run's)
    """

    def __init__(self, ports: tuple, bind_host: str, keyed: bool):
        self.ports = ports
        self.bind_host = bind_host
        self.keyed = keyed

    def check(self, spec, ipc_folder: str, endpoint: str | None) -> None:
        """ValueError (one line) unless `spec` (a `NodeSpec`) keeps to this policy; `ipc_folder`
        is the run's private folder, `endpoint` the worker's own (never bound by a node)."""
        if (spec.curve is None) == self.keyed:
            raise ValueError("this worker has CURVE keys: a node spec must carry the run's "
                             "public keys (runtime.secret_key)" if self.keyed else
                             "the spec carries CURVE keys but this worker has none "
                             "(--secret-key)")
        bound = spec.place.binds
        lo, hi = self.ports
        if bound.startswith("ipc://"):
            _check_ipc(ipc_folder, bound, new=True)
        else:
            m = _TCP.fullmatch(bound)
            if m is None or m["host"] not in ("*", self.bind_host):
                also = "" if self.bind_host == "*" else f" or tcp://{self.bind_host}:PORT"
                raise ValueError(f"a node here binds tcp://*:PORT{also}, not {bound[:80]!r}")
            port = int(m["port"])
            if not lo <= port <= hi or port == port_of(endpoint or ""):
                raise ValueError(f"port {port} is outside the ports of this worker's nodes "
                                 f"({lo}-{hi}, distmocap worker --ports)")
        for ep in (spec.control_endpoint, *spec.connect_endpoints):
            if ep.startswith("ipc://"):
                _check_ipc(ipc_folder, ep, new=False)
            elif _TCP.fullmatch(ep) is None or port_of(ep) == 0:
                raise ValueError(f"a node here connects to tcp://host:port endpoints, not "
                                 f"{ep[:80]!r}")

    def bound_here(self, spec: dict, bound: str) -> None:
        """Narrow what a checked spec (`spec`, its dict) binds, `bound`, from ``tcp://*:port``
        to the worker's ``--bind-host`` (in place)."""
        if self.bind_host != "*" and bound.startswith("tcp://*:"):
            spec["place"]["bind_endpoint"] = f"tcp://{self.bind_host}:{port_of(bound)}"


def _check_ipc(ipc_folder, endpoint, new):
    folder = os.path.realpath(ipc_folder)
    path = endpoint[len("ipc://"):]
    real = os.path.realpath(path)
    if os.path.dirname(real) != folder or os.path.basename(real) != os.path.basename(path):
        raise ValueError(f"ipc endpoints of a node here lie in {folder}, not "
                         f"{endpoint[:80]!r}")
    if new and os.path.lexists(real):
        raise ValueError(f"{endpoint[:80]!r} exists already")


class Refusals:
    """Refused messages, logged one line each, at most `per_s` lines a second; the rest are
    counted and summed up in one line when the second is over."""

    def __init__(self, per_s: int = 5):
        self.per_s = per_s
        self.total = 0
        self._window = 0.0
        self._logged = 0
        self._hidden = 0

    def __call__(self, reason: str) -> None:
        self.total += 1
        now = time.monotonic()
        self.flush(now)
        if self._logged < self.per_s:
            self._logged += 1
            logger.warning("worker: refused %s", reason)
        else:
            self._hidden += 1

    def flush(self, now: float) -> None:
        if now - self._window < 1.0:
            return
        if self._hidden:
            logger.warning("worker: %d more messages refused in the last %.0f s (not logged "
                           "one by one)", self._hidden, now - self._window)
        self._window, self._logged, self._hidden = now, 0, 0
