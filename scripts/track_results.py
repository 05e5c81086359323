"""Tracking against its targets (issue 19), into docs/results.md (section ``tracking``).

For each scenario and noise level: generate the capture (100 Hz), reconstruct it with the
centralized reconstructor (``camera_error_px`` = the noise: the reconstruction is told the
noise, tracking is what is measured here), score the per-frame points against the truth, then
feed the same points through the tracker (`distmocap.pipeline.TrackingWriter`, default
`TrackingParams`) and score the tracked output: ghosts and misses before and after (temporal
rejection and bridging), identity switches per 10,000 matched marker-frames, the share of each
marker's frames on its majority trajectory (mean and lowest), the tracker's time per frame
(thread CPU time inside the tracker, writing excluded, this process, one core) and its lag.

Scenarios:

- ``ring-32-c3d6``: a wall ring of 32 cameras around an 8 x 8 m room, 6 copies of a real C3D
  capture (``tests/data/pyc3d_my-motion.c3d``: 26 lower-body markers, real gaps), placed with
  random headings and start samples, a copy leaving when its file ends (``beyond_end =
  "absent"``: a loop would teleport its markers across the room, a switch no tracker can avoid),
  at 100 Hz: the file's 50 Hz samples interpolated half-way (the scene generator interpolates
  a file slower than the scene, `distmocap.scene.subjects.C3DSubjects`);
- ``thesis-256``: the thesis's scene (256 ceiling cameras, 18 people walking, 846 markers).

Usage::

    python scripts/track_results.py --write             # 400 frames, 0.5 1 2 px (~10 min)
    python scripts/track_results.py --quick             # 100 frames, 0.5 1 px, no file written
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as common

common.force_single_thread()

REPO = Path(__file__).resolve().parents[1]
RING = """seed = 11
rate_hz = 100.0
[room]
size = [8.0, 8.0, 3.5]
[cameras]
focal_px = 1000.0
resolution = [2048, 2048]
d_min = 0.3
d_max = 12.0
[[rigs]]
kind = "wall_ring"
count = 32
height = 2.4
inset = 0.15
aim = [0.0, 0.0, 0.6]
[[subjects]]
kind = "c3d"
name = "walker"
file = "{c3d}"
copies = 6
beyond_end = "absent"
[detection]
noise_px = 0.5
"""


def scenario_config(name: str, folder: Path) -> Path:
    if name == "ring-32-c3d6":
        path = folder / "ring-32-c3d6.toml"
        path.write_text(RING.format(c3d=(REPO / "tests" / "data" / "pyc3d_my-motion.c3d")
                                    .as_posix()))
        return path
    return common.scenario_path(name)


def prepare(name: str, sigma: float, frames: int, folder: Path) -> tuple:
    """The capture and its per-frame points (``plain.csv``) in ``folder/NAME-SIGMA-FRAMES``,
    generated and reconstructed unless already there (``--cache``). Returns (folder, rate_hz,
    markers per frame)."""
    import json

    from distmocap.io.calibration import read_calibration
    from distmocap.jobs import load_scene_for_generate
    from distmocap.pipeline import reconstruct_file
    from distmocap.reconstruct.centralized import CentralizedReconstructor
    from distmocap.reconstruct.params import ReconstructionParams
    from distmocap.scene.scenarios import write_scene

    cap = folder / f"{name}-{sigma:g}-{frames}"
    done = cap / "prepared.json"
    if done.exists():
        info = json.loads(done.read_text())
        return cap, info["rate_hz"], info["markers"]
    cfg = load_scene_for_generate(scenario_config(name, folder), frames=frames, noise_px=sigma)
    rate = float(cfg.rate_hz)
    stats = write_scene(cfg, cap, progress=False).to_dict()
    rig = read_calibration(cap / "calibration.toml")
    centroids = next(p for p in (cap / "centroids.csv", cap / "centroids.dmcb") if p.exists())
    rec = CentralizedReconstructor(rig, ReconstructionParams(camera_error_px=sigma))
    reconstruct_file(rig, centroids, cap / "plain.csv", rec, rate_hz=rate, progress=False)
    markers = stats.get("markers_per_frame")
    done.write_text(json.dumps({"rate_hz": rate, "markers": markers}))
    return cap, rate, markers


def measure(name: str, sigma: float, frames: int, folder: Path, classify: bool = False) -> dict:
    from distmocap.evaluate import evaluate
    from distmocap.io.recon import ReconWriter, iter_recon
    from distmocap.io.truth import iter_truth
    from distmocap.pipeline import TrackingWriter
    from distmocap.track import TrackingParams

    cap, rate, markers = prepare(name, sigma, frames, folder)
    plain = cap / "plain.csv"
    before = evaluate(iter_truth(cap / "truth.csv"), iter_recon(plain))
    tracked = cap / "tracked.csv"
    params = TrackingParams()
    writer = TrackingWriter(ReconWriter(tracked, with_cameras=True, with_tracks=True),
                            ReconWriter(cap / "tracked.rejected.csv", with_cameras=True),
                            params.tracker(rate))
    n = 0
    for frame in iter_recon(plain):
        writer.write(frame)
        n += 1
    writer.close()
    cpu = writer.tracker_s
    after = evaluate(iter_truth(cap / "truth.csv"), iter_recon(tracked))
    b, a = before.to_dict(), after.to_dict()
    t = a["tracking"]
    row = {"scenario": name, "sigma": sigma, "frames": n, "rate_hz": rate,
           "markers": round(markers or b["truth"] / n, 1),
           "ghosts_before": b["ghosts"], "ghosts_after": a["ghosts"],
           "missed_before": b["missed"], "missed_after": a["missed"],
           "reconstructable": b["reconstructable"],
           "switches_per_10k": t["switches_per_10k"], "share_mean": t["majority_share_mean"],
           "share_min": t["majority_share_min"], "ms_per_frame": 1000.0 * cpu / n,
           "lag_frames": writer.stats["lag_frames"], "rejected": writer.stats["rejected"],
           "bridged": writer.stats["bridged"], "spikes": writer.stats["spikes"],
           "tracks": writer.stats["tracks"],
           "point_error_mm": writer.stats["point_error_mm"]}
    if classify:
        from _track_ghosts import classify_ghosts
        row["ghosts_plain"] = classify_ghosts(iter_truth(cap / "truth.csv"), iter_recon(plain))
        row["ghosts_tracked"] = classify_ghosts(iter_truth(cap / "truth.csv"),
                                                iter_recon(tracked))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["ring-32-c3d6", "thesis-256"])
    ap.add_argument("--sigmas", nargs="+", type=float, default=None)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--write", action="store_true", help="write docs/results.md")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep the captures and their per-frame points in this folder and "
                         "reuse them (the tracker is what changes between runs)")
    ap.add_argument("--classify", action="store_true",
                    help="count the ghosts and misses by class (scripts/_track_ghosts.py)")
    args = ap.parse_args(argv)
    sigmas = args.sigmas or ([0.5, 1.0] if args.quick else [0.5, 1.0, 2.0])
    frames = args.frames or (100 if args.quick else 400)
    rows = []
    with tempfile.TemporaryDirectory(prefix="dmc-track-") as tmp:
        folder = args.cache or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for name in args.scenarios:
            for sigma in sigmas:
                common.log(f"tracking: {name} at {sigma:g} px, {frames} frames")
                rows.append(measure(name, sigma, frames, folder, args.classify))
                common.log(f"  {rows[-1]}")
    table = common.md_table(
        ["scenario", "px", "frames", "Hz", "markers/frame", "ghosts: points / tracked",
         "missed: points / tracked", "switches per 10k", "on majority track: mean / lowest",
         "rejected / spikes / bridged", "tracker ms/frame", "lag"],
        [[r["scenario"], f"{r['sigma']:g}", r["frames"], f"{r['rate_hz']:g}", r["markers"],
          f"{r['ghosts_before']} / {r['ghosts_after']}",
          f"{r['missed_before']} / {r['missed_after']}", f"{r['switches_per_10k']:.2f}",
          f"{100 * r['share_mean']:.2f} % / {100 * r['share_min']:.1f} %",
          f"{r['rejected']} / {r['spikes']} / {r['bridged']}",
          f"{r['ms_per_frame']:.2f}", r["lag_frames"]] for r in rows])
    classes = ""
    if args.classify:
        def cls(c, name):
            return str(c.get(name, 0))
        classes = "\n".join([
            "",
            "What the ghosts and misses are (`--classify`, `scripts/_track_ghosts.py`), per-frame "
            "points / tracked output. A ghost is *displaced* when the nearest marker within 100 mm "
            "is itself missed (a miss and a ghost at the same place: the marker's point 15-100 mm "
            "off; *on its track*: the ghost's trajectory is that marker's in most of its other "
            "frames), a *fragment* when the nearest marker lies within 30 mm and was found (a "
            "second point of a found marker), *near* when it lies 30-100 mm away and was found, "
            "*far* beyond 100 mm (a wrong correspondence). A miss is *displaced* with a ghost "
            "within 100 mm, else *lost*.",
            "",
            common.md_table(
                ["scenario", "px", "ghosts", "displaced (15-30 / 30-100 mm)",
                 "displaced on its track", "fragment", "near", "far",
                 "missed displaced", "missed lost"],
                [[r["scenario"], f"{r['sigma']:g}"] + [
                    " / ".join(v) for v in zip(*[
                        [cls(c, "ghosts"),
                         f"{cls(c, 'displaced')} ({cls(c, 'displaced_15_30')} / "
                         f"{cls(c, 'displaced_30_100')})",
                         cls(c, "displaced_on_its_track") if c is r["ghosts_tracked"] else "-",
                         cls(c, "fragment"), cls(c, "near"), cls(c, "far"),
                         cls(c, "missed_displaced"), cls(c, "missed_lost")]
                        for c in (r["ghosts_plain"], r["ghosts_tracked"])])]
                 for r in rows]),
        ])
    body = "\n".join([
        "## Tracking (issue 19)",
        "",
        common.provenance(),
        "",
        "Centralized reconstruction told the noise (`camera_error_px` = px), then the same points "
        "through the tracker at its defaults (docs/tracking.md). Ghosts and missed: "
        "`distmocap evaluate` (15 mm), per-frame points / tracked output. Switches, majority "
        "shares: `evaluate`'s tracking metrics. "
        "Rejected: short-lived points; spikes: points far off their trajectory's course for "
        "one frame, replaced by the midpoint of its neighbours; bridged: samples interpolated "
        "over gaps. Tracker time: thread CPU time inside the tracker (the writing of the files "
        "excluded), on the shared VM under the other engineers' load.",
        "",
        table,
        classes,
    ])
    print(body)
    if args.write:
        common.write_section("tracking", body)
        common.log("wrote docs/results.md (tracking)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
