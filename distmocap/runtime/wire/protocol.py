"""Protocol id and version, message kinds, sender ids, the decoder's `Limits`, the decoded
`Message` and the error a refused message raises (`RejectedMessage`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ...errors import WireError

__all__ = ["PROTOCOL", "PROTOCOL_NAME", "SCHEMA_VERSION", "COORDINATOR", "DATA_KINDS",
           "CONTROL_KINDS", "KINDS", "Limits", "DEFAULT_LIMITS", "Message", "RejectedMessage",
           "WireError"]

PROTOCOL_NAME = "DMC"
SCHEMA_VERSION = 1
PROTOCOL = f"{PROTOCOL_NAME}/{SCHEMA_VERSION}".encode("ascii")
COORDINATOR = -1

DATA_KINDS = ("centroids", "node_output", "points")
CONTROL_KINDS = ("ready", "start", "stop", "heartbeat", "stats", "error", "credit", "lost")
KINDS = DATA_KINDS + CONTROL_KINDS

_INT64_MAX = 2 ** 63 - 1
_NODE_MAX = 2 ** 31 - 1


@dataclass(frozen=True)
class Limits:
    """Upper bounds a decoder enforces before it trusts a message (all inclusive).

    Attributes
    ----------
    max_parts : parts per message (protocol + header + arrays)
    max_message_bytes : bytes of all parts together
    max_header_bytes : bytes of the msgpack header part
    max_array_bytes : bytes of one array part
    max_elements : elements of one array (product of its shape)
    max_frames : frames one message covers (length of ``frames``)
    max_centroids : centroid rows (K) of one message
    max_hypotheses : hypotheses (H) of one message
    max_rays : rays (R) of one message
    max_cameras : camera indices in headers are below this
    max_text : characters of one text field (reason, traceback, host...)
    max_stats : entries of a ``stats`` map
    """

    max_parts: int = 32
    max_message_bytes: int = 16 * 2 ** 20
    max_header_bytes: int = 64 * 2 ** 10
    max_array_bytes: int = 16 * 2 ** 20
    max_elements: int = 4 * 2 ** 20
    max_frames: int = 1024
    max_centroids: int = 2 ** 20
    max_hypotheses: int = 2 ** 19
    max_rays: int = 2 ** 21
    max_cameras: int = 2 ** 16
    max_text: int = 16384
    max_stats: int = 256

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if type(value) is not int or value < 0:
                raise ValueError(f"Limits.{name} must be an int >= 0, got {value!r}")
        if self.max_parts < 2:
            raise ValueError(f"Limits.max_parts must be >= 2, got {self.max_parts}")


DEFAULT_LIMITS = Limits()
# what an encoder checks: the schema, not the receiver's size limits
_UNLIMITED = Limits(**{name: 2 ** 62 for name in Limits.__dataclass_fields__})


class RejectedMessage(WireError):
    """A message that `decode` refused. One line; names the sender when the header told it.

    Attributes
    ----------
    reason : str, what is wrong
    node : int or None, sender node id (-1 the coordinator), None when unknown
    kind : str or None, message kind, None when unknown
    """

    def __init__(self, reason: str, node: int | None = None, kind: str | None = None):
        self.reason = reason
        self.node = node
        self.kind = kind
        if node is None:
            who = "message"
        elif node == COORDINATOR:
            who = "message from the coordinator"
        else:
            who = f"message from node {node}"
        if kind is not None:
            who += f" ({kind})"
        super().__init__(f"{who} rejected: {reason}")


@dataclass(frozen=True, eq=False)
class Message:
    """A decoded, validated message.

    Attributes
    ----------
    kind : str, one of `KINDS`
    version : int, schema version (`SCHEMA_VERSION`)
    node : int, sender node id, -1 for the coordinator (source, sink)
    frames : tuple of int, capture frames the message covers, strictly increasing
    t_send_ns : int, run clock (`clock_ns`) when the sender encoded the message
    fields : dict, the other header fields (kind-specific ones, ``seq``, ``t_recv_ns``...);
        ``cams`` as a tuple, ``incomplete`` as a dict frame -> tuple of cameras
    arrays : dict name -> read-only ndarray viewing the received parts (no copy)
    nbytes : int, bytes of all parts together
    """

    kind: str
    version: int
    node: int
    frames: tuple
    t_send_ns: int
    fields: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)
    nbytes: int = 0

