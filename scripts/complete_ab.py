#!/usr/bin/env python
"""detect() with and without the completion of colour-cut fruit, fruit by fruit (issue 13).

docs/ACCURACY.md, "Colour-cut fruit completed in the core". Each scene is detected twice
with detect()'s defaults (``fruitcluster.pipeline.run_detect``): as detect() does (the body
of the fruit-coloured points only) and with ``complete_cut=True`` (the refinement completes a
colour-cut fruit's reported body with the colour-rejected points that continue its surface,
rust/core/src/refine/complete.rs). The decisions are the same in both (checked: the same detections, the
same labels); printed per family, on the sized fruits (found, more than half visible, as
fruitcluster.validation), the medians of centre error (mm), |length| and |width| error (%)
without -> with, the fruits more than 10 mm off, and per class of scripts/centres.py
(whole / colour cut / view cut) the centre median; ``--list`` prints every fruit whose
centre moved more than 1 mm.

    python scripts/complete_ab.py --split tuning
    python scripts/complete_ab.py --split none --seeds 200-239 --families bell/rgbd-single
    python scripts/complete_ab.py --split validation --families ALL   # read once per candidate
    python scripts/complete_ab.py --cost /tmp/acc_scene1e6.npz        # seconds, without / with
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Optional, Sequence

import numpy as np

from fruitcluster.params import DetectParams
from fruitcluster.pipeline import run_detect
from fruitcluster.evaluate import evaluate
from fruitcluster.validation import cached_scene, detection_sizes, select

from centres import seen_by_refine  # scripts/centres.py (run as python scripts/complete_ab.py)

TUNING = ("bell/rgbd-multi,bell/rgbd-single,bell/photo,lamuyo/rgbd-multi,lamuyo/rgbd-single,lamuyo/photo,"
          "pointed/rgbd-multi,pointed/photo,conical/rgbd-multi,conical/rgbd-single")


def run(sc: Any, complete: bool) -> tuple[Any, Any, np.ndarray]:
    """detect()'s defaults on scene `sc` (run_detect), the refinement's result and input points;
    `complete`: with the completion of colour-cut fruit (``run_detect(complete_cut=True)``)."""
    return seen_by_refine(
        lambda: run_detect(sc.xyz, sc.rgb, DetectParams.from_kwargs(), complete_cut=complete))


def scene_rows(fam: str, seed: int) -> list[dict[str, Any]]:
    sc = cached_scene(fam, seed)
    a, ra, pts = run(sc, False)
    b, rb, _ = run(sc, True)
    if len(a.centers) != len(b.centers) or not np.array_equal(a.labels, b.labels):
        raise AssertionError(f"{fam} {seed}: the completion changed a decision")
    f = sc.fruits
    g = np.flatnonzero(sc.gt_mask())
    score = evaluate(a.centers, f.centers[g], f.radii[g])
    (la, wa), (lb, wb) = detection_sizes(a), detection_sizes(b)
    rows = []
    for j, fi in enumerate(g):
        k = int(score.fruit_detection[j])
        if k < 0 or f.visible_fraction[fi] <= 0.5 or la is None or wa is None or lb is None or wb is None:
            continue
        tc, ta, tl, tw = f.centers[fi], f.axes[fi], float(f.lengths[fi]), float(f.widths[fi])
        mine, whole = (pts[ra.labels == k] - tc) @ ta, (sc.xyz[sc.fruit_id == fi] - tc) @ ta
        cls = ("colour" if np.ptp(mine) < 0.8 * np.ptp(whole) else
               "view" if np.ptp(whole) < 0.8 * tl else "whole")

        def err(det: Any, lengths: np.ndarray, widths: np.ndarray) -> list[float]:
            return [float(np.linalg.norm(det.centers[k] - tc)) * 1e3, abs(float(lengths[k]) / tl - 1) * 100,
                    abs(float(widths[k]) / tw - 1) * 100]

        rows.append(dict(family=fam, seed=seed, fruit=int(fi), cls=cls, off=err(a, la, wa), on=err(b, lb, wb)))
    return rows


def cost(path: str, rounds: int = 5) -> None:
    """run_detect on the scene `path` (an .npz of xyz, rgb) without and with the completion,
    alternating, `rounds` times each (after one warm-up): total and refine seconds."""
    import time

    z = np.load(path)
    xyz, rgb = z["xyz"], z["rgb"]
    params = DetectParams.from_kwargs()
    run_detect(xyz, rgb, params, complete_cut=True)
    res: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    for _ in range(rounds):
        for c in (False, True):
            t = time.perf_counter()
            d = run_detect(xyz, rgb, params, complete_cut=c)
            res[c].append((time.perf_counter() - t, d.timings["refine"]))
    a, b = np.array(res[False]), np.array(res[True])
    print(f"{xyz.shape[0]} points, {len(d)} detections; without: total median {np.median(a[:, 0]):.3f} s "
          f"(refine {np.median(a[:, 1]):.3f}); with: {np.median(b[:, 0]):.3f} s (refine {np.median(b[:, 1]):.3f}); "
          f"B/A per round {np.round(b[:, 0] / a[:, 0], 3).tolist()}, median {np.median(b[:, 0] / a[:, 0]):.3f}")


def parse_seeds(text: str) -> Optional[list[int]]:
    out: list[int] = []
    for part in (s for s in text.split(",") if s):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out or None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="tuning", choices=("tuning", "validation", "none"))
    ap.add_argument("--families", default=TUNING)
    ap.add_argument("--seeds", default="", help="comma-separated seeds or ranges (200-239)")
    ap.add_argument("--list", action="store_true", help="every fruit whose centre moved more than 1 mm")
    ap.add_argument("--json", default="", help="write the per-fruit rows here")
    ap.add_argument("--cost", default="", help="time the completion on this .npz scene (xyz, rgb) instead")
    a = ap.parse_args(argv)
    if a.cost:
        cost(a.cost)
        return 0
    fams = [s for s in a.families.split(",") if s]
    if fams == ["ALL"]:
        from fruitcluster.scenes.families import FAMILIES
        fams = list(FAMILIES)
    seeds = parse_seeds(a.seeds)
    if a.split == "none" and not seeds:
        ap.error("--split none needs --seeds")
    rows = [r for fam, seed in select(None if a.split == "none" else a.split, fams, seeds)
            for r in scene_rows(fam, seed)]
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh)
    print("| family | sized | centre mm | length % | width % | > 10 mm | better / worse by > 2 mm "
          "| whole | colour cut | view cut |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for fam in fams + ["all"]:
        rs = [r for r in rows if fam == "all" or r["family"] == fam]
        if not rs:
            continue
        off, on = np.array([r["off"] for r in rs]), np.array([r["on"] for r in rs])
        mo, mn = np.median(off, axis=0), np.median(on, axis=0)
        d = on[:, 0] - off[:, 0]
        cells = []
        for cls in ("whole", "colour", "view"):
            e = np.array([(r["off"][0], r["on"][0]) for r in rs if r["cls"] == cls]).reshape(-1, 2)
            cells.append(f"{len(e)}: {np.median(e[:, 0]):.1f} -> {np.median(e[:, 1]):.1f}" if len(e) else "")
        print(f"| {fam} | {len(rs)} | {mo[0]:.1f} -> {mn[0]:.1f} | {mo[1]:.1f} -> {mn[1]:.1f} | "
              f"{mo[2]:.1f} -> {mn[2]:.1f} | {int((off[:, 0] > 10).sum())} -> {int((on[:, 0] > 10).sum())} | "
              f"{int((d < -2).sum())} / {int((d > 2).sum())} | " + " | ".join(cells) + " |")
    if a.list:
        for r in rows:
            if abs(r["on"][0] - r["off"][0]) > 1:
                print(f"{r['family']} {r['seed']} fruit {r['fruit']} {r['cls']}: centre {r['off'][0]:.1f} -> "
                      f"{r['on'][0]:.1f} mm, length {r['off'][1]:.0f} -> {r['on'][1]:.0f} %, "
                      f"width {r['off'][2]:.0f} -> {r['on'][2]:.0f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
