"""Work guards: a cost estimate before every path that can go super-linear, and a warning when
a scan's scale does not look like metres (the range checks of single values are in ``_checks``).

Each guard refuses with a one-line ``ValueError`` that names the parameter to change and states
the cost, unless the caller passes ``allow_large=True`` (the estimate is then skipped). The
estimates are cheap: O(1) for the k-NN, a fixed sample of at most 8192 points for the density,
and for the subtraction loop (only when its worst case, every point a centre, is beyond the
limit) the clustering of three windows of 4096 points, found by a pass over one coordinate.
"""

from __future__ import annotations

import warnings
from typing import Optional, Sequence, Tuple

import numpy as np

from . import _checks, _native

#: Work units of the k-NN (see :func:`knn_cost`) allowed without ``allow_large=True``: k=16 on
#: 1e8 points is 1.6e9, k=256 on 1e6 points 2e9.
KNN_COST_LIMIT = 2.0e10
#: Pair evaluations (each point against its 27-cell block, see :func:`density_pairs`) the
#: truncated density may take without ``allow_large=True``: 1e7 fruit points with ~1000
#: neighbours each is 1e10.
DENSITY_PAIR_LIMIT = 2.0e10
#: Point updates of the subtraction loop (see :func:`subtraction_cost`) allowed without
#: ``allow_large=True``: ~2 min at _SUBTRACT_RATE. detect() on the 1e6-point benchmark row
#: needs < 2e8 even with r = 1e-6; 3e6 points filling a 0.5 m cube with r = 1e-6 are ~6e9
#: (5e5 points at the same density, 8e8 estimated: a 55 s loop).
SUBTRACT_LIMIT = 2.0e9
#: Pair x feature evaluations the NumPy fallback of the estimator (data with more than three
#: features, exact O(N^2 d)) may take without ``allow_large=True``: 2e4 samples of 5 features
#: are 2e9 (~75 s measured on the development machine under load).
NUMPY_PAIR_LIMIT = 2.0e9
#: Its rate, for the message (the same measurement).
_NUMPY_RATE = 2.7e7
#: Above this many voxels along an axis, voxel keys lose exactness (21 bits per axis).
MAX_VOXELS_PER_AXIS = 2.0e6
#: Pair or neighbour evaluations per second, used only to put a time in the messages
#: (measured on the 2-core development machine; a rough guide).
_RATE = 2.0e8
#: Point updates of the subtraction loop per second (each visited point: a distance, an exp,
#: the candidate tree's update); measured on the same machine under load, 1-4e7.
_SUBTRACT_RATE = 1.5e7
#: sqrt(ln(1e12) / 4): the rb-normalised reach of a subtraction (terms below 1e-12 D_cl are
#: skipped; rust/core/src/subtractive.rs, SUBTRACT_REACH).
SUBTRACT_REACH = 2.6284018
#: Points in each window of :func:`centres_per_point` and the number of windows.
_WINDOW_POINTS = 4096
_WINDOWS = 3


def _seconds(cost: float, rate: float = _RATE) -> str:
    s = cost / rate
    if s < 120:
        return f"~{s:.0f} s"
    if s < 7200:
        return f"~{s / 60:.0f} min"
    return f"~{s / 3600:.0f} h"


def knn_cost(n: int, k: int) -> float:
    """Work units of the exact k-NN on n points: n k for the candidates, times k / 32 once the
    k kept candidates of a point outgrow one 32-wide rank pass (their canonical ranking is
    quadratic in k)."""
    k = max(1, min(k, n - 1))
    return float(n) * k * max(1.0, k / 32.0)


def check_knn(n: int, k: int, allow_large: bool, name: str = "k") -> None:
    """Refuse a k-NN whose cost estimate exceeds KNN_COST_LIMIT."""
    if allow_large or n < 2:
        return
    cost = knn_cost(n, k)
    if cost > KNN_COST_LIMIT:
        raise ValueError(f"{name}: {min(k, n - 1)} neighbours of {n} points is ~{cost:.1e} "
                         f"neighbour evaluations ({_seconds(cost)}); use a smaller {name} or "
                         "pass allow_large=True")


def density_pairs(pts: np.ndarray, h: Sequence[float], sample: int = 8192
                  ) -> Tuple[float, float]:
    """Estimated pair evaluations of the truncated density on cells of size ``h`` (metres per
    axis): every point against the points of its 3 x 3 x 3 cell block, from a fixed strided
    sample of at most ``sample`` points scaled by (n / sample)^2. Duplicate points count once:
    the core merges them into weights before the density (SortedCloud), so a cloud of
    identical points is one pair, not n^2. Returns (all pairs, the pairs of the largest cell,
    which one thread computes)."""
    n = pts.shape[0]
    if n < 2:
        return float(n), float(n)
    step = max(1, n // sample)
    s = np.ascontiguousarray(pts[::step][:sample], dtype=np.float64)
    m = s.shape[0]
    # (native: the distinct rows, their cells' counts and 27-cell block sums; NumPy's
    # np.unique(axis=0) and 27 searchsorted passes took ~10 ms a call)
    total, largest = _native.cell_block_pairs(s, [float(v) for v in h])
    scale = (n / m) ** 2
    return total * scale, largest * scale


def check_density(pts: np.ndarray, ra: Sequence[float], cutoff: Optional[float],
                  allow_large: bool, name: str = "ra") -> None:
    """Refuse radii whose normalised coordinate differences overflow, and a truncated density
    whose estimated pair count exceeds DENSITY_PAIR_LIMIT (radii that put the cloud in a few
    cells). A single cell runs on one thread, so the largest block counts once per thread."""
    if pts.shape[0] < 2:
        return
    ext = _checks.axis_extent(pts)
    if float(np.max(ext / np.asarray(ra, dtype=np.float64))) > _checks.MAX_SPREAD:
        raise ValueError(f"{name}: the coordinates span {float(ext.max()):.3g} m, over "
                         f"{_checks.MAX_SPREAD:.0e} radii: their normalised differences overflow")
    if allow_large or cutoff is None:
        return
    threads = max(1, int(_native.num_threads()))
    if float(pts.shape[0]) ** 2 * threads <= DENSITY_PAIR_LIMIT:
        return  # even all pairs on one thread are within the limit
    h = [r * cutoff for r in ra]
    total, largest = density_pairs(pts, h)
    pairs = max(total, threads * largest)
    if pairs > DENSITY_PAIR_LIMIT:
        r = ra[0] if len(set(ra)) == 1 else tuple(ra)
        raise ValueError(f"{name}: {r} m puts {pts.shape[0]} points in few cells: ~{pairs:.1e} "
                         f"pair evaluations ({_seconds(pairs)}); use a smaller {name} or pass "
                         "allow_large=True")


def _window(pts: np.ndarray, seed: np.ndarray, sample: np.ndarray, m: int) -> np.ndarray:
    """The ``m`` points of ``pts`` nearest ``seed`` (Chebyshev distance): a compact window at
    the cloud's full density. The box that should hold them is sized on ``sample`` (a strided
    sample of ``pts``); the points in it are found on the first axis, then on the others among
    those; the nearest ``m`` kept."""
    n, ns = pts.shape[0], sample.shape[0]
    dist = np.sort(np.max(np.abs(sample - seed), axis=1))
    # the box whose share of the sample is ~2 m / n of it holds ~2 m points (at least m)
    j = min(ns - 1, max(1, int(np.ceil(2.0 * m * ns / n))))
    while True:
        half = float(dist[j])
        idx = np.flatnonzero(np.abs(pts[:, 0] - seed[0]) <= half)
        near = np.asarray(pts[idx], dtype=np.float64)
        near = near[np.max(np.abs(near - seed), axis=1) <= half]
        if near.shape[0] >= m or j >= ns - 1:
            break
        j = min(ns - 1, 2 * j)
    if near.shape[0] > m:
        keep = np.argpartition(np.max(np.abs(near - seed), axis=1), m - 1)[:m]
        near = near[keep]
    return np.ascontiguousarray(near)


def centres_per_point(pts: np.ndarray, ra: Sequence[float], rb: Sequence[float], t_min: float,
                      r: float, cutoff: Optional[float]) -> float:
    """Estimated accepted centres per point of the subtractive clustering of ``pts``.

    Every accepted centre drives the density of the points near it to <= 0 (those whose
    density is at most D_cl exp(-4 (d / rb)^2), and every point within ``r``), so the centres
    a cloud carries depend on the space it covers at its density, not on how many points it
    has: a 0.5 m x 0.5 m plane carries ~1400 of them at rb = 0.0225 m and r = 1e-6 m whether it
    holds 5e4 or 2e5 points, a cube ~1 per (0.7 rb)^3. This runs the clustering itself on a few
    compact windows of the cloud at its full density (_WINDOWS of _WINDOW_POINTS points around
    seeds spread over it) and returns their centres per point; a window is a part
    of the cloud, so the figure carries over to the whole."""
    n = pts.shape[0]
    m = min(n, _WINDOW_POINTS)
    if m == n:
        sub = _native.subtractive_clustering(np.ascontiguousarray(pts, dtype=np.float64),
                                             list(ra), list(rb), t_min, r, cutoff)
        return len(sub.center_indices) / n
    step = max(1, n // 8192)
    sample = np.asarray(pts[::step][:8192], dtype=np.float64)
    rates = []
    for w in range(_WINDOWS):
        seed = sample[(2 * w + 1) * sample.shape[0] // (2 * _WINDOWS)]
        near = _window(pts, seed, sample, m)
        sub = _native.subtractive_clustering(near, list(ra), list(rb), t_min, r, cutoff)
        rates.append(len(sub.center_indices) / near.shape[0])
    return float(np.mean(rates))


def subtraction_cost(pts: np.ndarray, ra: Sequence[float], rb: Sequence[float], t_min: float,
                     r: float, cutoff: Optional[float]) -> Tuple[float, float, float]:
    """Estimated point updates of the subtraction loop: each accepted centre visits the
    points of the 3 x 3 x 3 cells of SUBTRACT_REACH rb around it (its subtraction; its label
    pass visits fewer). Returns (updates, centres, points visited per centre). The loop is
    linear in N for a given geometry, but with a constant that reaches ~1600 in a filled
    volume with a tiny ``r`` (centres ~(0.7 rb)^3 apart, each visiting (7.9 rb)^3)."""
    n = pts.shape[0]
    total, _ = density_pairs(pts, [SUBTRACT_REACH * b for b in rb])
    visited = total / max(1, n)
    # the loop can accept at most n centres: below the limit even then, no estimate needed
    if total <= SUBTRACT_LIMIT:
        return total, float(n), visited
    centres = min(float(n), centres_per_point(pts, ra, rb, t_min, r, cutoff) * n)
    return centres * visited, centres, visited


def check_subtraction(pts: np.ndarray, ra: Sequence[float], rb: Sequence[float], t_min: float,
                      r: float, cutoff: Optional[float], allow_large: bool,
                      name: str = "r") -> None:
    """Refuse a subtractive clustering whose loop (the centres the cloud carries at ``r``,
    ``rb`` and ``t_min``, times the points each one updates) exceeds SUBTRACT_LIMIT."""
    n = pts.shape[0]
    if allow_large or float(n) * n <= SUBTRACT_LIMIT:
        return  # (n centres each updating all n points are within the limit)
    cost, centres, visited = subtraction_cost(pts, ra, rb, t_min, r, cutoff)
    if cost > SUBTRACT_LIMIT:
        raise ValueError(f"{name}: {r:g} m lets {n} points carry ~{centres:.0f} centres, each "
                         f"updating ~{visited:.0f} points: ~{cost:.1e} updates "
                         f"({_seconds(cost, _SUBTRACT_RATE)}); use a larger {name} or pass "
                         "allow_large=True")


def check_voxels(pts: np.ndarray, voxel_size: float, name: str = "voxel_size") -> None:
    """Refuse voxels so small that their keys lose exactness (more than MAX_VOXELS_PER_AXIS
    along an axis)."""
    if pts.shape[0] < 2:
        return
    with np.errstate(over="ignore"):
        spread = float(_checks.axis_extent(pts).max())
        per_axis = spread / voxel_size
    if not np.isfinite(per_axis) or per_axis > MAX_VOXELS_PER_AXIS:
        raise ValueError(f"{name}: {voxel_size:.3g} m gives {per_axis:.3g} voxels along a "
                         f"{spread:.3g} m axis (at most {MAX_VOXELS_PER_AXIS:.0e}); use a larger "
                         f"{name}")


class ScaleWarning(UserWarning):
    """The scan's scale does not look like metres."""


def warn_if_not_metres(pts: np.ndarray, expected_spacing: float, stacklevel: int = 3) -> None:
    """Warn when the typical point spacing of ``pts`` is far above what a metre-scale scan
    of fruit has (``expected_spacing``, metres, e.g. the voxel size): a scan in millimetres has
    a spacing ~1000 times larger. The spacing is the median distance to the nearest of 8
    neighbours on a fixed sample of at most 20000 points."""
    n = pts.shape[0]
    if n < 50:
        return
    step = max(1, n // 20000)
    s = np.ascontiguousarray(pts[::step], dtype=np.float64)
    spread = float(_checks.axis_extent(s).max())
    if spread <= 50:
        # no warning whatever the spacing: the k-NN below (15-35 ms in detect's colour
        # stage on a loaded 2-core machine) is skipped for every metre-scale scan
        return
    # a sample of 1/step of the points: spacing on a surface grows as sqrt(step)
    spacing = float(np.median(_native.knn_mean_distance(s, 1))) / np.sqrt(step)
    if spacing > 50 * expected_spacing:
        warnings.warn(f"xyz: the points are {spacing:.3g} units apart over {spread:.3g} units; "
                      "this looks like millimetres (fruitcluster expects metres: divide by 1000)",
                      ScaleWarning, stacklevel=stacklevel)


def check_numpy_clustering(n: int, d: int, allow_large: bool) -> None:
    """Refuse the estimator's exact NumPy fallback (more than three features: every pair of
    samples in the density, and each centre against every sample) past NUMPY_PAIR_LIMIT."""
    cost = float(n) * n * d
    if allow_large or cost <= NUMPY_PAIR_LIMIT:
        return
    raise ValueError(f"X: {n} samples of {d} features cluster exactly in NumPy (no 3-D core "
                     f"path): ~{cost:.1e} pair x feature evaluations "
                     f"({_seconds(cost, _NUMPY_RATE)}); use fewer samples or features, or pass "
                     "allow_large=True")
