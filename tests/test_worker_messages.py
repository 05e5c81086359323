"""The typed messages of the worker protocol (`wire.workers`), without processes: every kind
round-trips, and a malformed message is refused with one line naming the peer, the kind and the
field."""

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from distmocap.runtime import wire
from distmocap.runtime.wire.messages import Schema, TypedMessage, optional, required
from distmocap.runtime.wire.workers import (
    Beat,
    Busy,
    Bye,
    Clock,
    Close,
    Exited,
    Hello,
    Kill,
    Ready,
    Refused,
    ServerDied,
    Setup,
    Spawn,
    Spawned,
    Welcome,
)


# --- the worker protocol ------------------------------------------------------------------------

def test_worker_messages_round_trip_and_bad_ones_are_named():
    timings = {"heartbeat_interval_s": 0.25, "coordinator_timeout_s": 10.0}
    setup = Setup({"name": "concat"}, False, **timings, rig=b"rig", plan=b"plan")
    parts = setup.to_wire()
    assert msgpack.unpackb(parts[2]) == {"v": wire.WORKER_SCHEMA_VERSION, "kind": "setup",
                                         "program": {"name": "concat"},
                                         "preload_kernels": False, **timings}
    assert parts[3:] == [b"rig", b"plan"]
    msg = wire.decode_worker(parts)
    assert msg == setup and isinstance(msg, Setup) and (msg.rig, msg.plan) == (b"rig", b"plan")
    for msg in (Hello("run-1"), Welcome(12, "h", 2, "DMC/1"), Busy("busy"), Refused("no"),
                Clock(5), Clock(5, 7), Ready(False, "bad"), Ready(True, preload_s=1.0),
                Spawn({"place": {}}), Spawned(3, 99), Exited(-1, 0, 1, "bad spec"),
                Exited(3, 99, -9), ServerDied("gone", 9), Kill(7), Beat(), Close(), Close("x"),
                Bye(), Bye(cpu_user_s=1.5, maxrss_kb=7)):
        assert wire.decode_worker(msg.to_wire()) == msg, msg
    assert set(wire.WORKER_KINDS) == {"hello", "welcome", "busy", "refused", "clock", "setup",
                                      "ready", "spawn", "spawned", "exited", "server_died",
                                      "kill", "beat", "close", "bye"}
    with pytest.raises(ValueError, match=r"cannot send a worker kill message: pid must be an "
                                         r"integer in \[1, 2147483647\], got 0"):
        Kill(0).to_wire()
    with pytest.raises(ValueError, match="heartbeat_interval_s must be > 0"):
        Setup({}, True, 0.0, 1.0, b"", b"").to_wire()
    with pytest.raises(ValueError, match="t0_ns must be int"):
        Clock("now").to_wire()
    v = wire.WORKER_SCHEMA_VERSION
    header = msgpack.packb({"v": v, "kind": "kill", "pid": "7"})

    def packed(**h):
        return [wire.PROTOCOL, b"W", msgpack.packb({"v": v, **h})]

    cases = [
        ([wire.PROTOCOL, b"W", header], r"\(kill\) rejected: pid must be int"),
        ([b"DMC/2", b"W", header], "speaks DMC/2"),
        ([wire.PROTOCOL, b"X", header], "not a worker message"),
        (packed(kind="rm -rf"), "unknown worker message kind"),
        (packed(kind=["hello"]), r"unknown worker message kind \['hello'\]"),
        (packed(kind={"op": 1}), "unknown worker message kind"),
        (packed(op="beat"), "unknown worker message kind None"),
        ([wire.PROTOCOL, b"W", msgpack.packb({"v": 2, "op": "beat"})],
         "speaks worker protocol v2, expected v3"),
        (packed(kind="beat", x=1), r"\(beat\) rejected: unknown field 'x'"),
        (packed(kind="kill"), "lacks pid"),
        (packed(kind="setup", program={}, preload_kernels=False, heartbeat_interval_s=0.25,
                coordinator_timeout_s=1.0), "carries 2 blobs, got 0"),
        (packed(kind="exited", node="7", pid=1, returncode=0), "node must be int"),
        (packed(kind="exited", node=2, pid=5, returncode=1, error=["x"]), "error must be str"),
        ([wire.PROTOCOL, b"W", b"\xc1"], "not valid msgpack"),
        ([wire.PROTOCOL], "at least 3 parts"),
        (packed(kind="kill", pid=0), r"pid must be an integer in \[1, 2147483647\]"),
        (packed(kind="hello", run="r" * 65), "run has 65 characters, limit 64"),
        (packed(kind="setup", program={}, preload_kernels=False, heartbeat_interval_s=0.25,
                coordinator_timeout_s=1e300), [b"", b""]),
        (packed(kind="setup", program={}, preload_kernels=False, heartbeat_interval_s=0.0,
                coordinator_timeout_s=1.0), [b"", b""]),
        (packed(kind="setup", program={}, preload_kernels=False,
                heartbeat_interval_s=float("nan"), coordinator_timeout_s=1.0), [b"", b""]),
    ]
    cases = [(parts + match, "must be|finite") if isinstance(match, list) else (parts, match)
             for parts, match in cases]
    for bad, match in cases:
        with pytest.raises(wire.RejectedMessage, match=match) as info:
            wire.decode_worker(bad, peer="worker w1 (tcp://h:7100)")
        assert str(info.value).startswith("worker message from worker w1 (tcp://h:7100)")
        assert "\n" not in str(info.value)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), min_size=0, max_size=6))
def test_worker_decoder_never_crashes(parts):
    try:
        wire.decode_worker([wire.PROTOCOL, b"W", *parts])
    except wire.RejectedMessage:
        pass


@settings(max_examples=200, deadline=None)
@given(node=st.integers(-1, 2 ** 31 - 1), pid=st.integers(0, 2 ** 31 - 1),
       rc=st.integers(-2 ** 31, 2 ** 31 - 1), error=st.none() | st.text(max_size=40))
def test_exit_notices_round_trip_whatever_their_values(node, pid, rc, error):
    msg = Exited(node, pid, rc, error)
    assert wire.decode_worker(msg.to_wire()) == msg


def test_an_optional_field_left_out_is_not_sent_and_comes_back_as_its_default():
    header = msgpack.unpackb(Spawned(3, 99).to_wire()[2])
    assert header == {"v": wire.WORKER_SCHEMA_VERSION, "kind": "spawned", "node": 3, "pid": 99,
                      "attempt": 0}
    assert msgpack.unpackb(Close().to_wire()[2]) == {"v": wire.WORKER_SCHEMA_VERSION,
                                                      "kind": "close"}
    assert wire.decode_worker(Close().to_wire()).reason is None


def test_a_schema_refuses_two_classes_of_one_kind_and_foreign_messages():
    from dataclasses import dataclass
    from typing import ClassVar

    @dataclass(frozen=True)
    class Ping(TypedMessage):
        kind: ClassVar[str] = "ping"
        n: int = required((int, 0, 9))
        note: str | None = optional((str, 4))

    @dataclass(frozen=True)
    class Pong(TypedMessage):
        kind: ClassVar[str] = "ping"

    with pytest.raises(ValueError, match="share a kind"):
        Schema("test", 1, (Ping, Pong))
    schema = Schema("test", 1, (Ping,))
    assert schema.parse(schema.header(Ping(3, "ab"))) == Ping(3, "ab")
    with pytest.raises(ValueError, match="Hello is not a test message"):
        schema.header(Hello("r"))
    with pytest.raises(ValueError, match="note has 5 characters, limit 4"):
        schema.header(Ping(1, "abcde"))
