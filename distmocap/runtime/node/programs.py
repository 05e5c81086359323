"""Node programs: the protocol (`NodeProgram`), references by registry name (`ProgramRef`),
the registry (`PROGRAMS`) and distmocap's own programs."""

from __future__ import annotations

import inspect
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ...reconstruct.frame import Hypotheses, concat_centroids, concat_hypotheses
from .spec import NodeSpec, _empty_pair

logger = logging.getLogger("distmocap.runtime.node")


# ------------------------------------------------------------------------------------------------
# programs

@runtime_checkable
class NodeProgram(Protocol):
    """What a tree node computes.

    ``setup(spec)`` runs in the node process after the fork and returns the node's state;
    ``step(state, left, right)`` combines two children's ``(Centroids, Hypotheses)`` into the
    node's output pair and returns ``(output, stats)``, stats a dict of name -> number (summed
    over the run and reported per node).

    Optionally ``prepare(rig, plan)`` runs once in the fork server before any node is forked:
    what it computes (per-plan tables for every node) is then shared by all nodes for free.
    """

    def setup(self, spec: NodeSpec) -> Any: ...

    def step(self, state: Any, left: tuple, right: tuple) -> tuple: ...


PROGRAM_PARAMS_MAX_ITEMS = 256
"""Most values (map entries, list items, scalars) in a program's params."""
PROGRAM_PARAMS_MAX_DEPTH = 6
"""Deepest nesting of maps and lists in a program's params."""
PROGRAM_PARAMS_MAX_TEXT = 1024
"""Longest string in a program's params."""


def check_params(params, what: str = "program params") -> dict:
    """`params` if it is a map of JSON values within the bounds above (str keys; str, finite
    number, bool, None, lists and maps of them); ValueError with a one-line reason otherwise."""
    if type(params) is not dict:
        raise ValueError(f"{what} must be a map, got {type(params).__name__}")
    count = 0
    todo = [(params, 1)]
    while todo:
        value, depth = todo.pop()
        count += 1
        if count > PROGRAM_PARAMS_MAX_ITEMS:
            raise ValueError(f"{what} hold more than {PROGRAM_PARAMS_MAX_ITEMS} values")
        if depth > PROGRAM_PARAMS_MAX_DEPTH:
            raise ValueError(f"{what} nest deeper than {PROGRAM_PARAMS_MAX_DEPTH} levels")
        kind = type(value)
        if kind is dict:
            for k, v in value.items():
                if type(k) is not str or len(k) > PROGRAM_PARAMS_MAX_TEXT:
                    raise ValueError(f"{what}: keys must be strings of at most "
                                     f"{PROGRAM_PARAMS_MAX_TEXT} characters")
                todo.append((v, depth + 1))
        elif kind in (list, tuple):
            todo.extend((v, depth + 1) for v in value)
        elif kind is str:
            if len(value) > PROGRAM_PARAMS_MAX_TEXT:
                raise ValueError(f"{what}: a string has {len(value)} characters, limit "
                                 f"{PROGRAM_PARAMS_MAX_TEXT}")
        elif kind is float:
            if not math.isfinite(value):
                raise ValueError(f"{what}: numbers must be finite, got {value}")
        elif kind is int:
            if abs(value) > 2 ** 63:
                raise ValueError(f"{what}: integer {value} out of range")
        elif value is not None and kind is not bool:
            raise ValueError(f"{what}: {kind.__name__} is not a JSON value")
    return params


@dataclass(frozen=True)
class ProgramRef:
    """A node program by its registry name (`PROGRAMS`: ``"reconstruct"``, ``"concat"``,
    ``"empty"``; ``"fault"`` in the tests) and JSON parameters, the keyword arguments of its class.

    Nothing is imported or called to check a name: only the names of `PROGRAMS` exist. The
    import paths of distmocap's own programs (``"distmocap.runtime.node:ConcatProgram"``) are
    accepted as exact aliases of their names (`PROGRAM_ALIASES`).
    """

    name: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        name = PROGRAM_ALIASES.get(self.name, self.name) if isinstance(self.name, str) \
            else self.name
        if not isinstance(name, str) or name not in PROGRAMS:
            raise ValueError(f"unknown program {self.name!r}: a program is one of "
                             f"{', '.join(sorted(PROGRAMS))}")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "params", dict(check_params(self.params)))
        factory = PROGRAMS[name]
        accepted = inspect.signature(factory).parameters
        unknown = sorted(set(self.params) - set(accepted))
        if unknown:
            raise ValueError(f"program {name!r} takes no parameter {unknown[0]!r} (it takes "
                             f"{', '.join(accepted) or 'none'})")

    @classmethod
    def coerce(cls, program) -> ProgramRef:
        """A ProgramRef from a ProgramRef, a name or a (name, params) pair."""
        if isinstance(program, ProgramRef):
            return program
        if isinstance(program, str):
            return cls(program)
        if isinstance(program, (tuple, list)) and len(program) == 2:
            return cls(program[0], program[1])
        raise ValueError(f"a program is a ProgramRef, a name ({', '.join(sorted(PROGRAMS))}) "
                         f"or (name, params), got {program!r}")

    @classmethod
    def from_dict(cls, d) -> ProgramRef:
        """The ProgramRef of `to_dict` (ValueError, one line, for anything else)."""
        if type(d) is not dict or set(d) - {"name", "params"} or "name" not in d:
            raise ValueError("a program is a map {name, params}")
        return cls(d["name"], d.get("params", {}))

    def build(self) -> NodeProgram:
        """Call the registered class with the params."""
        try:
            return PROGRAMS[self.name](**self.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"program {self.name!r}: {exc}") from None

    def to_dict(self) -> dict:
        return {"name": self.name, "params": self.params}


class ConcatProgram:
    """A real, checkable program that reconstructs nothing: concatenate the children's centroids
    and hypotheses and add one tag hypothesis per frame.

    The tag of node n for frame f is a hypothesis without rays at ``X = (n, k, f)``, k the number
    of centroids that reached the node for that frame. At the root, a frame's output holds
    every centroid of the frame and one tag of every node: a test can check that each node
    joined the right inputs exactly once.
    """

    def __init__(self, work_s: float = 0.0):
        self.work_s = float(work_s)

    def setup(self, spec: NodeSpec):
        return spec.node

    def step(self, state, left, right):
        if self.work_s:
            time.sleep(self.work_s)
        cent = concat_centroids([left[0], right[0]])
        frames = np.unique(np.concatenate([left[0].frame, right[0].frame, left[1].frame,
                                           right[1].frame]))
        counts = np.zeros(len(frames))
        if len(cent):
            np.add.at(counts, np.searchsorted(frames, cent.frame), 1.0)
        tags = Hypotheses(frames, np.column_stack([np.full(len(frames), float(state)), counts,
                                                   frames.astype(float)]),
                          np.zeros(len(frames)), np.zeros(len(frames) + 1, np.int64),
                          np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 2)))
        hyp = concat_hypotheses([left[1], right[1], tags])
        return (cent, hyp), {"centroids": len(cent), "tags": len(tags)}


class EmptyProgram:
    """A program that computes nothing: every step outputs no centroids and no hypotheses.

    A run with it costs only what the runtime itself costs per batch (joining, decoding the
    children's messages, encoding and sending the empty output, heartbeats, stats): the floor
    under any reconstruction program on the same tree (``scripts/bench.py --sections floor``).
    Level-1 nodes still decode the source's centroid messages in full.
    """

    def setup(self, spec: NodeSpec):
        return None

    def step(self, state, left, right):
        return _empty_pair(), {"centroids_in": len(left[0]) + len(right[0])}


class ReconstructProgram:
    """The tree reconstruction (`distmocap.reconstruct.node`) as a node program: every node runs
    `node_step` on its children's outputs exactly as `TreeReconstructor` does in one process.

    ``prepare`` (in the fork server) builds the visibility grid and every node's `NodeSetup`
    (camera pairs, fundamental matrices) once; each node takes its own in ``setup``.

    Parameters
    ----------
    params : dict, `ReconstructionParams` fields (validated)
    """

    def __init__(self, params: dict | None = None):
        from ...reconstruct.params import ReconstructionParams

        self.params = ReconstructionParams.model_validate(params or {})
        self.rig = None
        self.grid = None
        self.setups = None

    def prepare(self, rig, plan):
        from ...geometry.volume import CaptureVolume, visibility_grid
        from ...reconstruct.node import node_setups

        p = self.params
        volume = CaptureVolume(tuple(p.volume[:3]), tuple(p.volume[3:])) if p.volume else None
        self.rig = rig
        self.grid = visibility_grid(rig, volume, p.voxel_m)
        self.setups = node_setups(plan, rig, self.grid)

    def setup(self, spec: NodeSpec):
        if self.setups is None:
            self.prepare(spec.rig, spec.plan)
        return self.setups[spec.node]

    def step(self, state, left, right):
        from ...reconstruct.node import NodeOutput

        out, stats = state.step(NodeOutput(*left), NodeOutput(*right), self.rig, self.params,
                                self.grid)
        numbers = {k: v for k, v in stats.to_dict().items() if k not in ("node", "level")}
        return (out.cent, out.hyp), numbers


PROGRAMS = {"reconstruct": ReconstructProgram, "concat": ConcatProgram, "empty": EmptyProgram}
"""The node programs there are, by exact name (`ProgramRef`); programs of the test suite join
them through `TEST_PROGRAMS_ENV`."""
PROGRAM_ALIASES = {f"distmocap.runtime.node:{cls.__name__}": name
                   for name, cls in PROGRAMS.items()}
"""The import paths of distmocap's own programs, accepted as their names."""
DEFAULT_WORKER_PROGRAMS = ("reconstruct", "concat", "empty")
"""What a worker runs unless ``--allow-program`` names others."""

TEST_PROGRAMS_ENV = "DISTMOCAP_TEST_PROGRAMS"
"""The test suite's hook for node programs that are not product code (tests/fault_program.py:
``"fault"``, fault injection). When this environment variable names a Python file, the file is
loaded once, when this module is imported, and its ``PROGRAMS`` map (name -> class) is added
to `PROGRAMS`; distmocap's own programs cannot be replaced. tests/conftest.py sets it, and the
fork servers and workers the tests start inherit it. Nothing else changes: a program is still
named only by its registry name, and a worker runs only the programs it allows
(`DEFAULT_WORKER_PROGRAMS` and ``--allow-program``)."""


def _load_test_programs(path: str) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("distmocap_test_programs", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{TEST_PROGRAMS_ENV}: cannot load {path!r}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for name, cls in getattr(module, "PROGRAMS", {}).items():
        if name in PROGRAMS:
            raise ValueError(f"{TEST_PROGRAMS_ENV}: {path} cannot replace program {name!r}")
        PROGRAMS[name] = cls


if os.environ.get(TEST_PROGRAMS_ENV):
    _load_test_programs(os.environ[TEST_PROGRAMS_ENV])
