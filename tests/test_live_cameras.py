"""Live cameras: the camera message schema, the frame assembler (a pure state machine, no
sockets, time passed in), and runs over the live source on 127.0.0.1 fed by `replay`."""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ring_scene_toml
from distmocap.cli import main
from distmocap.errors import ConfigError, FormatError
from distmocap.io import camera_stream as cs
from distmocap.runtime.assembly import (AssembledFrame, CameraBack, CameraSilent,
                                        FrameAssembler, Refused, StreamEnded)

CAMS = ("a", "b", "c")


def frame_msg(camera, frame, uv=((1.0, 2.0),)):
    return cs.decode(cs.encode_frame(camera, frame, frame / 100.0, np.array(uv, float)))


def end_msg(camera, frames=0):
    return cs.decode(cs.encode_end(camera, frames))


def of(kind, actions):
    return [a for a in actions if isinstance(a, kind)]


# --------------------------------------------------------------------------------------------
# the schema
# --------------------------------------------------------------------------------------------


def test_camera_message_round_trip():
    uv = np.array([[1.5, 2.5], [100.25, 7.0]])
    m = cs.decode(cs.encode_frame("cam_1", 12, 0.12, uv, size=[3.0, 4.0],
                                  intensity=[10.0, 20.0]))
    assert (m.kind, m.camera, m.frame, m.time_s) == ("frame", "cam_1", 12, 0.12)
    np.testing.assert_array_equal(m.uv, uv)
    np.testing.assert_array_equal(m.size, [3.0, 4.0])
    np.testing.assert_array_equal(m.intensity, [10.0, 20.0])
    e = cs.decode(cs.encode_end("cam_1", 13))
    assert e.is_end and e.frames == 13 and e.camera == "cam_1"
    empty = cs.decode(cs.encode_frame("cam_1", 13, 0.13, np.zeros((0, 2))))
    assert empty.uv.shape == (0, 2) and empty.size is None


def _raw(**over):
    msg = {"schema": cs.SCHEMA, "version": cs.VERSION, "kind": "frame", "camera": "cam_7",
           "frame": 5, "time_s": 0.05, "uv": np.zeros(4).tobytes()}
    msg.update(over)
    return msgpack.packb({k: v for k, v in msg.items() if v is not None}, use_bin_type=True)


@pytest.mark.parametrize("data, needles", [
    (b"\xc1garbage", ["not a msgpack message"]),
    (msgpack.packb({"schema": "other"}), ["not a distmocap.camera message"]),
    (_raw(version=2), ["camera 'cam_7'", "frame 5", "version 2", "reads version 1"]),
    (_raw(uv=b"\x00" * 20), ["camera 'cam_7'", "frame 5", "uv holds 20 bytes"]),
    (_raw(uv=[1.0, 2.0]), ["camera 'cam_7'", "frame 5", "uv must be bytes"]),
    (_raw(frame=-1), ["camera 'cam_7'", "frame must be an int >= 0"]),
    (_raw(time_s=float("nan")), ["frame 5", "time_s must be a finite number"]),
    (_raw(camera=""), ["no camera name"]),
    (_raw(kind="hello"), ["unknown kind 'hello'"]),
    (_raw(size=np.zeros(3).tobytes()), ["size holds 24 bytes, expected 16 bytes for 2"]),
])
def test_malformed_camera_messages_are_one_line_format_errors(data, needles):
    with pytest.raises(FormatError) as info:
        cs.decode(data, "tcp://127.0.0.1:1")
    text = str(info.value)
    assert "\n" not in text and text.startswith("tcp://127.0.0.1:1")
    for needle in needles:
        assert needle in text, (needle, text)


# --------------------------------------------------------------------------------------------
# the assembler
# --------------------------------------------------------------------------------------------


def test_a_frame_goes_out_when_every_camera_reported_in_rig_order():
    a = FrameAssembler(CAMS, frame_timeout_ms=50)
    assert a.message(frame_msg("c", 0, [[5, 5]]), 0.0) == []
    assert a.message(frame_msg("a", 0, [[1, 1], [2, 2]]), 0.001) == []
    (f,) = a.message(frame_msg("b", 0, []), 0.002)
    assert isinstance(f, AssembledFrame) and f.frame == 0 and f.missing == ()
    np.testing.assert_array_equal(f.cam, [0, 0, 2])
    np.testing.assert_array_equal(f.uv, [[1, 1], [2, 2], [5, 5]])
    assert f.last_s == 0.002


def test_a_late_camera_is_left_out_after_the_timeout_and_refused_when_it_comes():
    a = FrameAssembler(CAMS, frame_timeout_ms=50)
    a.message(frame_msg("a", 0), 0.0)
    a.message(frame_msg("b", 0), 0.01)
    assert a.tick(0.049) == []
    (f,) = a.tick(0.05)
    assert f.frame == 0 and f.missing == ("c",)
    (r,) = a.message(frame_msg("c", 0), 0.06)
    assert isinstance(r, Refused) and r.camera == "c" and r.reason.startswith("late")
    # its next frame is taken again
    a.message(frame_msg("a", 1), 0.07)
    a.message(frame_msg("b", 1), 0.07)
    (f1,) = a.message(frame_msg("c", 1), 0.08)
    assert f1.frame == 1 and f1.missing == ()


def test_timeouts_are_judged_at_ticks_so_a_busy_reader_loses_nothing_queued():
    a = FrameAssembler(("a", "b"), frame_timeout_ms=50)
    a.message(frame_msg("a", 0), 0.0)
    # the reader was busy for a second; b's message was queued all along
    (f,) = a.message(frame_msg("b", 0), 1.0)
    assert f.frame == 0 and f.missing == ()
    a.message(frame_msg("a", 1), 1.0)
    (f,) = a.tick(1.05)
    assert f.frame == 1 and f.missing == ("b",)


def test_a_frame_carries_its_capture_time_on_the_receivers_clock():
    # camera a's clock is 100 s ahead of the receiver's, b's 5 s behind; both deliver in 2 ms
    # at best. Frame 1's messages queue 0.3 s (a busy receiver): it was captured at 0.01 on
    # the receiver's clock, whatever the clocks say, and is 0.3 s old when it comes out
    def msg(camera, frame, stamp):
        return cs.decode(cs.encode_frame(camera, frame, stamp, np.zeros((1, 2))))

    a = FrameAssembler(("a", "b"), frame_timeout_ms=50)
    a.message(msg("a", 0, 100.0), 0.002)
    (f0,) = a.message(msg("b", 0, -5.0), 0.002)
    assert f0.capture_s == pytest.approx(0.002)
    a.message(msg("a", 1, 100.01), 0.312)
    (f1,) = a.message(msg("b", 1, -4.99), 0.313)
    assert f1.capture_s == pytest.approx(0.012)
    assert f1.last_s - f1.capture_s == pytest.approx(0.301)


def test_frames_come_out_in_order():
    a = FrameAssembler(("a", "b"), frame_timeout_ms=50)
    a.message(frame_msg("a", 0), 0.0)
    # frame 1 is complete before frame 0: it waits for frame 0
    assert a.message(frame_msg("a", 1), 0.01) == []
    assert a.message(frame_msg("b", 1), 0.01) == []
    out = a.tick(0.05)
    assert [f.frame for f in out] == [0, 1] and out[0].missing == ("b",) and out[1].missing == ()
    # a frame number nobody reported is not made up
    a.message(frame_msg("a", 3), 0.06)
    (f3,) = a.message(frame_msg("b", 3), 0.06)
    assert f3.frame == 3 and a.emitted == 3


def test_a_silent_camera_is_reported_once_not_awaited_and_its_recovery_once():
    a = FrameAssembler(("a", "b"), frame_timeout_ms=10, silent_ms=100)
    events = []
    t = 0.0
    for frame in range(30):  # b stops after frame 4
        t = frame * 0.01
        events += a.message(frame_msg("a", frame), t)
        if frame < 5:
            events += a.message(frame_msg("b", frame), t)
        events += a.tick(t + 0.005)
    silent = of(CameraSilent, events)
    assert len(silent) == 1 and silent[0].camera == "b"
    assert a.silent == ("b",)
    frames = of(AssembledFrame, events)
    assert [f.frame for f in frames] == list(range(len(frames)))
    assert all(f.missing == ("b",) for f in frames[5:])
    # once silent, b is not awaited: a's frame goes out at once
    (f,) = a.message(frame_msg("a", 30), t + 0.01)
    assert f.frame == 30 and f.missing == ("b",)
    back = a.message(frame_msg("b", 31), t + 0.02)
    assert of(CameraBack, back) == [CameraBack("b", pytest.approx(t + 0.02 - 0.04))]
    assert a.silent == ()
    assert of(AssembledFrame, a.message(frame_msg("a", 31), t + 0.02))[0].missing == ()
    assert of(CameraBack, a.tick(t + 0.03)) == []


def test_refusals_unknown_camera_malformed_repeated_and_far_out_of_order():
    a = FrameAssembler(("a", "b"), frame_timeout_ms=50, max_ahead=100)
    (r,) = a.message(frame_msg("zz", 0), 0.0)
    assert isinstance(r, Refused) and r.camera == "zz" and "unknown camera" in r.reason
    (r,) = a.malformed("uv holds 3 bytes", 0.0, "a")
    assert r == Refused("uv holds 3 bytes", "a")
    a.message(frame_msg("a", 10), 0.0)
    (r,) = a.message(frame_msg("a", 10), 0.001)
    assert "out of order or repeated" in r.reason and r.frame == 10
    (r,) = a.message(frame_msg("a", 9), 0.001)
    assert "frame 9 after frame 10" in r.reason
    (r,) = a.message(frame_msg("b", 500), 0.002)
    assert "far out of order" in r.reason and r.frame == 500
    (f,) = a.message(frame_msg("b", 10), 0.003)
    assert f.frame == 10 and f.missing == ()
    assert a.refused == 5 and not a.done


def test_the_stream_ends_when_every_camera_ended_with_the_frames_held():
    a = FrameAssembler(CAMS, frame_timeout_ms=50)
    a.message(frame_msg("a", 0), 0.0)
    a.message(frame_msg("b", 0), 0.0)
    assert a.message(end_msg("a", 1), 0.01) == []
    assert a.message(end_msg("b", 1), 0.01) == []
    a.message(frame_msg("c", 1), 0.02)  # frame 0 complete now that a and b ended? c lacks it
    out = a.message(end_msg("c", 1), 0.03)
    frames, ends = of(AssembledFrame, out), of(StreamEnded, out)
    assert [f.frame for f in frames] == [0, 1]
    assert frames[0].missing == ("c",) and frames[1].missing == ("a", "b")
    assert ends == [StreamEnded(("a", "b", "c"), ())] and a.done
    (r,) = a.message(frame_msg("a", 2), 0.04)
    assert "ended" in r.reason


def test_the_stream_ends_when_the_cameras_that_did_not_end_are_silent():
    a = FrameAssembler(("a", "b"), frame_timeout_ms=10, silent_ms=100)
    a.message(frame_msg("a", 0), 0.0)
    a.message(frame_msg("b", 0), 0.0)
    a.message(frame_msg("a", 1), 0.01)
    assert of(StreamEnded, a.message(end_msg("a", 2), 0.02)) == []
    out = a.tick(0.2)
    assert of(CameraSilent, out) and of(StreamEnded, out) == [StreamEnded(("a",), ("b",))]
    (f1,) = of(AssembledFrame, out)
    assert f1.frame == 1 and f1.missing == ("b",) and a.done


def test_finish_flushes_what_is_held():
    a = FrameAssembler(("a", "b"), frame_timeout_ms=1000)
    a.message(frame_msg("a", 4), 0.0)
    out = a.finish(0.01)
    assert [f.frame for f in of(AssembledFrame, out)] == [4] and a.done
    assert of(StreamEnded, out) == [StreamEnded((), ("a", "b"))]


# --------------------------------------------------------------------------------------------
# runs over the live source, on 127.0.0.1
# --------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from distmocap.io.calibration import read_calibration
    from distmocap.jobs import plan_for
    from distmocap.config import load_toml
    from distmocap.scene.scenarios import parse_scene_config, write_scene

    d = tmp_path_factory.mktemp("live")
    (d / "scene.toml").write_text(ring_scene_toml(frames=30, noise_px=0.3))
    write_scene(parse_scene_config(load_toml(d / "scene.toml"), "scene"), d)
    rig = read_calibration(d / "calibration.toml")
    return d, rig, plan_for(rig)


def _file_run(capture, mode, out, params=None):
    from distmocap.jobs import reconstruct_capture
    from distmocap.reconstruct.params import ReconstructionParams
    d, rig, plan = capture
    return reconstruct_capture(mode, rig, d / "centroids.csv", out,
                               params or ReconstructionParams(), plan, progress=False).summary


def _live_run(capture, mode, out, endpoint, senders, sources=None, **live):
    """Reconstruct a live run fed by the threads `senders`; `sources`, when a list, gets the
    `LiveSource` (a sender may watch its stats)."""
    from distmocap.jobs import reconstruct_capture
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.runtime.cameras import LiveConfig, LiveSource
    d, rig, plan = capture
    with LiveSource(LiveConfig(source=endpoint, **live), rig.names) as src:
        if sources is not None:
            sources.append(src)
        threads = [threading.Thread(target=s, daemon=True) for s in senders]
        for t in threads:
            t.start()
        done = reconstruct_capture(mode, rig, src, out, ReconstructionParams(), plan,
                                   progress=False)
        for t in threads:
            t.join(10)
    return done.summary


def _rows(path):
    return [line.split(",") for line in path.read_text().splitlines()[1:]]


@pytest.mark.parametrize("mode", ["centralized", "tree", "distributed"])
def test_a_replayed_capture_gives_the_points_of_the_file(capture, tmp_path, mode):
    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    file_sum = _file_run(capture, mode, tmp_path / "file.csv")
    # no frame dropped for its age: the frames a rate-0 replay queues while the run starts are
    # all there at once, and on a slow machine their reconstruction takes longer than the
    # default max_latency_ms (they would be dropped, by design)
    live_sum = _live_run(capture, mode, tmp_path / "live.csv", endpoint,
                         [lambda: replay(d / "centroids.csv", rig, endpoint, 0.0)],
                         frame_timeout_ms=5000, max_latency_ms=600000)
    assert (tmp_path / "live.csv").read_bytes() == (tmp_path / "file.csv").read_bytes()
    live_log, file_log = _rows(tmp_path / "live.frames.csv"), _rows(tmp_path / "file.frames.csv")
    assert [r[:4] + r[5:] for r in live_log] == [r[:4] + r[5:] for r in file_log]
    assert live_sum.ok == file_sum.ok == 30
    v = live_sum.live
    assert v["frames"] == 30 and v["incomplete_frames"] == 0 and v["refused"] == 0
    assert v["ended_by"] == "end of stream" and v["messages"] == 30 * len(rig) + len(rig)
    assert live_sum.live["latency_ms"]["p95"] >= live_sum.live["latency_ms"]["p50"] > 0
    assert "live cameras on" in live_sum.format() and "p95" in live_sum.format()


KILLED_SENDER = textwrap.dedent("""
    import sys, time, zmq, numpy as np
    from distmocap.io import camera_stream as cs
    endpoint, camera = sys.argv[1], sys.argv[2]
    sock = zmq.Context().socket(zmq.PUSH)
    sock.connect(endpoint)
    for frame in range(1000):
        sock.send(cs.encode_frame(camera, frame, frame / 50, np.zeros((0, 2))))
        print(frame, flush=True)
        time.sleep(0.02)
""")


def test_a_killed_camera_sender_leaves_its_camera_missing_and_the_run_goes_on(capture,
                                                                              tmp_path):
    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    victim = rig.names[3]
    others = [n for n in rig.names if n != victim]
    proc = subprocess.Popen([sys.executable, "-c", KILLED_SENDER, endpoint, victim],
                            stdout=subprocess.PIPE, text=True)

    def kill_after_a_few_frames():
        for line in proc.stdout:
            if int(line) >= 5:
                break
        proc.kill()
        proc.wait()

    try:
        def play():
            time.sleep(0.3)  # the victim is under way
            replay(d / "centroids.csv", rig, endpoint, 50.0, others)

        summary = _live_run(capture, "centralized", tmp_path / "live.csv", endpoint,
                            [kill_after_a_few_frames, play], frame_timeout_ms=60,
                            silent_ms=300, max_latency_ms=600000)
    finally:
        proc.kill()
        proc.wait()
    assert summary.frames == 30 and summary.lost == 0 and summary.ok == 30
    log = _rows(tmp_path / "live.frames.csv")
    missing = [r for r in log if r[5] == f"cameras missing: {victim}"]
    assert missing and all(r[1] == "ok" for r in log)
    assert int(log[-1][0]) == 29 and log[-1][5] == f"cameras missing: {victim}"
    assert summary.live["silent"] == [victim]
    assert summary.live["ended_by"] == "end of stream"


def test_ctrl_c_ends_a_live_run_cleanly_with_the_frames_received(capture, tmp_path):
    import os
    import signal

    from distmocap import interrupt
    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    stop = threading.Event()
    sources = []
    # imports and compiled kernels loaded first: then the run loop starts within the replay
    _file_run(capture, "centralized", tmp_path / "warm.csv")

    def ctrl_c():
        # Ctrl-C once the run loop has taken 3 frames from the source, after the camera
        # error's (a signal before the loop runs is an `Interrupted`, as in any command)
        from distmocap.reconstruct.camera_error import AUTO_FRAMES
        deadline = time.monotonic() + 60
        while ((not sources or sources[0].stats["frames"] < AUTO_FRAMES + 3)
               and time.monotonic() < deadline):
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGINT)

    old = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    interrupt.install()
    try:
        summary = _live_run(capture, "centralized", tmp_path / "live.csv", endpoint,
                            [lambda: replay(d / "centroids.csv", rig, endpoint, 10.0,
                                            stop=stop), ctrl_c], sources,
                            frame_timeout_ms=1000, max_latency_ms=600000)
    finally:
        stop.set()
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])
    assert summary.live["ended_by"] == "SIGINT"
    assert 3 <= summary.frames < 30 and summary.lost == 0
    log = _rows(tmp_path / "live.frames.csv")
    assert len(log) == summary.frames and (tmp_path / "live.csv").is_file()


def test_on_ctrl_c_the_frames_queued_in_the_socket_are_still_yielded():
    # they arrived before the signal: "the frames received are reconstructed" includes them
    import os
    import signal

    import zmq

    from distmocap import interrupt
    from distmocap.runtime.cameras import LiveConfig, LiveSource
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    names = ["a", "b"]
    old = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    interrupt.install()
    ctx = zmq.Context()
    try:
        with LiveSource(LiveConfig(source=endpoint, max_latency_ms=600000), names) as src:
            push = ctx.socket(zmq.PUSH)
            push.linger = 0
            push.connect(endpoint)
            for frame in range(5):
                for n in names:
                    push.send(cs.encode_frame(n, frame, frame / 100.0, np.ones((1, 2))))
            time.sleep(0.5)  # delivered into the source's socket, none read yet
            with interrupt.deferred():
                os.kill(os.getpid(), signal.SIGINT)  # noted, taken by the source
                frames = [f.frame for f in src]
    finally:
        ctx.destroy(linger=0)
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])
    assert frames == [0, 1, 2, 3, 4] and src.stats["ended_by"] == "SIGINT"


def test_beyond_loopback_the_source_needs_keys_or_insecure(capture):
    from distmocap.runtime.cameras import LiveConfig, LiveSource
    _, rig, _ = capture
    with pytest.raises(ConfigError, match="listens beyond loopback.*capture.insecure"):
        LiveSource(LiveConfig(source="tcp://0.0.0.0:7399"), rig.names)
    with pytest.raises(ConfigError, match="capture.secret_key needs capture.authorized"):
        LiveSource(LiveConfig(source="tcp://0.0.0.0:7399", secret_key="x"), rig.names)


def test_curve_keys_admit_an_authorized_camera(capture, tmp_path):
    from distmocap.runtime.replay import replay
    from distmocap.runtime.keys import make_keys
    d, rig, _ = capture
    make_keys("run", tmp_path / "keys")
    (tmp_path / "cams").mkdir()
    make_keys("camera", tmp_path / "cams")
    port = free_port()
    endpoint = f"tcp://127.0.0.1:{port}"
    summary = _live_run(capture, "centralized", tmp_path / "live.csv", endpoint,
                        [lambda: replay(d / "centroids.csv", rig, endpoint, 0.0,
                                        secret_key=tmp_path / "cams" / "camera.key_secret",
                                        server_key=tmp_path / "keys" / "run.key")],
                        frame_timeout_ms=5000, secret_key=str(tmp_path / "keys/run.key_secret"),
                        authorized=str(tmp_path / "cams"))
    assert summary.ok == 30 and summary.live["incomplete_frames"] == 0


def test_cli_reconstruct_listen_cameras(capture, tmp_path):
    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "cli.csv"
    t = threading.Thread(target=lambda: replay(d / "centroids.csv", rig, endpoint, 200.0),
                         daemon=True)
    t.start()
    r = CliRunner().invoke(main, ["reconstruct", "--calibration", str(d / "calibration.toml"),
                                  "--listen-cameras", endpoint, "--out", str(out)])
    t.join(10)
    assert r.exit_code == 0, (r.output, r.exception)
    assert "ended by end of stream" in r.stdout and "frames: 30 (ok 30" in r.stdout
    both = CliRunner().invoke(main, ["reconstruct", "--calibration", str(d / "calibration.toml"),
                                     "--out", str(out)])
    assert both.exit_code == 2 and "Missing option '--centroids'" in both.stderr
    both = CliRunner().invoke(main, ["reconstruct", "--calibration", str(d / "calibration.toml"),
                                     "--out", str(out), "--centroids", str(d / "centroids.csv"),
                                     "--listen-cameras", endpoint])
    assert both.exit_code == 1 and "not both" in both.stderr


def test_run_config_capture_source_and_listen_cameras(capture, tmp_path):
    import json

    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    port = free_port()
    cfg = tmp_path / "live.toml"
    cfg.write_text(f"""
[run]
out_dir = "{tmp_path / 'out'}"
[capture]
calibration = "{d / 'calibration.toml'}"
truth = "{d / 'truth.csv'}"
source = "tcp://127.0.0.1:{port}"
frame_timeout_ms = 5000
""")
    t = threading.Thread(target=lambda: replay(d / "centroids.csv", rig,
                                               f"tcp://127.0.0.1:{port}", 0.0), daemon=True)
    t.start()
    r = CliRunner().invoke(main, ["run", "--config", str(cfg), "--quiet"])
    t.join(10)
    assert r.exit_code == 0, (r.output, r.exception)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["reconstruction"]["live"]["frames"] == 30
    assert summary["evaluation"]["found"] > 0
    # --listen-cameras overrides the capture's input; both inputs or none: one line
    port2 = free_port()
    t = threading.Thread(target=lambda: replay(d / "centroids.csv", rig,
                                               f"tcp://127.0.0.1:{port2}", 0.0), daemon=True)
    t.start()
    r = CliRunner().invoke(main, ["run", "--config", str(cfg), "--quiet", "--listen-cameras",
                                  f"tcp://127.0.0.1:{port2}"])
    t.join(10)
    assert r.exit_code == 0, (r.output, r.exception)
    assert f"listening for the cameras on tcp://127.0.0.1:{port2}" in r.stdout
    cfg.write_text(cfg.read_text() + f'centroids = "{d / "centroids.csv"}"\n')
    r = CliRunner().invoke(main, ["run", "--config", str(cfg), "--quiet"])
    assert r.exit_code == 1 and "centroids (a file) or source" in r.stderr, r.output


def test_cli_replay_sends_every_camera_then_its_end(capture):
    from distmocap.runtime.cameras import LiveConfig, LiveSource
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    got = []
    with LiveSource(LiveConfig(source=endpoint, frame_timeout_ms=5000, silent_ms=500),
                    rig.names) as src:
        t = threading.Thread(target=lambda: got.extend(src), daemon=True)
        t.start()
        r = CliRunner().invoke(main, ["replay", "--centroids", str(d / "centroids.csv"),
                                      "--calibration", str(d / "calibration.toml"),
                                      "--to", endpoint, "--cameras",
                                      ",".join(rig.names[:4])])
        t.join(20)
        assert not t.is_alive()
    assert r.exit_code == 0, r.output
    assert "replayed 30 frames of 4 cameras" in r.stdout
    assert [f.frame for f in got] == list(range(30))
    assert all(f.missing == tuple(rig.names[4:]) for f in got)
    assert src.stats["silent"] == list(rig.names[4:])


def test_a_live_run_refuses_bad_messages_in_one_line_each_and_goes_on(capture, tmp_path,
                                                                      caplog):
    import zmq

    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"

    def bad_sender():
        ctx = zmq.Context()
        sock = ctx.socket(zmq.PUSH)
        sock.connect(endpoint)
        for data in (b"\xc1junk", cs.encode_frame("stranger", 0, 0.0, np.zeros((1, 2))),
                     cs.encode_frame("stranger", 1, 0.0, np.zeros((1, 2))),
                     _raw(camera=rig.names[0], version=9)):
            sock.send(data)
        sock.close(linger=1000)
        ctx.term()
        replay(d / "centroids.csv", rig, endpoint, 0.0)

    with caplog.at_level("WARNING", logger="distmocap.runtime.cameras"):
        summary = _live_run(capture, "centralized", tmp_path / "live.csv", endpoint,
                            [bad_sender], frame_timeout_ms=5000)
    assert summary.ok == 30 and summary.live["refused"] == 4
    refused = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert any("not a msgpack message" in m for m in refused)
    assert any("camera 'stranger'" in m and "unknown camera" in m for m in refused)
    assert any("version 9" in m for m in refused)
    assert sum("stranger" in m and "unknown camera" in m for m in refused) == 1  # then counted
    assert all("\n" not in m for m in refused)


def test_frames_older_than_max_latency_are_dropped_and_every_frame_accounted_for(capture):
    # cameras at 100 Hz, a reader that takes 40 ms a frame: without a bound the latency grows
    # by 30 ms a frame; with max_latency_ms = 150 the old frames are dropped, the ones handed
    # over are recent, and every frame comes out once, handed over or dropped
    from distmocap.runtime.cameras import DroppedFrame, LiveConfig, LiveSource
    from distmocap.runtime.replay import replay
    d, rig, _ = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    got, ages = [], []
    with LiveSource(LiveConfig(source=endpoint, max_latency_ms=150, frame_timeout_ms=1000),
                    rig.names) as src:
        t = threading.Thread(target=replay, args=(d / "centroids.csv", rig, endpoint, 100.0),
                             daemon=True)
        t.start()
        for item in src:
            got.append(item)
            if not isinstance(item, DroppedFrame):
                ages.append(time.monotonic() - item.capture_s)
                time.sleep(0.04)
        t.join(10)
        summary = src.summary()
    assert [item.frame for item in got] == list(range(30))
    dropped = [item for item in got if isinstance(item, DroppedFrame)]
    assert dropped and summary["dropped"] == len(dropped) < 30
    assert all("max_latency_ms 150" in item.reason for item in dropped)
    assert max(ages) < 0.15 + 0.05


def test_a_run_logs_the_frames_a_live_source_dropped_as_lost(capture, tmp_path):
    from distmocap.io.centroids import iter_centroids
    from distmocap.jobs import reconstruct_capture
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.runtime.cameras import DroppedFrame
    d, rig, plan = capture

    class Source:
        def __init__(self):
            self.items = []
            for cf in iter_centroids(d / "centroids.csv", rig):
                self.items.append(DroppedFrame(cf.frame, "dropped: too old") if cf.frame % 4 == 1
                                  else AssembledFrame(cf.frame, cf.cam, cf.uv, (), 0.0, 0.0))

        def __iter__(self):
            return iter(self.items)

        def first_frames(self, count):
            return [i for i in self.items if isinstance(i, AssembledFrame)][:count]

        def summary(self):
            return {"dropped": 8}

    for mode in ("centralized", "distributed"):
        out = tmp_path / f"{mode}.csv"
        summary = reconstruct_capture(mode, rig, Source(), out, ReconstructionParams(), plan,
                                      progress=False).summary
        log = _rows(out.with_name(f"{mode}.frames.csv"))
        assert [int(r[0]) for r in log] == list(range(30))
        lost = [int(r[0]) for r in log if r[1] == "lost"]
        assert lost == [f for f in range(30) if f % 4 == 1]
        assert all(r[5] == "dropped: too old" for r in log if r[1] == "lost")
        assert summary.lost == len(lost) and summary.ok == 30 - len(lost)


def test_max_latency_ms_needs_live_cameras(capture, tmp_path):
    d, _, _ = capture
    r = CliRunner().invoke(main, ["reconstruct", "--calibration", str(d / "calibration.toml"),
                                  "--centroids", str(d / "centroids.csv"), "--out",
                                  str(tmp_path / "x.csv"), "--max-latency-ms", "200"])
    assert r.exit_code == 1 and "--max-latency-ms goes with --listen-cameras" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output
    cfg = tmp_path / "file.toml"
    cfg.write_text(f"""
[run]
out_dir = "{tmp_path / 'out'}"
[capture]
calibration = "{d / 'calibration.toml'}"
centroids = "{d / 'centroids.csv'}"
""")
    r = CliRunner().invoke(main, ["run", "--config", str(cfg), "--quiet", "--max-latency-ms",
                                  "200"])
    assert r.exit_code == 1 and "reads no live cameras" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output


PAUSING_SENDER = textwrap.dedent("""
    import sys, time, zmq
    from distmocap.io import camera_stream as cs
    from distmocap.io.calibration import read_calibration
    from distmocap.io.centroids import iter_centroids
    folder, endpoint, pause = sys.argv[1], sys.argv[2], float(sys.argv[3])
    paused = sys.argv[4] if len(sys.argv) > 4 else None  # a file made when the pause starts
    rig = read_calibration(folder + "/calibration.toml")
    ctx = zmq.Context()
    socks = {n: ctx.socket(zmq.PUSH) for n in rig.names}
    for s in socks.values():
        s.linger = 10000
        s.connect(endpoint)
    t0 = time.monotonic()
    for cf in iter_centroids(folder + "/centroids.csv", rig):
        if cf.frame == 10:
            if paused:
                open(paused, "w").close()
            time.sleep(pause)  # every camera silent: between two takes
        for i, n in enumerate(rig.names):
            socks[n].send(cs.encode_frame(n, cf.frame, time.monotonic() - t0,
                                          cf.uv[cf.cam == i]))
        time.sleep(0.01)
    for n, s in socks.items():
        s.send(cs.encode_end(n, 30))
        s.close()  # linger: what is queued is delivered first
    ctx.term()
""")


def test_a_distributed_live_run_outlives_a_pause_of_its_cameras(capture, tmp_path):
    # the cameras fall silent for longer than the nodes wait for their coordinator (1 s here):
    # the coordinator keeps serving its sockets while the source has no frame (before, it
    # waited in the source, and every node exited after coordinator_timeout_s)
    from distmocap.jobs import reconstruct_capture
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.runtime.cameras import LiveConfig, LiveSource
    from distmocap.runtime.config import RuntimeConfig
    d, rig, plan = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    runtime = RuntimeConfig(coordinator_timeout_s=1.0, max_restarts=0)
    with LiveSource(LiveConfig(source=endpoint, frame_timeout_ms=500, silent_ms=20000,
                               max_latency_ms=600000), rig.names) as src:
        # the runtime starts in 1.5-5 s here (after the first frames): the pause outlasts it
        proc = subprocess.Popen([sys.executable, "-c", PAUSING_SENDER, str(d), endpoint, "8"])
        try:
            done = reconstruct_capture("distributed", rig, src, tmp_path / "live.csv",
                                       ReconstructionParams(), plan, runtime, progress=False)
        finally:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0
    assert done.failure is None and done.summary.ok == 30 and done.summary.lost == 0
    # the tree's points of the file (row order and the last bits depend on the batching)
    _file_run(capture, "tree", tmp_path / "file.csv")

    def points(path):
        return sorted((int(r[0]), *(round(float(v), 6) for v in r[1:4]), int(r[4]))
                      for r in _rows(path))
    assert points(tmp_path / "live.csv") == points(tmp_path / "file.csv")


def test_ctrl_c_ends_a_distributed_live_run_cleanly(capture, tmp_path):
    # SIGINT while the cameras pause: the live source takes it and ends the stream; the
    # coordinator does not raise it, so the run commits the frames received
    import os
    import signal

    from distmocap import interrupt
    from distmocap.jobs import reconstruct_capture
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.runtime.cameras import LiveConfig, LiveSource
    d, rig, plan = capture
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    old = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    interrupt.install()
    paused = tmp_path / "paused"
    proc = subprocess.Popen([sys.executable, "-c", PAUSING_SENDER, str(d), endpoint, "30",
                             str(paused)])
    try:
        with LiveSource(LiveConfig(source=endpoint, frame_timeout_ms=500, silent_ms=60000,
                                   max_latency_ms=600000), rig.names) as src:
            def ctrl_c():
                # the cameras pause after 10 frames (on a loaded machine the runtime may still
                # be starting: the source still holds the 10 frames in its socket)
                deadline = time.monotonic() + 60
                while not paused.exists() and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(1.0)
                os.kill(os.getpid(), signal.SIGINT)
            threading.Thread(target=ctrl_c, daemon=True).start()
            done = reconstruct_capture("distributed", rig, src, tmp_path / "live.csv",
                                       ReconstructionParams(), plan, progress=False)
    finally:
        proc.kill()
        proc.wait()
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])
    summary = done.summary
    assert done.failure is None and summary.live["ended_by"] == "SIGINT"
    assert summary.frames == summary.ok == 10 and summary.lost == 0
    assert len(_rows(tmp_path / "live.frames.csv")) == 10 and (tmp_path / "live.csv").is_file()
