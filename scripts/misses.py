"""Which stage of detect() lost each missed fruit (issue 13; docs/ACCURACY.md "Misses").

For every counted fruit of the chosen scenes that detect() misses, the points it has after each
stage (scan, colour filter, voxels, outlier removal: how many of its voxels the rule removed as
too sparse or too dense, against the scan's bounds mu +- alpha sigma), whether a cluster centre
lies on it, and what the refinement did with its points: merged into a detection of another
fruit, or rejected by an acceptance test (found by re-running the refinement with that test
relaxed alone; the acceptance tests run after every merge, so relaxing them changes nothing
else). A voxel belongs to the fruit most of its points were measured on.

    python scripts/misses.py --split tuning                       # every tuning family
    python scripts/misses.py --split tuning --families bell/rgbd-single --params '{"alpha": 1.0}'
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from typing import Any

import numpy as np

from fruitcluster import evaluate
from fruitcluster.clustering import knn_mean_distance, subtractive_clustering
from fruitcluster.frontend import run_front_end
from fruitcluster.params import DetectParams
from fruitcluster.refine import refine_detections
from fruitcluster.validation import cached_scene, select

#: Fewer inlier points than this: the front end (or the scan) left too little of the fruit.
MIN_POINTS = 12

#: Each acceptance test of rust/core/src/refine/accept.rs, relaxed alone.
RELAX = {
    "points": {"min_points": 1},
    "share": {"accept_fraction": 0.0},
    "rms": {"accept_rms": 1.0},
    "flat": {"flat_ratio": 0.0},
    "red": {"min_redness": -1e9},
}


def classify(scene: Any, params: DetectParams) -> list[dict[str, Any]]:
    """One record per missed counted fruit of ``scene`` with ``params``."""
    fe = run_front_end(scene.xyz, scene.rgb, params.front_end, {})
    cp = params.clustering
    cl = subtractive_clustering(fe.points, ra=cp.ra, rb=cp.rb, t_min=cp.t_min, r=cp.r, cutoff=cp.cutoff)
    col = fe.point_colors()
    kw = params.refinement.kwargs()
    ref = refine_detections(fe.points, cl, rgb=col, **kw)
    gidx = np.flatnonzero(scene.gt_mask())
    f = scene.fruits
    s = evaluate(ref.centers, f.centers[gidx], f.radii[gidx])
    # majority fruit id of each voxel row
    fid_fruit = scene.fruit_id[fe.fruit_idx]
    m = fe.cloud.shape[0]
    nf = len(f.centers)
    counts = np.zeros((m, nf + 1), np.int64)
    np.add.at(counts, (fe.inverse, fid_fruit + 1), 1)
    row_fid = counts.argmax(axis=1) - 1
    kept_fid = row_fid[fe.keep]
    cen_fid = kept_fid[cl.center_indices]
    # the outlier rule's bounds (Eqs. 2-4 over the whole scan), to say why a fruit voxel went
    fp = params.front_end
    if fp.alpha is not None and m:
        dl = knn_mean_distance(fe.cloud, fp.k)
        mu, sd = float(dl.mean()), float(dl.std())
        hi, lo = mu + fp.alpha * sd, (mu - fp.alpha * sd if fp.two_sided else -np.inf)
    else:
        dl, hi, lo = np.zeros(m), np.inf, -np.inf
    relaxed = {name: refine_detections(fe.points, cl, rgb=col, **{**kw, **over}) for name, over in RELAX.items()}
    every = {k: v for over in RELAX.values() for k, v in over.items()}
    relaxed["all"] = refine_detections(fe.points, cl, rgb=col, **{**kw, **every})
    out = []
    for j in np.flatnonzero(s.fruit_detection < 0):
        fi = int(gidx[j])
        rec: dict[str, Any] = dict(
            fruit=fi, radius=float(f.radii[fi]), visible=float(f.visible_fraction[fi]),
            kind=["red", "bicolour", "green"][int(f.kind[fi])],
            scan=int(np.count_nonzero(scene.fruit_id == fi)),
            colour=int(np.count_nonzero(fid_fruit == fi)),
            voxels=int(np.count_nonzero(row_fid == fi)),
            inliers=int(np.count_nonzero(kept_fid == fi)),
            centres=int(np.count_nonzero(cen_fid == fi)))
        vox = row_fid == fi
        # fruit voxels the outlier rule removed as too sparse (d_l >= mu + alpha sigma) or too
        # dense (d_l <= mu - alpha sigma), the median d_l of its voxels and the scan's bounds (mm)
        rec.update(sparse=int(np.count_nonzero(vox & (dl >= hi))), dense=int(np.count_nonzero(vox & (dl <= lo))),
                   d_mm=round(1e3 * float(np.median(dl[vox])), 1) if vox.any() else None,
                   hi_mm=round(1e3 * hi, 1), lo_mm=round(1e3 * lo, 1))
        mine = kept_fid == fi
        lab = ref.labels[mine]
        on = lab[lab >= 0]
        rec["labelled"] = int(on.size)
        thr = min(MIN_POINTS, rec["scan"])
        if rec["inliers"] < 4:
            if rec["colour"] < thr:
                rec["stage"] = "colour"
            elif rec["inliers"] == 0 or rec["inliers"] < 0.5 * rec["voxels"]:
                rec["stage"] = "outliers"
            else:
                rec["stage"] = "voxel"
        elif rec["centres"] == 0 and on.size == 0:
            rec["stage"] = "clustering"
        elif on.size * 2 >= lab.size:
            d = int(np.bincount(on).argmax())
            other = s.detection_fruit[d]
            rec["stage"] = "merged" if other >= 0 else "merged-fp"
            rec["into"] = int(gidx[other]) if other >= 0 else -1
        else:
            # rejected: which relaxed test alone brings a detection on it, and the group's figures
            rec["stage"] = "rejected"
            rescued = []
            for name, r in relaxed.items():
                sr = evaluate(r.centers, f.centers[gidx], f.radii[gidx])
                if sr.fruit_detection[j] >= 0:
                    rescued.append(name)
            rec["rescued_by"] = rescued
            ra = relaxed["all"]
            la = ra.labels[mine]
            la = la[la >= 0]
            if la.size:
                d = int(np.bincount(la).argmax())
                rec.update(n=int(ra.n_points[d]), share=round(float(ra.inlier_fraction[d]), 3),
                           rms_mm=round(1e3 * float(ra.rms[d]), 2),
                           red=round(float(ra.redness[d]), 1) if ra.redness is not None else None,
                           semi_mm=[round(1e3 * float(a), 1) for a in ra.semi_axes[d]])
                pts = fe.points[ra.labels == d]
                c = pts - pts.mean(axis=0)
                rec["plane_mm"] = round(1e3 * float(np.sqrt(max(np.linalg.eigvalsh(c.T @ c / len(c))[0], 0.0))), 2)
            if rec["inliers"] < MIN_POINTS:
                rec["stage"] = "rejected<12"
        out.append(rec)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="tuning", help="tuning, validation, heldout or none (then give --families and --seeds)")
    ap.add_argument("--families", default=None, help="comma-separated")
    ap.add_argument("--seeds", default=None, help="comma-separated")
    ap.add_argument("--params", default="{}", help="detect() keywords as JSON")
    ap.add_argument("--json", default=None, help="write the records here")
    a = ap.parse_args(argv)
    fams = a.families.split(",") if a.families else None
    seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else None
    params = DetectParams.from_kwargs(**json.loads(a.params))
    recs = []
    split = None if a.split == "none" else a.split
    for fam, seed in select(split, fams, seeds):
        for r in classify(cached_scene(fam, seed), params):
            r.update(family=fam, seed=seed)
            recs.append(r)
            print(json.dumps(r), flush=True)
    c = collections.Counter(r["stage"] for r in recs)
    print(f"{len(recs)} misses: " + ", ".join(f"{k} {v}" for k, v in c.most_common()))
    per = collections.Counter((r["family"], r["stage"]) for r in recs)
    for (fam, st), v in sorted(per.items()):
        print(f"  {fam:22s} {st:12s} {v}")
    kinds = collections.Counter((r["stage"], r["kind"], "scan<20" if r["scan"] < 20 else "scan>=20") for r in recs)
    for (st, kind, sz), v in sorted(kinds.items()):
        print(f"  {st:12s} {kind:9s} {sz:9s} {v}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(recs, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
