"""The paper's Tables 1 and 2 on synthetic (or saved) scenes (the ``evaluate`` / ``report``
command-line verbs are in :mod:`fruitcluster.cli.scenes`).

:func:`run_report` runs :func:`fruitcluster.detect` on each scene (one plant per scene, as the
paper's 5 trees), with the refined subtractive pipeline, the paper's method as published and
the RANSAC baseline, and counts with :func:`fruitcluster.evaluate`. :meth:`Report.table1` and
:meth:`Report.table2` print the paper's layouts (per plant: fruits, occluded < 50 %, occluded
> 50 %, TP, FP, FN; totals with TPR / FPR / FNR over the fruits), plus precision / recall / F1
and the median distance of the refined centres to the true centres for fruits more than half
visible.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

from .evaluate import Score, evaluate
from .params import ClusteringParams, DetectParams
from .scenes import Scene

__all__ = ["PlantRow", "MethodResult", "Report", "run_report", "method_params", "write_figure",
           "METHODS"]

#: name -> the detect() keywords the method sets over the report's shared parameters ("paper" =
#: as published: no refinement, the paper's ra, a colour threshold in its recommended 20-50
#: range); see :func:`method_params`
METHODS: dict[str, dict[str, Any]] = {
    "refined": {},
    "paper": {"refine": False, "ra": 0.02, "delta": 30.0, "t_min": 0.15},
    "ransac": {"method": "ransac"},
}


@dataclass(frozen=True)
class PlantRow:
    """One plant (scene) of one method: counts as in the paper's Table 1."""

    name: str
    fruits: int
    occluded_lt50: int
    occluded_gt50: int
    tp: int
    fp: int
    fn: int
    center_errors: tuple[float, ...] = ()  # metres, detected fruits more than half visible
    seconds: float = 0.0


@dataclass(frozen=True)
class MethodResult:
    """All plants of one method, and the totals."""

    method: str
    rows: tuple[PlantRow, ...]
    params: DetectParams  # what detect() ran with (resolved)

    @property
    def total(self) -> Score:
        """Summed counts as a :class:`Score` (rates over the ground-truth fruits)."""
        tp = sum(r.tp for r in self.rows)
        fp = sum(r.fp for r in self.rows)
        fn = sum(r.fn for r in self.rows)
        g = tp + fn
        prec = tp / (tp + fp) if tp + fp else 0.0
        rec = tp / g if g else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        return Score(tp=tp, fp=fp, fn=fn, tpr=tp / g if g else 0.0, fpr=fp / g if g else 0.0,
                     fnr=fn / g if g else 0.0, precision=prec, recall=rec, f1=f1,
                     n_fruits=g, n_detections=tp + fp)

    @property
    def median_error(self) -> float:
        """Median centre error (metres) over detected fruits more than half visible (NaN if none)."""
        e = [x for r in self.rows for x in r.center_errors]
        return float(np.median(e)) if e else float("nan")


@dataclass
class Report:
    """Results of :func:`run_report`: one :class:`MethodResult` per method."""

    results: dict[str, MethodResult] = field(default_factory=dict)
    scene_names: list[str] = field(default_factory=list)

    def table1(self, method: str = "refined") -> str:
        """The paper's Table 1 layout for ``method``, as Markdown."""
        res = self.results[method]
        lines = [f"Table 1 ({method}): recognition performance per plant", "",
                 "| Plant | Total fruits | Occlusion area <50% | Occlusion area >50% | TP | FP | FN |",
                 "|---|---|---|---|---|---|---|"]
        for r in res.rows:
            lines.append(f"| {r.name} | {r.fruits} | {r.occluded_lt50} | {r.occluded_gt50} | {r.tp} | {r.fp} | {r.fn} |")
        t = res.total
        lines.append(f"| Total | {t.n_fruits} | {sum(r.occluded_lt50 for r in res.rows)} | "
                     f"{sum(r.occluded_gt50 for r in res.rows)} | {t.tp} ({100 * t.tpr:.2f}%) | "
                     f"{t.fp} ({100 * t.fpr:.2f}%) | {t.fn} ({100 * t.fnr:.2f}%) |")
        lines.append("")
        lines.append(self._summary(method))
        return "\n".join(lines)

    def table2(self, method: str = "ransac") -> str:
        """The paper's Table 2 layout (no occlusion columns) for ``method``, as Markdown."""
        res = self.results[method]
        lines = [f"Table 2 ({method}): recognition results per plant", "",
                 "| Plant | Total fruits | TP | FP | FN |", "|---|---|---|---|---|"]
        for r in res.rows:
            lines.append(f"| {r.name} | {r.fruits} | {r.tp} | {r.fp} | {r.fn} |")
        t = res.total
        lines.append(f"| Total | {t.n_fruits} | {t.tp} ({100 * t.tpr:.2f}%) | {t.fp} ({100 * t.fpr:.2f}%) | "
                     f"{t.fn} ({100 * t.fnr:.2f}%) |")
        lines.append("")
        lines.append(self._summary(method))
        return "\n".join(lines)

    def _summary(self, method: str) -> str:
        res = self.results[method]
        t = res.total
        secs = sum(r.seconds for r in res.rows)
        return (f"{method}: TPR {100 * t.tpr:.2f}%, FPR {100 * t.fpr:.2f}%, FNR {100 * t.fnr:.2f}%; "
                f"precision {t.precision:.3f}, recall {t.recall:.3f}, F1 {t.f1:.3f}; median centre error "
                f"(fruits > 50% visible) {1000 * res.median_error:.1f} mm; detect time {secs:.1f} s")

    def to_markdown(self) -> str:
        """Table 1 for the first method, Table 2 for each other (in insertion order)."""
        parts = []
        for i, m in enumerate(self.results):
            parts.append(self.table1(m) if i == 0 or m != "ransac" else self.table2(m))
        return "\n\n".join(parts)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for m, res in self.results.items():
            out[m] = {"total": res.total.as_dict(), "median_error_m": res.median_error,
                      "params": res.params.as_dict(),
                      "plants": [{k: (list(v) if isinstance(v, tuple) else v) for k, v in r.__dict__.items()}
                                 for r in res.rows]}
        return out


def _plant_row(name: str, scene: Scene, centers: np.ndarray, seconds: float) -> PlantRow:
    g = scene.gt_mask()
    vis = scene.fruits.visible_fraction[g]
    s = evaluate(centers, scene.gt_centers, scene.gt_radii)
    hit = s.fruit_detection >= 0
    errs: tuple[float, ...] = ()
    if np.any(hit):
        e = np.linalg.norm(np.asarray(centers)[s.fruit_detection[hit]] - scene.gt_centers[hit], axis=1)
        errs = tuple(float(x) for x in e[vis[hit] > 0.5])
    return PlantRow(name=name, fruits=int(g.sum()), occluded_lt50=int((vis >= 0.5).sum()),
                    occluded_gt50=int((vis < 0.5).sum()), tp=s.tp, fp=s.fp, fn=s.fn,
                    center_errors=errs, seconds=seconds)


def _shared(params: Union[DetectParams, Mapping[str, Any], None]) -> DetectParams:
    if isinstance(params, DetectParams):
        return params
    if params is None:
        return DetectParams()
    if isinstance(params, Mapping):
        return DetectParams.from_kwargs(**params)
    raise TypeError(f"params: expected DetectParams or a mapping of detect() keywords, "
                    f"got {type(params).__name__}")


def method_params(params: Union[DetectParams, Mapping[str, Any], None], method: str) -> DetectParams:
    """What ``method`` (a key of :data:`METHODS`) runs with: the report's shared ``params``
    (:class:`fruitcluster.params.DetectParams`; a mapping of detect() keywords or None is made
    into one) with the method's own keywords over them. An ``rb`` resolved from ``ra`` (1.5
    ``ra``, detect()'s rule) follows the method's ``ra``."""
    if method not in METHODS:
        raise ValueError(f"methods: expected one of {', '.join(METHODS)}, got {method!r}")
    shared = _shared(params)
    kw = shared.as_dict()
    own = METHODS[method]
    if "ra" in own and "rb" not in own and ClusteringParams(ra=shared.clustering.ra).rb == kw["rb"]:
        kw["rb"] = None
    kw.update(own)
    return DetectParams.from_kwargs(**kw)


def run_report(scenes: Sequence[Scene], params: Union[DetectParams, Mapping[str, Any], None] = None,
               *, methods: Sequence[str] = ("refined", "paper", "ransac"),
               names: Optional[Sequence[str]] = None) -> Report:
    """Run detect() with :func:`method_params` ``(params, m)`` for each method ``m`` on each
    scene and count.

    ``params`` are the detect() settings shared by all methods
    (:class:`fruitcluster.params.DetectParams`, e.g. ``DetectParams.from_kwargs(delta=35.0)``;
    a mapping of detect() keywords is accepted too; None: detect()'s defaults); ``names``
    label the plants (default: "seed S").
    """
    from .pipeline import run_detect

    shared = _shared(params)
    names = list(names) if names is not None else [f"seed {s.params.get('seed', i)}" for i, s in enumerate(scenes)]
    rep = Report(scene_names=names)
    for m in methods:
        mp = method_params(shared, m)
        rows = []
        for name, sc in zip(names, scenes):
            t = time.perf_counter()
            det = run_detect(sc.xyz, sc.rgb, mp)
            rows.append(_plant_row(name, sc, det.centers, time.perf_counter() - t))
        rep.results[m] = MethodResult(method=m, rows=tuple(rows), params=mp)
    return rep


def write_figure(scene: Scene, path: str, params: Optional[DetectParams] = None) -> None:
    """Front and top views of ``scene`` with its detections (detect() with ``params``, default
    its defaults) and ground truth (needs matplotlib)."""
    from .pipeline import run_detect
    from .plotting import plot_detections

    det = run_detect(scene.xyz, scene.rgb, params if params is not None else DetectParams())
    s = evaluate(det.centers, scene.gt_centers, scene.gt_radii)
    cams = scene.cameras
    forward = cams[:, :3, 2].mean(axis=0) if cams.size else None
    plot_detections(scene.xyz, scene.rgb, det.paper_centers if det.paper_centers is not None else det.centers,
                    radii=det.radii, refined_centers=det.refined_centers, gt_centers=scene.gt_centers,
                    up=scene.up, forward=forward, out=path,
                    title=f"seed {scene.params.get('seed')} ({scene.frame} frame): {len(det)} detections, "
                          f"{len(scene.gt_centers)} fruits (TP {s.tp}, FP {s.fp}, FN {s.fn})")
