"""Scan one input: read a point-cloud file (or take arrays), detect, and describe the result.

This is the one path the ``fruitcluster detect`` command and :func:`fruitcluster.batch` share:
:func:`scan_file` / :func:`scan_arrays` return a :class:`ScanResult` or raise :class:`ScanError`,
a ``ValueError`` whose message is one line naming the input.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, Optional, Sequence, Union

import numpy as np

from .io import CloudReadError, PointCloud, read_cloud
from .params import DetectParams
from .pipeline import run_detect
from .results import FruitModels, FruitViews

__all__ = ["ScanError", "ScanResult", "bag_scan_name", "scan_arrays", "scan_bag", "scan_file"]

PathLike = Union[str, "os.PathLike[str]"]


class ScanError(ValueError):
    """One input that cannot be scanned. The message is one line that names the input.

    Attributes:
        source: the input (path, or e.g. ``array[3]``).
        stage: ``"read"`` or ``"detect"``.
        missing_dependency: the file needs an optional dependency that is not installed.
    """

    def __init__(self, message: str, source: str, stage: str, missing_dependency: bool = False) -> None:
        super().__init__(" ".join(str(message).split()))
        self.source = source
        self.stage = stage
        self.missing_dependency = missing_dependency


@dataclass
class ScanResult(FruitViews):
    """What detection found in one input.

    Attributes:
        source: the input (a path, or a label such as ``array[3]``).
        centers: (K, 3) float64 detected fruit positions, metres.
        potentials: (K,) float64 (density of each centre; RANSAC: inlier count).
        fruits: the per-fruit model (fitted centres, radii...), or None.
        n_points: input points N; ``n_fruit_points``: those passing the colour filter;
            ``n_inliers``: those surviving outlier removal.
        seconds: wall time of the detection (reading excluded), seconds.
        counts, timings, params: as in :class:`fruitcluster.Detection` (``timings`` also has
            ``read`` for files).
    """

    source: str
    centers: np.ndarray
    potentials: np.ndarray
    fruits: Optional[FruitModels] = None
    n_points: int = 0
    n_fruit_points: int = 0
    n_inliers: int = 0
    seconds: float = 0.0
    counts: Dict[str, int] = field(default_factory=dict)
    timings: Dict[str, float] = field(default_factory=dict)
    params: Dict[str, Any] = field(default_factory=dict)
    error: str = ""
    #: the scan's name in outputs (default: ``source``); a bag message is ``BAG#TOPIC@STAMP``
    scan: str = ""
    #: for a ROS message: its topic, ``header.frame_id`` and ``header.stamp`` (ns)
    topic: str = ""
    frame_id: str = ""
    stamp: Optional[int] = None
    #: (N,) int64 the detection of each input point (-1 none), kept with ``keep_labels=True``
    labels: Optional[np.ndarray] = field(default=None, repr=False)
    #: the points detected in, kept with ``keep_labels=True`` (to write a labelled cloud)
    cloud: Optional[PointCloud] = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not self.scan:
            self.scan = self.source

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @staticmethod
    def failed(source: str, error: str, *, scan: str = "") -> "ScanResult":
        """The record of an input that could not be scanned (kept in the scans table)."""
        return ScanResult(source=source, centers=np.zeros((0, 3)), potentials=np.zeros(0),
                          error=" ".join(str(error).split()), scan=scan)

    def as_json(self) -> Dict[str, Any]:
        """The scan as plain JSON data (:func:`fruitcluster.export.scan_json`: lengths in
        metres, every field of the fruit model; NaN/inf become null)."""
        from .export import scan_json

        return scan_json(self)


def scan_arrays(xyz: Any, rgb: Any, params: DetectParams, source: str = "array", *,
                keep_labels: bool = False) -> ScanResult:
    """Detect in ``xyz`` (N, 3) metres with colours ``rgb`` (N, 3); raise :class:`ScanError`
    (naming ``source``) for bad input. ``keep_labels`` keeps the per-point labels and the
    points in the result (``labels``, ``cloud``)."""
    t0 = time.perf_counter()
    try:
        det = run_detect(xyz, rgb, params)
    except (ValueError, TypeError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise ScanError(msg if source in msg else f"{source}: {msg}", source, "detect") from exc
    except MemoryError:
        n = getattr(xyz, "shape", (len(xyz),))[0]
        raise ScanError(f"{source}: not enough memory to detect in {n} points", source, "detect") from None
    seconds = time.perf_counter() - t0
    return ScanResult(
        source=source, centers=np.asarray(det.centers, dtype=np.float64),
        potentials=np.asarray(det.potentials, dtype=np.float64), fruits=det.fruits,
        n_points=int(det.fruit_mask.shape[0]), n_fruit_points=int(det.fruit_mask.sum()),
        n_inliers=int(det.inlier_mask.sum()), seconds=seconds,
        counts={k: int(v) for k, v in det.counts.items()},
        timings={k: float(v) for k, v in det.timings.items()}, params=dict(det.params),
        labels=np.asarray(det.labels) if keep_labels else None,
        cloud=PointCloud(xyz=np.asarray(xyz), rgb=np.asarray(rgb)) if keep_labels else None)


def scan_file(path: PathLike, params: DetectParams, *, keep_labels: bool = False) -> ScanResult:
    """Read one point-cloud file (any format :func:`fruitcluster.io.read_cloud` reads; it must
    have colour) and detect in it; raise :class:`ScanError` naming the file on any problem."""
    source = os.fspath(path)
    t0 = time.perf_counter()
    try:
        cloud = read_cloud(source)
        rgb = cloud.require_rgb()
    except CloudReadError as exc:
        raise ScanError(str(exc), source, "read") from exc
    except ImportError as exc:
        raise ScanError(f"cannot read {source}: {exc}", source, "read", missing_dependency=True) from exc
    except OSError as exc:
        raise ScanError(f"cannot read {source}: {exc.strerror or exc}", source, "read") from exc
    t_read = time.perf_counter() - t0
    result = scan_arrays(cloud.xyz, rgb, params, source, keep_labels=keep_labels)
    result.timings = {"read": t_read, **result.timings}
    return result


def bag_scan_name(path: PathLike, topic: str, stamp: int) -> str:
    """The name of one bag message in outputs: ``BAG#TOPIC@SECONDS.NANOSECONDS``."""
    return f"{os.fspath(path)}#{topic}@{stamp // 1_000_000_000}.{stamp % 1_000_000_000:09d}"


def scan_bag(path: PathLike, params: DetectParams, topics: Optional[Sequence[str]] = None, *,
             keep_labels: bool = False) -> Iterator[ScanResult]:
    """Detect in every PointCloud2 message of a ROS bag (:func:`fruitcluster.ros.read_bag`:
    ROS 1 ``.bag``, ROS 2 folder, ``.db3`` or ``.mcap``), one :class:`ScanResult` per message
    in time order, named by :func:`bag_scan_name`, with the message's ``topic``, ``frame_id``
    and ``stamp``. Raises :class:`ScanError` for an unreadable bag or message."""
    from .ros import read_bag

    source = os.fspath(path)
    try:
        messages = read_bag(source, topics)
        t0 = time.perf_counter()
        for msg in messages:
            t_read = time.perf_counter() - t0
            name = bag_scan_name(source, msg.topic, msg.stamp)
            if msg.rgb is None:
                raise ScanError(f"{name}: the PointCloud2 has no rgb/rgba field and colour is "
                                "required", source, "read")
            result = scan_arrays(msg.xyz, msg.rgb, params, name, keep_labels=keep_labels)
            result.source, result.scan = source, name
            result.topic, result.frame_id, result.stamp = msg.topic, msg.frame_id, msg.stamp
            result.timings = {"read": t_read, **result.timings}
            yield result
            t0 = time.perf_counter()
    except CloudReadError as exc:
        raise ScanError(str(exc), source, "read") from exc
    except ImportError as exc:
        raise ScanError(f"cannot read {source}: {exc}", source, "read", missing_dependency=True) from exc
