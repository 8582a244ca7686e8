#!/usr/bin/env python
"""Per-fruit reported body against the truth (docs/ACCURACY.md, "Reported centres on one-sided views").

For every found fruit more than half visible (the sized fruits of fruitcluster.validation):
the centre error and its parts along the view direction (> 0: toward the camera) and along
the true main axis (> 0: toward the stalk), true and reported length / width, the reported
semi-axes, the angles of the reported main axis to the true one and to the view direction,
and how much of the fruit the detection's points cover along its axis. Each fruit is put in
one class:

* ``whole``: along the fruit's true axis the detection's points span at least 80 % of the
  span of the fruit's scanned points, and those at least 80 % of its length;
* ``colour``: the detection's points span less than 80 % of the fruit's scanned points (on
  the tuning families nearly always a bicolour fruit whose green part the colour filter
  removed; else a fruit split between detections);
* ``view``: the scan itself spans less than 80 % of the fruit's length (the image border,
  an occluding leaf or fruit).

    python scripts/centres.py                                   # rgbd-single tuning families
    python scripts/centres.py --split none --seeds 200,201,202  # extra seeds of those families
    python scripts/centres.py --families lamuyo/photo --all     # every fruit, not only > 10 mm
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Callable, Sequence

import numpy as np

import fruitcluster.refine as fr
from fruitcluster import detect
from fruitcluster.evaluate import evaluate
from fruitcluster.validation import cached_scene, detection_sizes, select

FAMILIES = "bell/rgbd-single,lamuyo/rgbd-single,conical/rgbd-single"


def seen_by_refine(call: Callable[[], Any]) -> tuple[Any, Any, np.ndarray]:
    """Run `call` (a detect() of some kind) and capture what its refinement saw.

    Returns (call's result, the refinement's result, the refinement's input points (M, 3),
    metres). Shared with scripts/colour_cut.py and scripts/complete_ab.py.
    """
    seen: dict[str, Any] = {}
    original = fr.refine_detections

    def keep(points: Any, clusters: Any = None, **kw: Any) -> Any:
        r = original(points, clusters, **kw)
        seen["points"], seen["refined"] = np.asarray(points, np.float64), r
        return r

    fr.refine_detections = keep
    try:
        out = call()
    finally:
        fr.refine_detections = original
    return out, seen["refined"], seen["points"]


def detect_seen(fam: str, seed: int) -> tuple[Any, Any, Any, np.ndarray]:
    """detect() with its defaults on one cached scene, and what its refinement saw.

    Returns (scene, detection, the refinement's result, the refinement's input points (M, 3),
    metres).
    """
    sc = cached_scene(fam, seed)
    det, refined, points = seen_by_refine(lambda: detect(sc.xyz, sc.rgb))
    return sc, det, refined, points


def fruit_rows(fam: str, seed: int) -> list[dict[str, Any]]:
    """One row per sized fruit of one scene (millimetres, degrees)."""
    sc, det, ref, pts = detect_seen(fam, seed)
    f = sc.fruits
    g = np.flatnonzero(sc.gt_mask())
    score = evaluate(det.centers, f.centers[g], f.radii[g])
    lengths, widths = detection_sizes(det)
    cams = sc.cameras[:, :3, 3]
    rows = []
    for j, fi in enumerate(g):
        k = int(score.fruit_detection[j])
        if k < 0 or f.visible_fraction[fi] <= 0.5 or lengths is None or widths is None:
            continue
        tc, ta = f.centers[fi], f.axes[fi]
        cam = cams[np.argmin(np.linalg.norm(cams - tc, axis=1))]
        view = (cam - tc) / np.linalg.norm(cam - tc)
        d = det.centers[k] - tc
        ax = ref.axes[k]
        mine = (pts[ref.labels == k] - tc) @ ta
        own = (sc.xyz[sc.fruit_id == fi] - tc) @ ta
        span, own_span = float(np.ptp(mine)), float(np.ptp(own))
        cls = "colour" if span < 0.8 * own_span else "view" if own_span < 0.8 * f.lengths[fi] else "whole"
        rows.append(dict(
            family=fam, seed=seed, fruit=int(fi), cls=cls, visible=float(f.visible_fraction[fi]),
            points=int(mine.size), err=float(np.linalg.norm(d)) * 1e3, along_view=float(d @ view) * 1e3,
            along_axis=float(d @ ta) * 1e3, length=(float(f.lengths[fi]) * 1e3, float(lengths[k]) * 1e3),
            width=(float(f.widths[fi]) * 1e3, float(widths[k]) * 1e3), semi_axes=ref.semi_axes[k] * 1e3,
            axis_deg=float(np.degrees(np.arccos(min(1.0, abs(float(ax @ ta)))))),
            view_deg=float(np.degrees(np.arccos(min(1.0, abs(float(ax @ view)))))),
            cover=(float(mine.min()) * 1e3, float(mine.max()) * 1e3, float(own.min()) * 1e3, float(own.max()) * 1e3)))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="tuning", choices=("tuning", "none"),
                    help="'none': every --families x every --seeds (seeds outside the validation split)")
    ap.add_argument("--families", default=FAMILIES, help="comma-separated family names")
    ap.add_argument("--seeds", default="", help="comma-separated seeds (default: the split's)")
    ap.add_argument("--all", action="store_true", help="print every sized fruit (default: errors > 10 mm)")
    a = ap.parse_args(argv)
    fams = [s for s in a.families.split(",") if s]
    seeds = [int(s) for s in a.seeds.split(",") if s] or None
    if a.split == "none" and not seeds:
        ap.error("--split none needs --seeds")
    rows = [r for fam, seed in select(None if a.split == "none" else a.split, fams, seeds)
            for r in fruit_rows(fam, seed)]
    for fam in fams:
        rs = [r for r in rows if r["family"] == fam]
        if not rs:
            continue
        err = np.array([r["err"] for r in rs])
        print(f"\n{fam}: {len(rs)} sized fruits, centre median {np.median(err):.1f} mm")
        for c in ("whole", "colour", "view"):
            e = np.array([r["err"] for r in rs if r["cls"] == c])
            if e.size:
                print(f"  {c:6s} {e.size:3d} fruits, centre median {np.median(e):5.1f} mm, {int((e > 10).sum())} over 10 mm")
        print("  seed fruit class  vis   n | err  view  axis | length true rep | width true rep | semi-axes "
              "| axis-true axis-view deg | span of det / scan along the true axis")
        for r in rs:
            if not a.all and r["err"] <= 10:
                continue
            s = r["semi_axes"]
            print(f"  {r['seed']} {r['fruit']:3d} {r['cls']:6s} {r['visible']:.2f} {r['points']:4d} | {r['err']:5.1f} "
                  f"{r['along_view']:5.1f} {r['along_axis']:5.1f} | {r['length'][0]:4.0f} {r['length'][1]:4.0f} | "
                  f"{r['width'][0]:3.0f} {r['width'][1]:3.0f} | {s[0]:4.1f} {s[1]:4.1f} {s[2]:4.1f} | "
                  f"{r['axis_deg']:3.0f} {r['view_deg']:3.0f} | {r['cover'][0]:4.0f} {r['cover'][1]:4.0f} / "
                  f"{r['cover'][2]:4.0f} {r['cover'][3]:4.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
