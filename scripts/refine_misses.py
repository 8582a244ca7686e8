"""Missed fruit that reach the refinement: where their points went and where the body sat.

For every counted fruit of the chosen scenes that detect() misses with at least 12 voxel rows
after the front end (scripts/misses.py classifies them; issue 13, docs/ACCURACY.md "Single-view
misses in the refinement"): its stage (merged into a neighbour's detection, into a detection on
no fruit, or rejected), its nearest neighbour's surface gap (centre distance minus both bounding
radii, mm; negative: the bounding spheres overlap), and for each of the (at most two) detections
holding its points: how many of the fruit's points, of how many in all, the reported centre's
distance to the true centre against the counting radius (radius + 10 mm), and the centre's depth
behind the fruit's points along the view (the ray from the scan's first camera to the points'
centroid, mm; the true centre's depth for comparison). For a "merged-fp" detection: two spheres
fitted to its points with the size prior of the refinement (toward 4 cm), started 4 cm on each
side of their plane, their RMS and where their centre falls (the body the sensor could have
seen: behind the points, or in front of them).

The camera is read from the scene (``Scene.cameras``): detect() is given no viewpoint.

    python scripts/refine_misses.py --split none --families bell/rgbd-single,lamuyo/rgbd-single,conical/rgbd-single \
        --seeds $(seq -s, 200 259)
"""

from __future__ import annotations

import argparse
import collections
import sys
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from fruitcluster.clustering import subtractive_clustering
from fruitcluster.frontend import run_front_end
from fruitcluster.params import DetectParams
from fruitcluster.refine import refine_detections
from fruitcluster.validation import cached_scene, select

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from misses import MIN_POINTS, classify  # noqa: E402

#: Weight of the radius prior (toward 4 cm) in the two side fits, per metre of residual.
PRIOR = 0.3


def side_fit(p: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Sphere (centre (3,), radius m, RMS m) fitted to ``p`` (N, 3) from centre ``start``."""
    def res(x: np.ndarray) -> np.ndarray:
        return np.r_[np.linalg.norm(p - x[:3], axis=1) - x[3], PRIOR * (x[3] - 0.04)]
    s = least_squares(res, np.r_[start, 0.04])
    r = np.linalg.norm(p - s.x[:3], axis=1) - s.x[3]
    return s.x[:3], float(s.x[3]), float(np.sqrt(np.mean(r ** 2)))


def trace(fam: str, seed: int, recs: list[dict[str, Any]], params: DetectParams) -> list[str]:
    """One line per record of ``recs`` (misses.py's) that reached the refinement."""
    want = [r for r in recs if r["inliers"] >= MIN_POINTS and r["stage"] in ("merged", "merged-fp", "rejected")]
    if not want:
        return []
    sc = cached_scene(fam, seed)
    fe = run_front_end(sc.xyz, sc.rgb, params.front_end, {})
    cp = params.clustering
    cl = subtractive_clustering(fe.points, ra=cp.ra, rb=cp.rb, t_min=cp.t_min, r=cp.r, cutoff=cp.cutoff)
    ref = refine_detections(fe.points, cl, rgb=fe.point_colors(), **params.refinement.kwargs())
    f = sc.fruits
    nf = len(f.centers)
    counts = np.zeros((fe.cloud.shape[0], nf + 1), np.int64)
    np.add.at(counts, (fe.inverse, sc.fruit_id[fe.fruit_idx] + 1), 1)
    row_fid = (counts.argmax(axis=1) - 1)[fe.keep]
    cam = sc.cameras[0][:3, 3]
    lines = []
    for rec in want:
        fi = rec["fruit"]
        mine = row_fid == fi
        c0, rad = f.centers[fi], float(f.radii[fi])
        pc = fe.points[mine].mean(axis=0)
        v = (pc - cam) / np.linalg.norm(pc - cam)
        gap = min((np.linalg.norm(f.centers[j] - c0) - f.radii[j] - rad for j in range(nf) if j != fi),
                  default=np.inf)
        s = (f"{fam} {seed} fruit {fi} {rec['kind']} {rec['stage']}: R {1e3 * rad:.0f} L {1e3 * f.lengths[fi]:.0f}"
             f" W {1e3 * f.widths[fi]:.0f} visible {rec['visible']:.2f} points {int(mine.sum())}"
             f" gap {1e3 * gap:.0f} true depth {1e3 * (c0 - pc) @ v:.0f}")
        if rec["stage"] == "rejected":
            s += f" rescued by {rec.get('rescued_by')} n {rec.get('n')} rms {rec.get('rms_mm')} plane {rec.get('plane_mm')}"
        lab = ref.labels[mine]
        for d, n in collections.Counter(lab[lab >= 0].tolist()).most_common(2):
            dc = ref.centers[d]
            comp = collections.Counter(row_fid[ref.labels == d].tolist()).most_common(3)
            s += (f" | det {d}: {n} of {ref.n_points[d]} {dict(comp)} centre off {1e3 * np.linalg.norm(dc - c0):.0f}"
                  f"/{1e3 * rad + 10:.0f} depth {1e3 * (dc - pc) @ v:.0f} semi {[round(1e3 * a) for a in ref.semi_axes[d]]}")
        if rec["stage"] == "merged-fp" and lab.max() >= 0:
            d = collections.Counter(lab[lab >= 0].tolist()).most_common(1)[0][0]
            p = fe.points[ref.labels == d]
            q = p - p.mean(axis=0)
            normal = np.linalg.eigh(q.T @ q)[1][:, 0]
            if normal @ v < 0:
                normal = -normal  # away from the camera
            for name, sgn in (("behind", 1.0), ("in front", -1.0)):
                c, r, rms = side_fit(p, p.mean(axis=0) + sgn * 0.04 * normal)
                s += (f" | {name}: rms {1e3 * rms:.2f} r {1e3 * r:.0f} depth {1e3 * (c - pc) @ v:.0f}"
                      f" off {1e3 * np.linalg.norm(c - c0):.0f}")
        lines.append(s)
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="tuning", help="tuning, validation, heldout or none (then give --families and --seeds)")
    ap.add_argument("--families", default=None, help="comma-separated")
    ap.add_argument("--seeds", default=None, help="comma-separated")
    a = ap.parse_args(argv)
    fams = a.families.split(",") if a.families else None
    seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else None
    params = DetectParams.from_kwargs()
    for fam, seed in select(None if a.split == "none" else a.split, fams, seeds):
        for line in trace(fam, seed, classify(cached_scene(fam, seed), params), params):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
