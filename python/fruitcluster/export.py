"""Detections out, for the next tool: a stable CSV schema, a scans table, JSON with versions and
every resolved parameter, labelled clouds, ROS-shaped JSON.

**Detections CSV** (``fruitcluster detect --out fruit.csv``): one row per fruit, the same columns
for one scan or many (:data:`DETECTION_COLUMNS`)::

    x,y,z,scan,fruit,radius,length,width,volume,n_points,rms,potential,paper_x,paper_y,paper_z,axis_x,axis_y,axis_z,frame_id,stamp

``x,y,z`` the fruit centre (metres, the scan's frame); ``scan`` the scan's name (its path, or
``BAG#TOPIC@STAMP`` for a bag message); ``fruit`` the detection's index in its scan (the id in
the labelled cloud); ``radius`` / ``length`` / ``width`` (metres) and ``volume`` (m^3) of the
fitted fruit model, ``n_points`` the points (voxels) supporting it and ``rms`` its fit residual
(metres) -- empty where the method gives no fruit model; ``potential`` the density of the
cluster centre when chosen; ``paper_x/y/z`` the paper's cluster centre (a surface point);
``axis_x/y/z`` the fruit's long axis (unit vector) when the model has one; ``frame_id`` and
``stamp`` (ns) of a ROS message, empty for files. Numbers have 6 decimals (micrometres) except
``volume`` and ``stamp``.

**Scans CSV** (``--scans scans.csv``): one row per input scan, also when it has no fruit or
failed (:data:`SCAN_COLUMNS`): ``scan,source,topic,stamp,frame_id,n_points,n_valid,
n_fruit_points,n_voxels,n_inliers,n_detections,seconds,error``.

**JSON** (``--json``): ``{"format": "fruitcluster-detections/1", "units": "m", "versions":
{"fruitcluster", "numpy", "python"}, "params": {every parameter as resolved}, "scans": [...]}``,
each scan with its name, source, ``frame_id``, ``stamp``, counts, timings and its detections
(every field of the fruit model).
"""

from __future__ import annotations

import csv
import io as _stdio
import math
import platform
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import numpy as np

__all__ = [
    "DETECTION_COLUMNS",
    "SCAN_COLUMNS",
    "detection_rows",
    "detections_csv",
    "detections_json",
    "fruit_columns",
    "scans_csv",
    "versions",
    "write_labelled_cloud",
    "LAS_FRUIT_CLASS",
]

#: The detections CSV header, in order (a documented, stable schema).
DETECTION_COLUMNS = ("x", "y", "z", "scan", "fruit", "radius", "length", "width", "volume",
                     "n_points", "rms", "potential", "paper_x", "paper_y", "paper_z",
                     "axis_x", "axis_y", "axis_z", "frame_id", "stamp")
#: The scans CSV header, in order.
SCAN_COLUMNS = ("scan", "source", "topic", "stamp", "frame_id", "n_points", "n_valid",
                "n_fruit_points", "n_voxels", "n_inliers", "n_detections", "seconds", "error")

_SINGULAR = {"radii": "radius", "lengths": "length", "widths": "width", "volumes": "volume",
             "n_points": "n_points", "rms": "rms", "centers": "center",
             "paper_centers": "paper_center", "axes": "axis"}


def versions() -> Dict[str, str]:
    """The versions a result was made with: fruitcluster, numpy, python."""
    from ._native import __version__

    return {"fruitcluster": str(__version__), "numpy": np.__version__,
            "python": platform.python_version()}


def fruit_columns(det: Any) -> Dict[str, np.ndarray]:
    """Per-fruit arrays of a Detection under singular names (radius, length, ...; (K, 3)
    arrays as ``NAME_x/_y/_z``): the fruit model's fields that are set, and ``potential``."""
    k = int(np.asarray(det.centers).shape[0])
    out: Dict[str, np.ndarray] = {"potential": np.asarray(det.potentials, dtype=np.float64)}
    fruits = getattr(det, "fruits", None)
    cols: Mapping[str, Any]
    if fruits is not None and hasattr(fruits, "columns"):
        cols = fruits.columns()
    else:  # a Detection without a nested fruit model (older layout)
        cols = {n: getattr(det, n) for n in ("radii", "n_points", "paper_centers")
                if getattr(det, n, None) is not None}
    for name, values in cols.items():
        arr = np.asarray(values)
        if name == "centers" or arr.shape[:1] != (k,):
            continue
        base = _SINGULAR.get(name, name[:-1] if name.endswith("s") else name)
        if arr.ndim == 2 and arr.shape[1] == 3:
            prefix = "paper" if base == "paper_center" else base
            for j, axis in enumerate("xyz"):
                out[f"{prefix}_{axis}"] = arr[:, j].astype(np.float64)
        elif arr.ndim == 1:
            out[base] = arr
    return out


def detection_rows(records: Iterable[Any]) -> List[Dict[str, Any]]:
    """One dict per detected fruit over all records, keyed by :data:`DETECTION_COLUMNS`
    (None where a value is not known)."""
    rows: List[Dict[str, Any]] = []
    for rec in records:
        det = rec
        if rec.error:
            continue
        centers = np.asarray(det.centers, dtype=np.float64).reshape(-1, 3)
        cols = fruit_columns(det)
        for i in range(centers.shape[0]):
            row: Dict[str, Any] = dict.fromkeys(DETECTION_COLUMNS)
            row.update(x=centers[i, 0], y=centers[i, 1], z=centers[i, 2], scan=rec.scan, fruit=i,
                       frame_id=rec.frame_id or None, stamp=rec.stamp)
            for name, arr in cols.items():
                if name in row:
                    row[name] = arr[i].item() if hasattr(arr[i], "item") else arr[i]
            rows.append(row)
    return rows


def _cell(name: str, value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "1" if value else "0"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            return ""
        return f"{f:.6g}" if name in ("volume", "seconds") else f"{f:.6f}"
    return str(value)


def _csv(header: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> str:
    buf = _stdio.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_cell(h, row.get(h)) for h in header])
    return buf.getvalue()


def detections_csv(records: Iterable[Any]) -> str:
    """The detections CSV (module docstring) of all records."""
    return _csv(DETECTION_COLUMNS, detection_rows(records))


def scans_csv(records: Iterable[Any]) -> str:
    """The scans CSV: one row per record, failed ones and ones without fruit included."""
    rows = []
    for rec in records:
        det = None if rec.error else rec
        counts: Mapping[str, Any] = rec.counts if det is not None else {}
        rows.append({
            "scan": rec.scan, "source": rec.source, "topic": rec.topic or None,
            "stamp": rec.stamp, "frame_id": rec.frame_id or None,
            "n_points": counts.get("input"), "n_valid": counts.get("valid"),
            "n_fruit_points": counts.get("fruit"), "n_voxels": counts.get("voxels"),
            "n_inliers": counts.get("inliers"),
            "n_detections": None if det is None else int(np.asarray(det.centers).shape[0]),
            "seconds": rec.seconds, "error": rec.error or None})
    return _csv(SCAN_COLUMNS, rows)


def _num(v: Any) -> Any:
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def jsonable(value: Any) -> Any:
    """Plain JSON data from params and results (tuples to lists, NaN/inf to None)."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    return _num(value)


def scan_json(rec: Any) -> Dict[str, Any]:
    """One scan's JSON object (see the module docstring)."""
    out: Dict[str, Any] = {"scan": rec.scan, "source": rec.source}
    if rec.topic:
        out["topic"] = rec.topic
    out["frame_id"] = rec.frame_id or None
    out["stamp"] = rec.stamp
    det = rec
    if rec.error:
        out.update(n_detections=0, detections=[], error=rec.error)
        return out
    centers = np.asarray(det.centers, dtype=np.float64).reshape(-1, 3)
    fruits = getattr(det, "fruits", None)
    model = fruits.columns() if fruits is not None and hasattr(fruits, "columns") else {}
    dets = []
    for i in range(centers.shape[0]):
        d: Dict[str, Any] = {"fruit": i, "center": jsonable(centers[i]),
                             "potential": _num(det.potentials[i])}
        for name, arr in model.items():
            a = np.asarray(arr)
            if a.shape[:1] != (centers.shape[0],):
                continue
            key = _SINGULAR.get(name, name)
            if key == "center":
                key = "refined_center"
            d[key] = jsonable(a[i])
        dets.append(d)
    out.update(n_detections=len(dets), detections=dets,
               counts={k: int(v) for k, v in getattr(det, "counts", {}).items()},
               timings={k: round(float(v), 6) for k, v in rec.timings.items()})
    if rec.error:
        out["error"] = rec.error
    return out


def detections_json(records: Sequence[Any], params: Optional[Mapping[str, Any]] = None,
                    errors: Sequence[str] = ()) -> Dict[str, Any]:
    """The whole JSON document: versions, the resolved parameters (those of the first scan
    that ran, else ``params``), and every scan."""
    used: Mapping[str, Any] = params or {}
    for rec in records:
        if not rec.error and rec.params:
            used = rec.params
            break
    doc: Dict[str, Any] = {"format": "fruitcluster-detections/1", "units": "m",
                           "versions": versions(), "params": jsonable(used),
                           "scans": [scan_json(r) for r in records]}
    if errors:
        doc["errors"] = list(errors)
    return doc


#: The LAS classification given to fruit points in a labelled LAS/LAZ (the first of the
#: user-definable classes 64..255 of LAS 1.4); other points are class 1 (unclassified).
LAS_FRUIT_CLASS = 64


def write_labelled_cloud(path: Any, xyz: Any, rgb: Any, labels: Any, *,
                         field_name: str = "fruit", binary: bool = True) -> None:
    """Write a cloud with a per-point fruit id, ``labels`` (N,) (-1 = no fruit), chosen by the
    extension and written atomically: PLY ``int`` property and PCD ``I 4`` field
    ``field_name``; LAS/LAZ 1.4 extra-bytes dimension ``field_name`` plus the classification
    (:data:`LAS_FRUIT_CLASS` on fruit points, 1 elsewhere); NPZ array. What
    :func:`fruitcluster.groundtruth.read_ground_truth` reads back as a labelled cloud."""
    from .io import write_cloud

    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels: expected shape (N,), got {lab.shape}")
    fields: Dict[str, np.ndarray] = {field_name: lab.astype(np.int32)}
    if str(path).lower().endswith((".las", ".laz")):
        fields["classification"] = np.where(lab >= 0, LAS_FRUIT_CLASS, 1).astype(np.uint8)
    write_cloud(path, xyz, rgb, binary=binary, fields=fields)
