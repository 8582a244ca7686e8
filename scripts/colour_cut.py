#!/usr/bin/env python
"""Would putting a bicolour fruit's green points back fix its reported centre? (issue 13)

docs/ACCURACY.md, "Colour-cut fruit: the green part put back (measured, not built)". A
report-only completion step after the refinement, in Python (a replica, to measure the rule
before building it): for each detection, the colour-REJECTED scan points (R - G <= delta)
inside its points' bounding box enlarged by ``--margin``, voxelized (4 mm centroids, as the
front end does), are added when they

* lie within ``--tol`` of the reported body's surface, the body stretched ``--stretch`` times
  along its main axis (a cut fruit's body closes a little past the cut, its true end lies up
  to ~1.4 main semi-axes from the centre);
* are reached from the fruit's own points through a chain of steps of at most ``--step``,
  the chain starting at a *seam* of candidates whose mean R - G is above ``--seam`` (the
  ripening gradient of a bicolour fruit; leaves, stems, stalks and green neighbours touch the
  fruit with R - G well below 0); ``--seam none`` drops that test;
* leave the union's refit RMS within ``--rms-k`` times the fruit's own fit, and the added
  points' RMS about the union body within ``--fit-k`` times the own points' (the green part
  continues the surface as well as the red part lies on it; a leaf or a stalk does not);

grown over ``--rounds`` rounds (each round against the last union body), for bodies at least
``--elong`` times as long as wide (0: all; the issue's slide of the centre along the axis is a
property of elongated bodies, whose reported centre is read along the axis). The union is
then refitted as refine/shape.rs reports a body (per-axis fit, the scale-prior refit for
narrow or elongated bodies) and its centre / length read as refine/shape.rs does.

Printed per family, the medians of centre error (mm), |length| and |width| error (%) for:
``base`` (detect()'s report), ``replica`` (the Python replica of the report on the
detection's own points: the floor the completion is to be compared with, since the replica
is not bit-identical to the Rust report) and ``complete``; per fruit class of
scripts/centres.py (whole / colour cut / view cut) the centre median replica -> complete.
Needs scipy (the ``test`` / ``bench`` extras).

    python scripts/colour_cut.py --split tuning
    python scripts/colour_cut.py --split none --families bell/rgbd-single --seeds 200,201
    python scripts/colour_cut.py --split tuning --seam none --elong 0   # without the seam test
    python scripts/colour_cut.py --split tuning --families bell/rgbd-multi --list  # per fruit
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

import fruitcluster.refine as fr
from fruitcluster import voxel_downsample
from fruitcluster.evaluate import evaluate
from fruitcluster.scenes._model import PART_NAMES
from fruitcluster.validation import detection_sizes, select

from centres import detect_seen  # scripts/centres.py (run as python scripts/colour_cut.py)

TUNING = ("bell/rgbd-multi,bell/rgbd-single,bell/photo,lamuyo/rgbd-multi,lamuyo/rgbd-single,lamuyo/photo,"
          "pointed/rgbd-multi,pointed/photo,conical/rgbd-multi,conical/rgbd-single")
VOXEL = 0.004
DELTA = 40.0


@dataclass(frozen=True)
class Rule:
    tol: float = 0.005
    stretch: float = 1.5
    step: float = 0.008
    margin: float = 0.06
    rms_k: float = 1.2
    fit_k: float = 1.0
    elong: float = 1.25
    seam: Optional[float] = 0.0
    rounds: int = 6
    min_add: int = 3


def report_fit(p: np.ndarray) -> Any:
    """The reported body as refine/shape.rs chooses it (replica)."""
    d = fr.fit_ellipsoid(p, max_points=300, iterations=15)
    if not d.ok:
        return d
    eq = 0.5 * (d.semi_axes[1] + d.semi_axes[2])
    if eq >= 0.04 and d.semi_axes[0] < 1.6 * eq:
        return d
    r = fr.fit_ellipsoid(p, prior_weight=0.02, taper_weight=0.001, size_prior="mean", max_points=150, iterations=15)
    return r if r.ok else d


def surface_distance(q: np.ndarray, f: Any, stretch: float = 1.0) -> np.ndarray:
    """Radial distance of q from the ellipsoid of f (taper and bend ignored), main axis stretched."""
    u = (q - f.center) @ f.rotation.T
    a = f.semi_axes * np.array([stretch, 1.0, 1.0])
    s = np.maximum(np.linalg.norm(u / a, axis=1), 1e-12)
    return np.abs(np.linalg.norm(u, axis=1) * (1.0 - 1.0 / s))


def observed(f: Any, pts: np.ndarray) -> tuple[float, np.ndarray]:
    """Length and centre read from the body f and its points, as refine/shape.rs `observed`."""
    a = f.semi_axes
    t = (pts - f.center) @ f.rotation[0]
    hi, lo, a0 = max(0.0, float(t.max())), min(0.0, float(t.min())), float(a[0])
    if a0 >= 1.25 * 0.5 * (a[1] + a[2]):
        def end(reach: float) -> float:
            return a0 if reach < 0.5 * a0 else min(reach, 1.2 * a0)
        top, bot = end(hi), -end(-lo)
        return top - bot, f.center + 0.5 * (top + bot) * f.rotation[0]
    return min(hi, a0) - max(lo, -a0), f.center


def voxelize(p: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voxel centroids of `p` (VOXEL edge, as the front end's grid) and each voxel's mean `w`."""
    g = voxel_downsample(p, VOXEL)
    return g.xyz, np.bincount(g.inverse, weights=w, minlength=len(g.counts)) / g.counts


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else 0.0


def complete(xyz: np.ndarray, rg: np.ndarray, own: np.ndarray, rule: Rule) -> Optional[dict[str, Any]]:
    """The completion of one detection (own: its refinement points); None if the body fails."""
    f = report_fit(own)
    if not f.ok:
        return None
    length, centre = observed(f, own)
    out = dict(replica=(centre, length, f.width), complete=(centre, length, f.width), added=own[:0])
    a = f.semi_axes
    if a[0] < rule.elong * 0.5 * (a[1] + a[2]):
        return out
    lo, hi = own.min(0) - rule.margin, own.max(0) + rule.margin
    inb = np.all((xyz >= lo) & (xyz <= hi), axis=1) & (rg <= DELTA)
    if np.count_nonzero(inb) < rule.min_add:
        return out
    cand, cand_rg = voxelize(xyz[inb], rg[inb])
    added = np.zeros(len(cand), bool)
    cur = f
    for _ in range(rule.rounds):
        idx = np.flatnonzero(surface_distance(cand, cur, rule.stretch) < rule.tol)
        if idx.size == 0:
            break
        tree = cKDTree(cand[idx])
        reached = np.zeros(idx.size, bool)
        start = sorted({j for nb in tree.query_ball_point(np.vstack([own, cand[added]]), rule.step) for j in nb})
        if rule.seam is not None:
            start = [j for j in start if added[idx[j]] or cand_rg[idx[j]] > rule.seam]
        stack = start
        reached[stack] = True
        while stack:
            stack = sorted({j for nb in tree.query_ball_point(cand[idx[stack]], rule.step) for j in nb
                            if not reached[j]})
            reached[stack] = True
        new = np.zeros(len(cand), bool)
        new[idx[reached]] = True
        if not (new & ~added).any():
            break
        g = report_fit(np.vstack([own, cand[new]]))
        if not g.ok or g.rms > rule.rms_k * max(f.rms, 0.001):
            break
        if rms(surface_distance(cand[new & ~added], g)) > rule.fit_k * max(rms(surface_distance(own, g)), 0.001):
            break
        added, cur = new, g
    if np.count_nonzero(added) >= rule.min_add:
        union = np.vstack([own, cand[added]])
        length, centre = observed(cur, union)
        out["complete"], out["added"] = (centre, length, cur.width), cand[added]
    return out


def scene_rows(fam: str, seed: int, rule: Rule) -> list[dict[str, Any]]:
    sc, det, ref, pts = detect_seen(fam, seed)
    f = sc.fruits
    rg = sc.rgb[:, 0].astype(np.float64) - sc.rgb[:, 1].astype(np.float64)
    g = np.flatnonzero(sc.gt_mask())
    score = evaluate(det.centers, f.centers[g], f.radii[g])
    lengths, widths = detection_sizes(det)
    tree: Optional[cKDTree] = None
    rows = []
    for j, fi in enumerate(g):
        k = int(score.fruit_detection[j])
        if k < 0 or f.visible_fraction[fi] <= 0.5 or lengths is None or widths is None:
            continue
        own = pts[ref.labels == k]
        c = complete(sc.xyz, rg, own, rule)
        if c is None:
            continue
        tc, ta, tl, tw = f.centers[fi], f.axes[fi], f.lengths[fi], f.widths[fi]
        mine, whole = (own - tc) @ ta, (sc.xyz[sc.fruit_id == fi] - tc) @ ta
        cls = ("colour" if np.ptp(mine) < 0.8 * np.ptp(whole) else
               "view" if np.ptp(whole) < 0.8 * tl else "whole")

        def err(centre: np.ndarray, length: float, width: float) -> tuple[float, float, float]:
            return (float(np.linalg.norm(centre - tc)) * 1e3, abs(length / tl - 1) * 100, abs(width / tw - 1) * 100)

        src: dict[str, int] = {}
        if len(c["added"]):
            tree = tree or cKDTree(sc.xyz)
            _, nn = tree.query(c["added"])
            for part, fid in zip(sc.part[nn], sc.fruit_id[nn]):
                name = PART_NAMES[part]
                if name in ("fruit", "peduncle"):
                    name += "(own)" if fid == fi else "(other)"
                src[name] = src.get(name, 0) + 1
        rows.append(dict(family=fam, seed=seed, fruit=int(fi), cls=cls, added=len(c["added"]), sources=src,
                         base=err(det.centers[k], float(lengths[k]), float(widths[k])),
                         replica=err(*c["replica"]), complete=err(*c["complete"])))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="tuning", choices=("tuning", "none"))
    ap.add_argument("--families", default=TUNING)
    ap.add_argument("--seeds", default="")
    ap.add_argument("--list", action="store_true", help="print every fruit the completion changed")
    d = Rule()
    for name in ("tol", "stretch", "step", "margin", "rms_k", "fit_k", "elong"):
        ap.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(d, name))
    ap.add_argument("--seam", default=str(d.seam), help="R - G of the seam's candidates, or 'none'")
    ap.add_argument("--rounds", type=int, default=d.rounds)
    ap.add_argument("--min-add", type=int, default=d.min_add)
    a = ap.parse_args(argv)
    rule = Rule(tol=a.tol, stretch=a.stretch, step=a.step, margin=a.margin, rms_k=a.rms_k, fit_k=a.fit_k,
                elong=a.elong, seam=None if a.seam == "none" else float(a.seam), rounds=a.rounds, min_add=a.min_add)
    fams = [s for s in a.families.split(",") if s]
    seeds = [int(s) for s in a.seeds.split(",") if s] or None
    if a.split == "none" and not seeds:
        ap.error("--split none needs --seeds")
    print(rule)
    rows = [r for fam, seed in select(None if a.split == "none" else a.split, fams, seeds)
            for r in scene_rows(fam, seed, rule)]
    print("| family | sized | changed | centre mm base / replica / complete | length % | width % "
          "| > 10 mm | whole | colour cut | view cut |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for fam in fams:
        rs = [r for r in rows if r["family"] == fam]
        if not rs:
            continue
        m = {key: np.median(np.array([r[key] for r in rs]), axis=0) for key in ("base", "replica", "complete")}
        over = {key: sum(r[key][0] > 10 for r in rs) for key in ("base", "replica", "complete")}
        cells = []
        for cls in ("whole", "colour", "view"):
            e = [(r["replica"][0], r["complete"][0]) for r in rs if r["cls"] == cls]
            cells.append(f"{len(e)}: {np.median([x[0] for x in e]):.1f} -> {np.median([x[1] for x in e]):.1f}"
                         if e else "")
        print(f"| {fam} | {len(rs)} | {sum(r['added'] > 0 for r in rs)} | "
              + " / ".join(f"{m[k][0]:.1f}" for k in ("base", "replica", "complete")) + " | "
              + " / ".join(f"{m[k][1]:.1f}" for k in ("base", "replica", "complete")) + " | "
              + " / ".join(f"{m[k][2]:.1f}" for k in ("base", "replica", "complete")) + " | "
              + " / ".join(str(over[k]) for k in ("base", "replica", "complete")) + " | " + " | ".join(cells) + " |")
    if a.list:
        for r in rows:
            if r["added"]:
                print(f"{r['family']} {r['seed']} fruit {r['fruit']} {r['cls']}: centre {r['replica'][0]:.1f} -> "
                      f"{r['complete'][0]:.1f} mm, length {r['replica'][1]:.0f} -> {r['complete'][1]:.0f} %, "
                      f"{r['added']} voxels from {r['sources']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
