"""What the ghosts and misses of a reconstruction are (scripts/track_results.py --classify).

Every frame is matched to its truth the way `distmocap evaluate` matches it (one-to-one within
15 mm). Each ghost (a point matched to no marker) is put in one class, by the nearest truth
marker and what became of it:

- ``displaced``: the nearest marker within 100 mm is itself missed: a miss and a ghost at the
  same place, the marker's point reconstructed 15-100 mm off (``displaced_15_30`` /
  ``displaced_30_100`` by the distance); ``displaced_on_its_track``: of those, the ones whose
  trajectory is matched to that very marker in most of its other frames (a spike in the
  marker's own trajectory);
- ``fragment``: the nearest marker lies within 30 mm and is matched to another point (a
  second point of a marker that was found);
- ``near``: the nearest marker lies 30-100 mm away and was found (a point mixing rays of
  markers near each other);
- ``far``: no marker within 100 mm (a wrong correspondence of rays).

The trajectory of a ghost (tracked input only) is *long-lived* when it has at least 10 samples
in the whole reconstruction. A miss is ``displaced`` when a ghost lies within 100 mm of it, else
``lost`` (no point near it at all).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
from scipy.spatial import cKDTree

NEAR_M = 0.1
FRAGMENT_M = 0.03
LONG_LIVED = 10


def classify_ghosts(truth_frames, recon_frames, tolerance_m: float = 0.015) -> dict:
    """Counts of ghosts and misses by class (module docstring), over all frames."""
    from distmocap.evaluate import score_frame

    ghosts = []   # (frame, track, class, distance, marker)
    counts = Counter()
    owner_votes: dict = {}  # track -> Counter(marker)
    samples = Counter()
    recon = {r.frame: r for r in recon_frames}
    for t in truth_frames:
        r = recon.get(t.frame)
        X = r.X if r is not None else np.zeros((0, 3))
        tracks = r.track if r is not None and r.track is not None else np.full(len(X), -1)
        s = score_frame(t.X, t.n_views, X, tolerance_m)
        for tr in tracks.tolist():
            samples[tr] += 1
        for m, i in zip(s.truth_index.tolist(), s.recon_index.tolist()):
            owner_votes.setdefault(int(tracks[i]), Counter())[t.marker[m]] += 1
        matched_t = np.zeros(len(t.X), bool)
        matched_t[s.truth_index] = True
        matched_r = np.zeros(len(X), bool)
        matched_r[s.recon_index] = True
        missed = (~matched_t) & (t.n_views >= 3)
        g = np.flatnonzero(~matched_r)
        if len(g) and len(t.X):
            d, m = cKDTree(t.X).query(X[g])
        else:
            d, m = np.full(len(g), np.inf), np.zeros(len(g), np.intp)
        near_missed = set()
        for gi, di, mi in zip(g.tolist(), d.tolist(), m.tolist()):
            if di <= NEAR_M and not matched_t[mi]:
                cls = "displaced"
                near_missed.add(mi)
            elif di <= FRAGMENT_M:
                cls = "fragment"
            elif di <= NEAR_M:
                cls = "near"
            else:
                cls = "far"
            ghosts.append((t.frame, int(tracks[gi]), cls, di, t.marker[mi] if len(t.X) else ""))
        # a missed marker with a ghost near it (not necessarily its nearest) is displaced
        if len(g) and missed.any():
            dm, _ = cKDTree(X[g]).query(t.X[missed], distance_upper_bound=NEAR_M)
            counts["missed"] += int(missed.sum())
            counts["missed_displaced"] += int(np.isfinite(dm).sum())
        else:
            counts["missed"] += int(missed.sum())
    owner = {tr: c.most_common(1)[0][0] for tr, c in owner_votes.items()}
    for frame, tr, cls, d, marker in ghosts:
        counts["ghosts"] += 1
        counts[cls] += 1
        if cls == "displaced":
            counts["displaced_15_30" if d <= FRAGMENT_M else "displaced_30_100"] += 1
            if tr >= 0 and owner.get(tr) == marker:
                counts["displaced_on_its_track"] += 1
        if tr >= 0 and samples[tr] >= LONG_LIVED:
            counts[f"{cls}_long_lived"] += 1
    counts["missed_lost"] = counts["missed"] - counts["missed_displaced"]
    return dict(counts)
