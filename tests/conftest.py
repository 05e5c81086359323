"""Shared fixtures: a seeded generator and small hand-built rigs."""

from __future__ import annotations

import os
import random
import socket
from pathlib import Path

# the test suite's node programs (fault injection), in this process and in every fork server and
# worker it starts (distmocap.runtime.node.programs.TEST_PROGRAMS_ENV); before distmocap loads
os.environ["DISTMOCAP_TEST_PROGRAMS"] = str(Path(__file__).with_name("fault_program.py"))

import numpy as np  # noqa: E402
import pytest

from distmocap.geometry.camera import Rig, look_at  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line("markers", "first: run before every other test of the session")


def pytest_collection_modifyitems(config, items):
    # the cold-cache demo (tests/test_main_job.py) first: on a fresh checkout it finds the
    # session's kernel cache cold, and what it compiles every later test loads
    items.sort(key=lambda item: item.get_closest_marker("first") is None)


@pytest.fixture
def rng():
    return np.random.default_rng(20110314)


def make_rig(positions, targets, focal_px=1000.0, size=(2048, 2048), dist=None, d_min=None,
             d_max=None, prefix="cam"):
    """A rig of pinhole cameras at `positions` looking at `targets` (both (C, 3))."""
    positions = np.asarray(positions, float)
    targets = np.asarray(targets, float)
    C = len(positions)
    R, t = look_at(positions, targets)
    K = np.array([[focal_px, 0.0, size[0] / 2], [0.0, focal_px, size[1] / 2], [0.0, 0.0, 1.0]])
    return Rig(tuple(f"{prefix}_{i:03d}" for i in range(C)), np.tile(size, (C, 1)),
               np.tile(K, (C, 1, 1)), np.zeros((C, 5)) if dist is None else np.tile(dist, (C, 1)),
               R, t, d_min, d_max)


def ring_rig(n=8, radius=4.0, height=2.5, target=(0.0, 0.0, 1.0), **kw):
    """`n` cameras on a horizontal ring around the origin, all looking at `target`."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, height)], axis=1)
    return make_rig(pos, np.tile(target, (n, 1)), **kw)


def observe(rig, X, sigma_px=0.0, rng=None):
    """Centroids (distorted pixels) of points X in every camera that sees them in its image.

    Returns cam (K,), uv (K, 2), marker (K,) and the number of views of each point (M,).
    """
    uv, depth = rig.project(X)
    w, h = rig.size[:, 0][:, None], rig.size[:, 1][:, None]
    vis = (depth > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & \
        (uv[..., 1] < h)
    cam, marker = np.nonzero(vis)
    obs = uv[cam, marker]
    if sigma_px:
        obs = obs + rng.normal(0.0, sigma_px, obs.shape)
    return cam.astype(np.int32), obs, marker, vis.sum(axis=0)


def spread_points(rng, n, lo, hi, min_sep=0.03):
    """n points uniform in a box, no two closer than min_sep (metres)."""
    pts = []
    while len(pts) < n:
        p = rng.uniform(lo, hi)
        if all(np.linalg.norm(p - q) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


@pytest.fixture
def small_rig():
    return ring_rig(8)


def ring_scene_toml(frames=3, seed=3, room_m=5.0, cameras=8, people=1,
                    motion='{ kind = "sway" }', noise_px=0.0, spurious_per_camera=None) -> str:
    """A small scene config (TOML text): a wall ring of `cameras` around a square room of
    `room_m`, `people` people with `motion`, at 100 Hz."""
    spurious = "" if spurious_per_camera is None else \
        f"spurious_per_camera = {spurious_per_camera}\n"
    return f"""\
seed = {seed}
frames = {frames}
rate_hz = 100.0

[room]
size = [{room_m}, {room_m}, 3.0]

[cameras]
focal_px = 1000.0
resolution = [2048, 2048]
d_min = 0.3

[[rigs]]
kind = "wall_ring"
count = {cameras}
height = 2.5
inset = 0.2
aim = [0.0, 0.0, 1.0]

[[subjects]]
kind = "people"
count = {people}
motion = {motion}

[detection]
noise_px = {noise_px}
{spurious}"""


def _ephemeral_start() -> int:
    """The first port of the kernel's ephemeral range (where outgoing connections take their
    local ports), 32768 where it cannot be read."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port_base(n: int, host: str = "127.0.0.1") -> int:
    """A port p such that p .. p + n - 1 are free on `host` now, below the kernel's ephemeral
    range: a port the kernel hands out (the local end of any connection made meanwhile, by
    the workers, the nodes or zmq) could otherwise be taken before a node binds it (a test
    failed with "cannot bind tcp://*:40974: Address already in use")."""
    top = _ephemeral_start() - n
    rng = random.Random(os.getpid() ^ id(object()))
    for _ in range(200):
        base = rng.randrange(10000, top)
        socks = []
        try:
            for p in range(base, base + n):
                t = socket.socket()
                socks.append(t)
                t.bind((host, p))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no free port range")
