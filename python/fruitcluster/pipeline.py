"""The whole pipeline: colour filter, voxel down-sampling, outlier removal, clustering."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from . import _checks
from ._checks import Radius
from .clustering import (
    DEFAULT_T_MIN,
    red_minus_green_above,
    remove_outliers,
    subtractive_clustering,
    voxel_downsample,
)


@dataclass(frozen=True)
class Detection:
    """Result of :func:`detect`. Per-point arrays are over the caller's input points.

    Attributes:
        centers: (K, 3) float64, one point per detected fruit (metres, input frame).
        potentials: (K,) float64 density of each centre when it was chosen.
        fruit_mask: (N,) bool, points that passed the colour filter (Eq. 1).
        inlier_mask: (N,) bool, fruit points that survived outlier removal (Eqs. 2-4).
        labels: (N,) int64, the detection each point belongs to, -1 for none.
        n_dropped: number of input points removed as NaN/inf (``drop_invalid=True``).
        counts: points left after each stage (input, valid, fruit, voxels, inliers).
        timings: seconds spent in each stage.
        params: the parameters used.
    """

    centers: np.ndarray
    potentials: np.ndarray
    fruit_mask: np.ndarray
    inlier_mask: np.ndarray
    labels: np.ndarray
    n_dropped: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    #: With ``refine=True`` (see :mod:`fruitcluster.refine`); None otherwise.
    #: refined_centers (K, 3) sphere-fit fruit centres (= ``centers``), radii (K,) fitted fruit
    #: radii, n_points (K,) inlier voxels per fruit, paper_centers (K, 3) the subtractive
    #: cluster centre (a surface point, as the paper reports) of each fruit; metres.
    refined_centers: Optional[np.ndarray] = None
    radii: Optional[np.ndarray] = None
    n_points: Optional[np.ndarray] = None
    paper_centers: Optional[np.ndarray] = None
    #: With ``refine=True``, the fruit model's description of each fruit (metres; see
    #: :class:`fruitcluster.refine.Refined`): lengths (K,), widths (K,), axes (K, 3) unit main
    #: axes, volumes (K,) cubic metres, rms (K,) fit residual RMS.
    lengths: Optional[np.ndarray] = None
    widths: Optional[np.ndarray] = None
    axes: Optional[np.ndarray] = None
    volumes: Optional[np.ndarray] = None
    rms: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return int(self.centers.shape[0])


def detect(
    xyz: Any,
    rgb: Any,
    *,
    delta: float = 40.0,
    voxel_size: Optional[float] = 0.004,
    k: int = 16,
    alpha: Optional[float] = 0.6,
    two_sided: bool = True,
    ra: Radius = 0.015,
    rb: Optional[Radius] = None,
    t_min: float = DEFAULT_T_MIN,
    r: float = 0.04,
    cutoff: Optional[float] = 1.0,
    drop_invalid: bool = False,
    refine: bool = True,
    min_redness: float = 60.0,
    r_min: float = 0.015,
    r_max: float = 0.075,
    method: str = "subtractive",
    seed: int = 0,
    fruit_model: str = "ellipsoid",
) -> Detection:
    """Detects fruit in a coloured point cloud (metres, any frame: no axis is assumed up).

    Stages: the Eq. 1 colour filter on every input point; voxel down-sampling of the
    fruit-coloured points (``voxel_size`` metres, ``None`` to skip), as the paper
    down-sampled its scenes; sparse outlier removal on the voxels (``k``, ``alpha``,
    ``two_sided``; ``alpha=None`` skips it); subtractive clustering of the inliers (``ra``,
    ``rb``, ``t_min``, ``r``, ``cutoff``). Each accepted centre is one fruit.

    With ``refine=True`` (the default) the clusters are then turned into one detection per
    fruit by :func:`fruitcluster.refine.refine_detections`: centres lying on one fruit surface
    are merged, a robust sphere is fitted to each fruit's points (``centers`` are then the
    sphere centres, inside the fruit; ``paper_centers`` the paper's cluster centres), and groups
    that are not fruit-shaped (fitted radius outside [``r_min``, ``r_max``] metres, poor fit)
    or not red enough on average (mean R - G below ``min_redness``) are dropped.
    ``fruit_model`` is the body fitted to each fruit: ``"ellipsoid"`` (centre, semi-axes,
    orientation, with shape priors of real peppers; ``lengths``, ``widths``, ``axes``,
    ``volumes`` per fruit) or ``"sphere"`` (the first refinement).
    ``refine=False`` is the paper's method as published. ``method="ransac"`` runs the RANSAC
    sphere-fitting baseline of the paper's Table 2 instead (:func:`fruitcluster.ransac.detect_ransac`,
    seeded by ``seed``).

    Defaults: ``k``, ``alpha``, ``two_sided``, ``r`` and ``rb = 1.5 ra`` are the paper's values;
    ``delta = 40``, ``ra = 0.015`` m and ``min_redness = 60`` were chosen by best F1 with
    ``python scripts/tune.py tune`` on the 12 tuning plants of :mod:`fruitcluster.scenes`
    (``TUNING_SEEDS``) only; the 5 validation plants (``VALIDATION_SEEDS``) were never used for
    choosing. ``t_min`` changed nothing in the tuned range (the ratio test hardly ever fires on
    voxel-down-sampled clouds), so it keeps the clustering default. ``voxel_size`` (4 mm) follows
    the paper's down-sampling. Numbers and a parameter sweep: docs/ACCURACY.md.

    Args:
        xyz: (N, 3) float32/float64 coordinates, metres.
        rgb: (N, 3) uint8 colours, or float in [0, 1].
        drop_invalid: drop points with NaN/inf coordinates (counted in ``n_dropped``)
            instead of raising ``ValueError``.

    Returns:
        :class:`Detection` with the centres and the per-stage masks over the input points.
    """
    if method not in ("subtractive", "ransac"):
        raise ValueError(f"method must be 'subtractive' or 'ransac', got {method!r}")
    if method == "ransac":
        from .ransac import detect_ransac

        return detect_ransac(xyz, rgb, delta=delta, voxel_size=voxel_size, k=k, alpha=alpha,
                             two_sided=two_sided, r_min=r_min, r_max=r_max, seed=seed,
                             drop_invalid=drop_invalid)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pts = _checks.points(xyz, allow_nonfinite=_checks.flag(drop_invalid, "drop_invalid"))
    n = pts.shape[0]
    col = _checks.colors(rgb, n=n)
    valid = np.isfinite(pts).all(axis=1) if drop_invalid else np.ones(n, dtype=bool)
    n_dropped = int(n - np.count_nonzero(valid))
    vs = None if voxel_size is None else _checks.real(voxel_size, "voxel_size", positive=True)
    kk = _checks.integer(k, "k")
    al = None if alpha is None else _checks.real(alpha, "alpha", minimum=0.0)
    timings["validate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fruit_mask = red_minus_green_above(col, _checks.real(delta, "delta")) & valid
    fruit_idx = np.flatnonzero(fruit_mask)
    fruit_pts = np.asarray(pts[fruit_idx], dtype=np.float64)
    timings["color_filter"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if vs is not None:
        grid = voxel_downsample(fruit_pts, vs)
        cloud, inverse = grid.xyz, grid.inverse
    else:
        cloud, inverse = fruit_pts, np.arange(fruit_idx.size, dtype=np.int64)
    timings["voxel"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    keep = remove_outliers(cloud, kk, al, two_sided) if al is not None else np.ones(cloud.shape[0], dtype=bool)
    timings["outliers"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    clusters = subtractive_clustering(cloud[keep], ra=ra, rb=rb, t_min=t_min, r=r, cutoff=cutoff)
    timings["clustering"] = time.perf_counter() - t0

    centers, potentials, point_labels = clusters.centers, clusters.potentials, clusters.labels
    extra: dict[str, Any] = {}
    if _checks.flag(refine, "refine"):
        from .refine import refine_detections

        t0 = time.perf_counter()
        fruit_col = col[fruit_idx]
        if vs is not None:
            cnt = np.maximum(np.bincount(inverse, minlength=cloud.shape[0]), 1)
            cloud_col = np.column_stack(
                [np.bincount(inverse, weights=fruit_col[:, j], minlength=cloud.shape[0]) for j in range(3)]
            ) / cnt[:, None]
        else:
            cloud_col = fruit_col
        ref = refine_detections(
            cloud[keep], clusters, rgb=cloud_col[keep],
            min_redness=_checks.real(min_redness, "min_redness"),
            r_min=_checks.real(r_min, "r_min", positive=True), r_max=_checks.real(r_max, "r_max", positive=True),
            fruit_model=fruit_model,
        )
        centers, potentials, point_labels = ref.centers, ref.potentials, ref.labels
        extra = dict(refined_centers=ref.centers, radii=ref.radii, n_points=ref.n_points,
                     paper_centers=ref.paper_centers, lengths=ref.lengths, widths=ref.widths,
                     axes=ref.axes, volumes=ref.volumes, rms=ref.rms)
        timings["refine"] = time.perf_counter() - t0

    inlier_mask = np.zeros(n, dtype=bool)
    inlier_mask[fruit_idx] = keep[inverse]
    cloud_labels = np.full(cloud.shape[0], -1, dtype=np.int64)
    cloud_labels[keep] = point_labels
    labels = np.full(n, -1, dtype=np.int64)
    labels[fruit_idx] = cloud_labels[inverse]

    counts = {
        "input": n,
        "valid": n - n_dropped,
        "fruit": int(fruit_idx.size),
        "voxels": int(cloud.shape[0]),
        "inliers": int(np.count_nonzero(keep)),
        "clusters": len(clusters),
        "detections": int(centers.shape[0]),
    }
    params: dict[str, Any] = dict(
        delta=delta, voxel_size=vs, k=kk, alpha=al, two_sided=two_sided, ra=ra, rb=rb,
        t_min=t_min, r=r, cutoff=cutoff, drop_invalid=drop_invalid, refine=bool(refine),
        min_redness=min_redness, r_min=r_min, r_max=r_max, method=method, fruit_model=fruit_model,
    )
    return Detection(
        centers=centers,
        potentials=potentials,
        fruit_mask=fruit_mask,
        inlier_mask=inlier_mask,
        labels=labels,
        n_dropped=n_dropped,
        counts=counts,
        timings=timings,
        params=params,
        **extra,
    )
