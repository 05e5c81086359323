"""Multipart send and receive with plain int flags (distmocap.runtime.zmqio)."""

import pytest
import zmq

from distmocap.runtime.zmqio import recv_parts, send_parts

pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def pair():
    ctx = zmq.Context()
    push, pull = ctx.socket(zmq.PUSH), ctx.socket(zmq.PULL)
    for s in (push, pull):
        s.linger = 0
    push.sndhwm = 1
    pull.rcvhwm = 1
    pull.bind("inproc://zmqio-test")
    push.connect("inproc://zmqio-test")
    yield push, pull
    push.close(0)
    pull.close(0)
    ctx.term()


def test_parts_arrive_whole_and_in_order(pair):
    push, pull = pair
    parts = [b"DMC/1", b"header", b"", memoryview(b"12345678"), bytearray(b"xy")]
    send_parts(push, parts, copy=False)
    assert pull.poll(5000)
    assert recv_parts(pull) == [b"DMC/1", b"header", b"", b"12345678", b"xy"]
    send_parts(push, [b"one"])
    assert pull.poll(5000)
    assert recv_parts(pull) == [b"one"]


def test_nothing_waiting_and_a_full_queue_raise_again_without_partial_messages(pair):
    push, pull = pair
    with pytest.raises(zmq.Again):
        recv_parts(pull)
    sent = 0
    with pytest.raises(zmq.Again):
        for i in range(1000):  # both high-water marks are 1: the queue fills within a few
            send_parts(push, [b"m", str(i).encode(), b"end"])
            sent += 1
    assert 1 <= sent < 1000
    got = []
    while pull.poll(200):
        got.append(recv_parts(pull))
    # every message that was accepted arrives whole; the refused one left nothing behind
    assert got == [[b"m", str(i).encode(), b"end"] for i in range(sent)]
