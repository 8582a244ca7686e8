"""What detect()'s front end leaves of every counted fruit (issue 13; docs/ACCURACY.md "Front-end
misses on single views").

For every fruit the scorer counts (``Scene.gt_mask``: a red or bicolour target with at least
``scenes.MIN_POINTS`` scan points, whatever its visible share) of the chosen scenes: its scan
points, the points passing the Eq. 1 colour filter, its voxels (a voxel belongs to the fruit most
of its points were measured on), the voxels the outlier rule (Eqs. 2-4 over the whole scan)
keeps, removes as too sparse (d_l >= mu + alpha sigma) or as too dense (d_l <= mu - alpha
sigma), its visible share and whether detect() (defaults, or ``--params``) finds it. Prints the
misses' breakdown by the first stage that leaves fewer than 12 points (the refinement's
``min_points``), the scans' outlier bounds and what the rule removes by part (fruit, leaf,
outlier, flying pixel ...).

``--keep-groups LINK,N`` replays detect() with one more rule emulated in Python (scipy) after the
paper's: voxels the rule removed are kept again when they form a group of at least N such voxels
linked at LINK metres (an isolated compact cap rather than sparse noise; ``LINK,N,all``: when the
LINK-linked component of the whole cloud they lie in has at least N voxels); ``--min-points N``
replays it with the refinement's ``min_points`` set to N (alone or with ``--keep-groups``). It
prints the tallies of both and the scenes whose counts differ. A measurement, not a detect() option.

    python scripts/front_end.py --split tuning
    python scripts/front_end.py --split none --families bell/rgbd-single,lamuyo/rgbd-single,\\
        conical/rgbd-single --seeds 200-259 --keep-groups 0.015,10
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from typing import Any, Callable, Optional

import numpy as np

import fruitcluster.frontend as frontend
import fruitcluster.refine as refine
from fruitcluster import evaluate
from fruitcluster.clustering import knn_mean_distance
from fruitcluster.params import DetectParams
from fruitcluster.pipeline import run_detect
from fruitcluster.scenes import Scene
from fruitcluster.scenes._model import KIND_NAMES, PART_NAMES
from fruitcluster.validation import cached_scene, select

#: The refinement's min_points: a group needs this many voxel rows.
MIN_POINTS = 12

STAGES = ("colour filter: < 12 points pass", "voxel grid: >= 12 points, < 12 voxels",
          "outlier rule: >= 12 voxels, < 12 kept", "reach the refinement with >= 12 voxels")


def stage(r: dict[str, Any]) -> str:
    """The first front-end stage that leaves the fruit fewer than MIN_POINTS points."""
    if r["colour"] < MIN_POINTS:
        return STAGES[0]
    if r["voxels"] < MIN_POINTS:
        return STAGES[1]
    if r["inliers"] < MIN_POINTS:
        return STAGES[2]
    return STAGES[3]


def fruit_records(scene: Scene, params: DetectParams, fam: str, seed: int,
                  parts: collections.Counter[tuple[str, str]]) -> list[dict[str, Any]]:
    """One record per counted fruit of ``scene``; adds the voxels by part (all / removed) to ``parts``."""
    fp = params.front_end
    fe = frontend.run_front_end(scene.xyz, scene.rgb, fp, {})
    det = run_detect(scene.xyz, scene.rgb, params)
    m = fe.cloud.shape[0]
    if fp.alpha is not None and m:
        d = knn_mean_distance(fe.cloud, fp.k)
        mu, sd = float(d.mean()), float(d.std())
        hi, lo = mu + fp.alpha * sd, (mu - fp.alpha * sd if fp.two_sided else -np.inf)
    else:
        d, mu, sd, hi, lo = np.zeros(m), 0.0, 0.0, np.inf, -np.inf
    f = scene.fruits
    gidx = np.flatnonzero(scene.gt_mask())
    s = evaluate(det.centers, f.centers[gidx], f.radii[gidx])
    fid = scene.fruit_id[fe.fruit_idx]
    counts = np.zeros((m, len(f.centers) + 1), np.int64)
    np.add.at(counts, (fe.inverse, fid + 1), 1)
    row_fid = counts.argmax(axis=1) - 1
    pc = np.zeros((m, len(PART_NAMES)), np.int64)
    np.add.at(pc, (fe.inverse, scene.part[fe.fruit_idx]), 1)
    row_part = pc.argmax(axis=1)
    for p in range(len(PART_NAMES)):
        parts[(PART_NAMES[p], "voxels")] += int(np.count_nonzero(row_part == p))
        parts[(PART_NAMES[p], "removed")] += int(np.count_nonzero((row_part == p) & ~fe.keep))
    out = []
    for j, fi in enumerate(gidx):
        v = row_fid == fi
        out.append(dict(
            family=fam, seed=seed, fruit=int(fi), found=bool(s.fruit_detection[j] >= 0),
            kind=KIND_NAMES[int(f.kind[fi])], visible=round(float(f.visible_fraction[fi]), 3),
            scan=int(np.count_nonzero(scene.fruit_id == fi)), colour=int(np.count_nonzero(fid == fi)),
            voxels=int(v.sum()), inliers=int(np.count_nonzero(fe.keep & v)),
            sparse=int(np.count_nonzero(v & (d >= hi))), dense=int(np.count_nonzero(v & (d <= lo))),
            mu_mm=round(1e3 * mu, 2), sigma_mm=round(1e3 * sd, 2), lo_mm=round(1e3 * lo, 2),
            hi_mm=round(1e3 * hi, 2)))
    return out


def _span(v: list[float]) -> str:
    return f"{min(v):g}-{max(v):g} (median {np.median(v):g})" if v else "-"


def table(recs: list[dict[str, Any]]) -> str:
    """Markdown: the misses by stage."""
    miss = [r for r in recs if not r["found"]]
    rows = [f"{len(recs)} counted fruits, {len(miss)} missed", "",
            "| stage | misses | red / bicolour | scan points | pass colour | voxels | kept by the outlier rule "
            "| removed as sparse / dense | visible share |", "|---|---|---|---|---|---|---|---|---|"]
    for st in STAGES:
        xs = [r for r in miss if stage(r) == st]
        if not xs:
            continue
        red = sum(r["kind"] == "red" for r in xs)
        rows.append(f"| {st} | {len(xs)} | {red} / {len(xs) - red} | {_span([r['scan'] for r in xs])} "
                    f"| {_span([r['colour'] for r in xs])} | {_span([r['voxels'] for r in xs])} "
                    f"| {_span([r['inliers'] for r in xs])} | {sum(r['sparse'] for r in xs)} / "
                    f"{sum(r['dense'] for r in xs)} | {_span([r['visible'] for r in xs])} |")
    return "\n".join(rows)


def keep_groups(link: float, n_min: int, whole: bool = False) -> Callable[..., np.ndarray]:
    """The paper's outlier rule, then voxels it removed kept again in groups of >= n_min linked at
    ``link`` metres (groups of removed voxels, or with ``whole`` components of the whole cloud)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    paper = frontend.remove_outliers

    def rule(cloud: np.ndarray, k: int, alpha: float, two_sided: bool, *, allow_large: bool = False) -> np.ndarray:
        keep = np.array(paper(cloud, k, alpha, two_sided, allow_large=allow_large))
        rem = np.flatnonzero(~keep)
        if rem.size:
            pts = cloud if whole else cloud[rem]
            pairs = cKDTree(pts).query_pairs(link, output_type="ndarray")
            g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
            _, lab = connected_components(g, directed=False)
            size = np.bincount(lab)[lab]
            keep[rem[(size[rem] if whole else size) >= n_min]] = True
        return keep
    return rule


def _tally(scene: Scene, params: DetectParams) -> tuple[int, int, int]:
    det = run_detect(scene.xyz, scene.rgb, params)
    gidx = np.flatnonzero(scene.gt_mask())
    s = evaluate(det.centers, scene.fruits.centers[gidx], scene.fruits.radii[gidx])
    return s.tp, s.fp, s.fn


def _seeds(text: Optional[str]) -> Optional[list[int]]:
    if not text:
        return None
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b) + 1) if b else [int(a)])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="tuning", help="tuning, validation, heldout or none (then give --families and --seeds)")
    ap.add_argument("--families", default=None, help="comma-separated")
    ap.add_argument("--seeds", default=None, help="comma-separated, ranges a-b allowed")
    ap.add_argument("--params", default="{}", help="detect() keywords as JSON")
    ap.add_argument("--keep-groups", default=None, help="LINK,N or LINK,N,all: also replay with that rule (see above)")
    ap.add_argument("--min-points", type=int, default=None, help="also replay with this refinement min_points")
    ap.add_argument("--json", default=None, help="write the per-fruit records here")
    a = ap.parse_args(argv)
    params = DetectParams.from_kwargs(**json.loads(a.params))
    pairs = select(None if a.split == "none" else a.split, a.families.split(",") if a.families else None, _seeds(a.seeds))
    recs: list[dict[str, Any]] = []
    parts: collections.Counter[tuple[str, str]] = collections.Counter()
    bounds = []
    for fam, seed in pairs:
        rs = fruit_records(cached_scene(fam, seed), params, fam, seed, parts)
        recs.extend(rs)
        if rs:
            bounds.append((rs[0]["mu_mm"], rs[0]["sigma_mm"], rs[0]["lo_mm"], rs[0]["hi_mm"]))
    print(table(recs))
    if bounds:
        b = np.array(bounds)
        print(f"\noutlier bounds over {len(b)} scans (mm): mu {_span(b[:, 0].tolist())}, sigma "
              f"{_span(b[:, 1].tolist())}, lower {_span(b[:, 2].tolist())}, upper {_span(b[:, 3].tolist())}")
    names = sorted({p for p, _ in parts}, key=lambda p: -parts[(p, "voxels")])
    print("voxels (removed by the outlier rule) by part: "
          + ", ".join(f"{p} {parts[(p, 'voxels')]} ({parts[(p, 'removed')]})" for p in names))
    if a.keep_groups or a.min_points is not None:
        paper = frontend.remove_outliers
        rule = paper
        if a.keep_groups:
            g = a.keep_groups.split(",")
            rule = keep_groups(float(g[0]), int(g[1]), whole=g[2:] == ["all"])  # type: ignore[assignment]
        refine_detections = refine.refine_detections

        def with_min_points(*args: Any, **kw: Any) -> Any:
            return refine_detections(*args, **{**kw, "min_points": a.min_points})
        tot = np.zeros((2, 3), np.int64)
        for fam, seed in pairs:
            sc = cached_scene(fam, seed)
            t0 = _tally(sc, params)
            frontend.remove_outliers = rule  # type: ignore[assignment]
            if a.min_points is not None:
                refine.refine_detections = with_min_points  # type: ignore[assignment]
            try:
                t1 = _tally(sc, params)
            finally:
                frontend.remove_outliers = paper
                refine.refine_detections = refine_detections  # type: ignore[assignment]
            tot += np.array([t0, t1])
            if t0 != t1:
                print(f"  {fam} {seed}: TP/FP/FN {t0} -> {t1}")
        print(f"TP/FP/FN paper rule {tuple(int(x) for x in tot[0])}, with --keep-groups {a.keep_groups} "
              f"--min-points {a.min_points}: {tuple(int(x) for x in tot[1])}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(recs, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
