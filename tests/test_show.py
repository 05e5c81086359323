"""`distmocap show`: what each view holds, the PNG decoded, the HTML parsed."""

from __future__ import annotations

import base64
import json
from html.parser import HTMLParser

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ring_scene_toml
from distmocap.cli import EXIT_USER_ERROR, main
from distmocap.evaluate import score_frame
from distmocap.io.calibration import read_calibration
from distmocap.io.recon import ReconFrame, ReconWriter, iter_recon
from distmocap.io.truth import iter_truth
from distmocap.plan.affinity import plan_affinity
from distmocap.show import draw, plan_groups, show_files
from distmocap.show.drawing import FOUND, GHOST, MISSED


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A 12-camera ring around two people, 6 frames, reconstructed with tracks; frame 2 of the
    reconstruction gets two ghosts and loses one point (so every fate is drawn)."""
    d = tmp_path_factory.mktemp("show")
    (d / "scene.toml").write_text(ring_scene_toml(frames=6, cameras=12, people=2,
                                                  noise_px=0.2))
    assert invoke("generate", "--config", d / "scene.toml", "--out", d / "cap").exit_code == 0
    cal, cen = d / "cap" / "calibration.toml", d / "cap" / "centroids.csv"
    assert invoke("plan", "--calibration", cal, "--out", d / "plan.json").exit_code == 0
    r = invoke("reconstruct", "--calibration", cal, "--centroids", cen, "--out", d / "r.csv",
               "--track", "--quiet")
    assert r.exit_code == 0, r.output
    frames = list(iter_recon(d / "r.csv"))
    f2 = frames[2]
    keep = np.arange(1, len(f2))
    ghosts = np.array([[0.0, 0.0, 2.9], [0.3, -0.4, 2.8]])
    frames[2] = ReconFrame(2, np.vstack([f2.X[keep], ghosts]),
                           np.concatenate([f2.n_rays[keep], [3, 3]]),
                           np.concatenate([f2.residual_px[keep], [0.1, 0.1]]),
                           track=np.concatenate([f2.track[keep], [-1, -1]]))
    with ReconWriter(d / "edited.csv", with_tracks=True) as w:
        for f in frames:
            w.write(ReconFrame(f.frame, f.X, f.n_rays, f.residual_px, track=f.track))
    return d


def test_frame_view_sorts_points_into_found_missed_and_ghosts(capture):
    rig = read_calibration(capture / "cap" / "calibration.toml")
    recon = list(iter_recon(capture / "edited.csv"))
    truth = next(t for t in iter_truth(capture / "cap" / "truth.csv") if t.frame == 2)
    drawing = draw(rig, recon_frames=recon, truth_frame=truth, frame=2)
    score = score_frame(truth.X, truth.n_views, recon[2].X)
    found, missed, ghosts = (next(layer for layer in drawing.layers if layer.name.startswith(k))
                             for k in ("found", "missed", "ghosts"))
    assert found.count == score.found and missed.count == score.missed >= 1
    assert ghosts.count == score.ghosts >= 2
    assert found.count + ghosts.count == len(recon[2])
    np.testing.assert_allclose(ghosts.xyz[-2:], [[0.0, 0.0, 2.9], [0.3, -0.4, 2.8]])
    assert drawing.views == ("rig", "frame", "tracks")
    assert drawing.layer("cameras").count == len(rig) == 12


def test_tracks_view_draws_one_polyline_per_trajectory(capture):
    rig = read_calibration(capture / "cap" / "calibration.toml")
    recon = list(iter_recon(capture / "r.csv"))
    drawing = draw(rig, recon_frames=recon, frame=0)
    tracks = next(layer for layer in drawing.layers if layer.name.startswith("tracks"))
    ids = {int(t) for f in recon for t in f.track if t >= 0}
    assert tracks.count == len(ids)
    # the polylines hold every tracked sample, one NaN row after each
    samples = sum(int((f.track >= 0).sum()) for f in recon)
    gaps = int(np.isnan(tracks.xyz[:, 0]).sum())
    assert len(tracks.xyz) - gaps == samples and gaps >= len(ids)


def test_plan_groups_are_whole_subtrees(capture):
    rig = read_calibration(capture / "cap" / "calibration.toml")
    plan = plan_affinity(rig)
    group_of = plan_groups(plan, n_groups=4)
    assert group_of.min() == 0 and 2 <= group_of.max() + 1 <= 4
    subtrees = [set(n.cameras) for n in plan.nodes] + [{c} for c in range(len(rig))]
    for g in range(group_of.max() + 1):
        assert set(np.flatnonzero(group_of == g)) in subtrees
    drawing = draw(rig, plan=plan)
    assert drawing.views == ("rig", "plan")
    assert sum(layer.count for layer in drawing.layers
               if layer.name.startswith("subtree")) == len(rig)


def _colour_pixels(png, hex_colour, tol=0.02) -> int:
    rgb = np.array([int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return int((np.abs(png[:, :, :3] - rgb).max(axis=2) < tol).sum())


def test_png_holds_the_three_fates_in_their_colours(capture, tmp_path):
    import matplotlib.image
    cal, truth = capture / "cap" / "calibration.toml", capture / "cap" / "truth.csv"
    pngs, fates = {}, {}
    for name, recon in (("edited", capture / "edited.csv"), ("clean", capture / "r.csv")):
        drawing = show_files(tmp_path / f"{name}.png", cal, recon=recon, truth=truth, frame=2)
        pngs[name] = matplotlib.image.imread(tmp_path / f"{name}.png")
        fates[name] = {layer.name.split()[0]: layer.count for layer in drawing.layers
                       if layer.name.split()[0] in ("found", "missed", "ghosts")}
    assert pngs["edited"].shape[:2] == (1200, 1600)
    # the legend shows each fate's colour in both pictures; the points add to it
    assert fates["edited"]["ghosts"] >= fates["clean"]["ghosts"] + 2
    assert fates["edited"]["missed"] >= fates["clean"]["missed"] + 1
    for colour in (FOUND, MISSED, GHOST):
        assert _colour_pixels(pngs["edited"], colour) > 20, colour
    for colour in (MISSED, GHOST):
        assert _colour_pixels(pngs["edited"], colour) > _colour_pixels(pngs["clean"], colour) + 20


class _Scripts(HTMLParser):
    def __init__(self):
        super().__init__()
        self.scripts, self.src, self._in = [], [], False

    def handle_starttag(self, tag, attrs):
        if tag == "script":
            self._in = True
            self.scripts.append("")
            self.src.extend(v for k, v in attrs if k == "src")

    def handle_endtag(self, tag):
        self._in = tag != "script" and self._in

    def handle_data(self, data):
        if self._in:
            self.scripts[-1] += data


def _values(v):
    if isinstance(v, dict):  # plotly's typed array: {"dtype": "f8", "bdata": base64}
        return np.frombuffer(base64.b64decode(v["bdata"]), dtype=v["dtype"]).astype(float)
    return np.array([np.nan if x is None else x for x in v], dtype=float)


def test_html_is_self_contained_and_holds_every_layer(capture, tmp_path):
    out = tmp_path / "view.html"
    drawing = show_files(out, capture / "cap" / "calibration.toml", plan=capture / "plan.json",
                         recon=capture / "edited.csv", truth=capture / "cap" / "truth.csv",
                         frame=2)
    parser = _Scripts()
    parser.feed(out.read_text())
    assert parser.src == []  # nothing fetched from a network
    assert any("plotly" in s and len(s) > 1_000_000 for s in parser.scripts)  # plotly.js inside
    call = next(s for s in parser.scripts if "Plotly.newPlot(" in s)
    args = call[call.index("Plotly.newPlot(") + len("Plotly.newPlot("):]
    args = args[args.index(",") + 1:].lstrip()
    traces, _ = json.JSONDecoder().raw_decode(args)
    assert [t["name"] for t in traces] == [layer.name for layer in drawing.layers]
    for trace, layer in zip(traces, drawing.layers):
        xyz = np.column_stack([_values(trace[k]) for k in "xyz"])
        np.testing.assert_allclose(xyz, layer.xyz, equal_nan=True)
    assert {"rig", "plan", "frame", "tracks"} == set(drawing.views)


def test_show_command_and_its_errors(capture, tmp_path):
    cal = capture / "cap" / "calibration.toml"
    r = invoke("show", "--calibration", cal, "--recon", capture / "r.csv", "--out",
               tmp_path / "x.png")
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output and (tmp_path / "x.png").stat().st_size > 10_000
    for args, needle in [
        (("--out", tmp_path / "x.svg"), "unknown picture format '.svg'"),
        (("--recon", capture / "r.csv", "--frame", 99, "--out", tmp_path / "y.png"),
         "no frame 99"),
        (("--plan", capture / "nope.json", "--out", tmp_path / "y.png"), "plan file not found"),
    ]:
        r = invoke("show", "--calibration", cal, *args)
        assert r.exit_code == EXIT_USER_ERROR, r.output
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], r.stderr
        assert "Traceback" not in r.output
