"""Live cameras: the source that assembles their stream into frames (`replay`, in
`distmocap.runtime.replay`, plays a recorded capture as cameras).

`LiveSource` binds a ZeroMQ PULL socket (``[capture] source``, ``--listen-cameras``), decodes
every camera message (`distmocap.io.camera_stream`) and feeds the `FrameAssembler`
(`distmocap.runtime.assembly`); iterating it yields the assembled frames in order, each with
the cameras it misses, until every camera has sent its end of stream (or the ones that did not
are silent), or until Ctrl-C (the run then ends cleanly on the frames it has). Refusals and
silent cameras are logged, one line each (a camera's further refusals of one kind are counted,
and summed up at the end). Beyond loopback the socket is a CURVE server like the points
publisher's: ``secret_key`` and ``authorized`` (the cameras' public keys), or ``insecure``.

When the reconstruction is slower than the cameras, their messages queue (`RECEIVE_QUEUE`),
and each frame is older when its turn comes. A frame captured more than ``max_latency_ms``
ago (`AssembledFrame.capture_s`) while a newer frame is assembled is not handed to the
reconstruction: it comes out as a `DroppedFrame`, which the run logs lost with the reason, and
the source reads on to the newer ones (the newest frame read always goes: a run whose
cameras themselves lag still reconstructs what comes). Latency stays bounded, and every
frame is accounted for. The bound starts when the reconstruction asks for its first frame
after those read ahead to measure the camera error (the start of a distributed runtime and the
first reconstruction, with its one-time costs, come before): a frame captured earlier counts as
captured then, so that a run that took seconds to start reconstructs what queued meanwhile
before it drops any of it.
"""

from __future__ import annotations

import logging
import signal
import time
from collections import Counter
from dataclasses import dataclass
from typing import Optional

import zmq
from pydantic import Field

from .. import interrupt
from ..config import StrictModel
from ..errors import ConfigError, FormatError
from ..io import camera_stream
from .assembly import (AssembledFrame, CameraBack, CameraSilent, FrameAssembler, Refused,
                       StreamEnded)
from .keys import Authenticator, key_paths_relative_to, listener_keys

__all__ = ["WAITING", "DroppedFrame", "LiveConfig", "LiveSource"]

log = logging.getLogger(__name__)

POLL_S = 0.02
"""Longest wait on the socket between checks of the timeouts and of Ctrl-C."""

RECEIVE_QUEUE = 10000
"""Messages of one camera the source's socket queues (ZeroMQ's receive high-water mark, per
connected camera). Many: while the run is busy (a slow frame, the start of a distributed
runtime) the cameras' messages wait here, every camera's alike, and come out together when it
reads on. (A short queue here does not hold a fast sender back anyway: over TCP the kernel's
socket buffers take thousands of small messages more.)"""


class _Waiting:
    """The type of `WAITING`."""

    waiting = True

    def __repr__(self) -> str:
        return "WAITING"


WAITING = _Waiting()
"""What `LiveSource.with_waiting` yields when no frame came within `POLL_S`: the consumer may
serve its own sockets (the distributed runtime's coordinator keeps its nodes alive while the
cameras pause) and ask again."""


@dataclass(frozen=True)
class DroppedFrame:
    """A frame the source did not hand to the reconstruction (logged lost with `reason`)."""

    frame: int
    reason: str


class LiveConfig(StrictModel):
    """The live camera stream's settings (keys of ``[capture]``)."""

    source: Optional[str] = Field(
        None, description="ZeroMQ endpoint a PULL socket binds to for the live cameras' "
        "messages (e.g. tcp://0.0.0.0:7300; docs/formats.md, live camera stream), instead of "
        "a centroid file.")
    frame_timeout_ms: float = Field(
        50.0, gt=0, description="A frame goes out this long after its first camera message "
        "even if cameras are missing (the frame log names them).")
    silent_ms: Optional[float] = Field(
        None, gt=0, description="A camera that sent nothing this long is reported silent (and "
        "not awaited until it is back); default the larger of 1 s and 10 frame timeouts.")
    max_ahead: int = Field(1000, ge=1, description="A message for a frame further than this "
                           "beyond the last frame assembled is refused (far out of order).")
    max_latency_ms: float = Field(
        1000.0, gt=0, description="A frame captured longer ago than this when its turn comes "
        "(the reconstruction is slower than the cameras) is dropped and logged lost, so that "
        "the latency stays bounded and the run catches up.")
    secret_key: Optional[str] = Field(
        None, description="This run's key pair (NAME.key_secret of `distmocap keys`): cameras "
        "connect with CURVE. Needed beyond loopback.")
    authorized: Optional[str] = Field(
        None, description="Folder of the cameras' public keys (*.key); no other sender "
        "completes a handshake.")
    insecure: bool = Field(False, description="Listen beyond loopback without keys (anyone "
                           "who reaches the port can send centroids): a trusted network only.")

    def relative_to(self, base) -> "LiveConfig":
        """The same settings with the key paths read relative to `base` (a config's folder)."""
        return key_paths_relative_to(self, base)


class LiveSource:
    """Assembled frames from live cameras (see the module docstring); bind at construction.

    Parameters
    ----------
    config : LiveConfig
    camera_names : the rig's camera names
    what : the setting named in one-line errors

    Attributes
    ----------
    stats : dict, what the source saw (frames, messages, refusals, late messages, frames with
        cameras missing, silent cameras, how it ended)
    """

    def __init__(self, config: LiveConfig, camera_names, what: str = "capture.source"):
        endpoint = config.source
        if endpoint is None:
            raise ConfigError(f"{what}: no endpoint to listen on")
        if not endpoint.startswith(("tcp://", "ipc://", "inproc://")):
            raise ConfigError(f"{what}: {endpoint!r} is not a ZeroMQ endpoint "
                              "(tcp://ADDR:PORT)")
        keys, allowed = listener_keys(endpoint, config.secret_key, config.authorized,
                                      config.insecure, "capture", "cameras")
        secure = keys is not None
        self.endpoint, self.config, self.what = endpoint, config, what
        self.assembler = FrameAssembler(camera_names, config.frame_timeout_ms,
                                        config.silent_ms, config.max_ahead)
        self._held: list = []  # frames read ahead (`first_frames`), yielded first
        self._refusals = Counter()  # (camera, kind) -> count
        self.stats = {"endpoint": endpoint, "frames": 0, "messages": 0, "refused": 0,
                      "late": 0, "incomplete_frames": 0, "dropped": 0, "silent": [],
                      "ended_by": None}
        self._ctx = zmq.Context()
        self._auth = Authenticator(self._ctx, allowed) if secure else None
        self._sock = self._ctx.socket(zmq.PULL)
        self._sock.linger = 0
        self._sock.rcvhwm = RECEIVE_QUEUE
        if keys is not None:
            keys.server(self._sock)
        try:
            self._sock.bind(endpoint)
        except zmq.ZMQError as exc:
            self.close()
            raise ConfigError(f"{what}: cannot bind {endpoint}: {exc}") from None
        self._ended = False
        self._ready_s = None  # when the latency bound started (see the module docstring)

    # -- reading -----------------------------------------------------------------------------

    def _step(self) -> list:
        """Wait up to `POLL_S` for messages, feed them and the time to the assembler; the
        frames that came out (and the end, as None)."""
        a = self.assembler
        signum = interrupt.take()
        if signum is not None:
            log.warning("%s: %s: stopping; the frames received are reconstructed",
                        self.what, signal.Signals(signum).name)
            self.stats["ended_by"] = signal.Signals(signum).name
            # "received" includes what waits in the socket: it arrived before the signal
            actions = self._read_queued()
            return self._act(actions + a.finish(time.monotonic()))
        actions = []
        # every message queued is handed over before the timeouts are judged (`tick`): while
        # the reconstruction was busy they queued here, none of them late
        if self._sock.poll(int(POLL_S * 1000)):
            actions = self._read_queued()
        actions += a.tick(time.monotonic())
        return self._act(actions)

    def _read_queued(self) -> list:
        """Feed every message queued in the socket to the assembler, without waiting; its
        actions."""
        a, actions = self.assembler, []
        for _ in range(100000):
            if a.done:
                break
            try:
                data = self._sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            now = time.monotonic()
            self.stats["messages"] += 1
            try:
                msg = camera_stream.decode(data, self.endpoint)
            except FormatError as exc:
                actions += a.malformed(exc.reason, now, exc.camera)
                continue
            actions += a.message(msg, now)
        return actions

    def _act(self, actions) -> list:
        out = []
        for act in actions:
            if isinstance(act, AssembledFrame):
                self.stats["frames"] += 1
                if act.missing:
                    self.stats["incomplete_frames"] += 1
                out.append(act)
            elif isinstance(act, Refused):
                self._refused(act)
            elif isinstance(act, CameraSilent):
                self.stats["silent"].append(act.camera)
                log.warning("%s: camera %r silent (nothing for %.1f s): its frames go on "
                            "without it", self.what, act.camera, act.silent_s)
            elif isinstance(act, CameraBack):
                log.warning("%s: camera %r back after %.1f s", self.what, act.camera,
                            act.silent_s)
            elif isinstance(act, StreamEnded):
                if self.stats["ended_by"] is None:
                    self.stats["ended_by"] = "end of stream"
                if act.silent:
                    log.warning("%s: ended without the end of stream of the silent cameras %s",
                                self.what, ", ".join(map(repr, act.silent)))
                out.append(None)
        return out

    def _refused(self, act: Refused) -> None:
        self.stats["refused"] += 1
        kind = act.reason.split(":")[0].split(" ")[0]
        if act.reason.startswith("late"):
            self.stats["late"] += 1
        key = (act.camera, kind)
        self._refusals[key] += 1
        if self._refusals[key] == 1:
            where = ", ".join(x for x in (act.camera and f"camera {act.camera!r}",
                                          act.frame is not None and f"frame {act.frame}")
                              if x)
            log.warning("%s: message refused%s: %s%s", self.what, f" ({where})" if where else
                        "", act.reason, " (further ones of this camera and kind counted)")

    def _frames(self):
        """Assembled frames as they come (a `DroppedFrame` for one captured longer than
        ``max_latency_ms`` ago; `WAITING` when none came within `POLL_S`), then None at the
        end."""
        limit_s = self.config.max_latency_ms / 1000.0
        while True:
            items = self._step()  # every message queued is read: the last frame is the newest
            if not items:
                yield WAITING
            for i, item in enumerate(items):
                newer = i + 1 < len(items) and items[i + 1] is not None
                if (newer and self._ready_s is not None
                        and time.monotonic() - max(item.capture_s, self._ready_s) > limit_s):
                    item = self._dropped(item, limit_s)
                yield item
                if item is None:
                    return

    def _dropped(self, frame: AssembledFrame, limit_s: float) -> DroppedFrame:
        self.stats["dropped"] += 1
        age = time.monotonic() - max(frame.capture_s, self._ready_s)
        if self.stats["dropped"] == 1:
            log.warning("%s: frame %d dropped, captured %.0f ms ago (max_latency_ms %g): the "
                        "reconstruction is slower than the cameras; dropped frames are logged "
                        "lost", self.what, frame.frame, 1000 * age, 1000 * limit_s)
        return DroppedFrame(frame.frame, f"dropped: captured {1000 * age:.0f} ms before its "
                            f"turn (capture.max_latency_ms {1000 * limit_s:g}); the "
                            "reconstruction is slower than the cameras")

    def first_frames(self, count: int) -> list:
        """Read ahead up to `count` frames with centroids (they are yielded first when the
        source is iterated): what ``camera_error_px = "auto"`` is measured on."""
        if self._ended:
            return [f for f in self._held if isinstance(f, AssembledFrame) and len(f.cam)]
        gen = self._frames()
        self._gen = gen
        n = 0
        for item in gen:
            if item is WAITING:
                continue
            self._held.append(item)
            if item is None:
                self._ended = True
                break
            if isinstance(item, AssembledFrame) and len(item.cam):
                n += 1
                if n >= count:
                    break
        return [f for f in self._held if isinstance(f, AssembledFrame) and len(f.cam)]

    def __iter__(self):
        """The assembled frames (`AssembledFrame`: frame, cam, uv, missing; `DroppedFrame` for
        one dropped), in order."""
        return (item for item in self.with_waiting() if item is not WAITING)

    def with_waiting(self):
        """`iter(self)`, and `WAITING` whenever no frame came within `POLL_S` (what a
        consumer with sockets of its own to serve iterates: `pipeline.stream_file`)."""
        held, self._held = self._held, []
        for item in held:
            if item is None:
                return
            yield item
        # the frames read ahead are done (the first reconstruction, with its one-time costs,
        # among them): the latency bound starts
        self._ready_s = time.monotonic()
        gen = getattr(self, "_gen", None) or self._frames()
        for item in gen:
            if item is None:
                return
            yield item

    def summary(self) -> dict:
        """The stats with the refusals by camera and kind."""
        d = dict(self.stats)
        d["refusals"] = {f"{c or '?'}: {k}": n for (c, k), n in self._refusals.items()}
        return d

    def close(self) -> None:
        if self._refusals:
            more = {k: n for k, n in self._refusals.items() if n > 1}
            if more:
                log.warning("%s: messages refused: %s", self.what, ", ".join(
                    f"{n} ({c or '?'}, {k})" for (c, k), n in sorted(more.items(),
                                                                     key=str)))
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        self._ctx.term()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
