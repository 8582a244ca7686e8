"""RANSAC sphere fitting: the baseline of the paper's Table 2.

Same front end as :func:`fruitcluster.detect` (Eq. 1 colour filter, voxel down-sampling, sparse
outlier removal), then spheres are found one after another: each round draws ``iterations``
minimal samples of 4 points, takes the sphere through each, keeps those with a radius in
[``r_min``, ``r_max``], and scores them by the number of points within ``threshold`` of the
surface. The best sphere is polished by a least-squares fit to its inliers and accepted when it
has at least ``min_inliers`` inliers; its points (those on or inside it) are removed and the next
round starts. Samples are drawn locally (a random seed point and three more from within
``2 * r_max`` of it), as a global draw almost never lands four points on one of many fruits.

Seeded (``seed``, a NumPy Generator), so results are reproducible. Metres, any frame.
``threshold`` = 5 mm and ``min_inliers`` = 80 were chosen by best F1 on 6 tuning plants
(``python scripts/tune.py tune-ransac``); the front end uses detect()'s tuned ``delta``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Optional

import numpy as np

from .frontend import run_front_end
from .params import FrontEndParams, RansacParams
from .refine import fit_sphere
from .results import Detection, FruitModels

__all__ = ["detect_ransac", "run_ransac", "spheres_through"]


def spheres_through(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spheres through sets of 4 points: ``quads`` (S, 4, 3) -> centres (S, 3), radii (S,).

    Degenerate (coplanar) sets give NaN.
    """
    p = np.asarray(quads, dtype=np.float64)
    a = np.concatenate([2 * p, np.ones(p.shape[:2] + (1,))], axis=2)  # (S, 4, 4)
    b = (p**2).sum(axis=2)  # (S, 4)
    det = np.linalg.det(a)
    ok = np.abs(det) > 1e-18
    sol = np.full((p.shape[0], 4), np.nan)
    if np.any(ok):
        sol[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    c = sol[:, :3]
    r2 = sol[:, 3] + (c**2).sum(axis=1)
    r = np.where(r2 > 0, np.sqrt(np.where(r2 > 0, r2, 0.0)), np.nan)
    return c, r


def detect_ransac(
    xyz: Any,
    rgb: Any,
    *,
    delta: float = 40.0,
    voxel_size: Optional[float] = 0.004,
    k: int = 16,
    alpha: Optional[float] = 0.6,
    two_sided: bool = True,
    r_min: float = 0.02,
    r_max: float = 0.07,
    threshold: float = 0.005,
    min_inliers: int = 80,
    iterations: int = 400,
    max_failures: int = 3,
    max_models: int = 1000,
    seed: int = 0,
    drop_invalid: bool = False,
) -> Detection:
    """Detect fruit as RANSAC spheres (the paper's comparison method); see the module docstring.

    Args:
        xyz: (N, 3) coordinates, metres. rgb: (N, 3) uint8 or float in [0, 1].
        delta, voxel_size, k, alpha, two_sided: the front end, as in :func:`fruitcluster.detect`.
        r_min, r_max: accepted sphere radii, metres.
        threshold: inlier distance to the sphere surface, metres.
        min_inliers: a sphere needs at least this many inlier points to be a fruit.
        iterations: minimal samples per round.
        max_failures: rounds in a row without an accepted sphere before stopping.
        max_models: hard cap on the number of spheres.
        seed: seed of the NumPy random Generator.

    Returns:
        :class:`fruitcluster.Detection` with ``centers`` the sphere centres, ``potentials`` the
        inlier counts, ``radii`` and ``n_points`` filled, ``labels`` the sphere of each point.
    """
    return run_ransac(
        xyz, rgb,
        FrontEndParams(delta=delta, voxel_size=voxel_size, k=k, alpha=alpha, two_sided=two_sided,
                       drop_invalid=drop_invalid),
        RansacParams(r_min=r_min, r_max=r_max, threshold=threshold, min_inliers=min_inliers,
                     iterations=iterations, max_failures=max_failures, max_models=max_models, seed=seed))


def run_ransac(xyz: Any, rgb: Any, front: FrontEndParams, params: RansacParams) -> Detection:
    """:func:`detect_ransac` with its parameters already grouped."""
    lo, hi, thr = params.r_min, params.r_max, params.threshold
    min_in, iters, max_failures, max_models = params.min_inliers, params.iterations, params.max_failures, params.max_models
    timings: dict[str, float] = {}
    fe = run_front_end(xyz, rgb, front, timings)
    rng = np.random.default_rng(params.seed)

    t0 = time.perf_counter()
    p = fe.points
    m = p.shape[0]
    point_label = np.full(m, -1, dtype=np.int64)
    remaining = np.ones(m, dtype=bool)
    centers: list[np.ndarray] = []
    radii: list[float] = []
    support: list[int] = []
    failures = 0
    while failures < max_failures and len(centers) < max_models and remaining.sum() >= min_in:
        ridx = np.flatnonzero(remaining)
        q = p[ridx]
        seeds = rng.integers(0, ridx.size, iters)
        # three more points near each seed (within 2 r_max): draw candidates, keep the near ones
        cand = rng.integers(0, ridx.size, (iters, 64))
        near = ((q[cand] - q[seeds][:, None, :]) ** 2).sum(axis=2) <= (2 * hi) ** 2
        near &= cand != seeds[:, None]
        enough = near.sum(axis=1) >= 3
        if not np.any(enough):
            failures += 1
            continue
        rows = np.flatnonzero(enough)
        pick = np.argsort(~near[rows], axis=1, kind="stable")[:, :3]  # first three near ones
        quad_idx = np.column_stack([seeds[rows], cand[rows[:, None], pick]])
        c, r = spheres_through(q[quad_idx])
        good = np.isfinite(r) & (r >= lo) & (r <= hi)
        if not np.any(good):
            failures += 1
            continue
        c, r = c[good], r[good]
        # score: points within thr of the surface (chunked over candidates)
        best_count, best = -1, -1
        for s0 in range(0, c.shape[0], 32):
            d = np.sqrt(((q[None, :, :] - c[s0:s0 + 32, None, :]) ** 2).sum(axis=2))
            cnt = (np.abs(d - r[s0:s0 + 32, None]) <= thr).sum(axis=1)
            j = int(np.argmax(cnt))
            if cnt[j] > best_count:
                best_count, best = int(cnt[j]), s0 + j
        if best_count < min_in:
            failures += 1
            continue
        dist = np.sqrt(((q - c[best]) ** 2).sum(axis=1))
        inl = np.abs(dist - r[best]) <= thr
        fit = fit_sphere(q[inl], radius_prior=float(r[best]), prior_weight=0.0)
        cen, rad = (fit.center, fit.radius) if fit.ok and lo <= fit.radius <= hi else (c[best], float(r[best]))
        dist = np.sqrt(((q - cen) ** 2).sum(axis=1))
        inl = np.abs(dist - rad) <= thr
        if inl.sum() < min_in:
            failures += 1
            continue
        claimed = dist <= rad + thr
        point_label[ridx[claimed]] = len(centers)
        remaining[ridx[claimed]] = False
        centers.append(np.asarray(cen, dtype=np.float64))
        radii.append(float(rad))
        support.append(int(inl.sum()))
        failures = 0
    timings["ransac"] = time.perf_counter() - t0

    kc = len(centers)
    c_arr = np.array(centers).reshape(kc, 3)
    counts = {**fe.counts(), "inliers": int(m), "detections": kc}
    all_params: dict[str, Any] = {"method": "ransac", **dataclasses.asdict(front), **dataclasses.asdict(params)}
    return Detection(
        centers=c_arr, potentials=np.array(support, dtype=np.float64), fruit_mask=fe.fruit_mask,
        inlier_mask=fe.inlier_mask(), labels=fe.scatter_labels(point_label), n_dropped=fe.n_dropped,
        counts=counts, timings=timings, params=all_params,
        fruits=FruitModels(centers=c_arr, radii=np.array(radii, dtype=np.float64),
                           n_points=np.bincount(point_label[point_label >= 0], minlength=kc).astype(np.int64),
                           paper_centers=None),
    )
