"""The cheapest runtime a process-per-node tree can have here: a bare ZeroMQ relay.

`time_relay` forks one process per tree node of a `Topology`, with the sockets of the
distributed runtime's nodes (a bound PULL, a PUSH to the parent or to the sink, ipc) and
nothing else: no schema, no decoding or validation, no timing records, no heartbeats, no control
socket, no step. A message is one part: an 8-byte batch key, then payload bytes (or, with
``parts`` > 1, the key and the payload cut into ``parts - 1`` more parts of one multipart
message, as many parts as the runtime's messages have). A node blocks in ``recv`` until each of
its senders has sent a key, then pushes the key and `up_bytes` bytes to its parent. The source (this process) sends every leaf node, per batch, the bytes of that
leaf's real centroid messages; the sink (this process too) takes the root's messages.

What such a run costs is what any runtime with one Python process per tree node costs on this
machine before it does anything of its own (`scripts/bench.py --sections floor` prints it next
to the real runtime's floor). It is a bench tool, not part of distmocap: the nodes live only as
long as the measurement and are SIGKILLed at its end (and by the kernel if this process dies).
"""

from __future__ import annotations

import os
import resource
import signal
import time

import _common as common

_KEY_BYTES = 8


def _cut(key: bytes, body: bytes, parts: int) -> list:
    """One message: [key + body] with one part, else the key and `body` in parts - 1 pieces."""
    if parts == 1:
        return [key + body]
    n = -(-len(body) // (parts - 1))
    return [key] + [body[i * n:(i + 1) * n] for i in range(parts - 1)]


def _node_main(place, endpoint_up: str, up_bytes: int, parts: int) -> None:
    """The loop of one relay node (in a forked child; never returns)."""
    import zmq

    from distmocap.runtime.forkserver import set_parent_death_signal

    set_parent_death_signal()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    ctx = zmq.Context(io_threads=1)
    pull = ctx.socket(zmq.PULL)
    pull.rcvhwm = 0
    pull.bind(place.binds)
    push = ctx.socket(zmq.PUSH)
    push.sndhwm = 0
    push.connect(endpoint_up)
    expected = len(place.senders)
    pad = b"\0" * up_bytes
    seen: dict = {}
    single = parts == 1  # then plain recv and send: no multipart loop in Python
    while True:
        key = (pull.recv() if single else pull.recv_multipart()[0])[:_KEY_BYTES]
        n = seen.get(key, 0) + 1
        if n < expected:
            seen[key] = n
            continue
        seen.pop(key, None)
        if single:
            push.send(key + pad)
        else:
            push.send_multipart(_cut(key, pad, parts))


def _fork_nodes(topology, up_bytes: int, parts: int) -> list:
    pids = []
    for place in topology.nodes:
        up = topology.sink_endpoint if place.parent < 0 else topology.node(place.parent).endpoint
        pid = os.fork()
        if pid == 0:  # the child: relay until killed, never back into the caller's code
            code = 0
            try:
                _node_main(place, up, up_bytes, parts)
            except BaseException:  # noqa: BLE001 - a child must not unwind into the bench
                code = 1
            os._exit(code)
        pids.append(pid)
    return pids


def _kill(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for pid in pids:
        try:
            os.waitpid(pid, 0)
        except ChildProcessError:
            pass


def time_relay(topology, leaf_payloads: dict, up_bytes: int, n_frames: int, batch: int,
               batches_in_flight: int = 1, warmup_batches: int = 4, parts: int = 1) -> dict:
    """Stream `n_frames` frames, `batch` per message, through a bare relay of `topology`.

    Parameters
    ----------
    topology : distmocap.runtime.topology.Topology with ``bind = "receiver"`` and ipc endpoints
        (its run folder exists)
    leaf_payloads : dict leaf node id -> list of bytes, the message bytes of that leaf for one
        frame (used in turn); a batch sends the concatenation of `batch` of them
    up_bytes : int, payload bytes of every node's message to its parent
    n_frames : int, frames measured (after `warmup_batches` batches that are not)
    batch : int, frames per message
    batches_in_flight : int, batches sent before the first of them has come out of the root
    parts : int >= 1, ZeroMQ parts per message

    Returns
    -------
    dict: frames, batch_frames, nodes, fps, latency_ms (mean, p50, p95; a batch's first send
    to its arrival at the sink, the same for its every frame), cpu_ms_per_frame (nodes: all
    their threads from /proc; source_sink: this process), startup_s
    """
    import numpy as np
    import zmq

    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    if topology.bind != "receiver" or topology.sink_endpoint is None:
        raise ValueError("time_relay needs a topology with bind = 'receiver' (a sink endpoint)")
    n_batches = -(-n_frames // batch)
    t0 = time.perf_counter()
    pids = _fork_nodes(topology, up_bytes, parts)  # before this process has a context to inherit
    ctx = zmq.Context()
    ctx.linger = 0
    try:
        sink = ctx.socket(zmq.PULL)
        sink.rcvhwm = 0
        sink.bind(topology.sink_endpoint)
        sources = {}
        for leaf in topology.leaves:
            s = ctx.socket(zmq.PUSH)
            s.sndhwm = 0
            s.connect(leaf.endpoint)
            sources[leaf.id] = s
        counters = {leaf: 0 for leaf in sources}

        def send(index):
            key = index.to_bytes(_KEY_BYTES, "little")
            for leaf, sock in sources.items():
                frames = leaf_payloads[leaf]
                body = b"".join(frames[(counters[leaf] + i) % len(frames)] for i in range(batch))
                counters[leaf] += batch
                if parts == 1:
                    sock.send(key + body)
                else:
                    sock.send_multipart(_cut(key, body, parts))

        def receive(timeout_s=60.0):
            if not sink.poll(int(timeout_s * 1000)):
                raise RuntimeError(f"relay: no batch out of the root for {timeout_s:.0f} s")
            first = sink.recv() if parts == 1 else sink.recv_multipart()[0]
            return int.from_bytes(first[:_KEY_BYTES], "little")

        for w in range(warmup_batches):  # every node connected and its code warm
            send(w)
            receive()
        startup_s = time.perf_counter() - t0
        first = warmup_batches
        cpu0, self0 = common.proc_cpu_s(pids), resource.getrusage(resource.RUSAGE_SELF)
        t_sent, latency = {}, []
        sent = done = 0
        t_first = time.perf_counter()
        while done < n_batches:
            while sent < n_batches and sent - done < batches_in_flight:
                t_sent[first + sent] = time.perf_counter()
                send(first + sent)
                sent += 1
            key = receive()
            latency.append(time.perf_counter() - t_sent.pop(key))
            done += 1
        wall = time.perf_counter() - t_first
        cpu1, self1 = common.proc_cpu_s(pids), resource.getrusage(resource.RUSAGE_SELF)
    finally:
        _kill(pids)
        ctx.destroy(linger=0)
    frames = n_batches * batch
    lat = np.asarray(latency) * 1e3
    self_s = (self1.ru_utime + self1.ru_stime) - (self0.ru_utime + self0.ru_stime)
    return {"frames": frames, "batch_frames": batch, "batches_in_flight": batches_in_flight,
            "parts": parts,
            "nodes": len(pids), "up_bytes": up_bytes, "startup_s": startup_s, "wall_s": wall,
            "fps": frames / wall if wall > 0 else float("nan"),
            "latency_ms": {"mean": float(lat.mean()), "p50": float(np.median(lat)),
                           "p95": float(np.percentile(lat, 95))},
            "cpu_ms_per_frame": {
                "nodes": (cpu1 - cpu0) * 1e3 / frames if cpu0 is not None else None,
                "source_sink": self_s * 1e3 / frames}}
