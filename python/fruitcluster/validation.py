"""Validation harness: how well ``detect()`` does on each scene family (issue 13).

For a detector parameter set (``detect(xyz, rgb, **params)``) and a set of (family, seed)
scenes from :mod:`fruitcluster.scenes.families`, the harness scores every scene with the
paper's counting rule (:func:`fruitcluster.evaluate`: a detection within a counted fruit's
bounding radius + 1 cm of its centre is on that fruit; the first one is its true positive,
every further one a false positive) and sums per family:

* ``tpr`` / ``fpr``: true / false positives over the counted fruits (``Scene.gt_mask``);
* ``second``: fruits that got a second (third ...) detection, as a share of the fruits, and
  ``n_second`` the extra detections on them; ``misses`` the fruits with no detection;
  ``fp_none`` detections on no counted fruit (``fp = n_second + fp_none``), of them
  ``fp_green`` on an unripe green (non-target) fruit;
* ``group_sep``: of the counted fruits in touching groups (``Fruits.group`` with at least two
  counted fruits), the share detected separately (each its own true positive);
* on the counted fruits more than half visible (``visible_fraction > 0.5``) that were found:
  ``centre_mm`` the median distance (mm) of the true-positive detection from the true centre
  (and ``centre_p90_mm``), ``length_pct`` / ``width_pct`` the median of
  ``|detected - true| / true`` (%) of the fruit's length and width.

**Size contract with the detector.** The length / width of detection k are read, in this
order of preference, from ``det.fruits.lengths[k]`` / ``det.fruits.widths[k]`` (when ``det``
has a ``fruits`` attribute with both fields not None), from ``det.lengths[k]`` /
``det.widths[k]`` (both not None), else from ``2 * det.radii[k]`` for both (a sphere's length
and width); with none of them (``radii`` None, e.g. ``refine=False``) no size error is
reported for that detector. Lengths and widths are metres: the fruit's full extent along its
main axis and its largest width across it, as ``Fruits.lengths`` / ``Fruits.widths``.

Generated scenes are cached on disk (``cache_dir``, default ``$FRUITCLUSTER_SCENE_CACHE`` or
``/tmp/fruitcluster-scenes``) as ``.npz`` + ``.json`` under a key that includes a hash of the
scene generator's source, so a changed generator never serves stale scenes; writes are atomic,
so concurrent runs may share a cache.

    from fruitcluster.validation import run, markdown, METHODS
    results = run(split="validation", methods={"defaults": {}})
    print(markdown(results))

The command line: ``python scripts/validate.py --help``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

from .evaluate import evaluate, match_detections
from .scenes import Fruits, Scene, family_seeds, family_split, make_family_scene
from .scenes._model import GREEN

__all__ = [
    "METHODS", "Tally", "score_scene", "detection_sizes", "cached_scene", "scene_cache_key", "run",
    "markdown", "summary_line", "default_cache_dir", "total", "to_json", "select", "describe",
]

#: The parameter sets the tables report: detect()'s defaults, the paper as published, RANSAC.
METHODS: dict[str, dict[str, Any]] = {
    "defaults": {},
    "refine=False": {"refine": False},
    "ransac": {"method": "ransac"},
}


def detection_sizes(det: Any) -> tuple[Optional[np.ndarray], Optional[np.ndarray]]:
    """(lengths, widths) (K,) of the detections, metres, by the size contract of this module;
    (None, None) when the detector reports no size."""
    for holder in (getattr(det, "fruits", None), det):
        if holder is not None and getattr(holder, "lengths", None) is not None \
                and getattr(holder, "widths", None) is not None:
            return np.asarray(holder.lengths, np.float64), np.asarray(holder.widths, np.float64)
    radii = getattr(det, "radii", None)
    if radii is not None:
        r = 2.0 * np.asarray(radii, np.float64)
        return r, r
    return None, None


@dataclass
class Tally:
    """Counts summed over scenes, and per-fruit errors (see the module docstring)."""

    n_scenes: int = 0
    n_fruits: int = 0
    tp: int = 0
    fp: int = 0
    fn: int = 0
    n_second: int = 0
    second_fruits: int = 0
    fp_none: int = 0
    fp_green: int = 0
    group_fruits: int = 0
    group_separated: int = 0
    centre_err: list[float] = field(default_factory=list)
    length_err: list[float] = field(default_factory=list)
    width_err: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, other: "Tally") -> None:
        """Add another tally into this one."""
        for name in ("n_scenes", "n_fruits", "tp", "fp", "fn", "n_second", "second_fruits", "fp_none",
                     "fp_green", "group_fruits", "group_separated", "seconds"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.centre_err.extend(other.centre_err)
        self.length_err.extend(other.length_err)
        self.width_err.extend(other.width_err)

    def row(self) -> dict[str, float]:
        """Rates (shares in [0, 1], errors in mm and %; NaN where nothing was measured)."""
        n = max(self.n_fruits, 1)

        def med(v: list[float], scale: float, q: float = 0.5) -> float:
            return float(np.quantile(v, q)) * scale if v else float("nan")
        return dict(
            scenes=self.n_scenes, fruits=self.n_fruits, tp=self.tp, fp=self.fp, fn=self.fn,
            tpr=self.tp / n, fpr=self.fp / n, second=self.second_fruits / n, n_second=self.n_second,
            misses=self.fn, fp_none=self.fp_none, fp_green=self.fp_green,
            group_fruits=self.group_fruits,
            group_sep=self.group_separated / self.group_fruits if self.group_fruits else float("nan"),
            centre_mm=med(self.centre_err, 1000.0), centre_p90_mm=med(self.centre_err, 1000.0, 0.9),
            length_pct=med(self.length_err, 100.0), width_pct=med(self.width_err, 100.0),
            n_sized=len(self.length_err), seconds=self.seconds,
        )


def score_scene(scene: Scene, centers: np.ndarray, lengths: Optional[np.ndarray] = None,
                widths: Optional[np.ndarray] = None, tolerance: float = 0.01) -> Tally:
    """Score detections (centres (K, 3), optional lengths / widths (K,), metres, in the scene's
    frame) on one scene; a ``Tally`` with one scene."""
    f: Fruits = scene.fruits
    gmask = scene.gt_mask()
    gidx = np.flatnonzero(gmask)
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    s = evaluate(centers, f.centers[gidx], f.radii[gidx], tolerance=tolerance)
    t = Tally(n_scenes=1, n_fruits=int(gidx.size), tp=s.tp, fp=s.fp, fn=s.fn)
    on = s.detection_fruit
    per_fruit = np.bincount(on[on >= 0], minlength=gidx.size) if gidx.size else np.zeros(0, np.int64)
    t.n_second = int(np.maximum(per_fruit - 1, 0).sum())
    t.second_fruits = int(np.count_nonzero(per_fruit >= 2))
    none = np.flatnonzero(on < 0)
    t.fp_none = int(none.size)
    green = np.flatnonzero(f.kind == GREEN)
    if none.size and green.size:
        hit = match_detections(centers[none], f.centers[green], f.radii[green], tolerance)
        t.fp_green = int(np.count_nonzero(hit >= 0))
    # touching groups with at least two counted fruits
    if gidx.size:
        g = np.asarray(f.group)[gidx]
        _, inv, cnt = np.unique(g, return_inverse=True, return_counts=True)
        in_group = cnt[inv] >= 2
        t.group_fruits = int(in_group.sum())
        t.group_separated = int(np.count_nonzero(in_group & (s.fruit_detection >= 0)))
        found = s.fruit_detection >= 0
        vis = found & (f.visible_fraction[gidx] > 0.5)
        k = s.fruit_detection[vis]
        fi = gidx[vis]
        t.centre_err = np.linalg.norm(centers[k] - f.centers[fi], axis=1).tolist()
        if lengths is not None and widths is not None and k.size:
            lt, wt = np.asarray(f.lengths)[fi], np.asarray(f.widths)[fi]
            ok = np.isfinite(lt) & np.isfinite(wt)
            t.length_err = (np.abs(np.asarray(lengths)[k] - lt) / lt)[ok].tolist()
            t.width_err = (np.abs(np.asarray(widths)[k] - wt) / wt)[ok].tolist()
    return t


# --------------------------------------------------------------------------- scene cache

def default_cache_dir() -> Path:
    """``$FRUITCLUSTER_SCENE_CACHE`` or ``/tmp/fruitcluster-scenes``."""
    return Path(os.environ.get("FRUITCLUSTER_SCENE_CACHE", "/tmp/fruitcluster-scenes"))


def _generator_hash() -> str:
    root = Path(__file__).resolve().parent / "scenes"
    h = hashlib.sha1()
    for p in sorted(root.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def scene_cache_key(family: str, seed: int) -> str:
    """File stem of a cached scene: family, seed and the generator's source hash."""
    return f"{family.replace('/', '__')}__{int(seed)}__{_generator_hash()}"


def _save_npz(scene: Scene, stem: Path) -> None:
    tmp = stem.with_name(stem.name + f".{os.getpid()}.tmp")
    with open(tmp.with_suffix(".npz"), "wb") as fh:
        np.savez(fh, xyz=scene.xyz, rgb=scene.rgb, fruit_id=scene.fruit_id, part=scene.part,
                 to_map=scene.to_map, cameras=scene.cameras)
    meta = {"frame": scene.frame, "params": scene.params, "fruits": scene.fruits.to_dict()}
    tmp.with_suffix(".json").write_text(json.dumps(meta))
    os.replace(tmp.with_suffix(".npz"), stem.with_suffix(".npz"))
    os.replace(tmp.with_suffix(".json"), stem.with_suffix(".json"))


def _load_npz(stem: Path) -> Scene:
    meta = json.loads(stem.with_suffix(".json").read_text())
    with np.load(stem.with_suffix(".npz")) as z:
        return Scene(xyz=z["xyz"], rgb=z["rgb"], fruit_id=z["fruit_id"], part=z["part"],
                     fruits=Fruits.from_dict(meta["fruits"]), frame=meta["frame"], to_map=z["to_map"],
                     cameras=z["cameras"], params=meta["params"])


def cached_scene(family: str, seed: int, cache_dir: Optional[Union[str, Path]] = None) -> Scene:
    """``make_family_scene(family, seed)``, read from / written to the cache directory
    ``cache_dir`` (None: ``default_cache_dir()``; "": no cache)."""
    if cache_dir == "":
        return make_family_scene(family, seed)
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    stem = d / scene_cache_key(family, seed)
    if stem.with_suffix(".npz").exists() and stem.with_suffix(".json").exists():
        try:
            return _load_npz(stem)
        except (OSError, ValueError, KeyError):
            pass  # a damaged entry: regenerate it
    scene = make_family_scene(family, seed)
    d.mkdir(parents=True, exist_ok=True)
    _save_npz(scene, stem)
    return scene


# --------------------------------------------------------------------------- runs

Detector = Callable[..., Any]


def select(split: Optional[str], families: Optional[Sequence[str]] = None,
           seeds: Optional[Sequence[int]] = None) -> list[tuple[str, int]]:
    """The (family, seed) pairs of ``split`` restricted to ``families`` / ``seeds`` (see ``run``)."""
    if split is None:
        if not families or not seeds:
            raise ValueError("with split=None give both families and seeds")
        for fam in families:
            family_split(fam)  # validates the name
        return [(f, int(s)) for f in families for s in seeds]
    pairs = family_seeds(split)
    if families:
        for fam in families:
            family_split(fam)
        pairs = [p for p in pairs if p[0] in set(families)]
    if seeds:
        pairs = [p for p in pairs if p[1] in {int(s) for s in seeds}]
    return pairs


def describe(pairs: Sequence[tuple[str, int]], cache_dir: Optional[Union[str, Path]] = None) -> str:
    """A Markdown table of what the scenes hold, per family (counted fruits; measured in the
    map frame; tilt = main axis off vertical)."""
    from .scenes import to_frame

    by_family: dict[str, list[Scene]] = {}
    for fam, seed in pairs:
        by_family.setdefault(fam, []).append(cached_scene(fam, seed, cache_dir))
    lines = ["| family | split | plants | points per plant | counted fruits | > 50 % occluded | "
             "in touching groups | bicolour | bounding radius cm (median, max) | "
             "length / width (median, max) | tilt deg (median, max) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, scenes in by_family.items():
        occl, grp, bic, rb, lw, tilt = [], [], [], [], [], []
        for sc in scenes:
            f = to_frame(sc, "map").fruits
            g = sc.gt_mask()
            occl += (f.visible_fraction[g] < 0.5).tolist()
            _, inv, cnt = np.unique(np.asarray(f.group)[g], return_inverse=True, return_counts=True)
            grp += (cnt[inv] >= 2).tolist()
            bic += (f.kind[g] == 1).tolist()
            rb += f.radii[g].tolist()
            lw += (np.asarray(f.lengths)[g] / np.asarray(f.widths)[g]).tolist()
            tilt += np.degrees(np.arccos(np.clip(f.axes[g][:, 2], -1.0, 1.0))).tolist()
        if not occl:
            continue
        pts = np.mean([len(sc) for sc in scenes])
        lines.append(f"| {fam} | {family_split(fam)} | {len(scenes)} | {pts / 1e3:.0f} k | {len(occl)} | "
                     f"{100 * np.mean(occl):.0f} % | {100 * np.mean(grp):.0f} % | {100 * np.mean(bic):.0f} % | "
                     f"{100 * np.median(rb):.1f}, {100 * np.max(rb):.1f} | {np.median(lw):.2f}, {np.max(lw):.2f} | "
                     f"{np.median(tilt):.0f}, {np.max(tilt):.0f} |")
    return "\n".join(lines)


def run(*, split: Optional[str] = "validation", families: Optional[Sequence[str]] = None,
        seeds: Optional[Sequence[int]] = None, methods: Optional[Mapping[str, Mapping[str, Any]]] = None,
        cache_dir: Optional[Union[str, Path]] = None, detector: Optional[Detector] = None,
        progress: Optional[Callable[[str], None]] = None) -> dict[str, dict[str, Tally]]:
    """Score each method on each family: ``{method: {family: Tally}}``.

    The scenes are the (family, seed) pairs of ``split`` ("tuning", "validation", "heldout"),
    restricted to ``families`` and ``seeds`` when given (with ``split=None`` every given family
    x every given seed: both must then be given). ``methods`` maps a label to ``detect()``
    keyword arguments (default ``METHODS``); ``detector`` replaces ``fruitcluster.detect``
    (called as ``detector(xyz, rgb, **params)``). ``progress`` gets a line per scene.
    """
    if detector is None:
        from .pipeline import detect as detector_
        detector = detector_
    methods = dict(METHODS if methods is None else methods)
    pairs = select(split, families, seeds)
    out: dict[str, dict[str, Tally]] = {m: {} for m in methods}
    for fam, seed in pairs:
        t0 = time.perf_counter()
        scene = cached_scene(fam, seed, cache_dir)
        t_gen = time.perf_counter() - t0
        msg = [f"{fam} seed {seed}: {len(scene)} points, {int(scene.gt_mask().sum())} fruits ({t_gen:.1f} s)"]
        for label, params in methods.items():
            t1 = time.perf_counter()
            det = detector(scene.xyz, scene.rgb, **dict(params))
            dt = time.perf_counter() - t1
            lengths, widths = detection_sizes(det)
            tally = score_scene(scene, np.asarray(det.centers), lengths, widths)
            tally.seconds = dt
            out[label].setdefault(fam, Tally()).add(tally)
            msg.append(f"{label}: {tally.tp} TP {tally.fp} FP {tally.fn} FN ({dt:.1f} s)")
        if progress is not None:
            progress("; ".join(msg))
    return out


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.1f}"


def _num(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.1f}"


HEADER = ("| family | family split | scenes | fruits | TPR % | FPR % | second % | misses | FP on no fruit | "
          "group sep. % | centre mm | length err % | width err % |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def _line(name: str, split: str, r: dict[str, float]) -> str:
    return (f"| {name} | {split} | {r['scenes']} | {r['fruits']} | {_pct(r['tpr'])} | {_pct(r['fpr'])} | "
            f"{_pct(r['second'])} | {r['misses']} | {r['fp_none']} | {_pct(r['group_sep'])} | "
            f"{_num(r['centre_mm'])} | {_num(r['length_pct'])} | {_num(r['width_pct'])} |")


def total(per_family: Mapping[str, Tally], which: Optional[Iterable[str]] = None) -> Tally:
    """The tally summed over families (all, or those in ``which``)."""
    t = Tally()
    keep = None if which is None else set(which)
    for fam, tally in per_family.items():
        if keep is None or fam in keep:
            t.add(tally)
    return t


def summary_line(label: str, per_family: Mapping[str, Tally]) -> str:
    """One line: the totals, and the worst family for FPR and TPR."""
    r = total(per_family).row()
    rows = {f: t.row() for f, t in per_family.items()}
    if not rows:
        return f"{label}: no scenes"
    worst_fpr = max(rows, key=lambda f: rows[f]["fpr"])
    worst_tpr = min(rows, key=lambda f: rows[f]["tpr"])
    return (f"**{label}**: {r['scenes']} scenes, {r['fruits']} fruits: TPR {_pct(r['tpr'])} %, "
            f"FPR {_pct(r['fpr'])} %, second detections {_pct(r['second'])} % of fruits, "
            f"group separation {_pct(r['group_sep'])} %, centre {_num(r['centre_mm'])} mm, "
            f"length {_num(r['length_pct'])} %, width {_num(r['width_pct'])} %; worst FPR "
            f"{worst_fpr} ({_pct(rows[worst_fpr]['fpr'])} %), worst TPR {worst_tpr} "
            f"({_pct(rows[worst_tpr]['tpr'])} %); detect {r['seconds']:.1f} s in all")


def markdown(results: Mapping[str, Mapping[str, Tally]]) -> str:
    """A table per method (one row per family, then all families) and its summary line."""
    parts = []
    for label, per_family in results.items():
        parts.append(f"### {label}\n")
        parts.append(HEADER)
        for fam in per_family:
            parts.append(_line(fam, family_split(fam), per_family[fam].row()))
        parts.append(_line("**all**", "", total(per_family).row()))
        parts.append("")
        parts.append(summary_line(label, per_family))
        parts.append("")
    return "\n".join(parts)


def to_json(results: Mapping[str, Mapping[str, Tally]], **extra: Any) -> dict[str, Any]:
    """A JSON-able dump: per method and family the rates (``Tally.row``) and the raw tallies."""
    def clean(d: dict[str, Any]) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}
    return {
        **extra,
        "methods": {
            label: {
                "families": {fam: {"split": family_split(fam), "rates": clean(t.row()), "tally": asdict(t)}
                             for fam, t in per_family.items()},
                "all": clean(total(per_family).row()),
            }
            for label, per_family in results.items()
        },
    }
