"""The affinity plan (thesis ch. 4): cost kernels, greedy pairing, tree shape, file, CLI."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from distmocap.cli import EXIT_USER_ERROR, main
from distmocap.errors import DistmocapError, FormatError
from distmocap.io.calibration import write_calibration
from distmocap.plan.affinity import (affinity, angle_cost, angle_matrix, build_tree,
                                     greedy_pairs, group_matrix, make_plan, plan_random,
                                     random_pairs, volume_matrix)
from distmocap.plan.tree import Plan, PlanNode
from distmocap.geometry.volume import visibility_grid

from conftest import make_rig, ring_rig


def ceiling_rig(nx, ny, spacing=1.0, height=5.0, tilt_deg=10.0, d_max=6.4, seed=0):
    """A grid of ceiling cameras looking down, tilted toward the room centre, shuffled."""
    gx = (np.arange(nx) - (nx - 1) / 2) * spacing
    gy = (np.arange(ny) - (ny - 1) / 2) * spacing
    xx, yy = np.meshgrid(gx, gy)
    pos = np.stack([xx.ravel(), yy.ravel(), np.full(nx * ny, height)], axis=1)
    pos = pos[np.random.default_rng(seed).permutation(len(pos))]
    r = np.hypot(pos[:, 0], pos[:, 1])
    inward = np.where(r[:, None] > 1e-9, -pos[:, :2] / np.maximum(r, 1e-9)[:, None], 0.0)
    tilt = math.radians(tilt_deg)
    target = pos + np.concatenate([inward * math.sin(tilt), np.full((len(pos), 1),
                                                                    -math.cos(tilt))], axis=1)
    C = len(pos)
    return make_rig(pos, target, d_min=np.full(C, 2.0), d_max=np.full(C, d_max))


def partner_rig(n_pairs=4, seed=3):
    """Pairs of cameras far apart from each other: the two of a pair look at the same spot from
    perpendicular directions and see nothing any other pair sees. Shuffled camera order."""
    spots = np.array([[20.0 * (k % 2), 20.0 * (k // 2), 0.5] for k in range(n_pairs)])
    pos = np.concatenate([spots + [3.0, 0.0, 3.0], spots + [0.0, 3.0, 3.0]])
    target = np.concatenate([spots, spots])
    order = np.random.default_rng(seed).permutation(len(pos))
    C = len(pos)
    rig = make_rig(pos[order], target[order], focal_px=800.0, d_max=np.full(C, 6.0))
    partner_of = (np.arange(C) + n_pairs) % C  # in the unshuffled order
    inv = np.argsort(order)
    partner = inv[partner_of[order]]
    return rig, partner


def check_tree(plan: Plan, n: int):
    """Structural properties every plan must have."""
    assert plan.n_cameras == n
    # every camera exactly once as a child, and the root holds all cameras
    cams = [ref for node in plan.nodes for kind, ref in node.children if kind == "camera"]
    assert sorted(cams) == list(range(n))
    assert sorted(plan.root.cameras) == list(range(n))
    parents = plan.parents
    assert parents[-1] == -1 and all(p > i for i, p in enumerate(parents[:-1]))
    for node in plan.nodes:
        assert node.id == plan.nodes.index(node)
        assert 1 <= len(node.children) <= 2
        kids = [ref for kind, ref in node.children if kind == "node"]
        assert all(k < node.id for k in kids)
        assert node.level == 1 + max([plan.nodes[k].level for k in kids], default=0)
        expected = []
        for kind, ref in node.children:
            expected.extend([ref] if kind == "camera" else plan.nodes[ref].cameras)
        assert list(node.cameras) == expected
    assert plan.n_levels == max(1, math.ceil(math.log2(n)))
    assert len(plan.nodes) == max(1, n - 1)
    single = [node for node in plan.nodes if len(node.children) == 1]
    assert len(single) == (1 if n == 1 else 0)
    assert [len(ids) for ids in plan.levels] == [sum(1 for x in plan.nodes if x.level == lv)
                                                 for lv in range(1, plan.n_levels + 1)]


# ------------------------------------------------------------------------------------------------
# cost kernels


def test_angle_cost_values():
    theta = np.array([0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(angle_cost(theta), [0.0, s, 1.0, s ** 3, 0.0], atol=1e-12)
    # the sin^3 branch is below sin past pi/2: cameras facing each other are penalized
    assert angle_cost(2.0) < math.sin(2.0)
    assert angle_cost(1.0) == pytest.approx(math.sin(1.0))
    assert np.isnan(angle_cost(-0.1)) and np.isnan(angle_cost(3.5))
    assert angle_cost(np.zeros((2, 3))).shape == (2, 3)


def test_angle_matrix_of_axes():
    axes = np.array([[0, 0, 1], [1, 0, 0], [0, 0, -1], [0, 2, 2]], float)  # last not unit
    a = angle_matrix(axes)
    assert a.shape == (4, 4)
    np.testing.assert_allclose(a, a.T)
    np.testing.assert_allclose(np.diag(a), 0.0, atol=1e-7)
    assert a[0, 1] == pytest.approx(1.0)           # 90 degrees
    assert a[0, 2] == pytest.approx(0.0, abs=1e-12)  # facing each other
    assert a[0, 3] == pytest.approx(math.sqrt(0.5))  # 45 degrees
    assert a[2, 3] == pytest.approx(math.sqrt(0.5) ** 3)  # 135 degrees
    with pytest.raises(ValueError, match=r"axes must be \(C, 3\)"):
        angle_matrix(np.zeros((3, 2)))


def test_volume_matrix_normalized_by_largest_pair():
    shared = np.array([[100, 40, 0], [40, 90, 20], [0, 20, 50]])
    v = volume_matrix(shared)
    np.testing.assert_allclose(v, [[0, 1, 0], [1, 0, 0.5], [0, 0.5, 0]])
    assert shared[0, 0] == 100  # input untouched
    np.testing.assert_array_equal(volume_matrix(np.diag([5, 6])), np.zeros((2, 2)))


def test_affinity_weights_and_grid():
    rig = ring_rig(6)
    grid = visibility_grid(rig, None, 0.5)
    aff = affinity(rig, angle_weight=0.4, volume_weight=0.6, grid=grid)
    np.testing.assert_allclose(aff.total, 0.4 * aff.angle + 0.6 * aff.volume
                               - np.diag(np.diag(0.4 * aff.angle + 0.6 * aff.volume)))
    assert aff.volume.max() == pytest.approx(1.0)
    np.testing.assert_array_equal(aff.shared, grid.shared)
    with pytest.raises(DistmocapError, match="angle_weight"):
        affinity(rig, angle_weight=-1.0, grid=grid)
    with pytest.raises(DistmocapError, match="voxel_m"):
        affinity(rig, voxel_m=0.0)


# ------------------------------------------------------------------------------------------------
# pairing


def test_greedy_takes_the_best_pair_first():
    cost = np.array([[0, .8, .5, .1],
                     [.8, 0, .2, .9],
                     [.5, .2, 0, .3],
                     [.1, .9, .3, 0]])
    pairs, left = greedy_pairs(cost)
    assert pairs.tolist() == [[1, 3], [0, 2]]
    assert left == -1


def test_greedy_is_greedy_not_optimal():
    # best pair (0, 1) first, even though (0, 2) + (1, 3) would sum higher (1.8 > 1.0)
    cost = np.array([[0, 1.0, .9, 0],
                     [1.0, 0, 0, .9],
                     [.9, 0, 0, 0],
                     [0, .9, 0, 0]])
    pairs, _ = greedy_pairs(cost)
    assert pairs.tolist() == [[0, 1], [2, 3]]


def test_pairs_without_shared_volume_come_last():
    cost = np.array([[0, .9, .2, .1],
                     [.9, 0, .1, .3],
                     [.2, .1, 0, .8],
                     [.1, .3, .8, 0]])
    shared = np.ones((4, 4))
    shared[0, 1] = shared[1, 0] = 0  # the best pair sees nothing in common
    shared[2, 3] = shared[3, 2] = 0
    pairs, _ = greedy_pairs(cost, shared)
    assert pairs.tolist() == [[1, 3], [0, 2]]
    # but they still pair when nothing else is left
    shared = np.zeros((2, 2))
    pairs, left = greedy_pairs(np.array([[0, .1], [.1, 0]]), shared)
    assert pairs.tolist() == [[0, 1]] and left == -1


def test_greedy_odd_count_leaves_one():
    cost = np.array([[0, .9, .1], [.9, 0, .2], [.1, .2, 0]])
    pairs, left = greedy_pairs(cost)
    assert pairs.tolist() == [[0, 1]] and left == 2
    pairs, left = greedy_pairs(np.zeros((1, 1)))
    assert pairs.shape == (0, 2) and left == 0
    with pytest.raises(ValueError, match=r"cost must be \(G, G\)"):
        greedy_pairs(np.zeros((2, 3)))


def test_group_cost_is_the_sum_of_member_costs():
    rng = np.random.default_rng(5)
    m = rng.random((7, 7))
    m = m + m.T
    groups = [[0, 3], [1, 2, 6], [4], [5]]
    g = group_matrix(m, groups)
    for a, ga in enumerate(groups):
        for b, gb in enumerate(groups):
            assert g[a, b] == pytest.approx(sum(m[i, j] for i in ga for j in gb))
    # thesis eq. 4.6: d([1 2], [3 4]) = c13 + c14 + c23 + c24
    labels = np.array([0, 0, 1, 1])
    c = np.arange(16, dtype=float).reshape(4, 4)
    c = c + c.T
    assert group_matrix(c, labels)[0, 1] == c[0, 2] + c[0, 3] + c[1, 2] + c[1, 3]


def test_random_pairs_deterministic_by_generator():
    a = random_pairs(9, np.random.default_rng(1))
    b = random_pairs(9, np.random.default_rng(1))
    c = random_pairs(9, np.random.default_rng(2))
    assert a[0].tolist() == b[0].tolist() and a[1] == b[1]
    assert a[0].tolist() != c[0].tolist() or a[1] != c[1]
    pairs, left = a
    assert sorted(pairs.ravel().tolist() + [left]) == list(range(9))
    assert np.all(pairs[:, 0] < pairs[:, 1])


# ------------------------------------------------------------------------------------------------
# trees


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), seed=st.integers(0, 2 ** 16))
def test_tree_shape_any_count(n, seed):
    rng = np.random.default_rng(seed)
    cost = rng.random((n, n))
    cost = cost + cost.T
    shared = (rng.random((n, n)) < 0.5).astype(float)
    shared = np.maximum(shared, shared.T)
    nodes, between = build_tree(n, greedy_pairs, cost, shared)
    plan = Plan(tuple(f"c{i}" for i in range(n)), nodes, "affinity")
    check_tree(plan, n)
    assert len(between) == len(nodes)
    # node cost = sum of the pair costs between its children's members
    for node in nodes:
        if len(node.children) == 2:
            (ka, ra), (kb, rb) = node.children
            ca = [ra] if ka == "camera" else nodes[ra].cameras
            cb = [rb] if kb == "camera" else nodes[rb].cameras
            assert node.cost == pytest.approx(cost[np.ix_(ca, cb)].sum())
    assert Plan.from_dict(json.loads(json.dumps(plan.to_dict()))) == plan


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 8, 13, 16, 100])
def test_plan_of_rig_every_camera_once(n):
    rig = ceiling_rig(n, 1, spacing=1.5) if n < 100 else ceiling_rig(10, 10)
    plan = make_plan(rig, voxel_m=0.5)
    check_tree(plan, n)
    assert plan.camera_names == rig.names
    if n == 1:
        assert plan.root.children == (("camera", 0),) and plan.root.level == 1
    if n == 2:
        assert len(plan.nodes) == 1 and set(plan.root.children) == {("camera", 0),
                                                                     ("camera", 1)}
    if n == 3:
        # one pair at level 1, the third camera goes up unchanged and meets it at level 2
        assert [len(ids) for ids in plan.levels] == [1, 1]
        kinds = sorted(kind for kind, _ in plan.root.children)
        assert kinds == ["camera", "node"]
        assert plan.carried(1) == [plan.root.children[1]]
    if n & (n - 1) == 0 and n > 1:  # a power of two: a full binary tree
        assert [len(ids) for ids in plan.levels] == [n >> k for k in range(1, plan.n_levels + 1)]
    # node costs are the affinity sums (eq. 4.6)
    total = affinity(rig, voxel_m=0.5).total
    for node in plan.nodes:
        if len(node.children) == 2:
            left = plan.nodes[node.children[0][1]].cameras if node.children[0][0] == "node" \
                else (node.children[0][1],)
            right = node.cameras[len(left):]
            assert node.cost == pytest.approx(total[np.ix_(left, right)].sum())


def test_affinity_pairs_the_cameras_that_share_a_volume():
    rig, partner = partner_rig(4)
    plan = make_plan(rig, voxel_m=0.25)
    level1 = {frozenset(plan.nodes[i].cameras) for i in plan.levels[0]}
    assert level1 == {frozenset((i, int(partner[i]))) for i in range(len(rig))}
    assert plan.costs["pairings_without_shared_volume"][0] == 0
    # at random, some of the pairs share nothing
    rnd = make_plan(rig, "random", seed=0, voxel_m=0.25)
    assert {frozenset(rnd.nodes[i].cameras) for i in rnd.levels[0]} != level1
    assert rnd.costs["pairings_without_shared_volume"][0] > 0


def test_random_deterministic_by_seed_and_differs_from_affinity():
    rig = ceiling_rig(6, 6, spacing=2.0)
    grid = visibility_grid(rig, None, 0.5)
    a = plan_random(rig, 7, grid=grid)
    b = make_plan(rig, "random", seed=7, grid=grid)
    c = plan_random(rig, 8, grid=grid)
    aff = make_plan(rig, grid=grid)
    assert a == b and a.seed == 7 and a.strategy == "random"
    assert a.nodes != c.nodes
    assert a.nodes != aff.nodes and aff.seed is None
    check_tree(a, 36)
    # the affinity plan pairs better at level 1, and never pairs cameras with nothing in
    # common while a better pair is left
    assert aff.costs["per_level"][0] > a.costs["per_level"][0]
    assert aff.costs["pairings_without_shared_volume"][0] <= \
        a.costs["pairings_without_shared_volume"][0]
    # a fresh seed is drawn and recorded when none is given
    d = plan_random(rig, None, grid=grid)
    assert isinstance(d.seed, int) and plan_random(rig, d.seed, grid=grid) == d


def test_unknown_strategy_is_an_error():
    with pytest.raises(DistmocapError, match="strategy"):
        make_plan(ring_rig(4), "clever")


def test_1000_cameras_plan_in_seconds():
    make_plan(ceiling_rig(2, 2), voxel_m=1.0)  # compile the voxel kernel outside the timing
    rig = ceiling_rig(40, 25)
    t0 = time.perf_counter()
    plan = make_plan(rig, voxel_m=1.0)
    elapsed = time.perf_counter() - t0
    check_tree(plan, 1000)
    assert plan.n_levels == 10
    assert elapsed < 8.0, f"planning 1000 cameras took {elapsed:.1f} s"
    # neighbours pair: level-1 partners share volume
    assert plan.costs["pairings_without_shared_volume"][0] == 0


# ------------------------------------------------------------------------------------------------
# file format


@pytest.fixture
def plan4():
    return make_plan(ring_rig(4), voxel_m=0.5)


def test_json_round_trip(tmp_path, plan4):
    path = tmp_path / "plan.json"
    plan4.write(path)
    back = Plan.read(path)
    assert back == plan4
    assert back.source == str(path)
    d = json.loads(path.read_text())
    assert d["format"] == "distmocap-plan" and d["version"] == 1
    assert d["cameras"] == list(plan4.camera_names)
    assert d["nodes"][0]["children"][0][0] == "camera"
    assert isinstance(d["nodes"][0]["children"][0][1], str)  # cameras by name
    assert [p.name for p in tmp_path.iterdir()] == ["plan.json"]  # no temporary left


def test_write_refuses_a_missing_folder(tmp_path, plan4):
    with pytest.raises(DistmocapError, match="cannot write"):
        plan4.write(tmp_path / "nope" / "plan.json")


def _mutated(plan: Plan, change):
    d = json.loads(json.dumps(plan.to_dict()))
    change(d)
    return d


def _set(d, path, value):
    for key in path[:-1]:
        d = d[key]
    d[path[-1]] = value


def _cycle(d):
    d["nodes"][0]["children"][0] = ["node", 2]


def _late_child(d):
    # node 0 takes node 1 as a child: no cycle, but not in topological order
    a, b, c = d["cameras"][:3]
    d["cameras"] = [a, b, c]
    d["nodes"] = [{"id": 0, "level": 2, "children": [["node", 1], ["camera", c]], "cost": 0},
                  {"id": 1, "level": 1, "children": [["camera", a], ["camera", b]], "cost": 0}]


BAD_PLANS = {
    "wrong version": (lambda d: _set(d, ["version"], 2), "unsupported plan version 2"),
    "not a plan": (lambda d: _set(d, ["format"], "other"), "not a distmocap plan"),
    "unknown camera": (lambda d: _set(d, ["nodes", 0, "children", 0, 1], "ghost"),
                       "camera 'ghost': node 0: unknown camera"),
    "camera twice": (lambda d: _set(d, ["nodes", 1, "children", 0],
                                    list(d["nodes"][0]["children"][0])), "is a child of nodes"),
    "camera missing": (lambda d: d["cameras"].append("cam_new"),
                       "camera 'cam_new': camera is in no node"),
    "camera listed twice": (lambda d: _set(d, ["cameras", 1], d["cameras"][0]),
                            "listed twice"),
    "cycle": (_cycle, "nodes form a cycle: 0 -> 2 -> 0"),
    "child not smaller": (_late_child, "node 0 has child node 1: a child must have a smaller id"),
    "three children": (lambda d: d["nodes"][2]["children"].append(["node", 0]),
                       "children must be a list of 1 or 2 entries, got 3"),
    "no children": (lambda d: _set(d, ["nodes", 2, "children"], []), "1 or 2 entries"),
    "bad child": (lambda d: _set(d, ["nodes", 2, "children", 0], ["leaf", 0]),
                  "a child must be"),
    "unknown node": (lambda d: _set(d, ["nodes", 2, "children", 0], ["node", 9]),
                     "unknown child node 9"),
    "wrong level": (lambda d: _set(d, ["nodes", 2, "level"], 3), "node 2: level is 3"),
    "wrong id": (lambda d: _set(d, ["nodes", 1, "id"], 5), "node at position 1 has id 5"),
    "nan cost": (lambda d: _set(d, ["nodes", 1, "cost"], "x"), "cost must be a finite number"),
    "two roots": (lambda d: _set(d, ["nodes", 2, "children"], [["node", 0]]),
                  "node 1 has no parent"),
    "bad strategy": (lambda d: _set(d, ["strategy"], "best"), "\"strategy\" must be one of"),
    "bad seed": (lambda d: _set(d, ["seed"], 1.5), "\"seed\" must be an integer"),
    "no nodes": (lambda d: _set(d, ["nodes"], []), "\"nodes\" must be a non-empty list"),
}


@pytest.mark.parametrize("case", sorted(BAD_PLANS))
def test_validation_errors_name_the_file(tmp_path, plan4, case):
    # plan4: nodes 0 and 1 pair cameras, node 2 is the root over both
    assert [len(n.children) for n in plan4.nodes] == [2, 2, 2]
    assert plan4.root.children == (("node", 0), ("node", 1))
    change, needle = BAD_PLANS[case]
    path = tmp_path / "my-plan.json"
    path.write_text(json.dumps(_mutated(plan4, change)))
    with pytest.raises(FormatError) as info:
        Plan.read(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(path)), msg
    assert needle in msg, msg


def test_not_json_and_missing_file(tmp_path):
    path = tmp_path / "p.json"
    path.write_text('{"format": "distmocap-plan",\n "version": 1,,\n}')
    with pytest.raises(FormatError, match=r"p\.json, line 2: not JSON"):
        Plan.read(path)
    path.write_text("[1, 2]")
    with pytest.raises(FormatError, match="must be a JSON object"):
        Plan.read(path)
    with pytest.raises(FormatError, match="file not found"):
        Plan.read(tmp_path / "missing.json")


def test_check_against_calibration(plan4):
    rig = ring_rig(4)
    plan4.check_against(rig)
    with pytest.raises(FormatError, match="the plan has 4 cameras, the calibration 5"):
        plan4.check_against(ring_rig(5))
    with pytest.raises(FormatError, match="calibration order"):
        plan4.check_against(rig.subset([1, 0, 2, 3]))
    with pytest.raises(FormatError, match="camera 'cam_000': not in the calibration"):
        plan4.check_against(ring_rig(4, prefix="other"))


def test_show_lists_levels_groups_and_carried_groups():
    plan = make_plan(ring_rig(5), voxel_m=0.5)
    text = plan.show()
    lines = text.splitlines()
    assert lines[0].startswith("affinity plan: 5 cameras, 3 levels, 4 nodes")
    assert sum(line.startswith("level ") for line in lines) == 3
    assert sum("carried up" in line and line.startswith("  ") for line in lines) >= 1
    for name in plan.camera_names:
        assert name in text
    root_line = next(line for line in lines if line.startswith("  node 3 "))
    assert all(name in root_line for name in plan.camera_names)
    assert " + " in root_line
    assert "5 cameras" in plan.summary(0.5) and "0.50 s" in plan.summary(0.5)


def test_plan_node_is_frozen():
    node = PlanNode(0, 1, (("camera", 0),), (0,), 0.0)
    with pytest.raises(AttributeError):
        node.cost = 1.0


# ------------------------------------------------------------------------------------------------
# command line


def _invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def test_cli_plan_writes_the_file_and_shows_the_tree(tmp_path):
    rig = ceiling_rig(3, 3, spacing=2.0)
    cal = tmp_path / "calibration.toml"
    write_calibration(cal, rig)
    out = tmp_path / "plan.json"
    result = _invoke("plan", "--calibration", cal, "--out", out, "--voxel-m", 0.5, "--show")
    assert result.exit_code == 0, result.output
    plan = Plan.read(out)
    plan.check_against(rig)
    check_tree(plan, 9)
    assert plan.parameters["voxel_m"] == 0.5 and plan.parameters["angle_weight"] == 0.25
    for name in rig.names:
        assert name in result.stdout
    assert "affinity plan of 9 cameras: 4 levels, 8 nodes" in result.stdout
    assert f"wrote {out}" in result.stdout


def test_cli_random_plan_is_deterministic_by_seed(tmp_path):
    cal = tmp_path / "calibration.toml"
    write_calibration(cal, ceiling_rig(4, 2, spacing=2.0))
    texts = []
    for name in ("a.json", "b.json"):
        result = _invoke("plan", "--calibration", cal, "--out", tmp_path / name, "--strategy",
                         "random", "--seed", 11, "--voxel-m", 0.5, "--angle-weight", 0.5,
                         "--volume-weight", 0.5)
        assert result.exit_code == 0, result.output
        texts.append((tmp_path / name).read_text())
    assert texts[0] == texts[1]
    plan = Plan.read(tmp_path / "a.json")
    assert plan.strategy == "random" and plan.seed == 11
    assert plan.parameters["angle_weight"] == 0.5


@pytest.mark.parametrize("content,needle", [
    (None, "calibration file not found"),
    ("[cam_0]\nname = 'a'\n", "missing keys"),
    ("this is = = not toml", "line 1"),
])
def test_cli_bad_calibration_is_one_line(tmp_path, content, needle):
    cal = tmp_path / "cal.toml"
    if content is not None:
        cal.write_text(content)
    out = tmp_path / "plan.json"
    result = _invoke("plan", "--calibration", cal, "--out", out)
    assert result.exit_code == EXIT_USER_ERROR, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("distmocap plan: error: ") and str(cal) in lines[0]
    assert needle in lines[0], lines[0]
    assert "Traceback" not in result.output and not out.exists()


def test_cli_missing_output_folder(tmp_path):
    cal = tmp_path / "calibration.toml"
    write_calibration(cal, ring_rig(3))
    result = _invoke("plan", "--calibration", cal, "--out", tmp_path / "no" / "plan.json")
    assert result.exit_code == EXIT_USER_ERROR
    assert "does not exist" in result.stderr and len(result.stderr.strip().splitlines()) == 1
