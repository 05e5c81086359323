"""The live points stream: one msgpack message per reconstructed frame (docs/formats.md).

A run with ``[output] publish`` (or ``reconstruct --publish``) sends, on a ZeroMQ PUB socket,
one single-part message per frame in frame order, then one end message. Every message is a
msgpack map with ``schema`` (``"distmocap.points"``), ``version`` (`VERSION`), ``kind``
(``"frame"`` or ``"end"``) and ``seq`` (0, 1, 2, ... over the run: a subscriber that sees a
jump lost messages). A frame message adds:

- ``frame`` (int), ``time_s`` (float): the capture frame number and its time, frame / rate;
- ``points``: N lists ``[x, y, z]`` in metres;
- ``n_rays``: N ints (the rays, one centroid each, behind each point; 0 for a bridged sample);
- ``residual_px``: N floats, RMS reprojection error of each point's rays, pixels;
- ``cameras``: N lists of the camera names of each point's rays;
- ``track``: N ints (trajectory, -1 untracked), only when tracking is on.

The end message adds ``frames`` (frame messages sent) and ``dropped`` (frames not sent because
a subscriber's queue was full).
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from ..errors import FormatError

__all__ = ["SCHEMA", "VERSION", "encode_frame", "encode_end", "decode"]

SCHEMA = "distmocap.points"
VERSION = 1


def encode_frame(seq: int, recon, rate_hz: float) -> bytes:
    """The message of one frame (`recon`: a ReconFrame)."""
    msg = {"schema": SCHEMA, "version": VERSION, "kind": "frame", "seq": int(seq),
           "frame": int(recon.frame), "time_s": recon.frame / rate_hz,
           "points": recon.X.tolist(), "n_rays": recon.n_rays.tolist(),
           "residual_px": recon.residual_px.tolist(),
           "cameras": [list(c) for c in recon.cameras] if recon.cameras is not None
           else [[] for _ in range(len(recon))]}
    if recon.track is not None:
        msg["track"] = recon.track.tolist()
    return msgpack.packb(msg, use_bin_type=True)


def encode_end(seq: int, frames: int, dropped: int) -> bytes:
    """The last message of a run."""
    return msgpack.packb({"schema": SCHEMA, "version": VERSION, "kind": "end", "seq": int(seq),
                          "frames": int(frames), "dropped": int(dropped)}, use_bin_type=True)


def decode(data: bytes, source: str = "points stream") -> dict:
    """A message as a dict; a frame's ``points`` as an (N, 3) float64 array.

    Raises FormatError (naming `source` and the message's ``seq`` when known) on anything that
    is not a message of this schema and version.
    """
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise FormatError(source, f"not a msgpack message ({exc})") from None
    if not isinstance(msg, dict) or msg.get("schema") != SCHEMA:
        raise FormatError(source, f"not a {SCHEMA} message")
    where = f"message {msg.get('seq')!r}"
    if msg.get("version") != VERSION:
        raise FormatError(source, f"{where}: schema version {msg.get('version')!r}, this "
                          f"distmocap reads version {VERSION}")
    if msg.get("kind") == "end":
        return msg
    if msg.get("kind") != "frame":
        raise FormatError(source, f"{where}: unknown kind {msg.get('kind')!r}")
    try:
        X = np.asarray(msg["points"], dtype=np.float64).reshape(-1, 3)
        n = len(X)
        for key in ("n_rays", "residual_px", "cameras") + (("track",) if "track" in msg else ()):
            if len(msg[key]) != n:
                raise ValueError(f"{key} holds {len(msg[key])} values for {n} points")
        if not (isinstance(msg["frame"], int) and msg["frame"] >= 0
                and math.isfinite(msg["time_s"])):
            raise ValueError("bad frame or time_s")
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(source, f"{where}: malformed frame message ({exc})") from None
    msg["points"] = X
    return msg
