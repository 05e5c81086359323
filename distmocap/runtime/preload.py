"""What the fork server prepares before it forks any node: the run's rig as a file (no pickle)
and the compiled reconstruction kernels (`warm_kernels`), so that no node compiles them."""

from __future__ import annotations

import os
import sys
import time

import numpy as np

__all__ = ["COMPILING_NOTICE", "RIG_NPZ_MAX_BYTES", "kernel_cache_missing", "rig_from_npz", "rig_to_npz",
           "warm_kernels"]


def rig_to_npz(rig, path) -> None:
    """Save a Rig's arrays (no pickle) for the server."""
    np.savez(path, names=np.array(rig.names, dtype=str), size=rig.size, K=rig.K, dist=rig.dist,
             R=rig.R, t=rig.t, d_min=rig.d_min, d_max=rig.d_max)


RIG_NPZ_MAX_BYTES = 64 * 2**20
"""Most bytes the arrays of a rig file may expand to (a rig of thousands of cameras is a few
MiB): a file from the network that claims more is refused before it is read."""


def rig_from_npz(path):
    """The Rig saved by `rig_to_npz` (ValueError for a file whose arrays would expand beyond
    `RIG_NPZ_MAX_BYTES`)."""
    import zipfile

    from ..geometry.camera import Rig

    with zipfile.ZipFile(path) as zf:
        size = sum(i.file_size for i in zf.infolist())
    if size > RIG_NPZ_MAX_BYTES:
        raise ValueError(f"the rig file expands to {size} bytes, limit {RIG_NPZ_MAX_BYTES}")
    with np.load(path, allow_pickle=False) as z:
        return Rig(tuple(str(n) for n in z["names"]), z["size"], z["K"], z["dist"], z["R"],
                   z["t"], z["d_min"], z["d_max"])


RECONSTRUCTION_MODULES = ("distmocap.reconstruct.", "distmocap.geometry.", "distmocap.assignment")
"""Where the kernels of a node step live (their cache says whether a run compiles)."""


COMPILING_NOTICE = ("compiling the reconstruction kernels (the first run after an install "
                    "only: 2-3 minutes on a quiet 2-core machine, longer on a busy one) ...")
"""What a user is told while the kernels compile (on the ``distmocap.status`` logger)."""


def kernel_cache_missing() -> bool | None:
    """Whether the compiled kernels of distmocap will be compiled now rather than loaded
    from numba's cache (the first run after an install): True when some cached kernel has no
    cache index yet, None when that cannot be told (numba's cache layout is not public)."""
    try:
        from numba.core.registry import CPUDispatcher

        from ..reconstruct import kernels  # noqa: F401  (imports every kernel module)
        found = False
        for name, module in list(sys.modules.items()):
            if module is None or not name.startswith(RECONSTRUCTION_MODULES):
                continue
            for obj in list(vars(module).values()):
                cache = getattr(obj, "_cache", None) if isinstance(obj, CPUDispatcher) else None
                index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
                if index is None:
                    continue
                found = True
                if not os.path.exists(index):
                    return True
        return False if found else None
    except Exception:  # noqa: BLE001 - a hint for the user, never a reason to fail
        return None


def warm_kernels() -> float:
    """Import the reconstruction kernels and run them once on a small scene (numba compiles or
    loads its cache now, once, instead of in every node). Returns the seconds it took.

    The scene (8 cameras, 40 markers, split blobs and spurious centroids, two frames in one
    batch, noise)
    goes through the centralized reconstructor and through the tree with every node's output
    relayed over the wire as in the distributed runtime (`distmocap.runtime.node.child_input`),
    so that the kernels a node runs are compiled once, before the fork, instead of by every
    node on a cold cache."""
    t0 = time.perf_counter()
    from ..geometry.camera import Rig, look_at
    from ..plan.affinity import make_plan
    from ..reconstruct.centralized import CentralizedReconstructor
    from ..reconstruct.frame import centroids_from_frame
    from ..reconstruct.frame import concat_centroids
    from ..reconstruct.node import NodeOutput
    from ..reconstruct.params import ReconstructionParams
    from ..reconstruct.tree import TreeReconstructor
    from . import wire
    from .node import child_input

    def relay(out):  # a node's output as its parent takes it
        frames = tuple(np.unique(np.concatenate([out.cent.frame, out.hyp.frame])).tolist())
        msg = wire.decode(wire.encode_node_output(out.cent, out.hyp, frames or (0,), 0))
        return NodeOutput(*child_input(msg))

    C = 8
    a = np.linspace(0.0, 2.0 * np.pi, C, endpoint=False)
    pos = np.stack([4.0 * np.cos(a), 4.0 * np.sin(a), np.full(C, 2.5)], axis=1)
    R, t = look_at(pos, np.tile([0.0, 0.0, 1.0], (C, 1)))
    K = np.array([[1000.0, 0.0, 1024.0], [0.0, 1000.0, 1024.0], [0.0, 0.0, 1.0]])
    rig = Rig(tuple(f"warm{i}" for i in range(C)), np.tile([2048, 2048], (C, 1)),
              np.tile(K, (C, 1, 1)), np.zeros((C, 5)), R, t)
    rng = np.random.default_rng(0)
    params = ReconstructionParams(camera_error_px=0.5)
    tables, gid = [], 0
    for frame in range(2):
        X = rng.uniform([-1.0, -1.0, 0.3], [1.0, 1.0, 1.7], (40, 3))
        uv, _ = rig.project(X)
        cam = np.repeat(np.arange(C), len(X))
        uv = uv.reshape(-1, 2) + rng.normal(0.0, 0.5, (C * len(X), 2))
        seen = rng.random(len(cam)) < 0.8  # occlusions: markers seen by some cameras only
        cam, uv = cam[seen], uv[seen]
        split = rng.choice(len(cam), 12, replace=False)  # blobs seen twice, 0.3 px apart
        cam = np.concatenate([cam, cam[split], rng.integers(0, C, 12)])
        uv = np.concatenate([uv, uv[split] + [0.3, 0.0], rng.uniform(0.0, 2048.0, (12, 2))])
        tables.append(centroids_from_frame(frame, cam, uv, rig, gid))
        gid += len(cam)
    CentralizedReconstructor(rig, params).reconstruct(tables[0])
    tree = TreeReconstructor(rig, make_plan(rig, "affinity"), params)
    tree.run_nodes(tables[0], relay=relay)
    outputs, _ = tree.run_nodes(concat_centroids(tables), relay=relay)
    # the root's result as the coordinator reads it at the sink (read-only views of the
    # message: numba compiles a kernel anew for read-only arrays, and one compile holds the
    # interpreter for seconds on a loaded machine), split per frame and filtered as the
    # coordinator and the pipeline do
    root = outputs[-1]
    for msg in (wire.decode(wire.encode_points(root.hyp, (0, 1), 0)),
                wire.decode(wire.encode_node_output(root.cent, root.hyp, (0, 1), 0))):
        hyp = wire.message_hypotheses(msg)
        for f in (0, 1):
            part = hyp.take(np.flatnonzero(hyp.frame == f))
            part.take(part.n_rays >= 2)
        if msg.kind == "node_output":
            cent = wire.message_centroids(msg)
            cent.take(np.flatnonzero(cent.frame == 0))
    return time.perf_counter() - t0


# ------------------------------------------------------------------------------------------------
# the server process
