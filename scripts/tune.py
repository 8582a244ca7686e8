#!/usr/bin/env python
"""Choose detect()'s defaults on the tuning plants; measure them on the validation plants.

The two seed sets never overlap (``fruitcluster.scenes.TUNING_SEEDS`` = 100..111,
``VALIDATION_SEEDS`` = 9001..9005); defaults are picked from ``tune`` output only.

    python scripts/tune.py tune            # grid over delta, ra, min_redness on the tuning plants
    python scripts/tune.py tune-ransac     # the RANSAC baseline's threshold / min_inliers (tuning)
    python scripts/tune.py sweep           # docs/ACCURACY.md table: validation plants, defaults,
                                           # one-at-a-time sweep of delta, t_min, ra, + baseline, RANSAC
    python scripts/tune.py tune-model      # the ellipsoid fruit model's shape law and merge limits,
                                           # on the TUNING families x the first 4 family tuning seeds
    python scripts/tune.py tune-length     # how the ellipsoid's fruit length is read (tuning families)
    python scripts/tune.py tune-merge      # the ellipsoid refinement's merge limits (tuning families
                                           # and the legacy tuning plants)
    python scripts/tune.py validate-model  # the per-family tables of docs/ACCURACY.md (validation split)
    python scripts/tune.py diagnose-merge  # why touching fruits share a detection and fruits get a
                                           # second one, counted on the tuning split

Both print Markdown. ``--plants N`` uses the first N plants of the set (smaller, quicker runs).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

import fruitcluster as fc
from fruitcluster.refine import refine_detections
from fruitcluster.scenes import TUNING_SEEDS, VALIDATION_SEEDS, Scene, make_scene


@dataclass
class Tally:
    """Summed counts over plants plus the refined-centre errors (metres) of > 50 % visible fruits."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    errors: list[float] | None = None

    def add(self, centers: np.ndarray, scene: Scene) -> None:
        s = fc.evaluate(centers, scene.gt_centers, scene.gt_radii)
        self.tp += s.tp
        self.fp += s.fp
        self.fn += s.fn
        vis = scene.fruits.visible_fraction[scene.gt_mask()]
        hit = s.fruit_detection >= 0
        if self.errors is None:
            self.errors = []
        if np.any(hit):
            e = np.linalg.norm(np.asarray(centers)[s.fruit_detection[hit]] - scene.gt_centers[hit], axis=1)
            self.errors.extend(e[vis[hit] > 0.5].tolist())

    def row(self) -> dict[str, float]:
        g = max(self.tp + self.fn, 1)
        prec = self.tp / max(self.tp + self.fp, 1)
        rec = self.tp / g
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        med = float(np.median(self.errors)) if self.errors else float("nan")
        return dict(tp=self.tp, fp=self.fp, fn=self.fn, tpr=self.tp / g, fpr=self.fp / g, fnr=self.fn / g,
                    precision=prec, recall=rec, f1=f1, median_error_mm=1000 * med)


def fmt(label: str, r: dict[str, float]) -> str:
    return (f"| {label} | {r['tp']} | {r['fp']} | {r['fn']} | {100 * r['tpr']:.1f} | {100 * r['fpr']:.1f} | "
            f"{100 * r['fnr']:.1f} | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} | "
            f"{r['median_error_mm']:.1f} |")


HEADER = ("| setting | TP | FP | FN | TPR % | FPR % | FNR % | precision | recall | F1 | median centre error mm |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def scenes_for(seeds: Sequence[int]) -> list[Scene]:
    t = time.perf_counter()
    out = [make_scene(seed=s) for s in seeds]
    print(f"<!-- generated {len(out)} plants in {time.perf_counter() - t:.0f} s -->", file=sys.stderr)
    return out


def tune(plants: int) -> None:
    """Grid on the tuning plants with the stages cached; prints the best settings."""
    scenes = scenes_for(TUNING_SEEDS[:plants])
    # t_min is swept on the validation plants in `sweep`: in a first grid (0.15, 0.3, 0.5) on these
    # plants it changed nothing, since the ratio test hardly ever fires (the point).
    deltas, ras, t_mins, rednesses = (30.0, 40.0, 50.0), (0.015, 0.02, 0.025), (0.15,), (0.0, 40.0, 60.0, 80.0)
    results: list[tuple[dict[str, Any], dict[str, float]]] = []
    for delta in deltas:
        staged = []
        for s in scenes:
            fm = fc.color_filter(s.rgb, delta)
            g = fc.voxel_downsample(s.xyz[fm], 0.004)
            cnt = np.maximum(g.counts, 1)[:, None]
            col = np.column_stack([np.bincount(g.inverse, s.rgb[fm][:, j].astype(float), len(g.xyz))
                                   for j in range(3)]) / cnt
            keep = fc.remove_outliers(g.xyz, 16, 0.6, True)
            staged.append((g.xyz[keep], col[keep]))
        for ra, t_min in itertools.product(ras, t_mins):
            refined = []
            for (pts, col) in staged:
                cl = fc.subtractive_clustering(pts, ra=ra, t_min=t_min, r=0.04)
                refined.append(refine_detections(pts, cl, rgb=col, min_redness=0.0))
            for mr in rednesses:
                tally = Tally()
                for s, ref in zip(scenes, refined):
                    ok = ref.redness >= mr if ref.redness is not None else np.ones(len(ref), bool)
                    tally.add(ref.centers[ok], s)
                results.append((dict(delta=delta, ra=ra, t_min=t_min, min_redness=mr), tally.row()))
            print(f"<!-- delta={delta} ra={ra} t_min={t_min} done -->", file=sys.stderr)
    # best F1; ties broken toward the paper's values (delta 30, ra 0.02) and a larger t_min
    def key(item: tuple[dict[str, Any], dict[str, float]]) -> tuple[float, float, float]:
        p, r = item
        return (round(r["f1"], 4), -abs(p["ra"] - 0.02) - abs(p["delta"] - 30) / 1000, p["t_min"])
    results.sort(key=key, reverse=True)
    print(f"Tuning plants: seeds {list(TUNING_SEEDS[:plants])} (refined pipeline, voxel 4 mm, paper k/alpha/r)\n")
    print(HEADER)
    for p, r in results[:15]:
        print(fmt(", ".join(f"{k}={v:g}" for k, v in p.items()), r))
    print(f"\nBest: {results[0][0]}")


def tune_ransac(plants: int) -> None:
    """The RANSAC baseline's inlier threshold and support on the tuning plants."""
    from fruitcluster.ransac import detect_ransac

    scenes = scenes_for(TUNING_SEEDS[:plants])
    print(HEADER)
    for thr, mi in itertools.product((0.003, 0.005), (40, 80, 120)):
        tally = Tally()
        for s in scenes:
            tally.add(detect_ransac(s.xyz, s.rgb, threshold=thr, min_inliers=mi).centers, s)
        print(fmt(f"threshold={thr:g}, min_inliers={mi}", tally.row()), flush=True)


def sweep(plants: int) -> None:
    """The validation table: defaults, one-at-a-time sweeps, the paper as published, RANSAC."""
    scenes = scenes_for(VALIDATION_SEEDS[:plants])
    rows: list[tuple[str, dict[str, Any]]] = [("**defaults** (refined)", {})]
    rows += [(f"delta = {d:g}", dict(delta=d)) for d in (20.0, 30.0, 40.0, 50.0, 60.0)]
    rows += [(f"t_min = {t:g}", dict(t_min=t)) for t in (0.05, 0.15, 0.3, 0.5, 0.7)]
    rows += [(f"ra = {a:g} m", dict(ra=a)) for a in (0.01, 0.015, 0.02, 0.03)]
    paper = dict(refine=False, delta=30.0, ra=0.02, t_min=0.15)
    rows += [("paper as published (refine=False, delta 30, ra 0.02, t_min 0.15)", paper)]
    rows += [(f"paper as published, t_min = {t:g}", {**paper, "t_min": t}) for t in (0.5, 0.8, 0.9, 0.95)]
    rows += [("RANSAC spheres (Table 2 baseline)", dict(method="ransac"))]
    print(f"Validation plants: seeds {list(VALIDATION_SEEDS[:plants])}; "
          f"{sum(len(s.gt_centers) for s in scenes)} target fruits, "
          f"{sum(int((s.fruits.visible_fraction[s.gt_mask()] < 0.5).sum()) for s in scenes)} of them more than half occluded\n")
    print(HEADER)
    for label, kw in rows:
        t = time.perf_counter()
        tally = Tally()
        for s in scenes:
            tally.add(fc.detect(s.xyz, s.rgb, **kw).centers, s)
        print(fmt(label, tally.row()), flush=True)
        print(f"<!-- {label}: {time.perf_counter() - t:.1f} s -->", file=sys.stderr)


def _model_detector(refine_kw: dict[str, Any]) -> Any:
    """detect() with refine_detections' keyword arguments replaced by ``refine_kw``."""
    import functools

    import fruitcluster.refine as fr

    real = fr.refine_detections

    def detector(xyz: np.ndarray, rgb: np.ndarray, **kw: Any) -> Any:
        fr.refine_detections = functools.partial(real, **refine_kw)  # type: ignore[assignment]
        try:
            d = fc.detect(xyz, rgb, **kw)
        finally:
            fr.refine_detections = real  # type: ignore[assignment]
        return d
    return detector


def tune_model(seeds: Sequence[int]) -> None:
    """Grid over the ellipsoid's shape law and merge limits on the tuning families only
    (fruitcluster.scenes.TUNING_FAMILIES x ``seeds`` from FAMILY_TUNING_SEEDS); best F1."""
    from fruitcluster.scenes import FAMILY_TUNING_SEEDS
    from fruitcluster.validation import run, total

    assert all(s in FAMILY_TUNING_SEEDS for s in seeds), "tuning seeds only"
    grids: list[dict[str, Any]] = []
    grids += [dict(max_aspect=a, max_axis=m) for a in (3.5, 5.0, 7.0) for m in (0.13, 0.16)]
    grids += [dict(max_aspect=5.0, max_axis=0.16, merge_rms_ratio=q, merge_max_rms=r, accept_rms=0.007)
              for q in (1.6, 2.5) for r in (0.0045, 0.007)]
    grids += [dict(max_aspect=5.0, max_axis=0.16, merge_max_rms=0.0055, accept_rms=0.007)]
    print("| refine parameters (ellipsoid) | TPR % | FPR % | second % | group sep. % | F1 | worst family FPR % |")
    print("|---|---|---|---|---|---|---|")
    for kw in grids:
        res = run(split="tuning", seeds=list(seeds), methods={"m": {}}, detector=_model_detector(kw))["m"]
        r = total(res).row()
        prec = r["tp"] / max(r["tp"] + r["fp"], 1)
        f1 = 2 * prec * r["tpr"] / max(prec + r["tpr"], 1e-12)
        worst = max(t.row()["fpr"] for t in res.values())
        print(f"| {', '.join(f'{k}={v:g}' for k, v in kw.items())} | {100 * r['tpr']:.1f} | {100 * r['fpr']:.1f} | "
              f"{100 * r['second']:.1f} | {100 * r['group_sep']:.1f} | {f1:.3f} | {100 * worst:.1f} |", flush=True)


def _detect_spying_refine(s: Any) -> tuple[Any, np.ndarray, Any]:
    """detect() with its defaults on scene ``s``, and what it handed the refinement: the
    (M, 3) points (metres) and refine_detections' result."""
    import fruitcluster.refine as fr

    real = fr.refine_detections
    seen: dict[str, Any] = {}

    def spy(*a: Any, **k: Any) -> Any:
        seen["xyz"], seen["r"] = np.asarray(a[0]), real(*a, **k)
        return seen["r"]
    fr.refine_detections = spy  # type: ignore[assignment]
    try:
        d = fc.detect(s.xyz, s.rgb)
    finally:
        fr.refine_detections = real  # type: ignore[assignment]
    return d, seen["xyz"], seen["r"]


def tune_length(seeds: Sequence[int]) -> None:
    """Median length error on > 50 % visible fruits of the tuning families for three ways of
    reading the length off an ellipsoid fit: 2 a0, the points' extent along the main axis, and
    per side the nearer of the two (the default)."""
    from fruitcluster.scenes import FAMILY_TUNING_SEEDS, TUNING_FAMILIES
    from fruitcluster.validation import cached_scene

    assert all(s in FAMILY_TUNING_SEEDS for s in seeds), "tuning seeds only"
    errs: dict[str, list[float]] = {"2 a0": [], "extent": [], "nearer per side (default)": []}
    for fam in TUNING_FAMILIES:
        for seed in seeds:
            s = cached_scene(fam, seed)
            d, xyz, r = _detect_spying_refine(s)
            f, g = s.fruits, np.flatnonzero(s.gt_mask())
            sc = fc.evaluate(d.centers, f.centers[g], f.radii[g])
            for j, k in enumerate(sc.fruit_detection):
                fi = g[j]
                if k < 0 or f.visible_fraction[fi] <= 0.5:
                    continue
                t = (xyz[r.labels == k] - r.centers[k]) @ r.axes[k]
                a0, true = r.semi_axes[k][0], f.lengths[fi]
                errs["2 a0"].append(abs(2 * a0 - true) / true)
                errs["extent"].append(abs(t.max() - t.min() - true) / true)
                errs["nearer per side (default)"].append(abs(min(a0, t.max()) + min(a0, -t.min()) - true) / true)
    for k, v in errs.items():
        print(f"| {k} | {100 * np.median(v):.1f} % | {len(v)} fruits |")


#: The merge limits tune-merge compares (merge_max_rms, merge_fraction, merge_rms_ratio).
MERGE_GRID = [(0.0055, 0.8, 1.6), (0.0045, 0.8, 1.6), (0.0045, 0.9, 1.6), (0.0045, 0.95, 1.6),
              (0.004, 0.9, 1.6), (0.0035, 0.9, 1.6), (0.0045, 0.9, 1.0), (0.0045, 0.9, 1.2),
              (0.0045, 0.9, 1.35)]


def tune_merge(plants: int) -> None:
    """The ellipsoid refinement's merge limits on the tuning split: every family tuning plant
    (fruitcluster.scenes.family_seeds("tuning")) and the first ``plants`` legacy tuning plants
    (TUNING_SEEDS); the default is the best F1 of both sets' totals together."""
    from fruitcluster.validation import run, total

    legacy = scenes_for(TUNING_SEEDS[:plants])
    print("| merge_max_rms, merge_fraction, merge_rms_ratio | TPR % | FPR % | second % | group sep. % "
          "| legacy TP / FP / FN | F1 (both) |")
    print("|---|---|---|---|---|---|---|")
    for mr, mf, rr in MERGE_GRID:
        kw = dict(merge_max_rms=mr, merge_fraction=mf, merge_rms_ratio=rr)
        det = _model_detector(kw)
        r = total(run(split="tuning", methods={"m": {}}, detector=det)["m"]).row()
        t = Tally()
        for s in legacy:
            t.add(det(s.xyz, s.rgb).centers, s)
        tp, fp = r["tp"] + t.tp, r["fp"] + t.fp
        fn = r["fn"] + t.fn
        print(f"| {1000 * mr:g} mm, {mf:g}, {rr:g} | {100 * r['tpr']:.1f} | {100 * r['fpr']:.1f} | "
              f"{100 * r['second']:.1f} | {100 * r['group_sep']:.1f} | {t.tp} / {t.fp} / {t.fn} | "
              f"{2 * tp / max(2 * tp + fp + fn, 1):.3f} |", flush=True)


def _majority(fruit: np.ndarray) -> tuple[int, float]:
    """The most common fruit id >= 0 among ``fruit`` and its share of all of them ((-1, 0) for none)."""
    ids = fruit[fruit >= 0]
    if ids.size == 0:
        return -1, 0.0
    cnt = np.bincount(ids)
    return int(cnt.argmax()), float(cnt.max() / fruit.size)


def diagnose_merge(adjacency: float = 0.012) -> None:
    """Causes, counted on the tuning split with detect()'s defaults, of (1) counted fruits of
    touching groups without their own detection and (2) second detections on one fruit, read
    off the refinement's per-point labels (each refined point takes the fruit id of its nearest
    scan point; a detection's fruit is the majority of its points)."""
    from collections import Counter

    from scipy.spatial import cKDTree

    from fruitcluster.scenes import TUNING_FAMILIES, family_seeds
    from fruitcluster.validation import cached_scene

    merged: Counter[str] = Counter()
    second: Counter[str] = Counter()
    for fam, seed in family_seeds("tuning"):
        assert fam in TUNING_FAMILIES
        s = cached_scene(fam, seed)
        d, xyz, r = _detect_spying_refine(s)
        pf = s.fruit_id[cKDTree(s.xyz).query(xyz)[1]]
        lab = np.asarray(r.labels)
        f, g = s.fruits, np.flatnonzero(s.gt_mask())
        sc = fc.evaluate(d.centers, f.centers[g], f.radii[g])
        major = [_majority(pf[lab == k]) for k in range(len(d.centers))]
        _, inv, cnt = np.unique(np.asarray(f.group)[g], return_inverse=True, return_counts=True)
        for j in np.flatnonzero((cnt[inv] >= 2) & (sc.fruit_detection < 0)):
            own = lab[pf == g[j]]
            if own.size < 12:
                merged["fewer than 12 points reach the refinement"] += 1
            elif np.count_nonzero(own >= 0) < 0.3 * own.size:
                merged["its points in no accepted detection"] += 1
            elif major[np.bincount(own[own >= 0]).argmax()][0] == g[j]:
                merged["its own detection, centre outside its radius + 1 cm"] += 1
            else:
                merged["merged into a touching neighbour's detection"] += 1
        for j in range(g.size):
            first = sc.fruit_detection[j]
            for k in np.flatnonzero(sc.detection_fruit == j):
                if k == first:
                    continue
                if major[k][0] != g[j]:
                    second["another group's centre within the fruit's radius"] += 1
                    continue
                gap = cKDTree(xyz[lab == first]).query(xyz[lab == k])[0].min()
                second["a part of the fruit, touching the first" if gap <= adjacency
                       else "a part of the fruit, not touching the first"] += 1
    print("| touching fruit without its own detection | fruits |\n|---|---|")
    for k, v in merged.most_common():
        print(f"| {k} | {v} |")
    print("\n| second detection on one fruit | detections |\n|---|---|")
    for k, v in second.most_common():
        print(f"| {k} | {v} |")


def validate_model(split: str) -> None:
    """The docs/ACCURACY.md 'After' tables: the validation harness on ``split`` for detect()'s
    defaults, refine=False, RANSAC and the sphere model, with the fruit sizes passed on."""
    from fruitcluster.validation import METHODS, markdown, run

    methods = {**METHODS, "sphere": {"fruit_model": "sphere"}}
    print(markdown(run(split=split, methods=methods)))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("tune", "tune-ransac", "sweep", "tune-model", "tune-length",
                                     "tune-merge", "validate-model", "diagnose-merge"))
    ap.add_argument("--split", default="validation", help="validate-model: the harness split")
    ap.add_argument("--seeds", default="100,101,102,103",
                    help="family tuning seeds for tune-model / tune-length")
    ap.add_argument("--plants", type=int, default=None, help="use the first N plants of the set")
    a = ap.parse_args(argv)
    if a.what == "tune":
        tune(a.plants or len(TUNING_SEEDS))
    elif a.what == "validate-model":
        validate_model(a.split)
    elif a.what == "tune-model":
        tune_model([int(x) for x in a.seeds.split(",")])
    elif a.what == "tune-length":
        tune_length([int(x) for x in a.seeds.split(",")])
    elif a.what == "diagnose-merge":
        diagnose_merge()
    elif a.what == "tune-merge":
        tune_merge(a.plants or len(TUNING_SEEDS))
    elif a.what == "tune-ransac":
        tune_ransac(a.plants or 6)
    else:
        sweep(a.plants or len(VALIDATION_SEEDS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
