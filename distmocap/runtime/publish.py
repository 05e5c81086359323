"""Live output: each reconstructed frame published on a ZeroMQ socket as soon as it is written.

`PointsPublisher` is a reconstruction writer (``write(ReconFrame)``, ``close``, ``abort``) that
sends every frame it is given as one message of `distmocap.io.live` on an XPUB socket bound to
the configured endpoint; subscribers connect a SUB socket. It never slows the reconstruction: a
send never blocks, and when a subscriber's queue (``hwm`` messages) is full the frame is not
sent and counted in ``dropped`` (``ZMQ_XPUB_NODROP``: the publisher learns of it, instead of
the subscriber losing messages in silence). Frames carry a sequence number, so a subscriber sees
its own gaps too.

It listens on a network, so it authenticates its peers like a worker: on loopback or ipc it
needs nothing; elsewhere it is a CURVE server with ``secret_key`` and admits only the public
keys in ``authorized`` (or, with ``insecure``, anyone who reaches the port).
"""

from __future__ import annotations

import logging
import time
from typing import Optional

import zmq
from pydantic import Field

from ..config import StrictModel
from ..errors import ConfigError
from ..io import live
from .keys import Authenticator, key_paths_relative_to, listener_keys

__all__ = ["PublishConfig", "PointsPublisher"]

log = logging.getLogger(__name__)


class PublishConfig(StrictModel):
    """``[output]`` of a run config: where the live points stream goes."""

    publish: Optional[str] = Field(
        None, description="ZeroMQ endpoint a PUB socket binds to and sends every frame on "
        "(e.g. tcp://127.0.0.1:7200); none: no live output.")
    secret_key: Optional[str] = Field(
        None, description="This publisher's key pair (NAME.key_secret of `distmocap keys`, "
        "relative to the config file): subscribers connect with CURVE. Needed beyond loopback.")
    authorized: Optional[str] = Field(
        None, description="Folder of the subscribers' public keys (*.key), relative to the "
        "config file; no other subscriber completes a handshake.")
    insecure: bool = Field(
        False, description="Publish beyond loopback without keys (anyone who reaches the port "
        "reads the points): a trusted network only.")
    hwm: int = Field(1000, ge=1, description="Frames queued per subscriber before further "
                     "frames are dropped for it (counted in the summary).")
    wait_subscribers: int = Field(
        0, ge=0, description="Subscribers to wait for before the first frame is sent "
        "(recording setups); 0: start at once.")
    wait_timeout_s: float = Field(
        10.0, gt=0, description="Longest wait for them, seconds (then a one-line error).")

    def relative_to(self, base) -> "PublishConfig":
        """The same settings with the key paths read relative to `base` (the config's folder)."""
        return key_paths_relative_to(self, base)


class PointsPublisher:
    """A reconstruction writer that publishes every frame (see the module docstring).

    Parameters
    ----------
    config : PublishConfig with ``publish`` set
    rate_hz : float, the capture's frame rate (a frame's ``time_s`` = frame / rate_hz)

    Attributes
    ----------
    frames, dropped : frame messages sent, and not sent because a queue was full
    """

    def __init__(self, config: PublishConfig, rate_hz: float):
        endpoint = config.publish
        keys, allowed = listener_keys(endpoint, config.secret_key, config.authorized,
                                      config.insecure, "output", "subscribers")
        secure = keys is not None
        self.endpoint, self.rate_hz, self.config = endpoint, float(rate_hz), config
        self.frames = self.dropped = 0
        self._seq = 0
        self._ctx = zmq.Context()
        self._auth = Authenticator(self._ctx, allowed) if secure else None
        self._sock = self._ctx.socket(zmq.XPUB)
        self._sock.sndhwm = config.hwm
        self._sock.linger = 1000
        self._sock.setsockopt(zmq.XPUB_NODROP, 1)
        # every subscription and unsubscription handed up, so that subscribers can be counted
        self._sock.setsockopt(getattr(zmq, "XPUB_VERBOSER", zmq.XPUB_VERBOSE), 1)
        if keys is not None:
            keys.server(self._sock)
        try:
            self._sock.bind(endpoint)
        except zmq.ZMQError as exc:
            self._shut()
            raise ConfigError(f"output.publish: cannot bind {endpoint}: {exc}") from None
        self.subscribers = 0
        if config.wait_subscribers:
            self._wait_for(config.wait_subscribers, config.wait_timeout_s)

    def _subscriptions(self, timeout_ms: int = 0) -> None:
        """Read the subscribe/unsubscribe notices that reached the socket (XPUB hands them up;
        left unread they would fill its queue)."""
        while self._sock.poll(timeout_ms, zmq.POLLIN):
            notice = self._sock.recv()
            if notice[:1] == b"\x01":
                self.subscribers += 1
            elif notice[:1] == b"\x00":
                self.subscribers = max(0, self.subscribers - 1)
            timeout_ms = 0

    def _wait_for(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.subscribers < n:
            left = deadline - time.monotonic()
            if left <= 0:
                self._shut()
                raise ConfigError(f"output.publish: {self.subscribers} of {n} subscribers "
                                  f"connected to {self.endpoint} within {timeout_s:g} s")
            self._subscriptions(int(min(left, 0.1) * 1000) + 1)

    def _send(self, data: bytes) -> bool:
        try:
            self._sock.send(data, zmq.NOBLOCK)
        except zmq.Again:
            return False
        return True

    def write(self, recon) -> None:
        """Publish one frame (a ReconFrame), or count it dropped; never blocks."""
        self._subscriptions()
        if self._send(live.encode_frame(self._seq, recon, self.rate_hz)):
            self.frames += 1
        else:
            self.dropped += 1
        self._seq += 1

    def close(self) -> None:
        """Send the end message (waiting up to a second for room in a full queue) and close."""
        end = live.encode_end(self._seq, self.frames, self.dropped)
        deadline = time.monotonic() + 1.0
        while not self._send(end) and time.monotonic() < deadline:
            self._subscriptions()
            time.sleep(0.01)
        if self.dropped:
            log.warning("output.publish: %d of %d frames dropped (a subscriber's queue of %d "
                        "was full)", self.dropped, self.frames + self.dropped, self.config.hwm)
        self._shut()

    def abort(self) -> None:
        """Close without an end message (the run failed: its subscribers see no end)."""
        self._shut()

    def _shut(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        self._ctx.term()

    @property
    def stats(self) -> dict:
        return {"endpoint": self.endpoint, "frames": self.frames, "dropped": self.dropped}
