"""The live points stream: a subscriber gets every frame of a run, in order, as written; a slow
subscriber never slows the run (its frames dropped and counted); beyond loopback only with keys."""

from __future__ import annotations

import socket
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ring_scene_toml
from distmocap.cli import EXIT_USER_ERROR, main
from distmocap.errors import FormatError
from distmocap.io import live
from distmocap.io.recon import ReconFrame, iter_recon
from distmocap.runtime.keys import make_keys

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import subscribe  # scripts/subscribe.py  # noqa: E402


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    d = tmp_path_factory.mktemp("publish")
    (d / "scene.toml").write_text(ring_scene_toml(frames=12, cameras=8, people=1,
                                                  noise_px=0.2))
    assert invoke("generate", "--config", d / "scene.toml", "--out", d).exit_code == 0
    return d


class Listener:
    """A subscriber on a thread (scripts/subscribe.py's loop), started before the run."""

    def __init__(self, endpoint, **kw):
        self.frames, self.counts = [], None
        connected = threading.Event()
        self.thread = threading.Thread(
            target=lambda: setattr(self, "counts", subscribe.subscribe(
                endpoint, self.frames.append, timeout_s=60, ready=connected.set, **kw)),
            daemon=True)
        self.thread.start()
        assert connected.wait(10)

    def join(self):
        self.thread.join(70)
        assert not self.thread.is_alive()
        return self.counts


def reconstruct(capture, out, config_text="", *extra):
    cfg = out.with_suffix(".toml")
    cfg.write_text(config_text)
    return invoke("reconstruct", "--calibration", capture / "calibration.toml", "--centroids",
                  capture / "centroids.csv", "--out", out, "--config", cfg, "--json", *extra)


@pytest.mark.parametrize("track", [False, True], ids=["points", "tracked"])
def test_a_subscriber_gets_every_frame_as_written(capture, tmp_path, track):
    endpoint = free_endpoint()
    listener = Listener(endpoint)
    out = tmp_path / "r.csv"
    r = reconstruct(capture, out, "[output]\nwait_subscribers = 1\n", "--publish", endpoint,
                    *(["--track"] if track else []))
    assert r.exit_code == 0, r.output
    counts = listener.join()
    written = list(iter_recon(out))
    assert counts == {"received": len(written), "missed_here": 0, "ended": True,
                      "sent": len(written), "dropped": 0}
    assert [m["frame"] for m in listener.frames] == [f.frame for f in written] == list(range(12))
    for msg, rec in zip(listener.frames, written):
        np.testing.assert_allclose(msg["points"], rec.X, atol=1e-6)  # the CSV holds 1e-6 m
        assert msg["n_rays"] == rec.n_rays.tolist()
        assert msg["time_s"] == pytest.approx(rec.frame / 100.0)
        assert [tuple(c) for c in msg["cameras"]] == list(rec.cameras)
        assert ("track" in msg) == track
        if track:
            assert msg["track"] == rec.track.tolist()
    import json
    assert json.loads(r.stdout)["publish"] == {"endpoint": endpoint, "frames": 12, "dropped": 0}


def test_a_subscriber_that_never_reads_slows_nothing_and_its_frames_are_counted():
    import time

    import zmq

    from distmocap.runtime.publish import PointsPublisher, PublishConfig
    endpoint = free_endpoint()
    ctx = zmq.Context()
    stuck = ctx.socket(zmq.SUB)
    stuck.rcvhwm = 1
    stuck.setsockopt(zmq.RCVBUF, 4096)
    stuck.setsockopt(zmq.SUBSCRIBE, b"")
    stuck.connect(endpoint)
    rng = np.random.default_rng(0)
    frames = [ReconFrame(f, rng.normal(size=(2000, 3)), np.full(2000, 5), np.zeros(2000))
              for f in range(200)]  # about 100 kB a message: far beyond the socket buffers
    try:
        pub = PointsPublisher(PublishConfig(publish=endpoint, hwm=1, wait_subscribers=1), 100.0)
        t0 = time.monotonic()
        for f in frames:
            pub.write(f)
        took = time.monotonic() - t0
        pub.close()
        assert pub.frames + pub.dropped == 200 and pub.dropped > 100
        assert took < 20.0  # never waited for the subscriber (encoding alone takes seconds)
        # what the stuck subscriber reads at last: the frames sent, with gaps where dropped
        seqs = []
        while stuck.poll(500):
            seqs.append(live.decode(stuck.recv())["seq"])
        assert seqs == sorted(seqs) and len(seqs) <= pub.frames + 1
        assert len(seqs) < 200
    finally:
        stuck.close(linger=0)
        ctx.term()


def test_publishing_beyond_loopback_needs_keys(capture, tmp_path):
    r = reconstruct(capture, tmp_path / "r.csv", "", "--publish", "tcp://0.0.0.0:7299")
    assert r.exit_code == EXIT_USER_ERROR
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "beyond loopback" in lines[0] and "secret_key" in lines[0]
    assert not (tmp_path / "r.csv").exists()


def test_with_keys_only_an_authorized_subscriber_reads(capture, tmp_path):
    make_keys("publisher", tmp_path / "keys")
    make_keys("viewer", tmp_path / "keys")
    make_keys("stranger", tmp_path / "other")
    (tmp_path / "authorized").mkdir()
    (tmp_path / "authorized" / "viewer.key").write_bytes(
        (tmp_path / "keys" / "viewer.key").read_bytes())
    endpoint = free_endpoint()
    stranger = Listener(endpoint, server_key=tmp_path / "keys" / "publisher.key",
                        secret_key=tmp_path / "other" / "stranger.key_secret")
    viewer = Listener(endpoint, server_key=tmp_path / "keys" / "publisher.key",
                      secret_key=tmp_path / "keys" / "viewer.key_secret")
    cfg = (f'[output]\nsecret_key = "{tmp_path}/keys/publisher.key_secret"\n'
           f'authorized = "{tmp_path}/authorized"\nwait_subscribers = 1\n')
    r = reconstruct(capture, tmp_path / "r.csv", cfg, "--publish", endpoint)
    assert r.exit_code == 0, r.output
    assert viewer.join()["received"] == 12
    stranger.thread.join(0.5)
    assert stranger.frames == []  # its handshake never completes: nothing delivered


def test_a_message_of_another_version_or_shape_is_refused_in_one_line():
    rec = ReconFrame(3, np.zeros((2, 3)), np.array([3, 4]), np.zeros(2), (("a",), ("b",)))
    msg = live.decode(live.encode_frame(7, rec, 100.0))
    assert msg["frame"] == 3 and msg["seq"] == 7 and msg["points"].shape == (2, 3)
    bad = msgpack.unpackb(live.encode_frame(7, rec, 100.0))
    for change, needle in [({"version": 2}, "schema version 2, this distmocap reads version 1"),
                           ({"n_rays": [3]}, "n_rays holds 1 values for 2 points"),
                           ({"kind": "hello"}, "unknown kind 'hello'"),
                           ({"schema": "x"}, "not a distmocap.points message")]:
        with pytest.raises(FormatError, match=needle) as info:
            live.decode(msgpack.packb({**bad, **change}), "tcp://x")
        assert "\n" not in str(info.value)
    with pytest.raises(FormatError, match="not a msgpack message"):
        live.decode(b"\xc1garbage")


def test_run_config_output_table_holds_the_scene_and_the_stream_keys(tmp_path):
    endpoint = free_endpoint()
    cfg = tmp_path / "job.toml"
    cfg.write_text(ring_scene_toml(frames=5, cameras=8) + f'''
[output]
centroid_format = "dmcb"
publish = "{endpoint}"
wait_subscribers = 1

[run]
out_dir = "{tmp_path / 'out'}"
''')
    listener = Listener(endpoint)
    r = invoke("run", "--config", cfg, "--quiet")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "centroids.dmcb").is_file()  # the scene's key, for generate
    assert listener.join()["received"] == 5  # the stream's keys, for the job
    assert "published: 5 frames" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg.read_text().replace("wait_subscribers", "wait_subscriber"))
    r = invoke("run", "--config", bad, "--quiet")
    assert r.exit_code == EXIT_USER_ERROR and "output.wait_subscriber" in r.stderr
