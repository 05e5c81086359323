"""The live camera stream: one msgpack message per camera and frame (docs/formats.md, "Live
camera stream").

Camera processes (one per camera, or one per camera server) PUSH single-part messages to the
PULL socket a run binds (``[capture] source``, ``distmocap run --listen-cameras``). Every
message is a msgpack map with ``schema`` (``"distmocap.camera"``), ``version`` (`VERSION`),
``kind`` (``"frame"`` or ``"end"``) and ``camera`` (the camera's name in the calibration). A
frame message adds:

- ``frame`` (int >= 0): the capture frame number, shared by every camera of the rig;
- ``time_s`` (float): the capture timestamp of the frame on the camera, seconds;
- ``uv`` (bin): the K centroids in distorted pixels (u right, v down), K × 2 little-endian
  float64 (``<f8``), row-major: ``u0 v0 u1 v1 ...``, 16 K bytes;
- ``size`` (bin, optional): K little-endian float64, each blob's area in pixels;
- ``intensity`` (bin, optional): K little-endian float64, each blob's summed intensity.

The end message (the camera's last) adds ``frames``: how many frame messages it sent. Keys
beyond these are ignored (later versions may add optional ones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack
import numpy as np

from ..errors import FormatError

__all__ = ["SCHEMA", "VERSION", "CameraMessage", "encode_frame", "encode_end", "decode"]

SCHEMA = "distmocap.camera"
VERSION = 1
_F8 = np.dtype("<f8")


@dataclass(frozen=True, eq=False)
class CameraMessage:
    """One decoded camera message.

    Attributes
    ----------
    kind : "frame" or "end"
    camera : str, the camera's name
    frame : int, capture frame number (-1 for an end message)
    time_s : float, capture timestamp, seconds (nan for an end message)
    uv : (K, 2) float64 ndarray, distorted pixels (an end message: (0, 2))
    size, intensity : (K,) float64 ndarray or None
    frames : int, frame messages the camera sent (an end message; else 0)
    """

    kind: str
    camera: str
    frame: int = -1
    time_s: float = math.nan
    uv: np.ndarray = None
    size: np.ndarray | None = None
    intensity: np.ndarray | None = None
    frames: int = 0

    @property
    def is_end(self) -> bool:
        return self.kind == "end"


def _f8_bytes(a, shape_tail, what) -> bytes:
    a = np.ascontiguousarray(a, dtype=_F8)
    if a.shape[1:] != shape_tail:
        raise ValueError(f"{what} must be (K{', ' if shape_tail else ''}"
                         f"{', '.join(map(str, shape_tail))}), got {a.shape}")
    return a.tobytes()


def encode_frame(camera: str, frame: int, time_s: float, uv, size=None,
                 intensity=None) -> bytes:
    """The message of one camera's frame: `uv` (K, 2) distorted pixels, `size` and
    `intensity` (K,) or None."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    msg = {"schema": SCHEMA, "version": VERSION, "kind": "frame", "camera": str(camera),
           "frame": int(frame), "time_s": float(time_s), "uv": _f8_bytes(uv, (2,), "uv")}
    for key, a in (("size", size), ("intensity", intensity)):
        if a is not None:
            a = np.asarray(a, dtype=np.float64)
            if a.shape != (len(uv),):
                raise ValueError(f"{key} must be ({len(uv)},), got {a.shape}")
            msg[key] = _f8_bytes(a, (), key)
    return msgpack.packb(msg, use_bin_type=True)


def encode_end(camera: str, frames: int) -> bytes:
    """A camera's last message: it sent `frames` frame messages."""
    return msgpack.packb({"schema": SCHEMA, "version": VERSION, "kind": "end",
                          "camera": str(camera), "frames": int(frames)}, use_bin_type=True)


def _array(msg, key, width, k, source, camera, frame):
    data = msg[key]
    if not isinstance(data, bytes):
        raise FormatError(source, f"{key} must be bytes (little-endian float64), got "
                          f"{type(data).__name__}", frame=frame, camera=camera)
    per = 8 * width
    if len(data) % per or (k is not None and len(data) != per * k):
        want = f"{per * k} bytes for {k} centroids" if k is not None else f"a multiple of {per}"
        raise FormatError(source, f"{key} holds {len(data)} bytes, expected {want}",
                          frame=frame, camera=camera)
    a = np.frombuffer(data, dtype=_F8)
    return (a.reshape(-1, width) if width > 1 else a).astype(np.float64)


def decode(data: bytes, source: str = "camera stream") -> CameraMessage:
    """A camera message, checked.

    Raises FormatError (one line naming `source`, the camera and the frame when known) on
    anything that is not a message of this schema and version: not msgpack, another schema or
    version, an unknown kind, a missing or mistyped key, centroid bytes that are not K × 2
    float64, a non-finite timestamp.
    """
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError) as exc:
        raise FormatError(source, f"not a msgpack message ({exc})") from None
    if not isinstance(msg, dict) or msg.get("schema") != SCHEMA:
        raise FormatError(source, f"not a {SCHEMA} message")
    camera = msg.get("camera")
    camera = camera if isinstance(camera, str) else None
    frame = msg.get("frame")
    frame = frame if isinstance(frame, int) and not isinstance(frame, bool) else None
    if msg.get("version") != VERSION:
        raise FormatError(source, f"schema version {msg.get('version')!r}, this distmocap "
                          f"reads version {VERSION}", frame=frame, camera=camera)
    if camera is None or not camera:
        raise FormatError(source, "no camera name (a non-empty str)", frame=frame)
    kind = msg.get("kind")
    if kind == "end":
        n = msg.get("frames")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise FormatError(source, f"end message: frames must be an int >= 0, got {n!r}",
                              camera=camera)
        return CameraMessage("end", camera, uv=np.zeros((0, 2)), frames=n)
    if kind != "frame":
        raise FormatError(source, f"unknown kind {kind!r}", frame=frame, camera=camera)
    if frame is None or frame < 0:
        raise FormatError(source, f"frame must be an int >= 0, got {msg.get('frame')!r}",
                          camera=camera)
    t = msg.get("time_s")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        raise FormatError(source, f"time_s must be a finite number, got {t!r}", frame=frame,
                          camera=camera)
    if "uv" not in msg:
        raise FormatError(source, "no uv (the centroids)", frame=frame, camera=camera)
    uv = _array(msg, "uv", 2, None, source, camera, frame)
    extra = {key: _array(msg, key, 1, len(uv), source, camera, frame)
             for key in ("size", "intensity") if msg.get(key) is not None}
    return CameraMessage("frame", camera, frame, float(t), uv, extra.get("size"),
                         extra.get("intensity"))
