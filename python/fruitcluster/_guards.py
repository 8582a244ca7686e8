"""Work guards: a cost estimate before every path that can go super-linear, and a warning when
a scan's scale does not look like metres (the range checks of single values are in ``_checks``).

Each guard refuses with a one-line ``ValueError`` that names the parameter to change and states
the cost, unless the caller passes ``allow_large=True`` (the estimate is then skipped). The
estimates are cheap: O(1) for the k-NN, a fixed sample of at most 8192 points for the density.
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
#: Above this many voxels along an axis, voxel keys lose exactness (21 bits per axis).
MAX_VOXELS_PER_AXIS = 2.0e6
#: Pair or neighbour evaluations per second, used only to put a time in the messages
#: (measured on the 2-core development machine; a rough guide).
_RATE = 2.0e8


def _seconds(cost: float) -> str:
    s = cost / _RATE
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
    s = np.asarray(pts[::step][:sample], dtype=np.float64)
    m = s.shape[0]
    s = np.unique(s, axis=0)
    lo = s.min(axis=0)
    cells = np.floor((s - lo) / np.asarray(h, dtype=np.float64)).astype(np.int64)
    span = cells.max(axis=0) + 3
    key = lambda c: ((c[:, 0] + 1) * span[1] + (c[:, 1] + 1)) * span[2] + (c[:, 2] + 1)  # noqa: E731
    keys, counts = np.unique(key(cells), return_counts=True)
    uniq = np.unique(cells, axis=0)
    block = np.zeros(uniq.shape[0], dtype=np.float64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                nk = key(uniq + np.array([dx, dy, dz]))
                pos = np.clip(np.searchsorted(keys, nk), 0, keys.size - 1)
                block += np.where(keys[pos] == nk, counts[pos], 0)
    own = counts[np.searchsorted(keys, key(uniq))]
    scale = (n / m) ** 2
    return float(np.dot(own, block)) * scale, float((own * block).max()) * scale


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
    # a sample of 1/step of the points: spacing on a surface grows as sqrt(step)
    spacing = float(np.median(_native.knn_mean_distance(s, 1))) / np.sqrt(step)
    spread = float((s.max(axis=0) - s.min(axis=0)).max())
    if spacing > 50 * expected_spacing and spread > 50:
        warnings.warn(f"xyz: the points are {spacing:.3g} units apart over {spread:.3g} units; "
                      "this looks like millimetres (fruitcluster expects metres: divide by 1000)",
                      ScaleWarning, stacklevel=stacklevel)
