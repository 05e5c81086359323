"""The reconstruction tree: which cameras meet in which node (the affinity plan).

A `Plan` is a binary tree over the cameras of a rig. Its leaves are cameras; every node joins one
or two children (cameras or nodes) and its output goes up to its parent; the last node is the
root. Nodes are numbered 0..N-1 in topological order: a node's children always have smaller ids,
so running the nodes in id order (or level by level) always finds the children's results ready.

The plan is stored as JSON (``"format": "distmocap-plan"``, ``"version": 1``, see docs/plan.md)
with the cameras by name, so that a plan is checked against the calibration it is used with
(`Plan.check_against`). Building plans: `distmocap.plan.affinity.make_plan`.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field

from ..errors import FormatError
from ..geometry.camera import Rig
from ..io.files import AtomicFile

__all__ = ["FORMAT", "STRATEGIES", "VERSION", "Plan", "PlanNode"]

logger = logging.getLogger(__name__)

FORMAT = "distmocap-plan"
VERSION = 1
STRATEGIES = ("affinity", "random")
_KEYS = ("format", "version", "strategy", "seed", "cameras", "parameters", "costs", "nodes")
_NODE_KEYS = ("id", "level", "children", "cost")
_CHILD_KINDS = ("camera", "node")


@dataclass(frozen=True)
class PlanNode:
    """One node of the tree.

    Attributes
    ----------
    id : int, 0..N-1; children always have smaller ids than their parent
    level : int, 1 + the largest level of its node children (0 for camera children)
    children : tuple of 1 or 2 ``("camera", camera_index)`` or ``("node", node_id)``
    cameras : tuple of int, every camera index under this node, the first child's first
    cost : float, affinity of the pairing: the sum of the pair costs between the members of the
        two children (thesis eq. 4.6); 0 for a single child
    """

    id: int
    level: int
    children: tuple
    cameras: tuple
    cost: float


@dataclass(frozen=True)
class Plan:
    """A reconstruction tree over the cameras of a calibration.

    Attributes
    ----------
    camera_names : tuple of C str, in calibration order (camera indices refer to it)
    nodes : tuple of N PlanNode, topological order; the last is the root
    strategy : str, "affinity" or "random"
    seed : int or None, seed of the random strategy
    parameters : dict, how the plan was made (weights, voxel size, capture volume, ...)
    costs : dict or None, summary of the costs (per level, total, ...)
    source : str, where the plan came from (file name in error messages); not compared
    """

    camera_names: tuple
    nodes: tuple
    strategy: str
    seed: int | None = None
    parameters: dict = field(default_factory=dict)
    costs: dict | None = None
    source: str = field(default="plan", compare=False)

    # -- structure -----------------------------------------------------------------------------

    @property
    def n_cameras(self) -> int:
        return len(self.camera_names)

    @property
    def root(self) -> PlanNode:
        return self.nodes[-1]

    @property
    def n_levels(self) -> int:
        return self.root.level

    @property
    def levels(self) -> list:
        """Node ids of each level 1..n_levels: ``levels[0]`` lists the level-1 nodes."""
        out = [[] for _ in range(self.n_levels)]
        for n in self.nodes:
            out[n.level - 1].append(n.id)
        return out

    def node(self, node_id: int) -> PlanNode:
        return self.nodes[node_id]

    @property
    def parents(self) -> tuple:
        """Parent node id of every node (-1 for the root)."""
        parent = [-1] * len(self.nodes)
        for n in self.nodes:
            for kind, ref in n.children:
                if kind == "node":
                    parent[ref] = n.id
        return tuple(parent)

    @property
    def camera_nodes(self) -> tuple:
        """The node each camera feeds (C,): the node that has the camera as a child."""
        owner = [-1] * self.n_cameras
        for n in self.nodes:
            for kind, ref in n.children:
                if kind == "camera":
                    owner[ref] = n.id
        return tuple(owner)

    def carried(self, level: int) -> list:
        """Groups that skip `level` (an odd group out at that level goes up unchanged).

        Returns a list of ``("camera", index)`` or ``("node", id)`` children whose own level is
        below `level` while their parent's level is above it.
        """
        out = []
        for n in self.nodes:
            if n.level <= level:
                continue
            for kind, ref in n.children:
                child_level = 0 if kind == "camera" else self.nodes[ref].level
                if child_level < level:
                    out.append((kind, ref))
        return out

    # -- file format ---------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """The JSON document of the plan (cameras by name)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "strategy": self.strategy,
            "seed": self.seed,
            "cameras": list(self.camera_names),
            "parameters": self.parameters,
            "costs": self.costs,
            "nodes": [
                {"id": n.id, "level": n.level,
                 "children": [[kind, self.camera_names[ref] if kind == "camera" else ref]
                              for kind, ref in n.children],
                 "cost": n.cost}
                for n in self.nodes
            ],
        }

    @classmethod
    def from_dict(cls, d, source="plan") -> Plan:
        """Validate a plan document and build the Plan.

        Raises
        ------
        FormatError
            One line naming `source` and the problem: not a plan, wrong version, unknown or
            repeated camera, a camera in no node or in two, a node with no or more than 2
            children, a cycle, a child id not smaller than its parent, a node without parent,
            a wrong level.
        """
        source = str(source)

        def bad(reason, **kw):
            return FormatError(source, reason, **kw)

        if not isinstance(d, dict):
            raise bad(f"not a distmocap plan: the document must be a JSON object, got "
                      f"{type(d).__name__}")
        if d.get("format") != FORMAT:
            raise bad(f"not a distmocap plan: \"format\" must be {FORMAT!r}, got "
                      f"{_short(d.get('format'))}")
        version = d.get("version")
        if version != VERSION or isinstance(version, bool):
            raise bad(f"unsupported plan version {_short(version)} (this distmocap reads "
                      f"version {VERSION})")
        unknown = sorted(set(d) - set(_KEYS))
        if unknown:
            logger.warning("%s: ignoring unknown plan keys %s", source, ", ".join(unknown))
        strategy = d.get("strategy")
        if strategy not in STRATEGIES:
            raise bad(f"\"strategy\" must be one of {', '.join(STRATEGIES)}, got "
                      f"{_short(strategy)}")
        seed = d.get("seed")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise bad(f"\"seed\" must be an integer or null, got {_short(seed)}")
        parameters = d.get("parameters", {})
        if not isinstance(parameters, dict):
            raise bad(f"\"parameters\" must be an object, got {_short(parameters)}")
        costs = d.get("costs")
        if costs is not None and not isinstance(costs, dict):
            raise bad(f"\"costs\" must be an object or null, got {_short(costs)}")

        names = d.get("cameras")
        if not isinstance(names, list) or not names:
            raise bad(f"\"cameras\" must be a non-empty list of camera names, got "
                      f"{_short(names)}")
        index = {}
        for i, name in enumerate(names):
            if not isinstance(name, str) or not name:
                raise bad(f"\"cameras\" entry {i} must be a non-empty string, got "
                          f"{_short(name)}")
            if name in index:
                raise bad("listed twice in \"cameras\"", camera=name)
            index[name] = i

        raw_nodes = d.get("nodes")
        if not isinstance(raw_nodes, list) or not raw_nodes:
            raise bad(f"\"nodes\" must be a non-empty list, got {_short(raw_nodes)}")
        N = len(raw_nodes)
        children_of = []
        levels = []
        node_costs = []
        camera_parent = {}
        node_parent = {}
        for pos, raw in enumerate(raw_nodes):
            if not isinstance(raw, dict):
                raise bad(f"node at position {pos} must be an object, got {_short(raw)}")
            missing = [k for k in _NODE_KEYS if k not in raw]
            if missing:
                raise bad(f"node at position {pos}: missing {', '.join(missing)}")
            nid = raw["id"]
            if nid != pos or isinstance(nid, bool):
                raise bad(f"node at position {pos} has id {_short(nid)}: nodes must be listed "
                          f"by id, 0..{N - 1}")
            level = raw["level"]
            if not isinstance(level, int) or isinstance(level, bool) or level < 1:
                raise bad(f"node {pos}: level must be an integer >= 1, got {_short(level)}")
            cost = raw["cost"]
            if not isinstance(cost, (int, float)) or isinstance(cost, bool) \
                    or not math.isfinite(cost):
                raise bad(f"node {pos}: cost must be a finite number, got {_short(cost)}")
            kids = raw["children"]
            if not isinstance(kids, list) or not 1 <= len(kids) <= 2:
                count = len(kids) if isinstance(kids, list) else None
                raise bad(f"node {pos}: children must be a list of 1 or 2 entries, got "
                          + (f"{count}" if count is not None else _short(kids)))
            parsed = []
            for kid in kids:
                if not (isinstance(kid, list) and len(kid) == 2 and kid[0] in _CHILD_KINDS):
                    raise bad(f"node {pos}: a child must be [\"camera\", name] or "
                              f"[\"node\", id], got {_short(kid)}")
                kind, ref = kid
                if kind == "camera":
                    if ref not in index:
                        raise bad(f"node {pos}: unknown camera (not in \"cameras\")",
                                  camera=str(ref))
                    if ref in camera_parent:
                        raise bad(f"camera is a child of nodes {camera_parent[ref]} and {pos}",
                                  camera=ref)
                    camera_parent[ref] = pos
                    parsed.append(("camera", index[ref]))
                else:
                    if not isinstance(ref, int) or isinstance(ref, bool) or not 0 <= ref < N:
                        raise bad(f"node {pos}: unknown child node {_short(ref)} (ids are "
                                  f"0..{N - 1})")
                    if ref in node_parent:
                        raise bad(f"node {ref} is a child of nodes {node_parent[ref]} and {pos}")
                    node_parent[ref] = pos
                    parsed.append(("node", ref))
            children_of.append(tuple(parsed))
            levels.append(level)
            node_costs.append(float(cost))

        # order: children before parents (a cycle is the worst case of a wrong order)
        late = [(p, ref) for p, kids in enumerate(children_of)
                for kind, ref in kids if kind == "node" and ref >= p]
        if late:
            cycle = _find_cycle(children_of)
            if cycle:
                raise bad("nodes form a cycle: " + " -> ".join(map(str, cycle)))
            p, ref = late[0]
            raise bad(f"node {p} has child node {ref}: a child must have a smaller id than its "
                      "parent (topological order)")
        missing = [n for n in names if n not in camera_parent]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise bad(f"camera is in no node{more}", camera=missing[0])
        orphans = [i for i in range(N - 1) if i not in node_parent]
        if orphans:
            raise bad(f"node {orphans[0]} has no parent: only the last node, the root, may "
                      "have none")
        if N - 1 in node_parent:
            raise bad(f"the last node ({N - 1}) must be the root, but it is a child of node "
                      f"{node_parent[N - 1]}")

        nodes = []
        for i, kids in enumerate(children_of):
            want = 1 + max([nodes[ref].level for kind, ref in kids if kind == "node"],
                           default=0)
            if levels[i] != want:
                raise bad(f"node {i}: level is {levels[i]}, but its children make it {want} "
                          "(1 + the largest level of its node children)")
            cams = []
            for kind, ref in kids:
                cams.extend((ref,) if kind == "camera" else nodes[ref].cameras)
            nodes.append(PlanNode(i, want, kids, tuple(cams), node_costs[i]))
        return cls(tuple(names), tuple(nodes), strategy, seed, parameters, costs, source)

    def write(self, path) -> None:
        """Write the plan as JSON, atomically (one node per line)."""
        d = self.to_dict()
        nodes = d.pop("nodes")
        lines = ["{"]
        for key, value in d.items():
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)},")
        lines.append('  "nodes": [')
        lines.append(",\n".join("    " + json.dumps(n) for n in nodes))
        lines.append("  ]")
        lines.append("}")
        f = AtomicFile(path)
        try:
            f.write(("\n".join(lines) + "\n").encode("utf-8"))
            f.commit()
        finally:
            f.abort()

    @classmethod
    def read(cls, path) -> Plan:
        """Read and validate a plan file (FormatError naming the file on any problem)."""
        from ..io.files import read_bytes
        data = read_bytes(path)
        try:
            d = json.loads(data.decode("utf-8"))
        except UnicodeDecodeError as e:
            raise FormatError(path, "not UTF-8 text",
                              line=data[: e.start].count(b"\n") + 1) from None
        except json.JSONDecodeError as e:
            raise FormatError(path, f"not JSON: {e.msg} (column {e.colno})",
                              line=e.lineno) from None
        return cls.from_dict(d, source=str(path))

    def check_against(self, rig: Rig) -> None:
        """Raise FormatError unless the plan's cameras are the rig's, in the same order."""
        names = tuple(rig.names)
        if names == self.camera_names:
            return
        if len(names) != len(self.camera_names):
            raise FormatError(self.source, f"the plan has {len(self.camera_names)} cameras, the "
                              f"calibration {len(names)}; make a plan for this calibration")
        cal = set(names)
        for i, (mine, theirs) in enumerate(zip(self.camera_names, names)):
            if mine not in cal:
                raise FormatError(self.source, "not in the calibration", camera=mine)
            if mine != theirs:
                raise FormatError(self.source, f"camera {i} of the plan is {mine!r} but camera "
                                  f"{i} of the calibration is {theirs!r}: the plan's cameras "
                                  "must be in calibration order", camera=mine)

    # -- reading it ----------------------------------------------------------------------------

    def _group(self, child) -> str:
        kind, ref = child
        cams = (ref,) if kind == "camera" else self.nodes[ref].cameras
        return "[" + " ".join(self.camera_names[c] for c in cams) + "]"

    def show(self) -> str:
        """The tree as text: per level the groups of camera names (thesis Table 4.1).

        Each node is listed with its cost and its children's groups (``[a b] + [c d]``); a
        group that an odd count left over at a level is listed as carried up.
        """
        p = self.parameters
        head = f"{self.strategy} plan: {self.n_cameras} cameras, {self.n_levels} levels, " \
               f"{len(self.nodes)} nodes"
        extra = []
        if self.seed is not None:
            extra.append(f"seed {self.seed}")
        for key, label in (("angle_weight", "angle weight"), ("volume_weight", "volume weight"),
                           ("voxel_m", "voxels")):
            if key in p:
                extra.append(f"{label} {p[key]:g}" + (" m" if key == "voxel_m" else ""))
        lines = [head + ("; " + ", ".join(extra) if extra else "")]
        width = len(str(len(self.nodes) - 1))
        for level, ids in enumerate(self.levels, start=1):
            carried = self.carried(level)
            total = sum(self.nodes[i].cost for i in ids)
            lines.append(f"level {level}: {len(ids)} node{'s' if len(ids) != 1 else ''}, "
                         f"cost {total:.4f}"
                         + (f", {len(carried)} group carried up" if carried else ""))
            for i in ids:
                n = self.nodes[i]
                groups = " + ".join(self._group(c) for c in n.children)
                lines.append(f"  node {i:>{width}}  cost {n.cost:9.4f}  {groups}")
            for c in carried:
                lines.append(f"  carried up{' ' * (width + 13)}{self._group(c)}")
        return "\n".join(lines)

    def summary(self, elapsed_s: float | None = None) -> str:
        """One paragraph: cameras, levels, nodes, pairings without shared volume, time."""
        first = sum(1 for n in self.nodes if n.level == 1 and len(n.children) == 2)
        text = (f"{self.strategy} plan of {self.n_cameras} camera"
                f"{'s' if self.n_cameras != 1 else ''}: {self.n_levels} level"
                f"{'s' if self.n_levels != 1 else ''}, {len(self.nodes)} node"
                f"{'s' if len(self.nodes) != 1 else ''} ({first} camera pairs at level 1")
        odd = sum(1 for level in range(1, self.n_levels + 1) if self.carried(level))
        text += f", an odd group carried up at {odd} level{'s' if odd != 1 else ''})" if odd \
            else ")"
        costs = self.costs or {}
        per_level = costs.get("per_level")
        if isinstance(per_level, list) and per_level and isinstance(per_level[0], (int, float)):
            pairs = max(first, 1)
            text += f"; level-1 cost {per_level[0]:.4f} ({per_level[0] / pairs:.4f} per pair)"
        blind = costs.get("pairings_without_shared_volume")
        if isinstance(blind, list) and any(blind):
            where = ", ".join(f"{b} at level {i}" for i, b in enumerate(blind, start=1) if b)
            text += f"; pairings whose children share no volume: {where}"
        if self.seed is not None:
            text += f"; seed {self.seed}"
        if elapsed_s is not None:
            text += f"; planned in {elapsed_s:.2f} s"
        return text + "."


def _find_cycle(children_of) -> list:
    """A cycle of node ids in the child graph (first id repeated at the end), or []."""
    state = [0] * len(children_of)  # 0 new, 1 on the stack, 2 done
    for start in range(len(children_of)):
        if state[start]:
            continue
        stack = [(start, iter(ref for kind, ref in children_of[start] if kind == "node"))]
        path = [start]
        state[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                path.pop()
                state[node] = 2
            elif state[nxt] == 1:
                return path[path.index(nxt):] + [nxt]
            elif state[nxt] == 0:
                state[nxt] = 1
                path.append(nxt)
                stack.append((nxt, iter(r for k, r in children_of[nxt] if k == "node")))
    return []


def _short(value) -> str:
    text = json.dumps(value) if _jsonable(value) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _jsonable(value) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True
