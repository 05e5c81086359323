"""The wire format of the distributed runtime: one versioned schema for every message.

A message is a list of parts (the runtime sends it as one multipart ZeroMQ message; its
parts are "parts" here, never "frames", which are capture frames)::

    [PROTOCOL, header, *array_parts]

- ``PROTOCOL`` is ``b"DMC/1"``: protocol id and version, checked before anything else is parsed.
- ``header`` is a msgpack map: schema version ``v``, ``kind``, sender ``node`` (-1 for the
  coordinator, source or sink), the capture ``frames`` the message covers (a message may carry a
  batch of frames), ``t_send_ns`` (the run clock `clock_ns`: the coordinator's monotonic clock,
  in ns), the dtype and shape of every array part (``arrays``), and the small fields of its kind.
- every array travels as one part of raw C-contiguous little-endian bytes: no per-element lists,
  zero-copy on both sides (a memoryview of the array when encoding, a read-only
  ``np.frombuffer`` view of the part when decoding).

`decode` validates everything against the schema and against `Limits` (sizes, counts, dtypes,
shapes, finiteness, ray pointers, frames of rows within the message's frames) and raises
`RejectedMessage` (a `WireError`) with a one-line reason naming the sender when it is known, and
nothing else, on any input. Headers are parsed with one-shot ``msgpack.unpackb`` per part
(``strict_map_key=True``, ``raw=False``, extension types refused); there is no streaming
``Unpacker`` and never pickle. docs/wire.md describes the format for implementers.

The modules: `protocol` (id and version, kinds, sender ids, `Limits`, `Message`,
`RejectedMessage`), `schema` (header fields and array templates of every kind, content checks),
`codec` (`decode`, `encode_message`, `encode_control`: the only msgpack parsing), `tables`
(`Centroids` and `Hypotheses` as messages and back), `messages` (typed messages checked
against a versioned schema), `workers` (the coordinator <-> worker messages, typed: `Hello`,
`Setup`, `Spawned`, ...). The run clock is `distmocap.runtime.clock` (re-exported here).
"""

from ..clock import clock_ns, host_clock_ns, set_clock_offset, set_host_clock_skew
from .codec import decode, encode_control, encode_message, parts_nbytes
from .protocol import (
    CONTROL_KINDS,
    COORDINATOR,
    DATA_KINDS,
    DEFAULT_LIMITS,
    KINDS,
    PROTOCOL,
    PROTOCOL_NAME,
    SCHEMA_VERSION,
    Limits,
    Message,
    RejectedMessage,
    WireError,
)
from .schema import CENTROID_ARRAYS, HYPOTHESIS_ARRAYS
from .tables import (
    encode_centroids,
    encode_node_output,
    encode_points,
    message_centroids,
    message_hypotheses,
)
from .workers import (
    MAX_TIMEOUT_S,
    WORKER_KINDS,
    WORKER_SCHEMA_VERSION,
    WORKER_TAG,
    RejectedWorkerMessage,
    WorkerMessage,
    decode_worker,
)

__all__ = [
    "PROTOCOL", "PROTOCOL_NAME", "SCHEMA_VERSION", "COORDINATOR", "DATA_KINDS", "CONTROL_KINDS",
    "KINDS", "Limits", "DEFAULT_LIMITS", "Message", "RejectedMessage", "encode_message",
    "encode_centroids", "encode_node_output", "encode_points", "encode_control", "decode",
    "message_centroids", "message_hypotheses", "parts_nbytes", "WireError", "clock_ns",
    "host_clock_ns", "set_clock_offset", "set_host_clock_skew", "CENTROID_ARRAYS",
    "HYPOTHESIS_ARRAYS", "MAX_TIMEOUT_S", "WORKER_KINDS", "WORKER_SCHEMA_VERSION", "WORKER_TAG",
    "RejectedWorkerMessage", "WorkerMessage", "decode_worker",
]
