"""The wire schema: round trips of every kind, every validation rule, and a fuzzed decoder.

Whatever the input, `decode` returns a valid `Message` or raises `WireError` (one line, naming
the sender when known), in bounded time and memory.
"""

from __future__ import annotations

import gc
import re
import time
import tracemalloc
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from distmocap.errors import WireError
from distmocap.reconstruct.frame import Centroids, Hypotheses
from distmocap.runtime import wire
from distmocap.runtime.wire import (
    CONTROL_KINDS,
    DEFAULT_LIMITS,
    KINDS,
    PROTOCOL,
    SCHEMA_VERSION,
    Limits,
    RejectedMessage,
    decode,
    encode_centroids,
    encode_control,
    encode_message,
    encode_node_output,
    encode_points,
    message_centroids,
    message_hypotheses,
    parts_nbytes,
)

SRC = Path(wire.__file__)
N_CAMERAS = 32


def make_centroids(rng, K, frames, n_cameras=N_CAMERAS):
    frames = np.asarray(frames)
    return Centroids(np.sort(rng.choice(frames, K)), rng.integers(0, n_cameras, K),
                     rng.uniform(0, 2048, (K, 2)), rng.permutation(10 * K + 1)[:K])


def make_hypotheses(rng, H, R, frames, n_cameras=N_CAMERAS):
    counts = rng.multinomial(R, np.ones(H) / H) if H else np.zeros(0, np.int64)
    ptr = np.concatenate([[0], np.cumsum(counts)])
    return Hypotheses(np.sort(rng.choice(np.asarray(frames), H)), rng.normal(0, 3, (H, 3)),
                      rng.uniform(0, 1.5, H), ptr, rng.integers(0, 5000, R),
                      rng.integers(0, n_cameras, R), rng.uniform(0, 2048, (R, 2)))


def as_bytes(parts):
    """What a receiver gets from ZeroMQ with copy=True."""
    return [bytes(p) for p in parts]


def header_of(parts):
    return msgpack.unpackb(parts[1], raw=False)


def with_header(parts, change):
    """`parts` with its header decoded, changed in place by `change`, and packed again."""
    header = header_of(parts)
    change(header)
    return [bytes(parts[0]), msgpack.packb(header, use_bin_type=True), *as_bytes(parts[2:])]


def rejected(parts, match, limits=DEFAULT_LIMITS):
    with pytest.raises(WireError, match=match) as info:
        decode(parts, limits)
    text = str(info.value)
    assert "\n" not in text and "decoder fault" not in text
    return info.value


SEED_RNG = np.random.default_rng(5)
CENT = make_centroids(SEED_RNG, 60, [10, 11, 12])
HYP = make_hypotheses(SEED_RNG, 15, 50, [10, 11, 12])
SAMPLES = {
    "centroids": encode_centroids(CENT, [10, 11, 12], -1, cams=range(N_CAMERAS), seq=4,
                                  t_send_ns=123),
    "node_output": encode_node_output(CENT, HYP, [10, 11, 12], 5, incomplete={11: [3, 4]}),
    "points": encode_points(HYP, [10, 11, 12], 0),
    "ready": encode_control("ready", 3, pid=4321, host="localhost"),
    "start": encode_control("start", -1),
    "stop": encode_control("stop", -1, reason="end of capture"),
    "heartbeat": encode_control("heartbeat", 2, t_echo_ns=99),
    "stats": encode_control("stats", 2, stats={"compute_s": 1.25, "parts": 7},
                            table={"frame": np.arange(4), "compute_ns": np.arange(4.0)}),
    "error": encode_control("error", 6, frames=[11], exc_type="ValueError",
                            reason="x must be (N, 2), got (3,)", traceback="line 1\nline 2"),
    "credit": encode_control("credit", -1, frames=[10, 11], credits=2),
    "lost": encode_control("lost", -1, frames=[11, 12], reason="node 4 died", cams=[2, 3],
                           lost_node=4),
}


# --- library and imports -----------------------------------------------------------------------

def test_msgpack_is_at_least_1_2_1():
    # CVE-2026-57585: older msgpack crashes when an Unpacker is reused after an error
    assert tuple(msgpack.version[:3]) >= (1, 2, 1)


def test_wire_module_boundaries():
    modules = sorted(SRC.parent.glob("*.py"))
    source = "\n".join(p.read_text(encoding="utf-8") for p in modules)
    assert not re.search(r"^\s*(import|from)\s+zmq", source, re.M)
    assert not re.search(r"^\s*(import|from)\s+(pickle|msgpack_numpy|dill)", source, re.M)
    assert "Unpacker(" not in source and not re.search(r"pickle\.\w+\(", source)
    assert source.count("msgpack.unpackb(") == 1 and "strict_map_key=True" in source
    package = SRC.parents[2]
    importers = [p.relative_to(package).as_posix() for p in package.rglob("*.py")
                 if re.search(r"^\s*(import|from)\s+msgpack", p.read_text(encoding="utf-8"), re.M)]
    # the wire between the run's processes, and the two documented streams with the world
    # outside (docs/formats.md: the live points out, the cameras' centroids in)
    assert sorted(importers) == ["io/camera_stream.py", "io/live.py", "runtime/wire/codec.py",
                                 "runtime/wire/workers.py"]
    for name in ("io/camera_stream.py", "io/live.py"):
        text = (package / name).read_text(encoding="utf-8")
        assert text.count("msgpack.unpackb(") == 1 and "strict_map_key=True" in text, name
        assert not re.search(r"Unpacker\(|ext_hook|object_hook|pickle", text), name


def test_every_kind_has_a_sample():
    assert set(SAMPLES) == set(KINDS)
    assert PROTOCOL == f"DMC/{SCHEMA_VERSION}".encode()


# --- round trips -------------------------------------------------------------------------------

def assert_centroids_equal(got: Centroids, want: Centroids):
    for name in ("frame", "cam", "uv", "gid"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b)


def assert_hypotheses_equal(got: Hypotheses, want: Hypotheses):
    for name in ("frame", "X", "rms_px", "ray_ptr", "ray_gid", "ray_cam", "ray_uv"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b)


def test_centroids_round_trip_is_exact_and_read_only(rng):
    cent = make_centroids(rng, 200, [7])
    before = time.monotonic_ns()
    parts = encode_centroids(cent, [7], -1, cams=range(N_CAMERAS), seq=17)
    after = time.monotonic_ns()
    msg = decode(as_bytes(parts))
    assert (msg.kind, msg.version, msg.node, msg.frames) == ("centroids", SCHEMA_VERSION, -1, (7,))
    assert before <= msg.t_send_ns <= after
    assert msg.fields == {"cams": tuple(range(N_CAMERAS)), "seq": 17}
    assert msg.nbytes == parts_nbytes(parts) == sum(len(bytes(p)) for p in parts)
    got = message_centroids(msg, N_CAMERAS)
    assert_centroids_equal(got, cent)
    for a in (got.frame, got.cam, got.uv, got.gid, *msg.arrays.values()):
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        got.uv[0, 0] = 1.0


def test_encode_and_decode_are_zero_copy(rng):
    cent = make_centroids(rng, 100, [1, 2])
    hyp = make_hypotheses(rng, 20, 60, [1, 2])
    parts = encode_node_output(cent, hyp, [1, 2], 9)
    names = [a["name"] for a in header_of(parts)["arrays"]]
    # encoding views the caller's arrays
    assert np.shares_memory(np.frombuffer(parts[2 + names.index("c.uv")], np.uint8), cent.uv)
    assert np.shares_memory(np.frombuffer(parts[2 + names.index("h.ray_ptr")], np.uint8),
                            hyp.ray_ptr)
    # decoding views the received parts: here the encoder's views, so the original arrays
    msg = decode(parts)
    assert np.shares_memory(msg.arrays["c.uv"], cent.uv)
    assert np.shares_memory(msg.arrays["h.ray_uv"], hyp.ray_uv)
    assert not msg.arrays["c.uv"].flags.writeable and cent.uv.flags.writeable
    # the frame structures keep the views (canonical dtypes need no conversion)
    assert np.shares_memory(message_centroids(msg).uv, cent.uv)
    assert np.shares_memory(message_hypotheses(msg).ray_gid, hyp.ray_gid)
    # bytes parts as ZeroMQ delivers them are viewed, not copied
    received = as_bytes(parts)
    msg = decode(received)
    assert np.shares_memory(msg.arrays["h.X"],
                            np.frombuffer(received[2 + names.index("h.X")], np.uint8))


def test_node_output_and_points_round_trip_a_batch(rng):
    frames = [100, 101, 102, 105]
    cent = make_centroids(rng, 300, frames)
    hyp = make_hypotheses(rng, 80, 240, frames)
    msg = decode(as_bytes(encode_node_output(cent, hyp, frames, 12, t_send_ns=5,
                                             incomplete={101: (7, 3)}, t_recv_ns=4)))
    assert (msg.kind, msg.node, msg.frames, msg.t_send_ns) == ("node_output", 12,
                                                               tuple(frames), 5)
    assert msg.fields == {"incomplete": {101: (3, 7)}, "t_recv_ns": 4}
    assert_centroids_equal(message_centroids(msg, N_CAMERAS), cent)
    assert_hypotheses_equal(message_hypotheses(msg, N_CAMERAS), hyp)

    msg = decode(as_bytes(encode_points(hyp, frames, 0, seq=3)))
    assert msg.kind == "points" and set(msg.arrays) == set(wire.HYPOTHESIS_ARRAYS)
    got = message_hypotheses(msg, N_CAMERAS)
    assert_hypotheses_equal(got, hyp)
    assert got.cameras_of(0, [f"c{i}" for i in range(N_CAMERAS)]) == \
        hyp.cameras_of(0, [f"c{i}" for i in range(N_CAMERAS)])


def test_empty_tables_round_trip():
    msg = decode(as_bytes(encode_node_output(Centroids.empty(), Hypotheses.empty(), [3], 1)))
    cent, hyp = message_centroids(msg, 4), message_hypotheses(msg, 4)
    assert len(cent) == 0 and len(hyp) == 0 and hyp.ray_ptr.tolist() == [0]
    assert cent.uv.shape == (0, 2) and hyp.X.shape == (0, 3) and hyp.ray_uv.shape == (0, 2)
    msg = decode(as_bytes(encode_centroids(Centroids.empty(), [3, 4], 2, cams=[0, 1])))
    assert len(message_centroids(msg)) == 0 and msg.fields["cams"] == (0, 1)
    # a camera that saw nothing is present: default cams are those with rows
    msg = decode(encode_centroids(Centroids.empty(), [3], 2))
    assert msg.fields["cams"] == ()


@pytest.mark.parametrize("kind", CONTROL_KINDS)
def test_control_round_trip(kind):
    parts = SAMPLES[kind]
    msg = decode(as_bytes(parts))
    header = header_of(parts)
    assert msg.kind == kind and msg.node == header["node"] and msg.frames == tuple(header["frames"])
    assert msg.t_send_ns == header["t_send_ns"]
    expected = {k: v for k, v in header.items()
                if k not in ("v", "kind", "node", "frames", "t_send_ns", "arrays")}
    expected = {k: tuple(v) if isinstance(v, list) else v for k, v in expected.items()}
    assert msg.fields == expected
    assert len(parts) == 2 + len(msg.arrays)


def test_stats_table_round_trip():
    msg = decode(as_bytes(SAMPLES["stats"]))
    assert msg.fields["stats"] == {"compute_s": 1.25, "parts": 7}
    assert msg.arrays["frame"].dtype == np.dtype("<i8")
    np.testing.assert_array_equal(msg.arrays["compute_ns"], np.arange(4.0))
    assert not msg.arrays["frame"].flags.writeable


def test_error_message_keeps_its_text():
    msg = decode(SAMPLES["error"])
    assert msg.fields == {"exc_type": "ValueError", "reason": "x must be (N, 2), got (3,)",
                          "traceback": "line 1\nline 2"}
    assert msg.frames == (11,)


def test_narrow_integer_dtypes_are_accepted_and_converted(rng):
    cent = make_centroids(rng, 50, [4, 5])
    parts = encode_message("centroids", -1, [4, 5],
                           {"c.frame": cent.frame.astype("<i4"), "c.cam": cent.cam.astype("<u2"),
                            "c.uv": cent.uv, "c.gid": cent.gid.astype("<i4")},
                           cams=range(N_CAMERAS))
    header = header_of(parts)
    assert [a["dtype"] for a in header["arrays"]] == ["<i4", "<u2", "<f8", "<i4"]
    assert parts_nbytes(parts[2:]) == 50 * (4 + 2 + 16 + 4)
    got = message_centroids(decode(as_bytes(parts)), N_CAMERAS)
    assert_centroids_equal(got, cent)
    assert not got.cam.flags.writeable and not got.frame.flags.writeable
    # an unsafe cast is refused when encoding; a safe one (big-endian floats) is done
    with pytest.raises(ValueError, match="'c.cam' has dtype int64, allowed"):
        encode_message("centroids", -1, [4], {"c.frame": cent.frame,
                                               "c.cam": cent.cam.astype(np.int64),
                                               "c.uv": cent.uv, "c.gid": cent.gid}, cams=[0])
    parts = encode_message("points", 0, [4], {
        "h.frame": [4], "h.X": np.ones((1, 3), ">f8"), "h.rms_px": [0.5], "h.ray_ptr": [0, 2],
        "h.ray_gid": [1, 2], "h.ray_cam": np.array([0, 1], np.int32),
        "h.ray_uv": np.zeros((2, 2))})
    assert header_of(parts)["arrays"][1]["dtype"] == "<f8"
    np.testing.assert_array_equal(decode(parts).arrays["h.X"], np.ones((1, 3)))


def test_zmq_frames_decode_without_copies():
    zmq = pytest.importorskip("zmq")
    parts = [zmq.Frame(bytes(p)) for p in SAMPLES["node_output"]]
    msg = decode(parts)
    assert_centroids_equal(message_centroids(msg), CENT)
    assert_hypotheses_equal(message_hypotheses(msg), HYP)


def test_other_bytes_like_parts(rng):
    parts = SAMPLES["points"]
    for convert in (bytearray, memoryview, lambda p: np.frombuffer(bytes(p), np.uint8)):
        msg = decode([convert(bytes(p)) for p in parts])
        assert_hypotheses_equal(message_hypotheses(msg), HYP)
        assert all(not a.flags.writeable for a in msg.arrays.values())
    # a part given as a float array is read as its bytes
    parts = [bytes(p) for p in parts]
    i = 2 + [a["name"] for a in header_of(parts)["arrays"]].index("h.X")
    parts[i] = HYP.X.copy()
    assert_hypotheses_equal(message_hypotheses(decode(parts)), HYP)


def test_thesis_sized_node_output_is_fast_and_compact(rng):
    frames = [40]
    cent = make_centroids(rng, 8000, frames, 256)
    hyp = make_hypotheses(rng, 2000, 15000, frames, 256)
    parts = encode_node_output(cent, hyp, frames, 3)
    payload = 8000 * (8 + 4 + 16 + 8) + 2000 * (8 + 24 + 8) + 2001 * 8 + 15000 * (8 + 4 + 16)
    assert parts_nbytes(parts[2:]) == payload
    assert len(parts[1]) < 600 and len(PROTOCOL) + len(parts[1]) + payload == parts_nbytes(parts)
    best = np.inf
    for _ in range(15):
        t = time.perf_counter()
        msg = decode(encode_node_output(cent, hyp, frames, 3))
        message_centroids(msg, 256), message_hypotheses(msg, 256)
        best = min(best, time.perf_counter() - t)
    assert best < 0.005, f"encode + decode took {best * 1e6:.0f} us"


# --- protocol and version ----------------------------------------------------------------------

def test_other_protocol_version_names_the_sender():
    parts = as_bytes(SAMPLES["ready"])
    err = rejected([b"DMC/2", *parts[1:]], r"^message from node 3 rejected: speaks DMC/2, "
                   r"expected DMC/1$")
    assert isinstance(err, RejectedMessage) and err.node == 3 and err.kind is None
    rejected([b"DMC/2", b"\xc1garbage"], r"^message rejected: speaks DMC/2, expected DMC/1")
    rejected([b"GET / HTTP/1.1", parts[1]], r"unknown protocol id b'GET / HTTP/1.1'")
    rejected([b"DMC/1\x00", parts[1]], r"unknown protocol id")
    rejected([b"", parts[1]], r"unknown protocol id b''")
    err = rejected(with_header(parts, lambda h: h.update(v=2)),
                   r"^message from node 3 rejected: speaks schema v2, expected v1$")
    assert err.node == 3


# --- validation rules --------------------------------------------------------------------------

def drop(key):
    return lambda h: h.pop(key)


def put(**values):
    return lambda h: h.update(values)


HEADER_CASES = [
    ("node_output", drop("v"), r"lacks v"),
    ("node_output", drop("kind"), r"lacks kind"),
    ("node_output", drop("node"), r"lacks node"),
    ("node_output", drop("frames"), r"lacks frames"),
    ("node_output", drop("t_send_ns"), r"lacks t_send_ns"),
    ("node_output", drop("arrays"), r"lacks arrays"),
    ("centroids", drop("cams"), r"lacks cams"),
    ("stats", drop("stats"), r"lacks stats"),
    ("error", drop("exc_type"), r"lacks exc_type"),
    ("credit", drop("credits"), r"lacks credits"),
    ("node_output", put(extra=1), r"unknown header key 'extra'"),
    ("heartbeat", put(reason="x"), r"unknown header key 'reason'"),
    ("start", put(arrays=[]), r"unknown header key 'arrays'"),
    ("node_output", put(kind="bogus"), r"unknown kind 'bogus'"),
    ("node_output", put(kind=3), r"unknown kind 3"),
    ("node_output", put(node="5"), r"node must be an int"),
    ("node_output", put(node=True), r"node must be an int"),
    ("node_output", put(node=-2), r"node must be an int in \[-1,"),
    ("node_output", put(node=2 ** 40), r"node must be an int"),
    ("node_output", put(frames="10"), r"frames must be a list"),
    ("node_output", put(frames=[10.0, 11, 12]), r"frames must hold ints"),
    ("node_output", put(frames=[12, 11, 10]), r"strictly increasing"),
    ("node_output", put(frames=[10, 10, 11, 12]), r"strictly increasing"),
    ("node_output", put(frames=[-1, 10, 11, 12]), r"frames must lie in"),
    ("node_output", put(frames=[]), r"must cover at least one frame"),
    ("lost", put(frames=[]), r"must name at least one frame"),
    ("node_output", put(t_send_ns=-1), r"t_send_ns must be an int"),
    ("node_output", put(t_send_ns=1.5), r"t_send_ns must be an int"),
    ("node_output", put(seq=-1), r"seq must be an int"),
    ("node_output", put(incomplete=[[13, [1]]]), r"incomplete names frame 13"),
    ("node_output", put(incomplete=[[11, []]]), r"names no camera"),
    ("node_output", put(incomplete={"11": [1]}), r"incomplete must be a list"),
    ("node_output", put(incomplete=[[11, [2, 1]]]), r"strictly increasing"),
    ("node_output", put(incomplete=[[12, [1]], [11, [1]]]), r"strictly increasing"),
    ("centroids", put(cams=[0, 0]), r"cams must be strictly increasing"),
    ("centroids", put(cams=[-1]), r"cams must lie in"),
    ("centroids", put(cams=[0, 2 ** 16]), r"cams must lie in"),
    ("stop", put(reason=b"bytes"), r"reason must be a string"),
    ("ready", put(pid=-3), r"pid must be an int"),
    ("stats", put(stats=[1, 2]), r"stats must be a map"),
    ("stats", put(stats={"a b": 1}), r"not an identifier"),
    ("stats", put(stats={"x": float("nan")}), r"'x' = nan is not finite"),
    ("stats", put(stats={"x": float("-inf")}), r"is not finite"),
    ("stats", put(stats={"x": "1"}), r"must be a number"),
    ("stats", put(stats={"x": True}), r"must be a number"),
    ("credit", put(credits=-1), r"credits must be an int"),
    ("lost", put(lost_node="4"), r"lost_node must be an int"),
    ("node_output", put(arrays={}), r"arrays must be a list"),
]


@pytest.mark.parametrize("kind, change, match", HEADER_CASES)
def test_header_rules(kind, change, match):
    err = rejected(with_header(SAMPLES[kind], change), match)
    assert isinstance(err, RejectedMessage)


def test_errors_name_the_sender_and_kind():
    err = rejected(with_header(SAMPLES["node_output"], put(extra=1)),
                   r"^message from node 5 \(node_output\) rejected: unknown header key 'extra'$")
    assert (err.node, err.kind, err.reason) == (5, "node_output", "unknown header key 'extra'")
    rejected(with_header(SAMPLES["start"], put(extra=1)),
             r"^message from the coordinator \(start\) rejected:")
    rejected(with_header(SAMPLES["start"], put(kind="a\nb" * 50)), r"unknown kind 'a\\nb")


def spec(change_spec, name="h.X"):
    def change(h):
        for s in h["arrays"]:
            if s["name"] == name:
                change_spec(s)
    return change


ARRAY_CASES = [
    (spec(lambda s: s.update(dtype=">f8")), r"'h.X' has dtype '>f8', allowed <f8"),
    (spec(lambda s: s.update(dtype="<f4")), r"'h.X' has dtype '<f4'"),
    (spec(lambda s: s.update(dtype=8)), r"'h.X' has dtype 8"),
    (spec(lambda s: s.update(dtype="<i8"), "c.cam"), r"'c.cam' has dtype '<i8', allowed"),
    (spec(lambda s: s.update(dtype="O"), "c.gid"), r"'c.gid' has dtype 'O'"),
    (spec(lambda s: s.update(shape=[15 * 3])), r"'h.X' must have shape \(H, 3\)"),
    (spec(lambda s: s.update(shape=[15, 1, 3])), r"'h.X' must have shape \(H, 3\)"),
    (spec(lambda s: s.update(shape=[15, 9])), r"'h.X' must have shape \(H, 3\), got \[15, 9\]"),
    (spec(lambda s: s.update(shape=[15, "3"])), r"'h.X' has dimension '3'"),
    (spec(lambda s: s.update(shape=[-15, 3])), r"'h.X' has dimension -15"),
    (spec(lambda s: s.update(shape=[2 ** 40, 3])), r"'h.X' has dimension 1099511627776"),
    (spec(lambda s: s.update(shape=[16, 3])), r"'h.X' has shape \[16, 3\], inconsistent with "
                                              r"H = 15"),
    (spec(lambda s: s.update(shape=[0]), "h.ray_ptr"), r"at least 1 rows"),
    (spec(lambda s: s.update(shape="15")), r"must have shape"),
    (spec(lambda s: s.update(name="h.Y")), r"unknown array 'h.Y' in a node_output message"),
    (spec(lambda s: s.update(name="h.rms_px")), r"'h.rms_px' must have shape \(H,\)"),
    (spec(lambda s: s.pop("dtype")), r"maps of exactly name, dtype, shape"),
    (spec(lambda s: s.update(order="F")), r"maps of exactly name, dtype, shape"),
    (spec(lambda s: s.update(name=5)), r"array name must be a string"),
]


@pytest.mark.parametrize("change, match", ARRAY_CASES)
def test_array_description_rules(change, match):
    rejected(with_header(SAMPLES["node_output"], change), match)


def test_duplicate_array_name():
    parts = as_bytes(SAMPLES["points"])

    def twice(h):
        h["arrays"][1] = dict(h["arrays"][0])
    parts = with_header(parts, twice)
    parts[3] = parts[2]
    rejected(parts, r"array 'h.frame' appears twice")


def test_array_parts_must_match_the_header():
    parts = as_bytes(SAMPLES["node_output"])
    rejected(parts[:-1], r"describes 11 arrays but the message has 10 array parts")
    rejected(parts + [b""], r"describes 11 arrays but the message has 12")
    names = [a["name"] for a in header_of(parts)["arrays"]]
    i = 2 + names.index("c.uv")
    short = list(parts)
    short[i] = parts[i][:-1]
    rejected(short, r"'c.uv' of shape \[60, 2\] and dtype <f8 needs 960 bytes, its part has 959")

    def without_gid(h):
        h["arrays"] = [a for a in h["arrays"] if a["name"] != "c.gid"]
    missing = with_header(parts, without_gid)
    del missing[2 + names.index("c.gid")]
    rejected(missing, r"lacks array c.gid$")
    rejected(with_header(SAMPLES["heartbeat"], lambda h: None) + [b"x"],
             r"describes 0 arrays but the message has 1")


def test_parts_themselves():
    rejected([], r"message has 0 parts, expected at least 2")
    rejected([PROTOCOL], r"message has 1 part, expected at least 2")
    rejected(b"DMC/1", r"parts must be a list")
    rejected(None, r"parts must be a list")
    rejected([PROTOCOL, 5], r"part 1 is int, not bytes-like")
    rejected([PROTOCOL, "header"], r"part 1 is str, not bytes-like")
    rejected([PROTOCOL, np.zeros((4, 4))[:, 1]], r"part 1 is not a contiguous buffer")
    rejected([PROTOCOL] + [b""] * 40, r"message has 41 parts, limit 32")


def test_a_header_other_than_ours_packs_it_is_decoded_the_same():
    """Another encoder may pick wider msgpack formats than ``packb`` (the canonical one the
    decoder checks in C first): the same header decodes to the same message."""
    parts = as_bytes(SAMPLES["node_output"])
    header = header_of(SAMPLES["node_output"])
    assert header["node"] < 128 and header["v"] < 128
    wide = bytearray(b"\xdf" + len(header).to_bytes(4, "big"))  # map32 instead of a fixmap
    for key, value in header.items():
        wide += b"\xd9" + len(key).to_bytes(1, "big") + key.encode()  # str8, not fixstr
        wide += (b"\xd3" + value.to_bytes(8, "big", signed=True)) if type(value) is int \
            else msgpack.packb(value)  # ints as int64
    assert bytes(wide) != parts[1]
    a, b = decode(parts), decode([parts[0], bytes(wide), *parts[2:]])
    assert (a.kind, a.node, a.frames, a.t_send_ns, a.fields) == \
        (b.kind, b.node, b.frames, b.t_send_ns, b.fields)
    assert all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)


def test_header_must_be_one_msgpack_map():
    rejected([PROTOCOL, msgpack.packb([1, 2])], r"header must be a map, got list")
    rejected([PROTOCOL, b""], r"header is not valid msgpack")
    rejected([PROTOCOL, as_bytes(SAMPLES["start"])[1] + b"\x00"], r"not valid msgpack.*"
                                                                   r"ExtraData")
    rejected([PROTOCOL, b"\x81\xa1v\xa1\xff"], r"not valid msgpack.*UnicodeDecodeError")
    rejected([PROTOCOL, b"\x81\x01\x02"], r"not valid msgpack")  # int key, strict_map_key
    rejected([PROTOCOL, msgpack.packb({"v": msgpack.ExtType(5, b"x")})],
             r"extension type 5, which this protocol refuses")
    # the same key twice: other parsers may keep the first, this one would keep the last
    start = header_of(SAMPLES["start"])
    packed = msgpack.packb(start)
    twice = bytes([packed[0] + 1]) + packed[1:] + msgpack.packb("node") + msgpack.packb(4)
    rejected([PROTOCOL, twice], r"repeated key")
    # ... also inside a nested map (an array description)
    out = header_of(SAMPLES["node_output"])
    spec = msgpack.packb(out["arrays"][0])
    nested = bytes([spec[0] + 1]) + spec[1:] + msgpack.packb("dtype") + msgpack.packb("<f8")
    packed = msgpack.packb(out)
    at = packed.index(spec)
    parts = list(as_bytes(SAMPLES["node_output"]))
    parts[1] = packed[:at] + nested + packed[at + len(spec):]
    rejected(parts, r"repeated key")
    # nested deeper than msgpack packs (its re-pack check fails): judged by the schema
    rejected([PROTOCOL, b"\x81\xa1v" + b"\x91" * 700 + b"\x01"], r"speaks schema v")
    # a msgpack timestamp is not an int
    rejected(with_header(SAMPLES["start"], put(t_send_ns=msgpack.Timestamp(1, 0))),
             r"t_send_ns must be an int")


CONTENT_CASES = [
    ("c.uv", lambda a: a.__setitem__((3, 1), np.nan), r"'c.uv' holds non-finite values"),
    ("c.uv", lambda a: a.__setitem__((0, 0), np.inf), r"'c.uv' holds non-finite"),
    ("h.X", lambda a: a.__setitem__((14, 2), -np.inf), r"'h.X' holds non-finite"),
    ("h.rms_px", lambda a: a.__setitem__(0, np.nan), r"'h.rms_px' holds non-finite"),
    ("h.rms_px", lambda a: a.__setitem__(0, -0.5), r"'h.rms_px' holds negative"),
    ("h.ray_uv", lambda a: a.__setitem__((49, 0), np.nan), r"'h.ray_uv' holds non-finite"),
    ("c.cam", lambda a: a.__setitem__(5, -1), r"'c.cam' holds negative"),
    ("c.gid", lambda a: a.__setitem__(5, -7), r"'c.gid' holds negative"),
    ("h.ray_gid", lambda a: a.__setitem__(5, -7), r"'h.ray_gid' holds negative"),
    ("h.ray_cam", lambda a: a.__setitem__(0, -7), r"'h.ray_cam' holds negative"),
    ("h.ray_ptr", lambda a: a.__setitem__(0, 1), r"h.ray_ptr must be non-decreasing from 0 "
                                                 r"to 50"),
    ("h.ray_ptr", lambda a: a.__setitem__(-1, 49), r"h.ray_ptr must be non-decreasing"),
    ("h.ray_ptr", lambda a: a.__setitem__(5, a[7] + 1), r"h.ray_ptr must be non-decreasing"),
    ("c.frame", lambda a: a.__setitem__(0, 9), r"'c.frame' holds frame 9, not among"),
    ("h.frame", lambda a: a.__setitem__(-1, 13), r"'h.frame' holds frame 13, not among"),
]


def with_array(parts, name, change):
    parts = as_bytes(parts)
    names = [a["name"] for a in header_of(parts)["arrays"]]
    i = 2 + names.index(name)
    dtype = header_of(parts)["arrays"][i - 2]["dtype"]
    a = np.frombuffer(parts[i], dtype).copy()
    change(a.reshape(header_of(parts)["arrays"][i - 2]["shape"]))
    parts[i] = a.tobytes()
    return parts


@pytest.mark.parametrize("name, change, match", CONTENT_CASES)
def test_content_rules(name, change, match):
    kind = "points" if name.startswith("h.") else "node_output"
    rejected(with_array(SAMPLES[kind], name, change), match)


def test_rows_frames_within_a_sparse_batch(rng):
    frames = [3, 8, 20]
    cent = make_centroids(rng, 30, frames)
    ok = decode(encode_centroids(cent, frames, -1))
    assert set(ok.arrays["c.frame"].tolist()) <= set(frames)
    rejected(with_array(encode_centroids(cent, frames, -1), "c.frame",
                        lambda a: a.__setitem__(4, 5)), r"holds frame 5, not among")


def test_centroids_only_of_listed_cameras(rng):
    cent = make_centroids(rng, 40, [1], n_cameras=8)
    cams = sorted(set(cent.cam.tolist()))
    decode(encode_centroids(cent, [1], -1, cams=cams))
    rejected(encode_centroids(cent, [1], -1, cams=cams[1:]),
             rf"centroid of camera {cams[0]}, which is not in the message's cams")
    rejected(encode_centroids(cent, [1], -1, cams=cams[:-1]),
             rf"centroid of camera {cams[-1]}, which is not in")
    rejected(with_array(encode_centroids(cent, [1], -1, cams=cams), "c.cam",
                        lambda a: a.__setitem__(0, 2 ** 31 - 1)), r"camera 2147483647")
    # cameras with gaps: a row of a camera in a gap is found
    even = Centroids(cent.frame, cent.cam // 2 * 2, cent.uv, cent.gid)
    decode(encode_centroids(even, [1], -1, cams=[0, 2, 4, 6]))
    rejected(with_array(encode_centroids(even, [1], -1, cams=[0, 2, 4, 6]), "c.cam",
                        lambda a: a.__setitem__(7, 3)), r"centroid of camera 3, which is not")


def test_stats_table_rules():
    rejected(with_header(SAMPLES["stats"], spec(lambda s: s.update(name="Frame"), "frame")),
             r"stats column name 'Frame' is not a lowercase identifier")
    rejected(with_header(SAMPLES["stats"], spec(lambda s: s.update(dtype="<i4"), "frame")),
             r"'frame' has dtype '<i4', allowed <f8, <i8")
    columns = {"a": np.arange(3), "b": np.arange(4)}
    with pytest.raises(ValueError, match=r"'b' has shape \[4\], inconsistent with N = 3"):
        encode_control("stats", 1, stats={}, table=columns)
    header = header_of(encode_control("stats", 1, stats={}))
    header["arrays"] = [{"name": k, "dtype": "<i8", "shape": [len(v)]} for k, v in columns.items()]
    parts = [PROTOCOL, msgpack.packb(header), *(v.tobytes() for v in columns.values())]
    rejected(parts, r"'b' has shape \[4\], inconsistent with N = 3")
    parts = encode_control("stats", 1, stats={}, table={"a": np.array([1.0, np.nan])})
    rejected(parts, r"'a' holds non-finite")


def test_rig_size_is_checked_by_the_frame_views():
    msg = decode(SAMPLES["node_output"])
    message_centroids(msg, N_CAMERAS)
    message_hypotheses(msg, N_CAMERAS)
    top = int(CENT.cam.max())
    with pytest.raises(WireError, match=rf"message from node 5 \(node_output\) rejected: "
                                        rf"array 'c.cam' holds camera {top}, the rig has {top} "
                                        r"cameras$"):
        message_centroids(msg, top)
    top = int(HYP.ray_cam.max())
    with pytest.raises(WireError, match=rf"'h.ray_cam' holds camera {top}, the rig has {top}"):
        message_hypotheses(msg, top)
    with pytest.raises(WireError, match=r"header names camera 5, the rig has 5 cameras"):
        message_centroids(decode(encode_centroids(Centroids.empty(), [1], -1, cams=[0, 5])), 5)
    with pytest.raises(WireError, match=r"header names camera 4, the rig has 4"):
        message_hypotheses(decode(encode_points(Hypotheses.empty(), [10, 11], 0,
                                                incomplete={11: [4]})), 4)
    with pytest.raises(WireError, match=r"\(points\) rejected: carries no centroids"):
        message_centroids(decode(SAMPLES["points"]))
    with pytest.raises(WireError, match=r"\(centroids\) rejected: carries no hypotheses"):
        message_hypotheses(decode(SAMPLES["centroids"]))


LIMIT_CASES = [
    ("node_output", Limits(max_parts=12), r"13 parts, limit 12"),
    ("node_output", Limits(max_message_bytes=3000), r"bytes, limit 3000"),
    ("node_output", Limits(max_header_bytes=100), r"header has \d+ bytes, limit 100"),
    ("node_output", Limits(max_array_bytes=800), r"'c.uv' has 960 bytes, limit 800"),
    ("node_output", Limits(max_elements=99), r"'c.uv' has 120 elements, limit 99"),
    ("node_output", Limits(max_frames=2), r"frames has 3 entries, limit 2"),
    ("node_output", Limits(max_centroids=59), r"60 centroids, limit 59"),
    ("node_output", Limits(max_hypotheses=14), r"15 hypotheses, limit 14"),
    ("points", Limits(max_rays=49), r"50 rays, limit 49"),
    ("lost", Limits(max_cameras=3), r"cams must lie in \[0, 2\]"),
    ("error", Limits(max_text=10), r"reason has 26 characters, limit 10"),
    ("stats", Limits(max_stats=1), r"stats has 2 entries, limit 1"),
]


@pytest.mark.parametrize("kind, limits, match", LIMIT_CASES)
def test_limits(kind, limits, match):
    decode(SAMPLES[kind])
    rejected(as_bytes(SAMPLES[kind]), match, limits)


def test_limits_must_be_sane():
    with pytest.raises(ValueError, match="max_parts"):
        Limits(max_parts=1)
    with pytest.raises(ValueError, match="max_rays"):
        Limits(max_rays=-1)
    assert DEFAULT_LIMITS.max_message_bytes == 16 * 2 ** 20


def test_oversized_message_is_rejected_without_copying_it():
    big = np.zeros(5 * 2 ** 20, np.uint8).tobytes()
    tracemalloc.start()
    try:
        rejected([PROTOCOL, as_bytes(SAMPLES["start"])[1], big], r"bytes, limit 1048576",
                 Limits(max_message_bytes=2 ** 20))
        # a header claiming 2**32 items, in the msgpack array and in an array shape
        rejected([PROTOCOL, b"\x81\xa6frames\xdd\xff\xff\xff\xff"], r"not valid msgpack")
        rejected(with_header(SAMPLES["points"], spec(lambda s: s.update(shape=[2 ** 32, 3]))),
                 r"has dimension 4294967296")
        rejected(with_header(SAMPLES["points"],
                             spec(lambda s: s.update(shape=[2 ** 21]), "h.ray_gid")),
                 r"'h.ray_cam' has shape \[50\], inconsistent with R = 2097152")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2 ** 20, f"peak {peak} bytes"


# --- encoder -----------------------------------------------------------------------------------

def test_encoder_refuses_what_the_decoder_would_reject(rng):
    cent = make_centroids(rng, 10, [1])
    with pytest.raises(ValueError, match="frames must be strictly increasing"):
        encode_centroids(cent, [2, 1], 0)
    with pytest.raises(ValueError, match="node and frames must be ints"):
        encode_centroids(cent, [1.5], 0)
    with pytest.raises(ValueError, match="node and frames must be ints"):
        encode_centroids(cent, 1, 0)
    with pytest.raises(ValueError, match="must cover at least one frame"):
        encode_points(Hypotheses.empty(), [], 0)
    with pytest.raises(ValueError, match="not a control kind"):
        encode_control("points", 0)
    with pytest.raises(ValueError, match="unknown header key 'colour'"):
        encode_control("start", 0, colour="red")
    with pytest.raises(ValueError, match="lacks credits"):
        encode_control("credit", 0)
    with pytest.raises(ValueError, match="only stats messages carry a table"):
        encode_control("heartbeat", 0, table={"a": np.arange(2)})
    with pytest.raises(ValueError, match="stats 'x' = nan is not finite"):
        encode_control("stats", 0, stats={"x": np.float64("nan")})
    with pytest.raises(ValueError, match="stats value must be a number"):
        encode_control("stats", 0, stats={"x": True})
    with pytest.raises(ValueError, match="unknown kind 'nope'"):
        encode_message("nope", 0)
    with pytest.raises(ValueError, match="lacks array"):
        encode_message("points", 0, [1], {"h.X": np.zeros((0, 3))})
    # numpy scalars are plain numbers on the wire
    msg = decode(encode_control("stats", np.int64(2), frames=np.array([4, 5]),
                                stats={"n": np.int32(3), "s": np.float32(0.5)}, seq=np.int64(1)))
    assert (msg.node, msg.frames, msg.fields) == (2, (4, 5), {"stats": {"n": 3, "s": 0.5},
                                                              "seq": 1})


# --- fuzzing -----------------------------------------------------------------------------------

FUZZ = settings(max_examples=250, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
MAX_DECODE_CPU_S = 0.1  # thread CPU time: a loaded machine's scheduling does not count


def decode_or_reject(parts):
    """decode(parts): a Message or a one-line WireError, never anything else, and fast."""
    gc.disable()  # a collection of the test runner's garbage is not the decoder's time
    t = time.thread_time()
    try:
        msg = decode(parts)
        error = None
    except WireError as e:
        msg, error = None, str(e)
    finally:
        elapsed = time.thread_time() - t
        gc.enable()
    if error is not None:
        assert "\n" not in error and len(error) < 400, error
        assert "decoder fault" not in error, error
    assert elapsed < MAX_DECODE_CPU_S, f"decode took {elapsed:.3f} s of CPU"
    if msg is not None:
        assert msg.kind in KINDS and all(not a.flags.writeable for a in msg.arrays.values())
        if "c.cam" in msg.arrays:
            message_centroids(msg)
        if "h.X" in msg.arrays:
            message_hypotheses(msg)
    return msg


msgpack_scalars = (st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1)
                   | st.floats() | st.text(max_size=12) | st.binary(max_size=12)
                   | st.sampled_from(KINDS + ("c.uv", "h.X", "<f8", "<i8", "|u1")))
msgpack_values = st.recursive(
    msgpack_scalars,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(
        st.sampled_from(["name", "dtype", "shape", "v", "kind", "frames"]) | st.text(max_size=8),
        inner, max_size=6),
    max_leaves=24)
HEADER_KEYS = sorted({"v", "kind", "node", "frames", "t_send_ns", "arrays", "cams", "incomplete",
                      "seq", "t_recv_ns", "stats", "reason", "exc_type", "credits", "pid",
                      "t_echo_ns", "lost_node", "traceback", "host"})


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=40))
def test_fuzz_random_parts(parts):
    decode_or_reject(parts)


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=14), st.binary(max_size=200))
def test_fuzz_random_headers_behind_the_protocol_id(arrays, header):
    decode_or_reject([PROTOCOL, header, *arrays])


@FUZZ
@given(st.dictionaries(st.sampled_from(HEADER_KEYS) | st.text(max_size=6), msgpack_values,
                       max_size=10), st.integers(0, 12))
def test_fuzz_random_msgpack_maps_as_headers(header, n_parts):
    parts = [PROTOCOL, msgpack.packb(header, use_bin_type=True)] + [b"\x00" * 8] * n_parts
    decode_or_reject(parts)


@FUZZ
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_fuzz_mutated_valid_headers(kind, data):
    header = header_of(SAMPLES[kind])
    action = data.draw(st.sampled_from(["replace", "delete", "add", "spec"]))
    if action == "replace":
        header[data.draw(st.sampled_from(sorted(header)))] = data.draw(msgpack_values)
    elif action == "delete":
        header.pop(data.draw(st.sampled_from(sorted(header))))
    elif action == "add":
        header[data.draw(st.sampled_from(HEADER_KEYS) | st.text(max_size=6))] = \
            data.draw(msgpack_values)
    elif header.get("arrays"):
        entry = data.draw(st.sampled_from(header["arrays"]))
        key = data.draw(st.sampled_from(["name", "dtype", "shape"]))
        entry[key] = data.draw(msgpack_values | st.lists(st.integers(-3, 2 ** 33), max_size=3))
    parts = [PROTOCOL, msgpack.packb(header, use_bin_type=True), *as_bytes(SAMPLES[kind][2:])]
    decode_or_reject(parts)


@FUZZ
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_fuzz_bit_flips(kind, data):
    parts = as_bytes(SAMPLES[kind])
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(parts) - 1))
        if not parts[i]:
            continue
        b = bytearray(parts[i])
        j = data.draw(st.integers(0, len(b) - 1))
        b[j] ^= 1 << data.draw(st.integers(0, 7))
        parts[i] = bytes(b)
    decode_or_reject(parts)


@FUZZ
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_fuzz_truncations_and_extensions(kind, data):
    parts = as_bytes(SAMPLES[kind])
    action = data.draw(st.sampled_from(["truncate", "extend", "drop", "insert"]))
    i = data.draw(st.integers(0, len(parts) - 1))
    if action == "truncate":
        parts[i] = parts[i][:data.draw(st.integers(0, max(len(parts[i]) - 1, 0)))]
    elif action == "extend":
        parts[i] = parts[i] + data.draw(st.binary(min_size=1, max_size=16))
    elif action == "drop":
        del parts[i]
    else:
        parts.insert(i, data.draw(st.binary(max_size=16)))
    # every part's length is known from the header: any such change is caught
    assert decode_or_reject(parts) is None


DEEP_LIST = b"\x91" * 1020 + b"\x05"  # [[[...[5]...]]], about as deep as msgpack decodes
DEEP_MAP = b"\x81\xa1a" * 1020 + b"\x05"  # {"a": {"a": ...}}


def splice(header: dict, key: str, raw: bytes, entry=None) -> bytes:
    """msgpack bytes of `header` with the value of `key` (of header["arrays"][entry] when
    given) replaced by the raw msgpack value `raw` (too deep for msgpack's packer)."""
    marker = "\x00marker\x00"
    if entry is None:
        header = dict(header, **{key: marker})
    else:
        header = dict(header, arrays=[dict(s) for s in header["arrays"]])
        header["arrays"][entry][key] = marker
    packed = msgpack.packb(header, use_bin_type=True)
    return packed.replace(msgpack.packb(marker), raw)


@pytest.mark.parametrize("raw", [DEEP_LIST, DEEP_MAP], ids=["list", "map"])
def test_deeply_nested_values_are_rejected_cleanly(raw):
    for kind in ("node_output", "stats", "lost"):
        parts = as_bytes(SAMPLES[kind])
        header = header_of(parts)
        for key in sorted(header):
            rejected([PROTOCOL, splice(header, key, raw), *parts[2:]], r".")
        for i in range(len(header.get("arrays", []))):
            for key in ("name", "dtype", "shape"):
                rejected([PROTOCOL, splice(header, key, raw, i), *parts[2:]], r".")
        # nested inside lists whose first entries are right: [K + 1, deep] as a (K, 2) shape
        names = [spec["name"] for spec in header.get("arrays", [])]
        if "c.uv" in names:
            i = names.index("c.uv")
            bad_shape = b"\x92" + msgpack.packb(header["arrays"][i]["shape"][0] + 1) + raw
            rejected([PROTOCOL, splice(header, "shape", bad_shape, i), *parts[2:]],
                     r"'c.uv' has shape \[61, [\[{].*, inconsistent with K = 60")
        rejected([PROTOCOL, splice(header, "frames", b"\x92\x0a" + raw), *parts[2:]], r".")


def test_decoder_is_reusable_after_errors():
    # one-shot unpackb per part: an error leaves no state behind (CVE-2026-57585 was an
    # Unpacker reused after an error)
    good = as_bytes(SAMPLES["node_output"])
    for bad in ([PROTOCOL, good[1][:7]], [PROTOCOL, b"\xdd\xff\xff\xff\xff"], good[:5]):
        with pytest.raises(WireError):
            decode(bad)
        assert_hypotheses_equal(message_hypotheses(decode(good)), HYP)
