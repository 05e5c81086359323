"""Multipart send and receive without pyzmq's per-call flag arithmetic.

pyzmq's ``send_multipart`` and ``recv_multipart`` are Python loops over ``send``/``recv`` whose
flags are ``IntFlag`` enums: every part pays an enum ``|`` and an enum ``getsockopt``. With
hundreds of node processes on two cores that is a visible share of a node's time per batch
(one 13-part message: 35 us with ``send_multipart``, 17 us with plain int flags; receiving 29 us
and 22 us, measured on the development VM). These two functions are the same loops with plain
ints: same semantics (ZeroMQ queues a multipart message atomically: once its first part is
accepted the others are, so ``zmq.Again`` can only come from the first part).
"""

from __future__ import annotations

import zmq

__all__ = ["recv_parts", "send_parts", "try_send"]

_NOBLOCK = int(zmq.NOBLOCK)
_SNDMORE = int(zmq.SNDMORE)
_RCVMORE = int(zmq.RCVMORE)


def send_parts(sock: zmq.Socket, parts, copy: bool = True) -> None:
    """Send `parts` (a non-empty list of bytes-like) as one multipart message without blocking.

    Raises ``zmq.Again`` when the socket cannot take the message now (nothing was sent).
    """
    last = len(parts) - 1
    more = _NOBLOCK | _SNDMORE
    for i in range(last):
        sock.send(parts[i], more, copy=copy)
    sock.send(parts[last], _NOBLOCK, copy=copy)


def recv_parts(sock: zmq.Socket) -> list:
    """Receive one multipart message without blocking: its parts as a list of bytes.

    Raises ``zmq.Again`` when no message is waiting.
    """
    parts = [sock.recv(_NOBLOCK)]
    while sock.getsockopt(_RCVMORE):
        parts.append(sock.recv(_NOBLOCK))
    return parts


def try_send(sock: zmq.Socket, parts, ident=None) -> bool:
    """`send_parts` (after the routing id `ident` of a ROUTER, if given); False when the socket
    cannot take the message now (nothing was sent)."""
    try:
        send_parts(sock, ([ident] if ident is not None else []) + parts)
        return True
    except zmq.Again:
        return False
