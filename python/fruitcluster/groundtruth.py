"""Ground truth for your own scans: a small documented format, read into what
:func:`fruitcluster.evaluate` needs (fruit centres and radii, metres).

Three ways to give the fruit of a scan, whichever is easiest to make:

1. **CSV** (``.csv``): one row per fruit, a header row naming the columns, ``#`` comments::

       x,y,z,radius
       0.112,-0.034,0.871,0.041
       0.305,0.020,0.902,0.038

   Required: ``x``, ``y``, ``z`` (the fruit centre) and ``radius`` (or ``diameter``); optional:
   ``scan`` (which scan the fruit is in: one table for a whole folder), ``id``, ``length``,
   ``width`` (fruit size, metres) and ``visible`` (the visible fraction, 0..1). Other columns
   are ignored.
2. **JSON** (``.json``): ``{"units": "m", "fruits": [{"center": [x, y, z], "radius": r}, ...]}``
   (each fruit may also have ``id``, ``length``, ``width``, ``visible``, ``scan``; ``units`` is
   ``m`` (default), ``cm`` or ``mm``), or just the list of fruits. The ``.gt.json`` files that
   :func:`fruitcluster.scenes.save_scene` writes are read too (their counted fruits).
3. **A labelled cloud**: any point-cloud file (or the scan itself) with a per-point fruit id
   field (``fruit``, ``fruit_id``, ``label`` or ``instance``; negative ids are "no fruit", or
   pass ``background=0`` when 0 marks the unlabelled points, as in many labelling tools). Each
   fruit's centre is a sphere fitted to its points (:func:`fruitcluster.refine.fit_sphere`;
   the mean of the points when fewer than 4 or the fit fails) and its radius the largest
   distance from that centre to the fruit's points (the bounding radius the counting rule
   uses). ``fruitcluster detect --labels`` writes such a cloud.

:func:`find_ground_truth` looks for a scan's ground truth beside it: ``NAME.gt.csv``,
``NAME.gt.json`` or ``NAME.gt.<cloud extension>`` (``NAME`` the scan's file name with or
without its extension), then a ``ground_truth.csv`` / ``ground_truth.json`` table in the same
folder with a ``scan`` column.
"""

from __future__ import annotations

import csv
import io as _stdio
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

from .evaluate import Score, evaluate
from .io import FORMATS, CloudReadError, read_cloud

__all__ = [
    "GroundTruth",
    "LABEL_FIELDS",
    "TABLE_NAMES",
    "find_ground_truth",
    "from_labels",
    "read_ground_truth",
    "read_ground_truth_table",
    "write_ground_truth",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Per-point fields taken as fruit ids in a labelled cloud, in this order.
LABEL_FIELDS = ("fruit", "fruit_id", "label", "instance")
#: Folder-level tables with a ``scan`` column.
TABLE_NAMES = ("ground_truth.csv", "ground_truth.json")

_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


@dataclass(frozen=True)
class GroundTruth:
    """The fruit of one scan.

    Attributes:
        centers: (F, 3) float64 fruit centres, metres, in the scan's frame.
        radii: (F,) float64 positive radii, metres (the counting rule's "on or in the fruit").
        ids: (F,) int64 the fruit ids of the file (0..F-1 when it has none).
        lengths, widths: (F,) float64 fruit sizes, metres, NaN where not given.
        visible: (F,) float64 visible fractions in [0, 1], NaN where not given.
        source: the file it was read from ("" when made in memory).
    """

    centers: np.ndarray
    radii: np.ndarray
    ids: np.ndarray
    lengths: np.ndarray
    widths: np.ndarray
    visible: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def __repr__(self) -> str:
        where = f", source={self.source!r}" if self.source else ""
        return f"GroundTruth({len(self)} fruits{where})"

    def evaluate(self, centers: Any, tolerance: float = 0.01) -> Score:
        """Score detections (K, 3) against these fruit with the paper's counting rule."""
        return evaluate(centers, self.centers, self.radii, tolerance)

    @staticmethod
    def make(centers: Any, radii: Any, *, ids: Any = None, lengths: Any = None,
             widths: Any = None, visible: Any = None, source: str = "") -> "GroundTruth":
        """Build and check one: ``centers`` (F, 3) and ``radii`` (F,) in metres, the optional
        columns (F,) each. Raises ValueError naming the column for bad values."""
        c = np.asarray(centers, dtype=np.float64).reshape(-1, 3) if np.size(centers) else \
            np.zeros((0, 3))
        f = c.shape[0]
        r = np.asarray(radii, dtype=np.float64).reshape(-1)
        if r.shape[0] != f:
            raise ValueError(f"radius: {r.shape[0]} values for {f} fruit centres")
        if not np.isfinite(c).all():
            raise ValueError("x/y/z: fruit centres must be finite")
        if not (np.isfinite(r).all() and (r > 0).all()):
            raise ValueError("radius: fruit radii must be positive and finite")

        def column(values: Any, name: str, dtype: Any = np.float64) -> np.ndarray:
            if values is None:
                return np.full(f, np.nan) if dtype is np.float64 else np.arange(f, dtype=dtype)
            arr = np.asarray(values, dtype=dtype).reshape(-1)
            if arr.shape[0] != f:
                raise ValueError(f"{name}: {arr.shape[0]} values for {f} fruit")
            return arr

        vis = column(visible, "visible")
        if np.any((vis < 0) | (vis > 1)):
            raise ValueError("visible: fractions must lie in [0, 1]")
        return GroundTruth(centers=c, radii=r, ids=column(ids, "id", np.int64),
                           lengths=column(lengths, "length"), widths=column(widths, "width"),
                           visible=vis, source=source)


# ------------------------------------------------------------------------------ reading


def _fail(path: PathLike, reason: str) -> CloudReadError:
    return CloudReadError(f"cannot read ground truth {os.fspath(path)}: {' '.join(str(reason).split())}")


def _scan_matches(value: str, scan: str) -> bool:
    """A table's ``scan`` entry names a scan by path, file name or stem."""
    v = value.strip()
    p = Path(scan)
    return v in (scan, p.name, p.stem, str(p)) or Path(v).name == p.name


def _rows_to_gt(rows: Sequence[Mapping[str, Any]], path: PathLike, scale: float = 1.0
                ) -> GroundTruth:
    def get(row: Mapping[str, Any], key: str) -> Any:
        v = row.get(key)
        return None if v is None or (isinstance(v, str) and not v.strip()) else v

    centers, radii, ids, lengths, widths, visible = [], [], [], [], [], []
    for i, row in enumerate(rows):
        try:
            if "center" in row:
                c = [float(v) for v in row["center"]]
                if len(c) != 3:
                    raise ValueError(f"center has {len(c)} values")
            else:
                c = [float(row[k]) for k in ("x", "y", "z")]
            if get(row, "radius") is not None:
                rad = float(row["radius"])
            elif get(row, "diameter") is not None:
                rad = float(row["diameter"]) / 2.0
            else:
                raise ValueError("no radius (or diameter)")
            centers.append([v * scale for v in c])
            radii.append(rad * scale)
            ids.append(int(float(row["id"])) if get(row, "id") is not None else i)
            lengths.append(float(row["length"]) * scale if get(row, "length") is not None else math.nan)
            widths.append(float(row["width"]) * scale if get(row, "width") is not None else math.nan)
            visible.append(float(row["visible"]) if get(row, "visible") is not None else math.nan)
        except (KeyError, TypeError, ValueError) as exc:
            what = f"missing column {exc}" if isinstance(exc, KeyError) else str(exc)
            raise _fail(path, f"fruit {i + 1}: {what}") from None
    try:
        return GroundTruth.make(np.asarray(centers, dtype=np.float64).reshape(-1, 3), radii,
                                ids=ids, lengths=lengths, widths=widths, visible=visible,
                                source=os.fspath(path))
    except ValueError as exc:
        raise _fail(path, str(exc)) from None


def _csv_rows(path: PathLike) -> List[Dict[str, str]]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _fail(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _fail(path, getattr(exc, "strerror", None) or str(exc)) from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise _fail(path, "empty file (expected a header row such as x,y,z,radius)")
    reader = csv.DictReader(_stdio.StringIO("\n".join(lines)), skipinitialspace=True)
    names = [n.strip().lower() for n in (reader.fieldnames or [])]
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing or not ({"radius", "diameter"} & set(names)):
        need = missing + ([] if {"radius", "diameter"} & set(names) else ["radius"])
        raise _fail(path, f"the header has no {'/'.join(need)} column (found: {', '.join(names)})")
    return [{(k or "").strip().lower(): v for k, v in row.items()} for row in reader]


def _json_doc(path: PathLike) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise _fail(path, "no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail(path, getattr(exc, "strerror", None) or str(exc)) from None


def _json_rows(doc: Any, path: PathLike) -> tuple[Sequence[Mapping[str, Any]], float]:
    if isinstance(doc, list):
        rows, units = doc, "m"
    elif isinstance(doc, dict) and isinstance(doc.get("fruits"), list):
        rows, units = doc["fruits"], str(doc.get("units", "m"))
    else:
        raise _fail(path, 'expected {"fruits": [{"center": [x, y, z], "radius": r}, ...]} '
                          "or a list of such fruits")
    if units not in _UNITS:
        raise _fail(path, f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    if not all(isinstance(r, dict) for r in rows):
        raise _fail(path, "every fruit must be an object with center and radius")
    return rows, _UNITS[units]


def _scene_gt(doc: Mapping[str, Any], path: PathLike) -> GroundTruth:
    """The counted fruits of a synthetic scene's ``.gt.json``."""
    from .scenes import MIN_POINTS, MIN_VISIBLE, Fruits

    try:
        fr = Fruits.from_dict(doc["fruits"])
    except (KeyError, TypeError, ValueError) as exc:
        raise _fail(path, f"malformed scene ground truth ({type(exc).__name__}: {exc})") from None
    m = fr.target & (fr.visible_fraction >= MIN_VISIBLE) & (fr.n_points >= MIN_POINTS)
    return GroundTruth.make(fr.centers[m], fr.radii[m], ids=np.flatnonzero(m),
                            visible=fr.visible_fraction[m], source=os.fspath(path))


def from_labels(xyz: Any, labels: Any, *, background: Optional[int] = None,
                source: str = "") -> GroundTruth:
    """Ground truth from a labelled cloud: ``xyz`` (N, 3) metres, ``labels`` (N,) integer
    fruit ids (negative = no fruit; also ``background`` when given). One fruit per distinct
    id, in increasing id order; centre and radius as described in the module docstring."""
    from .refine import fit_sphere

    pts = np.asarray(xyz, dtype=np.float64)
    lab = np.asarray(labels)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz: expected shape (N, 3), got {pts.shape}")
    if lab.shape != (pts.shape[0],):
        raise ValueError(f"labels: expected shape ({pts.shape[0]},), got {lab.shape}")
    if lab.dtype.kind == "f":
        if not np.all(np.isfinite(lab) | np.isnan(lab)) or np.any(lab[np.isfinite(lab)] % 1):
            raise ValueError("labels must be integer fruit ids")
        lab = np.where(np.isfinite(lab), lab, -1)
    lab = lab.astype(np.int64)
    fruit = lab >= 0
    if background is not None:
        fruit &= lab != int(background)
    fruit &= np.isfinite(pts).all(axis=1)
    ids = np.unique(lab[fruit])
    centers = np.zeros((ids.size, 3))
    radii = np.zeros(ids.size)
    order = np.argsort(lab[fruit], kind="stable")
    grouped = pts[fruit][order]
    starts = np.searchsorted(lab[fruit][order], ids)
    ends = np.append(starts[1:], grouped.shape[0])
    for i, (a, b) in enumerate(zip(starts, ends)):
        p = grouped[a:b]
        c = p.mean(axis=0)
        if p.shape[0] >= 4:
            fit = fit_sphere(p)
            if fit.ok and np.isfinite(fit.center).all():
                c = fit.center
        radii[i] = max(float(np.sqrt(((p - c) ** 2).sum(axis=1)).max()), 1e-4)
        centers[i] = c
    return GroundTruth.make(centers, radii, ids=ids, source=source)


def read_ground_truth(path: PathLike, *, scan: Optional[str] = None, field: Optional[str] = None,
                      background: Optional[int] = None) -> GroundTruth:
    """Read ground truth from a CSV or JSON file or a labelled cloud (module docstring).

    Args:
        path: the ground-truth file.
        scan: for a table with a ``scan`` column, the scan whose fruit to take (matched by
            path, file name or stem); without it every row is taken.
        field: for a labelled cloud, the per-point id field (default: the first of
            :data:`LABEL_FIELDS` present).
        background: for a labelled cloud, an id that means "no fruit" besides negative ids.

    Raises:
        CloudReadError: a missing or malformed file, one line naming it.
    """
    p = Path(os.fspath(path))
    ext = p.suffix.lower()
    if ext == ".json":
        doc = _json_doc(p)
        if isinstance(doc, dict) and str(doc.get("format", "")).startswith("fruitcluster-scene-gt"):
            return _scene_gt(doc, p)
        rows, scale = _json_rows(doc, p)
        if scan is not None:
            rows = [r for r in rows if "scan" not in r or _scan_matches(str(r["scan"]), scan)]
        return _rows_to_gt(rows, p, scale)
    if ext == ".csv" and _looks_like_table(p):
        rows_csv = _csv_rows(p)
        if scan is not None:
            rows_csv = [r for r in rows_csv if not r.get("scan") or _scan_matches(r["scan"], scan)]
        return _rows_to_gt(rows_csv, p)
    if ext in FORMATS:
        cloud = read_cloud(p)
        names = [field] if field is not None else [f for f in LABEL_FIELDS if f in cloud.fields]
        if not names or names[0] not in cloud.fields:
            raise _fail(p, f"the cloud has no per-point fruit id field "
                           f"({field or ', '.join(LABEL_FIELDS)}; fields: "
                           f"{', '.join(cloud.fields) or 'none'})")
        try:
            return from_labels(cloud.xyz, cloud.fields[names[0]], background=background,
                               source=os.fspath(p))
        except ValueError as exc:
            raise _fail(p, str(exc)) from None
    raise _fail(p, f"unknown ground-truth extension {ext or '(none)'!r} "
                   "(.csv, .json or a labelled point cloud)")


def _looks_like_table(path: Path) -> bool:
    """A ``.csv`` is a ground-truth table when its first non-comment line names columns
    (a CSV point cloud starts with numbers)."""
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                s = line.strip()
                if s and not s.startswith("#"):
                    first = s.split(",")[0].strip()
                    try:
                        float(first)
                    except ValueError:
                        return True
                    return False
    except (OSError, UnicodeDecodeError):
        return True  # let the table reader report the problem
    return True


def read_ground_truth_table(path: PathLike) -> Dict[str, GroundTruth]:
    """A CSV/JSON table with a ``scan`` column (or ``scan`` key per fruit) as
    scan name -> :class:`GroundTruth`, in the order the scans first appear."""
    p = Path(os.fspath(path))
    rows: Sequence[Mapping[str, Any]]
    if p.suffix.lower() == ".json":
        rows, scale = _json_rows(_json_doc(p), p)
    else:
        rows, scale = _csv_rows(p), 1.0
    groups: Dict[str, List[Mapping[str, Any]]] = {}
    for i, row in enumerate(rows):
        name = str(row.get("scan") or "").strip()
        if not name:
            raise _fail(p, f"fruit {i + 1}: no scan name (a table for several scans needs a "
                           "scan column)")
        groups.setdefault(name, []).append(row)
    return {name: _rows_to_gt(g, p, scale) for name, g in groups.items()}


def find_ground_truth(scan: PathLike) -> Optional[Path]:
    """The ground-truth file of a scan, or None: ``NAME.gt.csv``, ``NAME.gt.json``,
    ``NAME.gt.<cloud ext>`` beside it (``NAME`` with or without the scan's extension), else a
    folder table (:data:`TABLE_NAMES`) that lists the scan."""
    p = Path(os.fspath(scan))
    bases = [p.with_suffix(""), p] if p.suffix else [p]
    exts = [".gt.csv", ".gt.json"] + [".gt" + e for e in sorted(FORMATS) if e != ".csv"]
    for base in bases:
        for ext in exts:
            cand = base.with_name(base.name + ext)
            if cand.is_file() and cand != p:
                return cand
    for name in TABLE_NAMES:
        table = p.parent / name
        if table.is_file():
            try:
                scans = read_ground_truth_table(table)
            except CloudReadError:
                return table  # malformed: reading it will report why
            if any(_scan_matches(s, str(p)) for s in scans):
                return table
    return None


def write_ground_truth(path: PathLike, gt: GroundTruth) -> None:
    """Write ``gt`` as CSV (``x,y,z,radius,id[,length,width,visible]``) or JSON (by the
    extension), atomically; what :func:`read_ground_truth` reads back."""
    from .io import atomic_write_text

    p = os.fspath(path)
    cols = {"length": gt.lengths, "width": gt.widths, "visible": gt.visible}
    extra = [k for k, v in cols.items() if np.isfinite(v).any()]
    if p.lower().endswith(".json"):
        fruits = []
        for i in range(len(gt)):
            d: Dict[str, Any] = {"id": int(gt.ids[i]), "center": [float(v) for v in gt.centers[i]],
                                 "radius": float(gt.radii[i])}
            for k in extra:
                if np.isfinite(cols[k][i]):
                    d[k] = float(cols[k][i])
            fruits.append(d)
        text = json.dumps({"format": "fruitcluster-gt/1", "units": "m", "fruits": fruits},
                          indent=1) + "\n"
    else:
        buf = _stdio.StringIO()
        buf.write(",".join(["x", "y", "z", "radius", "id"] + extra) + "\n")
        for i in range(len(gt)):
            vals = [repr(float(v)) for v in gt.centers[i]] + [repr(float(gt.radii[i])),
                                                              str(int(gt.ids[i]))]
            vals += ["" if not np.isfinite(cols[k][i]) else repr(float(cols[k][i])) for k in extra]
            buf.write(",".join(vals) + "\n")
        text = buf.getvalue()
    atomic_write_text(p, text)
