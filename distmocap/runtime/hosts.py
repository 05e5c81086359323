"""Starting and closing the hosts of a run's nodes: the local fork server and the workers.

Every host is a `spawner.Spawner`; `start_hosts` brings them all up in parallel where it can
(every worker is greeted before the local fork server starts, and each answers while the next is
asked), `close_hosts` ends them whatever state the run is in.
"""

from __future__ import annotations

import logging
import time

import zmq

from .forkserver import ForkServer
from .lifecycle import Phase
from .config import LOCAL
from .remote import RemoteHost

__all__ = ["close_hosts", "start_hosts"]

logger = logging.getLogger(__name__)


def start_hosts(spawners: dict, net, topology, config, rig, plan, program, metrics,
                on_wait) -> tuple:
    """Start every host of `topology` and hand each the run (rig, plan, program).

    Parameters
    ----------
    spawners : dict host name -> Spawner, filled here as each host is started (the caller
        closes them all with `close_hosts`, also when this fails)
    net : sockets.RunSockets, open (its context, keys and poller)
    topology : Topology; config : RuntimeConfig
    rig, plan, program : what every node gets (program a ProgramRef)
    metrics : RunMetrics, takes the hosts' hello and clock records
    on_wait : callable, run while a spawn request waits for the fork server (keeps the nodes'
        heartbeats going)

    Returns
    -------
    forkserver : the local ForkServer, or None when no node is local
    t_started : float, monotonic time when every host was up (before the setups were awaited)
    """
    remote = [h for h in topology.hosts if h != LOCAL]
    workers = dict(zip(config.worker_names, config.workers))
    for h in remote:  # say hello to every worker first: they answer in parallel
        spawners[h] = RemoteHost(net.ctx, h, workers[h], config, net.keys, net.host_keys.get(h))
        spawners[h].connect()
    siblings = tuple(spawners.values())
    for host in siblings:
        host.siblings = siblings
    forkserver = None
    if LOCAL in topology.hosts:
        forkserver = ForkServer(config.preload_kernels, max(config.ready_timeout_s, 10.0))
        spawners[LOCAL] = forkserver  # closed with the others if its start fails
        forkserver.start()
        metrics.forkserver.update(forkserver.hello)
        forkserver.on_wait = on_wait
    for h in remote:
        host = spawners[h]
        host.wait_welcome()
        host.measure_clock()
        host.send_setup(rig, plan, program)
    for spawner in spawners.values():
        net.poller.register(spawner.pollable, zmq.POLLIN)
    t_started = time.monotonic()
    if forkserver is not None:
        forkserver.setup(rig, plan, program, config.secret_key if net.keys else None)
    for h in remote:
        spawners[h].wait_setup()
        metrics.hosts[h] = _host_record(spawners[h])
    return forkserver, t_started


def _host_record(host) -> dict:
    return {"address": host.address, "pid": host.pid, "host": host.hello.get("host"),
            "cpus": host.hello.get("cpus"), "clock_offset_ns": host.clock_offset_ns,
            "clock_rtt_ns": host.clock_rtt_ns, "preload_s": host.hello.get("preload_s"),
            "warm_s": host.hello.get("warm_s")}


def close_hosts(spawners: dict, nodes, metrics) -> None:
    """Kill the nodes still there while their host still holds them (their pids cannot be
    reused meanwhile), then close every host (each kills what it has left) and record its bye."""
    alive = {h: s.alive() for h, s in spawners.items()}
    for state in (nodes if nodes is not None else ()):
        if alive.get(state.place.host) and state.pid and state.phase is not Phase.EXITED:
            spawners[state.place.host].kill_node(state.pid)
    for host, spawner in spawners.items():
        try:
            spawner.close(timeout_s=5.0)
        finally:
            if host == LOCAL:
                metrics.forkserver.update(spawner.bye)
            elif metrics is not None:
                metrics.hosts.setdefault(host, {})["bye"] = dict(spawner.bye)
