"""The messages that carry the two tables of every mode: `Centroids` and `Hypotheses` as
array parts (encode_centroids, encode_node_output, encode_points) and back (message_centroids,
message_hypotheses)."""

from __future__ import annotations

import operator

import numpy as np

from ...reconstruct.frame import Centroids, Hypotheses
from .codec import _encode
from .protocol import Message, RejectedMessage
from .schema import _Bad

def _centroid_arrays(cent: Centroids) -> dict:
    return {"c.frame": cent.frame, "c.cam": cent.cam, "c.uv": cent.uv, "c.gid": cent.gid}


def _hypothesis_arrays(hyp: Hypotheses) -> dict:
    return {"h.frame": hyp.frame, "h.X": hyp.X, "h.rms_px": hyp.rms_px, "h.ray_ptr": hyp.ray_ptr,
            "h.ray_gid": hyp.ray_gid, "h.ray_cam": hyp.ray_cam, "h.ray_uv": hyp.ray_uv}


def encode_centroids(cent: Centroids, frames, node: int, *, cams=None,
                     t_send_ns: int | None = None, **fields) -> list:
    """Camera data entering a leaf: the centroids of some cameras for a batch of frames.

    Parameters
    ----------
    cent : Centroids (K rows), ideal pixels, rows' frames among `frames`
    frames : iterable of int, the frames the message covers (including frames without rows)
    node : int, sender (-1 for the coordinator or a camera adapter without a node id)
    cams : iterable of int, cameras whose data the message carries, so that a camera that saw
        nothing is *present, empty* rather than missing; default the cameras of `cent`'s rows
    **fields : optional ``seq``, ``t_recv_ns``, ``incomplete`` ({frame: cameras missing})
    """
    if cams is None:
        cams = np.unique(cent.cam).tolist()
    return _encode("centroids", node, frames, _centroid_arrays(cent), t_send_ns,
                   {"cams": cams, **fields}, check_arrays=False)


def encode_node_output(cent: Centroids, hyp: Hypotheses, frames, node: int, *,
                       t_send_ns: int | None = None, **fields) -> list:
    """A node's result for its parent: the centroids still alive and the hypotheses (a batch).

    ``**fields``: optional ``seq``, ``t_recv_ns``, ``incomplete`` ({frame: cameras missing}).
    """
    return _encode("node_output", node, frames,
                   {**_centroid_arrays(cent), **_hypothesis_arrays(hyp)}, t_send_ns, fields,
                   check_arrays=False)


def encode_points(hyp: Hypotheses, frames, node: int, *, t_send_ns: int | None = None,
                  **fields) -> list:
    """The root's reconstructed points (hypotheses with their rays) for the sink."""
    return _encode("points", node, frames, _hypothesis_arrays(hyp), t_send_ns, fields,
                   check_arrays=False)


# --- typed views of decoded messages -------------------------------------------------------------

def _check_cameras(msg: Message, n_cameras, name):
    """Camera indices of array `name` and of the header are below the rig size `n_cameras`."""
    if n_cameras is None:
        return
    n_cameras = operator.index(n_cameras)
    try:
        a = msg.arrays[name]
        if a.size and int(a.max()) >= n_cameras:
            raise _Bad(f"array {name!r} holds camera {int(a.max())}, the rig has "
                       f"{n_cameras} cameras")
        cams = list(msg.fields.get("cams", ()))
        for cs in msg.fields.get("incomplete", {}).values():
            cams.extend(cs)
        if cams and max(cams) >= n_cameras:
            raise _Bad(f"header names camera {max(cams)}, the rig has {n_cameras} cameras")
    except _Bad as e:
        raise RejectedMessage(str(e), msg.node, msg.kind) from None


def message_centroids(msg: Message, n_cameras: int | None = None,
                      copy: bool = False) -> Centroids:
    """The centroid table of a decoded ``centroids`` or ``node_output`` message (no copy when the
    dtypes are canonical; the arrays stay read-only).

    Parameters
    ----------
    msg : Message from `decode`
    n_cameras : int, rig size: every camera index must be below it (RejectedMessage otherwise)
    copy : bool, instead: writable arrays of the canonical dtypes that own their data (one copy
        of each), without the table constructor's shape checks (`decode` made them)
    """
    if "c.cam" not in msg.arrays:
        raise RejectedMessage("carries no centroids", msg.node, msg.kind)
    _check_cameras(msg, n_cameras, "c.cam")
    a = msg.arrays
    if copy:
        return Centroids.unchecked(np.array(a["c.frame"], np.int64), np.array(a["c.cam"], np.int32),
                              np.array(a["c.uv"], np.float64), np.array(a["c.gid"], np.int64))
    return Centroids(_readonly(a["c.frame"], np.int64), _readonly(a["c.cam"], np.int32),
                     a["c.uv"], _readonly(a["c.gid"], np.int64))


def message_hypotheses(msg: Message, n_cameras: int | None = None,
                       copy: bool = False) -> Hypotheses:
    """The hypotheses of a decoded ``node_output`` or ``points`` message (see
    `message_centroids`)."""
    if "h.X" not in msg.arrays:
        raise RejectedMessage("carries no hypotheses", msg.node, msg.kind)
    _check_cameras(msg, n_cameras, "h.ray_cam")
    a = msg.arrays
    if copy:
        return Hypotheses.unchecked(
            np.array(a["h.frame"], np.int64), np.array(a["h.X"], np.float64),
            np.array(a["h.rms_px"], np.float64), np.array(a["h.ray_ptr"], np.int64),
            np.array(a["h.ray_gid"], np.int64), np.array(a["h.ray_cam"], np.int32),
            np.array(a["h.ray_uv"], np.float64))
    return Hypotheses(_readonly(a["h.frame"], np.int64), a["h.X"], a["h.rms_px"],
                      _readonly(a["h.ray_ptr"], np.int64), _readonly(a["h.ray_gid"], np.int64),
                      _readonly(a["h.ray_cam"], np.int32), a["h.ray_uv"])


def _readonly(a, dtype):
    if a.dtype == dtype:
        return a
    out = a.astype(dtype)
    out.flags.writeable = False
    return out


