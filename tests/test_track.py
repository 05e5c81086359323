"""Tracking (distmocap.track): the Kalman bank and the streaming tracker, on made-up motion."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import ring_scene_toml

from distmocap.track import Tracker
from distmocap.track import kalman

RATE = 100.0


def markers(n, frames, rng, speed=1.5):
    """`n` markers on smooth paths (sums of sines, up to `speed` m/s), (frames, n, 3) metres,
    at least 5 cm apart at every frame."""
    t = np.arange(frames)[:, None] / RATE
    base = rng.uniform(-2, 2, (n, 3)) * [1, 1, 0] + [0, 0, 1.0]
    amp = rng.uniform(0.05, speed / 6, (n, 3))
    freq = rng.uniform(0.3, 1.5, (n, 3))
    phase = rng.uniform(0, 2 * np.pi, (n, 3))
    X = base[None] + amp[None] * np.sin(2 * np.pi * freq[None] * t[..., None] + phase[None])
    return X


def test_kalman_predict_and_update_follow_a_constant_velocity():
    p = np.zeros((1, 3))
    v = np.zeros((1, 3))
    P = kalman.initial_covariance(1, 0.001, 2.0)
    truth_v = np.array([1.0, -0.5, 0.2])
    for k in range(1, 30):
        p, v, P = kalman.predict(p, v, P, 0.01, 10.0)
        p, v, P = kalman.update(p, v, P, (truth_v * k * 0.01)[None], 0.001)
    np.testing.assert_allclose(v[0], truth_v, atol=0.05)
    assert P[0, 0, 0] < 0.001 ** 2 and np.all(np.linalg.eigvalsh(P[0]) > 0)


def test_every_marker_keeps_one_track_ghosts_are_rejected_and_gaps_bridged():
    rng = np.random.default_rng(1)
    F, M = 200, 60
    X = markers(M, F, rng)
    tracker = Tracker(RATE, max_gap_frames=2, min_track_frames=3, point_error_mm=1.0)
    assert tracker.lag_frames == 2
    seen = rng.random((F, M)) > 0.03           # 3 % dropouts: gaps of 1-2 frames
    seen[:, 0] = True
    seen[50:52, 0] = False                      # marker 0 missing for 2 frames
    out, rows = [], []
    for f in range(F):
        pts = X[f, seen[f]] + rng.normal(0, 0.001, (seen[f].sum(), 3))
        ghosts = rng.uniform([-2, -2, 0], [2, 2, 2], (3, 3))  # one-frame ghosts
        rows.append(np.concatenate([np.flatnonzero(seen[f]), np.full(3, -1)]))
        done = tracker.push(f, np.concatenate([pts, ghosts]))
        assert all(d.frame == f - 2 for d in done) and len(done) == (1 if f >= 2 else 0)
        out += done
    out += tracker.flush()
    assert [d.frame for d in out] == list(range(F))
    ghost_kept = sum(int((d.track[r < 0] >= 0).sum()) for d, r in zip(out, rows))
    ghost_total = sum(int((r < 0).sum()) for r in rows)
    assert ghost_kept <= 0.01 * ghost_total, (ghost_kept, ghost_total)
    # each marker: its majority track holds >= 98 % of its frames, identity switches rare
    switches = 0
    for m in range(M):
        ids = np.concatenate([d.track[r == m] for d, r in zip(out, rows)])
        ids = ids[ids >= 0]
        _, counts = np.unique(ids, return_counts=True)
        assert counts.max() >= 0.98 * seen[:, m].sum(), (m, counts)
        switches += int((np.diff(ids) != 0).sum())
    assert switches <= 2, switches
    # marker 0's gap is bridged at frames 50 and 51 with its own track, between its neighbours
    track0 = out[49].track[rows[49] == 0][0]
    for f in (50, 51):
        b = out[f].bridged_track == track0
        assert b.sum() == 1
        np.testing.assert_allclose(out[f].bridged_X[b][0], X[f, 0], atol=0.01)


def test_a_spike_is_replaced_by_its_neighbours_midpoint_and_only_the_spike():
    # a marker's point 25 mm off for one frame (lost or wrong rays) is a spike: its point is
    # dropped and its trajectory gets the midpoint of the samples around it; the samples next
    # to it (whose midpoint offset is half the spike) are kept; noise is never a spike
    rng = np.random.default_rng(4)
    F, M = 120, 40
    X = markers(M, F, rng)
    off = {(60, 3): [0.025, 0.0, 0.0], (80, 5): [0.0, -0.02, 0.01]}
    tracker = Tracker(RATE, max_gap_frames=2, min_track_frames=3, point_error_mm=2.0)
    out = []
    for f in range(F):
        pts = X[f] + rng.normal(0, 0.001, (M, 3))
        for (g, m), d in off.items():
            if g == f:
                pts[m] += d
        out += tracker.push(f, pts)
    out += tracker.flush()
    flagged = {(d.frame, int(m)) for d in out for m in np.flatnonzero(d.spike)}
    assert set(off) <= flagged, flagged
    assert len(flagged) <= len(off) + 0.002 * F * M, flagged  # p = 0.999 per sample
    for (g, m) in off:
        d, before = out[g], out[g - 1]
        t = before.track[m]  # the marker's trajectory
        assert d.track[m] == -1 and not d.rejected[m]
        b = d.bridged_track == t
        assert b.sum() == 1
        np.testing.assert_allclose(d.bridged_X[b][0], X[g, m], atol=0.004)
        assert out[g + 1].track[m] == t and not out[g + 1].spike[m]
        assert not before.spike[m] and not out[g + 1].spike[m]
    # the offset's spread is measured: three points of 1 mm, per axis, and a little curvature
    assert 1.1e-3 < np.sqrt(tracker.curve_var_m2) < 1.6e-3, tracker.curve_var_m2


def test_a_long_gap_ends_the_track_and_a_new_one_starts():
    X = np.array([[0.0, 0.0, 1.0]])
    tracker = Tracker(RATE, max_gap_frames=2, min_track_frames=3)
    out = []
    for f in range(10):
        out += tracker.push(f, X + [0.001 * f, 0, 0])
    for f in range(14, 24):  # missing frames 10-13: longer than max_gap_frames
        out += tracker.push(f, X + [0.001 * f, 0, 0])
    out += tracker.flush()
    first = {int(d.track[0]) for d in out if d.frame < 10}
    second = {int(d.track[0]) for d in out if d.frame >= 14}
    assert len(first) == len(second) == 1 and first != second
    assert not any(len(d.bridged_track) for d in out)


def _ids_of(out, marker_rows):
    return [int(d.track[marker_rows[d.frame]]) for d in out]


@pytest.mark.parametrize("rescue_mm, keeps", [(30.0, True), (0.0, False)])
def test_a_point_a_few_millimetres_off_keeps_its_track(rescue_mm, keeps):
    """A marker reconstructed 22 mm off for one frame (few rays, a changed ray set) and 9 mm off
    the next: with the rescue its track goes on, the off points correct it as outliers (its
    velocity is not thrown, the point after is linked again); without it, it switches."""
    other = np.array([0.3, 0.0, 1.0])  # another marker, far away
    tracker = Tracker(RATE, max_gap_frames=2, min_track_frames=3, point_error_mm=0.5,
                      rescue_mm=rescue_mm)
    out = []
    for f in range(40):
        x = np.array([0.0005 * f, 0.0, 1.0])
        if f == 20:
            x = x + [0.0, 0.022, 0.0]
        if f == 21:
            x = x + [0.009, 0.0, 0.0]
        out += tracker.push(f, np.stack([x, other]))
    out += tracker.flush()
    # the marker's trajectory each frame: its point's, or the sample that replaced it (a spike)
    ids = {int(d.bridged_track[0]) if d.spike[0] else int(d.track[0]) for d in out}
    assert (len(ids) == 1) == keeps, ids
    if keeps:
        assert all(d.track[0] >= 0 or d.spike[0] for d in out)
        assert not any(d.rejected[0] for d in out)
        # the point 22 mm off for one frame is a spike: replaced by its neighbours' midpoint
        assert [d.frame for d in out if d.spike[0]] == [20]
        np.testing.assert_allclose(out[20].bridged_X[0], [0.0005 * 20, 0.0, 1.0], atol=5e-3)


def test_the_rescue_never_takes_a_point_nearer_another_marker():
    """Marker A is missing; a point 22 mm from A's prediction lies 18 mm from marker B (40 mm
    from A), whose own point is there too: A does not take it (it is nearer to B than to A),
    though it lies within `rescue_mm` of A."""
    tracker = Tracker(RATE, max_gap_frames=2, min_track_frames=3, point_error_mm=0.5,
                      rescue_mm=30.0)
    a, b = np.array([0.0, 0.0, 1.0]), np.array([0.040, 0.0, 1.0])
    out = []
    for f in range(10):
        out += tracker.push(f, np.stack([a, b]))
    stray = a + [0.022, 0.0, 0.0]
    out += tracker.push(10, np.stack([b, stray]))
    for f in range(11, 15):
        out += tracker.push(f, np.stack([a, b]))
    out += tracker.flush()
    track_a, track_b = int(out[0].track[0]), int(out[0].track[1])
    frame10 = out[10]
    assert int(frame10.track[0]) == track_b  # B kept its marker
    assert int(frame10.track[1]) != track_a  # the stray point did not become A
    assert {int(d.track[0]) for d in out[11:]} == {track_a}  # A found again, bridged
    assert list(frame10.bridged_track) == [track_a]


def test_frames_must_increase():
    tracker = Tracker(RATE)
    tracker.push(3, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="frames must increase"):
        tracker.push(3, np.zeros((1, 3)))


def test_the_point_error_is_learned_from_the_data():
    rng = np.random.default_rng(2)
    X = markers(80, 150, rng)
    tracker = Tracker(RATE, point_error_mm=5.0)
    for f in range(150):
        tracker.push(f, X[f] + rng.normal(0, 0.001, (80, 3)))
    # 1 mm of noise: the filter's point error moves from the 5 mm it was told to about 1 mm
    assert 0.00085 < tracker.point_error_m < 0.0012, tracker.point_error_m


def test_tracking_846_markers_costs_little_per_frame():
    rng = np.random.default_rng(3)
    X = markers(846, 60, rng, speed=1.0)
    tracker = Tracker(RATE, point_error_mm=1.0)
    t = []
    for f in range(60):
        pts = X[f] + rng.normal(0, 0.001, X[f].shape)
        t0 = time.perf_counter()
        tracker.push(f, pts)
        t.append(time.perf_counter() - t0)
    # a loose bound for a shared CI machine; scripts/results.py measures the figure
    assert np.median(t[10:]) < 0.05, np.median(t[10:])


# --- through the command line ------------------------------------------------------------------

WALK_SCENE = ring_scene_toml(frames=40, seed=5, room_m=6.0, cameras=10, people=2,
                             motion='{ kind = "walk", speed_m_s = [1.0, 1.3] }', noise_px=0.5,
                             spurious_per_camera=2.0)


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    from click.testing import CliRunner

    from distmocap.cli import main

    base = tmp_path_factory.mktemp("walk")
    (base / "scene.toml").write_text(WALK_SCENE)
    result = CliRunner().invoke(main, ["generate", "--config", str(base / "scene.toml"),
                                       "--out", str(base / "gen"), "--quiet"])
    assert result.exit_code == 0, result.output
    return base / "gen"


def _reconstruct(walk, out, *more):
    from click.testing import CliRunner

    from distmocap.cli import main

    result = CliRunner().invoke(main, ["reconstruct", "--calibration",
                                       str(walk / "calibration.toml"), "--centroids",
                                       str(walk / "centroids.csv"), "--out", str(out),
                                       "--json", *more])
    assert result.exit_code == 0, result.output
    import json
    return json.loads(result.stdout)


def test_reconstruct_track_writes_trajectories_bridges_and_rejects(walk, tmp_path):
    from distmocap.io.recon import iter_recon
    from distmocap.io.truth import iter_truth

    plain = _reconstruct(walk, tmp_path / "plain.csv")
    summary = _reconstruct(walk, tmp_path / "tracked.csv", "--track")
    t = summary["tracking"]
    assert plain["tracking"] is None and t["lag_frames"] == 2
    assert t["points"] + t["rejected"] + t["spikes"] == plain["points"]
    frames = list(iter_recon(tmp_path / "tracked.csv"))
    rejected = list(iter_recon(tmp_path / "tracked.rejected.csv"))
    assert [f.frame for f in frames] == list(range(40)) and all(f.track is not None
                                                                for f in frames)
    assert sum(len(f) for f in rejected) == t["rejected"] + t["spikes"]
    assert sum(int((f.n_rays == 0).sum()) for f in frames) == t["bridged"] + t["spikes"]
    assert all((f.track >= 0).all() for f in frames)
    # a trajectory moves smoothly: consecutive samples of one track are close (people walk
    # at about 1.3 m/s: at most a few cm per frame at 100 Hz)
    last = {}
    jumps = []
    for f in frames:
        for tr, x in zip(f.track.tolist(), f.X):
            if tr in last and last[tr][0] == f.frame - 1:
                jumps.append(float(np.linalg.norm(x - last[tr][1])))
            last[tr] = (f.frame, x)
    assert jumps and np.percentile(jumps, 99) < 0.05, np.percentile(jumps, 99)
    # each truth marker mostly on one trajectory
    truth = {tf.frame: tf for tf in iter_truth(walk / "truth.csv")}
    from scipy.spatial import cKDTree
    owner: dict = {}
    for f in frames:
        tf = truth[f.frame]
        d, i = cKDTree(f.X).query(tf.X, distance_upper_bound=0.015) if len(f) else ([], [])
        for m, dist, j in zip(tf.marker.tolist(), d, i):
            if np.isfinite(dist):
                owner.setdefault(m, []).append(int(f.track[j]))
    share = [np.unique(v, return_counts=True)[1].max() / len(v) for v in owner.values()]
    assert np.mean(share) > 0.95, np.mean(share)


def test_every_mode_gives_the_same_tracks_for_the_same_points(walk, tmp_path):
    # the tree and the distributed runtime give the same points, so the same tracks
    tree, dist, cent = tmp_path / "t.csv", tmp_path / "d.csv", tmp_path / "c.csv"
    _reconstruct(walk, tree, "--mode", "tree", "--track")
    _reconstruct(walk, dist, "--mode", "distributed", "--track")
    assert tree.read_bytes() == dist.read_bytes()
    assert (tmp_path / "t.rejected.csv").read_bytes() == (tmp_path / "d.rejected.csv").read_bytes()
    _reconstruct(walk, cent, "--track")
    assert cent.read_bytes().splitlines()[0].endswith(b",track")


def test_a_batch_of_frames_gives_each_frame_exactly_its_points_alone(walk):
    # the distributed runtime sends several frames per message: each frame's points, their
    # order included (tracks are numbered in it), are those of the frame alone. Before, a batch
    # settled every frame again when the root's recovery made a point in any one of them, and
    # frame 39 of this scene came out in another order in a batch of 4.
    from distmocap.io.calibration import read_calibration
    from distmocap.io.centroids import iter_centroids
    from distmocap.plan.affinity import make_plan
    from distmocap.reconstruct.camera_error import resolve_camera_error
    from distmocap.reconstruct.frame import centroids_from_frame, stack_frames, unstack_frames
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.reconstruct.tree import TreeReconstructor
    rig = read_calibration(walk / "calibration.toml")
    tables = [centroids_from_frame(c.frame, c.cam, c.uv, rig)
              for c in iter_centroids(walk / "centroids.csv", rig)]
    params, _ = resolve_camera_error(ReconstructionParams(), rig, tables[:3])
    tree = TreeReconstructor(rig, make_plan(rig), params)
    for start in range(0, len(tables), 4):
        group = tables[start:start + 4]
        cent, offsets = stack_frames(group)
        outputs, _ = tree.run_nodes(cent)
        root = outputs[tree.plan.root.id]
        batch = unstack_frames(root.cent, root.hyp, [int(t.frame[0]) for t in group], offsets)
        for table, (_, got) in zip(group, batch):
            alone = tree.reconstruct(table).points
            assert np.array_equal(got.X, alone.X) and np.array_equal(got.ray_gid, alone.ray_gid)
            assert np.array_equal(got.ray_ptr, alone.ray_ptr), int(table.frame[0])


def test_tracked_c3d_has_one_slot_per_trajectory_readable_by_both_libraries(walk, tmp_path):
    import ezc3d

    from distmocap.io.c3d import iter_recon_c3d
    from distmocap.io.recon import iter_recon

    csv, c3d = tmp_path / "o.csv", tmp_path / "o.c3d"
    summary = _reconstruct(walk, csv, "--track")
    _reconstruct(walk, c3d, "--track")
    frames = list(iter_recon(csv))
    tracks = sorted({t for f in frames for t in f.track.tolist()})
    assert len(tracks) == summary["tracking"]["tracks"]
    e = ezc3d.c3d(str(c3d))
    labels = e["parameters"]["POINT"]["LABELS"]["value"]
    assert len(labels) == min(255, len(tracks)) and labels[0] == "T0001"
    pts = e["data"]["points"]  # (4, slots, frames), mm
    assert pts.shape[1] == len(tracks) and pts.shape[2] == 40
    # a slot is one trajectory: its consecutive valid samples are continuous
    jumps = []
    back = list(iter_recon_c3d(c3d))
    for f0, f1 in zip(back, back[1:]):
        common, i0, i1 = np.intersect1d(f0.track, f1.track, return_indices=True)
        jumps += np.linalg.norm(f1.X[i1] - f0.X[i0], axis=1).tolist()
    assert jumps and max(jumps) < 0.05, max(jumps)
    # the same points and tracks as the CSV (mm in float32: 1e-4 m)
    for a, b in zip(frames, back):
        oa, ob = np.argsort(a.track), np.argsort(b.track)
        np.testing.assert_array_equal(a.track[oa], b.track[ob] )
        np.testing.assert_allclose(a.X[oa], b.X[ob], atol=1e-4)


def test_trajectories_cut_short_by_the_end_of_the_stream_are_kept_ghosts_before_it_not():
    tracker = Tracker(RATE, max_gap_frames=2, min_track_frames=3)
    marker = np.array([[0.0, 0.0, 1.0]])
    out = tracker.push(0, marker)
    out += tracker.push(1, np.concatenate([marker + [0.001, 0, 0], [[1.0, 1.0, 1.0]]]))  # ghost
    out += tracker.push(2, marker + [0.002, 0, 0])
    out += tracker.push(3, np.concatenate([marker + [0.003, 0, 0], [[-1.0, 1.0, 1.0]]]))
    out += tracker.flush()
    assert [d.frame for d in out] == [0, 1, 2, 3]
    assert out[1].rejected.tolist() == [False, True]   # a ghost of one frame in mid-stream
    assert out[3].rejected.tolist() == [False, False]  # one the end cut short: kept
    two = Tracker(RATE, min_track_frames=3)
    done = two.push(0, marker) + two.push(1, marker) + two.flush()
    assert all(not d.rejected.any() for d in done)  # a 2-frame capture keeps its markers


def test_evaluation_counts_identity_switches_fragments_and_majority_shares():
    from distmocap.evaluate import evaluate
    from distmocap.io.recon import ReconFrame
    from distmocap.io.truth import TruthFrame

    truth, recon = [], []
    for f in range(10):
        X = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]) + [0.01 * f, 0, 0]
        truth.append(TruthFrame(f, np.array(["A", "B"]), X, np.array([5, 5])))
        track = np.array([0 if f < 6 else 7, 1])  # A changes trajectory at frame 6
        recon.append(ReconFrame(f, X + 0.001, np.array([5, 5]), np.zeros(2), None, track))
    result = evaluate(truth, recon)
    t = result.to_dict()["tracking"]
    assert t["identity_switches"] == 1 and t["markers"] == 2 and t["tracks"] == 3
    assert t["fragments_per_marker"] == 1.5
    assert t["majority_share_mean"] == pytest.approx((0.6 + 1.0) / 2)
    assert t["majority_share_min"] == pytest.approx(0.6)
    assert t["switches_per_10k"] == pytest.approx(1e4 / 20)
    assert t["mean_track_frames"] == pytest.approx(20 / 3)
    assert "identity switches" in result.summary_table()
    untracked = evaluate(truth, [ReconFrame(r.frame, r.X, r.n_rays, r.residual_px)
                                 for r in recon])
    assert untracked.to_dict()["tracking"] is None


def test_evaluate_reports_tracks_of_a_tracked_reconstruction(walk, tmp_path):
    import json

    from click.testing import CliRunner

    from distmocap.cli import main

    _reconstruct(walk, tmp_path / "o.csv", "--track")
    result = CliRunner().invoke(main, ["evaluate", "--truth", str(walk / "truth.csv"),
                                       "--recon", str(tmp_path / "o.csv"), "--json"])
    assert result.exit_code == 0, result.output
    t = json.loads(result.stdout)["tracking"]
    assert t["markers"] > 80 and t["majority_share_mean"] > 0.95
    assert t["switches_per_10k"] < 200  # 10 cameras, 0.5 px, two people walking, 40 frames


def test_tracked_trc_has_one_marker_per_trajectory(walk, tmp_path):
    from distmocap.io.recon import iter_recon

    summary = _reconstruct(walk, tmp_path / "o.csv", "--track")
    _reconstruct(walk, tmp_path / "o.trc", "--track")
    lines = (tmp_path / "o.trc").read_text().split("\n")
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    rate, _, n_frames, n_markers, units = lines[2].split("\t")[:5]
    n = summary["tracking"]["tracks"]
    assert (float(rate), int(n_frames), int(n_markers), units) == (100.0, 40, n, "mm")
    names = [x for x in lines[3].split("\t")[2:] if x]
    assert names[0] == "T0001" and len(names) == n
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"] and lines[5] == ""
    rows = [x.split("\t") for x in lines[6:] if x]
    assert len(rows) == 40 and all(len(r) == 2 + 3 * n for r in rows)
    for frame, row in zip(iter_recon(tmp_path / "o.csv"), rows):
        assert int(row[0]) == frame.frame + 1
        for t, x in zip(frame.track.tolist(), frame.X):
            got = [float(v) for v in row[2 + 3 * t:5 + 3 * t]]
            np.testing.assert_allclose(got, x * 1000.0, atol=0.002)
        filled = sum(1 for k in range(n) if row[2 + 3 * k])
        assert filled == len(frame)


def test_an_unknown_output_extension_is_an_error_before_any_work(walk, tmp_path):
    from click.testing import CliRunner

    from distmocap.cli import main

    result = CliRunner().invoke(main, ["reconstruct", "--calibration",
                                       str(walk / "calibration.toml"), "--centroids",
                                       str(walk / "centroids.csv"), "--out",
                                       str(tmp_path / "o.txt"), "--quiet"])
    assert result.exit_code == 1
    assert "unknown output format '.txt'" in result.stderr and "Traceback" not in result.output
    assert not list(tmp_path.iterdir())


def test_a_run_with_trc_output_writes_it_and_skips_the_evaluation(walk, tmp_path):
    from click.testing import CliRunner

    from distmocap.cli import main

    cfg = tmp_path / "job.toml"
    cfg.write_text(f'[capture]\ncalibration = "{(walk / "calibration.toml").as_posix()}"\n'
                   f'centroids = "{(walk / "centroids.csv").as_posix()}"\n'
                   f'truth = "{(walk / "truth.csv").as_posix()}"\n[run]\noutput_format = "trc"\n'
                   f'out_dir = "{(tmp_path / "out").as_posix()}"\n[tracking]\nenabled = true\n')
    result = CliRunner().invoke(main, ["run", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    assert "TRC file is not read back" in result.stdout
    assert (tmp_path / "out" / "recon.trc").read_text().startswith("PathFileType\t4")
    result = CliRunner().invoke(main, ["evaluate", "--truth", str(walk / "truth.csv"),
                                       "--recon", str(tmp_path / "out" / "recon.trc")])
    assert result.exit_code == 1 and "not read back" in result.stderr


def test_tracking_is_on_by_default_when_the_frame_rate_is_known():
    from distmocap.track import TrackingParams

    assert TrackingParams().enabled is None
    assert TrackingParams().resolved(True).enabled is True
    assert TrackingParams().resolved(False).enabled is False
    assert TrackingParams(enabled=False).resolved(True).enabled is False
    assert TrackingParams(enabled=True).resolved(False).enabled is True


@pytest.mark.parametrize("rate, tracked", [("", False), ("rate_hz = 100.0\n", True)])
def test_a_run_tracks_a_capture_whose_frame_rate_it_is_given(walk, tmp_path, rate, tracked):
    # no [tracking] table: a recorded capture is tracked when its [capture] table gives the
    # frame rate (a scene always has one)
    import json

    from click.testing import CliRunner

    from distmocap.cli import main

    cfg = tmp_path / "job.toml"
    cfg.write_text(f'[capture]\ncalibration = "{(walk / "calibration.toml").as_posix()}"\n'
                   f'centroids = "{(walk / "centroids.csv").as_posix()}"\n{rate}'
                   f'[run]\nout_dir = "{(tmp_path / "out").as_posix()}"\n')
    result = CliRunner().invoke(main, ["run", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert (summary["reconstruction"]["tracking"] is not None) == tracked
    assert (tmp_path / "out" / "recon.rejected.csv").exists() == tracked
    header = (tmp_path / "out" / "recon.csv").read_text().splitlines()[0]
    assert ("track" in header.split(",")) == tracked
