"""Replay: a recorded capture played as live cameras.

`replay` plays a centroid file as live cameras: one sender thread (its own PUSH socket) per
camera, each frame at ``t0 + (frame - first) / rate_hz`` (rate 0: as fast as the receiver
takes them), then every camera's end of stream (`distmocap.io.camera_stream` messages, what
`distmocap.runtime.cameras.LiveSource` receives).
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import zmq

from ..errors import ConfigError
from ..io import camera_stream
from .keys import is_loopback, load_public, load_secret

__all__ = ["replay"]

log = logging.getLogger(__name__)

SEND_QUEUE = 100000
"""Messages a replayed camera at a frame rate queues for a busy receiver before it waits."""

LINGER_MS = 60000
"""How long a replayed camera's socket, closing, still delivers what a busy receiver has not
taken yet (stopped: nothing more)."""

def replay(centroids_path, rig, endpoint: str, rate_hz: float = 0.0, cameras=None,
           secret_key=None, server_key=None, stop=None, progress=None) -> dict:
    """Play a centroid file as live cameras: one sender thread (its own PUSH socket connected
    to `endpoint`) per camera of `cameras` (default: every camera of the rig), every frame of
    the file at ``t0 + (frame - first frame) / rate_hz`` (`rate_hz` 0: as fast as the receiver
    takes them), a camera with no centroids in a frame sending an empty message; then each
    camera's end of stream. `stop` (threading.Event): set to end early (the end messages are
    still sent). CURVE: `secret_key` (this sender's .key_secret) and `server_key` (the run's
    public key file).

    Returns
    -------
    dict: frames read, messages sent per camera, wall seconds, whether it was stopped
    """
    from ..io.centroids import iter_centroids

    names = list(rig.names) if cameras is None else list(cameras)
    unknown = [n for n in names if n not in rig.names]
    if unknown:
        raise ConfigError(f"replay --cameras: {', '.join(map(repr, unknown))} not in the "
                          "calibration")
    if (secret_key is None) != (server_key is None):
        raise ConfigError("replay: --secret-key and --server-key go together")
    if secret_key is None and not is_loopback(endpoint) and endpoint.startswith("tcp://"):
        log.warning("replay: %s is beyond loopback and sent to without keys: the run must "
                    "listen with capture.insecure", endpoint)
    keys = load_secret(secret_key, "--secret-key") if secret_key else None
    server = load_public(server_key, "--server-key") if server_key else None
    frames = iter_centroids(centroids_path, rig)  # the header checked before anything is sent
    index = {n: rig.names.index(n) for n in names}
    stop = stop or threading.Event()
    ctx = zmq.Context()
    queues = {n: queue.Queue(maxsize=8) for n in names}
    sent = dict.fromkeys(names, 0)
    errors = []
    t0 = [None]
    first = [None]

    def reader():
        try:
            for cf in frames:
                if stop.is_set():
                    break
                if first[0] is None:
                    first[0], t0[0] = cf.frame, time.monotonic()
                for n in names:
                    rows = cf.cam == index[n]
                    item = (cf.frame, cf.uv[rows])
                    while not stop.is_set():
                        try:
                            queues[n].put(item, timeout=0.1)
                            break
                        except queue.Full:
                            pass
        except Exception as exc:  # noqa: BLE001 - reported by the caller, in one line
            errors.append(exc)
            stop.set()
        finally:
            for q in queues.values():
                _put_end(q, stop)

    def sender(name):
        sock = ctx.socket(zmq.PUSH)
        # as fast as the receiver takes them: a short queue holds the cameras together; at a
        # frame rate the senders never wait for a busy receiver (as real cameras do not): its
        # messages queue up, every camera's alike, and none of them turns late
        sock.sndhwm = 16 if rate_hz <= 0 else SEND_QUEUE
        sock.linger = LINGER_MS  # what is queued for a busy receiver is delivered before the close
        if keys is not None:
            keys.client(sock, server)
        sock.connect(endpoint)
        try:
            while True:
                item = queues[name].get()
                if item is None or stop.is_set():
                    break
                frame, uv = item
                if rate_hz > 0:
                    wait = t0[0] + (frame - first[0]) / rate_hz - time.monotonic()
                    if wait > 0 and stop.wait(wait):
                        break
                # the capture time: the frame's time in the capture at a rate, else now (as
                # fast as the receiver takes them: when it takes them)
                stamp = ((frame - first[0]) / rate_hz if rate_hz > 0
                         else time.monotonic() - t0[0])
                data = camera_stream.encode_frame(name, frame, stamp, uv)
                while not stop.is_set():
                    try:
                        sock.send(data, zmq.NOBLOCK)
                        sent[name] += 1
                        break
                    except zmq.Again:
                        time.sleep(0.001)
            _send_end(sock, camera_stream.encode_end(name, sent[name]), stop)
        finally:
            sock.close(linger=0 if stop.is_set() else None)

    t_start = time.monotonic()
    threads = [threading.Thread(target=reader, name="replay-reader", daemon=True)]
    threads += [threading.Thread(target=sender, args=(n,), name=f"replay-{n}", daemon=True)
                for n in names]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():
                t.join(0.1)
                if progress is not None:
                    progress(sent)
    except BaseException:
        stop.set()
        for t in threads:
            t.join(3.0)
        ctx.term()
        raise
    ctx.term()
    if errors:
        raise errors[0]
    return {"cameras": len(names), "messages": dict(sent),
            "frames": max(sent.values()) if sent else 0,
            "wall_s": time.monotonic() - t_start, "stopped": stop.is_set()}


def _put_end(q, stop):
    """The end marker into a sender's queue (waiting for room; when stopped, the frames the
    sender will not send make room)."""
    while True:
        try:
            q.put(None, timeout=0.1)
            return
        except queue.Full:
            if stop.is_set():
                try:
                    q.get_nowait()
                except queue.Empty:
                    pass


def _send_end(sock, data, stop):
    """A camera's end of stream: waits for room while running; stopped, gives up after 1 s."""
    deadline = None
    while True:
        try:
            sock.send(data, zmq.NOBLOCK)
            return
        except zmq.Again:
            if stop.is_set():
                deadline = deadline or time.monotonic() + 1.0
                if time.monotonic() > deadline:
                    return
            time.sleep(0.002)
