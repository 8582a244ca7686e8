"""Evaluate and tune :func:`fruitcluster.detect` on your own labelled scans.

A labelled scan is a point cloud with ground truth in the format of
:mod:`fruitcluster.groundtruth` (a ``NAME.gt.csv`` / ``NAME.gt.json`` beside it, a folder
``ground_truth.csv`` with a ``scan`` column, or a per-point fruit id field in the scan itself)::

    from fruitcluster.tuning import load_labelled_scans, grid_search
    scans = load_labelled_scans(["my_scans/"])
    result = grid_search(scans, {"delta": [30, 40, 50], "ra": [0.015, 0.02, 0.025]})
    result.best            # {'delta': 40.0, 'ra': 0.02}: pass to detect(..., **result.best)
    print(result.to_markdown())

The command line runs the same: ``fruitcluster evaluate my_scans/`` and
``fruitcluster tune my_scans/ --grid delta=30,40,50 --grid ra=0.015,0.02 --out tuned.json``
(then ``fruitcluster detect scan.ply --params tuned.json``). Scores are the paper's counting
rule (:func:`fruitcluster.evaluate`) summed over the scans; the best setting has the highest F1,
ties going to the setting closest to detect()'s defaults, then to the first in grid order.
"""

from __future__ import annotations

import inspect
import itertools
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from .evaluate import Score, evaluate
from .groundtruth import LABEL_FIELDS, GroundTruth, find_ground_truth, from_labels, read_ground_truth
from .io import CloudReadError, read_cloud

__all__ = [
    "DEFAULT_GRID",
    "LabelledScan",
    "Trial",
    "TuneResult",
    "detect_defaults",
    "evaluate_scans",
    "grid_search",
    "load_labelled_scans",
    "parse_grid",
    "sum_scores",
]

_log = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]

#: The grid ``fruitcluster tune`` searches without ``--grid``: the three parameters that
#: scripts/tune.py chose the defaults by (colour threshold, density radius, fruit redness).
DEFAULT_GRID: Dict[str, Tuple[float, ...]] = {
    "delta": (30.0, 40.0, 50.0),
    "ra": (0.015, 0.02, 0.025),
    "min_redness": (40.0, 60.0, 80.0),
}

#: File extensions taken from folders as scans (ground-truth side files ``*.gt.*`` excluded).
_SCAN_EXTENSIONS = (".las", ".laz", ".npz", ".pcd", ".ply", ".xyz", ".xyzrgb")


def detect_defaults() -> Dict[str, Any]:
    """detect()'s keyword defaults, read from its signature."""
    from .pipeline import detect

    return {name: p.default for name, p in inspect.signature(detect).parameters.items()
            if p.kind is inspect.Parameter.KEYWORD_ONLY}


@dataclass(frozen=True)
class LabelledScan:
    """One scan with its ground truth: ``xyz`` (N, 3) metres, ``rgb`` (N, 3) uint8."""

    name: str
    xyz: np.ndarray
    rgb: np.ndarray
    truth: GroundTruth

    def __repr__(self) -> str:
        return f"LabelledScan({self.name!r}, {self.xyz.shape[0]} points, {len(self.truth)} fruits)"


def _scan_files(inputs: Sequence[PathLike], recursive: bool) -> List[Path]:
    files: List[Path] = []
    for item in inputs:
        p = Path(os.fspath(item))
        if p.is_dir():
            pattern = "**/*" if recursive else "*"
            found = sorted(q for q in p.glob(pattern) if q.is_file()
                           and q.suffix.lower() in _SCAN_EXTENSIONS
                           and ".gt." not in q.name and not q.name.startswith("."))
            if not found:
                raise CloudReadError(f"{p}: no point-cloud files in this folder")
            files.extend(found)
        else:
            files.append(p)
    return files


def load_labelled_scans(inputs: Sequence[PathLike], *, recursive: bool = False,
                        field: Optional[str] = None, background: Optional[int] = None
                        ) -> List[LabelledScan]:
    """Read scans and their ground truth.

    Args:
        inputs: scan files and folders of scans (``*.gt.*`` files in folders are ground truth,
            not scans).
        recursive: look into sub-folders.
        field, background: for ground truth given as per-point fruit ids (in the scan itself
            or a labelled ``NAME.gt.ply``), see :func:`fruitcluster.groundtruth.read_ground_truth`.

    Raises:
        CloudReadError: a scan that cannot be read, has no colour, or has no ground truth (the
            message says where it was looked for).
    """
    out: List[LabelledScan] = []
    for path in _scan_files(inputs, recursive):
        cloud = read_cloud(path)
        rgb = cloud.require_rgb()
        gt_path = find_ground_truth(path)
        if gt_path is not None:
            truth = read_ground_truth(gt_path, scan=str(path), field=field, background=background)
        else:
            names = [field] if field else [f for f in LABEL_FIELDS if f in cloud.fields]
            if not names or names[0] not in cloud.fields:
                raise CloudReadError(
                    f"{path}: no ground truth (looked for {path.stem}.gt.csv / .gt.json beside "
                    f"it, a ground_truth.csv table in its folder, and a per-point "
                    f"{' / '.join(LABEL_FIELDS)} field in the scan)")
            truth = from_labels(cloud.xyz, cloud.fields[names[0]], background=background,
                                source=str(path))
        out.append(LabelledScan(name=str(path), xyz=cloud.xyz, rgb=rgb, truth=truth))
    return out


def sum_scores(scores: Iterable[Score]) -> Score:
    """One :class:`Score` from the counts of several (rates over all their fruits)."""
    tp = fp = fn = 0
    for s in scores:
        tp, fp, fn = tp + s.tp, fp + s.fp, fn + s.fn
    fruits, dets = tp + fn, tp + fp

    def ratio(a: int, b: int) -> float:
        return a / b if b else 0.0

    p, r = ratio(tp, dets), ratio(tp, fruits)
    return Score(tp=tp, fp=fp, fn=fn, tpr=ratio(tp, fruits), fpr=ratio(fp, fruits),
                 fnr=ratio(fn, fruits), precision=p, recall=r,
                 f1=2 * p * r / (p + r) if p + r > 0 else 0.0, n_fruits=fruits, n_detections=dets)


def evaluate_scans(scans: Sequence[LabelledScan], params: Optional[Mapping[str, Any]] = None, *,
                   tolerance: float = 0.01, jobs: int = 1) -> Tuple[Score, List[Score]]:
    """Detect in every scan with ``params`` (detect() keywords) and score it: (the summed
    score, one score per scan in order)."""
    from .pipeline import detect

    kw = dict(params or {})

    def one(scan: LabelledScan) -> Score:
        det = detect(scan.xyz, scan.rgb, **kw)
        return evaluate(det.centers, scan.truth.centers, scan.truth.radii, tolerance)

    if jobs > 1 and len(scans) > 1:
        with ThreadPoolExecutor(max_workers=jobs) as pool:  # the Rust kernels release the GIL
            per = list(pool.map(one, scans))
    else:
        per = [one(s) for s in scans]
    return sum_scores(per), per


@dataclass(frozen=True)
class Trial:
    """One setting of the grid: its parameters, the summed score and the per-scan scores."""

    params: Dict[str, Any]
    score: Score
    scores: Tuple[Score, ...] = field(repr=False, default=())


@dataclass(frozen=True)
class TuneResult:
    """Result of :func:`grid_search`: ``best`` the chosen values of the searched parameters,
    ``score`` their summed score, ``trials`` every setting best first, ``base`` the fixed
    detect() keywords every trial used, ``scans`` the scan names."""

    best: Dict[str, Any]
    score: Score
    trials: Tuple[Trial, ...]
    base: Dict[str, Any] = field(default_factory=dict)
    scans: Tuple[str, ...] = ()

    def __repr__(self) -> str:
        return (f"TuneResult(best={self.best}, f1={self.score.f1:.4f}, {len(self.trials)} trials, "
                f"{len(self.scans)} scans)")

    @property
    def params(self) -> Dict[str, Any]:
        """The keywords to pass to detect(): the fixed ones and the best values."""
        return {**self.base, **self.best}

    def to_json(self) -> Dict[str, Any]:
        """Plain data: the best parameters (``params`` ready for ``detect --params``), the
        score, every trial."""
        def clean(d: Mapping[str, Any]) -> Dict[str, Any]:
            return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

        return {"format": "fruitcluster-tune/1", "params": clean(self.params),
                "best": clean(self.best), "score": self.score.as_dict(),
                "scans": list(self.scans),
                "trials": [{"params": clean(t.params), **t.score.as_dict()} for t in self.trials]}

    def to_markdown(self, top: int = 15) -> str:
        """The ``top`` settings as a Markdown table (TP, FP, FN, precision, recall, F1)."""
        lines = ["| setting | TP | FP | FN | precision | recall | F1 |", "|---|---|---|---|---|---|---|"]
        for t in self.trials[:top]:
            s = t.score
            label = ", ".join(f"{k}={_fmt(v)}" for k, v in t.params.items()) or "defaults"
            lines.append(f"| {label} | {s.tp} | {s.fp} | {s.fn} | {s.precision:.3f} | "
                         f"{s.recall:.3f} | {s.f1:.3f} |")
        return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (tuple, list)):
        return ",".join(_fmt(x) for x in v)
    return str(v)


def _distance_to_defaults(params: Mapping[str, Any], defaults: Mapping[str, Any]) -> float:
    """How far a setting is from detect()'s defaults (relative, summed): the tie-break."""
    total = 0.0
    for k, v in params.items():
        d = defaults.get(k)
        if isinstance(v, bool) or isinstance(d, bool) or not isinstance(v, (int, float)) \
                or not isinstance(d, (int, float)):
            total += 0.0 if v == d else 1.0
            continue
        total += abs(float(v) - float(d)) / max(abs(float(d)), 1e-12)
    return total


def grid_search(scans: Sequence[LabelledScan], grid: Optional[Mapping[str, Sequence[Any]]] = None,
                *, params: Optional[Mapping[str, Any]] = None, tolerance: float = 0.01,
                jobs: int = 1, progress: Optional[Callable[[int, int], None]] = None
                ) -> TuneResult:
    """Try every combination of ``grid`` (detect() keyword -> values to try) on the labelled
    scans and rank the settings by summed F1 (ties: closest to detect()'s defaults, then grid
    order).

    Args:
        scans: from :func:`load_labelled_scans` (or made in memory).
        grid: the search space; None = :data:`DEFAULT_GRID`.
        params: fixed detect() keywords used by every trial (e.g. ``{"voxel_size": 0.003}``).
        tolerance: the counting rule's tolerance, metres.
        jobs: scans detected at once (threads).
        progress: called as ``progress(done, total)`` after each setting.

    Raises:
        ValueError: an empty grid, an unknown parameter name, or no scans.
    """
    space = dict(DEFAULT_GRID if grid is None else grid)
    defaults = detect_defaults()
    unknown = sorted(set(space) - set(defaults)) + sorted(set(params or {}) - set(defaults))
    if unknown:
        raise ValueError(f"grid: unknown detect() parameter {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(defaults))})")
    if not space or any(len(list(v)) == 0 for v in space.values()):
        raise ValueError("grid: every parameter needs at least one value")
    if not scans:
        raise ValueError("scans: no labelled scans to tune on")
    base = dict(params or {})
    names = list(space)
    combos = list(itertools.product(*(list(space[n]) for n in names)))
    trials: List[Tuple[Tuple[float, float, int], Trial]] = []
    for i, values in enumerate(combos):
        setting = dict(zip(names, values))
        total, per = evaluate_scans(scans, {**base, **setting}, tolerance=tolerance, jobs=jobs)
        _log.info("tune %d/%d %s: F1 %.4f (TP %d, FP %d, FN %d)", i + 1, len(combos), setting,
                  total.f1, total.tp, total.fp, total.fn)
        key = (-round(total.f1, 9), _distance_to_defaults(setting, defaults), i)
        trials.append((key, Trial(params=setting, score=total, scores=tuple(per))))
        if progress is not None:
            progress(i + 1, len(combos))
    trials.sort(key=lambda kv: kv[0])
    ranked = tuple(t for _, t in trials)
    return TuneResult(best=dict(ranked[0].params), score=ranked[0].score, trials=ranked,
                      base=base, scans=tuple(s.name for s in scans))


def parse_grid(items: Sequence[str]) -> Dict[str, Tuple[Any, ...]]:
    """``["delta=30,40", "ra=0.015,0.02", "refine=true,false"]`` -> a grid. Values are
    numbers, ``none``, ``true``/``false`` or words; ``ra`` may hold per-axis triples as
    ``0.02:0.02:0.03``."""
    out: Dict[str, Tuple[Any, ...]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name or not values.strip():
            raise ValueError(f"grid: expected NAME=V1,V2,..., got {item!r}")
        out[name] = tuple(_value(v.strip()) for v in values.split(",") if v.strip())
    return out


def _value(text: str) -> Any:
    low = text.lower()
    if low in ("none", "off"):
        return None
    if low in ("true", "false"):
        return low == "true"
    if ":" in text:
        return tuple(float(v) for v in text.split(":"))
    try:
        f = float(text)
    except ValueError:
        return text
    return int(f) if f.is_integer() and "." not in text and "e" not in low else f
