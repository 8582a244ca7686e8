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
from typing import Any, Dict, Optional, Union

import numpy as np

from .io import CloudReadError, read_cloud
from .params import DetectParams
from .pipeline import run_detect
from .results import FruitModels

__all__ = ["ScanError", "ScanResult", "scan_arrays", "scan_file"]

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
class ScanResult:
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

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @property
    def refined_centers(self) -> Optional[np.ndarray]:
        """(K, 3) fitted fruit centres, or None."""
        return None if self.fruits is None else self.fruits.centers

    @property
    def radii(self) -> Optional[np.ndarray]:
        """(K,) fitted fruit radii in metres, or None."""
        return None if self.fruits is None else self.fruits.radii

    @property
    def paper_centers(self) -> Optional[np.ndarray]:
        """(K, 3) the paper's cluster centres, or None."""
        return None if self.fruits is None else self.fruits.paper_centers

    def as_json(self) -> Dict[str, Any]:
        """The scan as plain JSON data (lengths in metres; NaN/inf become null)."""
        def num(v: Any) -> Optional[float]:
            f = float(v)
            return f if math.isfinite(f) else None

        refined, radii, paper = self.refined_centers, self.radii, self.paper_centers
        dets = []
        for i in range(self.centers.shape[0]):
            d: Dict[str, Any] = {"center": [num(v) for v in self.centers[i]],
                                 "potential": num(self.potentials[i])}
            if refined is not None:
                d["refined_center"] = [num(v) for v in refined[i]]
            if radii is not None:
                d["radius"] = num(radii[i])
            if paper is not None:
                d["paper_center"] = [num(v) for v in paper[i]]
            dets.append(d)
        out: Dict[str, Any] = {"source": self.source, "n_detections": len(dets),
                               "detections": dets, "counts": self.counts,
                               "timings": {k: round(v, 6) for k, v in self.timings.items()}}
        if self.error:
            out["error"] = self.error
        return out


def scan_arrays(xyz: Any, rgb: Any, params: DetectParams, source: str = "array") -> ScanResult:
    """Detect in ``xyz`` (N, 3) metres with colours ``rgb`` (N, 3); raise :class:`ScanError`
    (naming ``source``) for bad input."""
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
        timings={k: float(v) for k, v in det.timings.items()}, params=dict(det.params))


def scan_file(path: PathLike, params: DetectParams) -> ScanResult:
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
    result = scan_arrays(cloud.xyz, rgb, params, source)
    result.timings = {"read": t_read, **result.timings}
    return result
