"""The paper's building blocks as NumPy-in, NumPy-out functions (Eqs. 1-7).

Coordinates are metres, arrays of shape (N, 3) in float32 or float64 and any memory order;
the heavy lifting (k-NN, density, subtraction, voxel grid) runs in the Rust core with the
GIL released. Results are always float64 / int64 / bool arrays.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from . import _checks, _guards, _native
from ._checks import Radius
from .results import Clusters, VoxelGrid

#: Default T_min of Eq. 7 (see :func:`fruitcluster.detect` for how it was chosen).
DEFAULT_T_MIN = 0.15

#: Above this many points ``cutoff=None`` (exact, O(N^2)) is refused unless
#: ``allow_large_exact=True``: 250 000 points are 6.25e10 pair evaluations.
EXACT_POINT_LIMIT = 250_000

#: Pair evaluations per second the exact kernel sustains on a 2-core AVX-512 machine when
#: no tile can be skipped; used to state the expected time in the refusal message.
_EXACT_PAIRS_PER_SECOND = 2e9


def color_filter(rgb: Any, delta: float = 30.0) -> np.ndarray:
    """Eq. 1: True where R - G > ``delta`` on the 0..255 scale.

    Args:
        rgb: (N, 3) uint8 (0..255) or float32/float64 in [0, 1] (scaled by 255 first).
        delta: threshold on the 0..255 scale; the paper uses 20..50.

    Returns:
        (N,) bool mask of fruit-coloured points.
    """
    return red_minus_green_above(_checks.colors(rgb), _checks.real(delta, "delta"))


def red_minus_green_above(rgb255: np.ndarray, delta: float) -> np.ndarray:
    """Eq. 1 on already-checked (N, 3) float64 colours on the 0..255 scale."""
    return np.asarray((rgb255[:, 0] - rgb255[:, 1]) > delta, dtype=bool)


def knn_mean_distance(xyz: Any, k: int = 16, *, allow_large: bool = False) -> np.ndarray:
    """Eq. 2: mean Euclidean distance (metres) from each point to its ``k`` nearest other points.

    The point itself is excluded; ``k`` is clamped to N - 1 (a lone point gets 0.0). A ``k``
    whose cost estimate is far beyond ordinary use (see ``_guards.check_knn``) is refused with a
    ValueError stating the cost, unless ``allow_large=True``.

    Returns:
        (N,) float64.
    """
    pts = _checks.points(xyz)
    kk = _checks.integer(k, "k")
    _guards.check_knn(pts.shape[0], kk, _checks.flag(allow_large, "allow_large"))
    return np.asarray(_native.knn_mean_distance(pts, _clamped(kk, pts.shape[0])))


def _clamped(k: int, n: int) -> int:
    """k clamped to N - 1 (at least 1), as the contract says."""
    return max(1, min(k, n - 1))


def remove_outliers(xyz: Any, k: int = 16, alpha: float = 0.6, two_sided: bool = True, *,
                    allow_large: bool = False) -> np.ndarray:
    """Eqs. 3-4: sparse outlier removal; returns the (N,) bool inlier mask.

    mu and sigma are the population mean and standard deviation (1/n) of the Eq. 2
    distances; a point is kept when its distance lies in the open interval
    (mu - alpha sigma, mu + alpha sigma), or below mu + alpha sigma with ``two_sided=False``
    (the PCL / Open3D rule). When every distance is equal (sigma = 0) the open interval is
    empty and nothing is kept, as the formula says. ``allow_large`` as in
    :func:`knn_mean_distance`.
    """
    pts = _checks.points(xyz)
    kk = _checks.integer(k, "k")
    a = _checks.real(alpha, "alpha", minimum=0.0)
    ts = _checks.flag(two_sided, "two_sided")
    _guards.check_knn(pts.shape[0], kk, _checks.flag(allow_large, "allow_large"))
    return np.asarray(_native.remove_outliers(pts, _clamped(kk, pts.shape[0]), a, ts))


def _exact_allowed(n: int, allow_large_exact: bool) -> None:
    if n > EXACT_POINT_LIMIT and not allow_large_exact:
        pairs = float(n) * float(n)
        seconds = pairs / _EXACT_PAIRS_PER_SECOND
        raise ValueError(
            f"cutoff: None asks for the exact O(N^2) density on {n} points, {pairs:.3g} pair evaluations "
            f"(up to about {seconds:.0f} s on a 2-core machine, longer on older CPUs); use a finite cutoff "
            f"(cutoff=1.0 is the paper's neighbourhood) or pass allow_large_exact=True to run it anyway"
        )


def density(xyz: Any, ra: Radius = 0.02, cutoff: Optional[float] = 1.0, *, allow_large_exact: bool = False,
            allow_large: bool = False) -> np.ndarray:
    """Eq. 5: D_i = sum_j exp(-sum_axis (dx / (ra_axis / 2))^2).

    Args:
        xyz: (N, 3) coordinates, metres.
        ra: density radius R_a in metres, a scalar or per axis (R_ax, R_ay, R_az).
        cutoff: sum only over points j with sqrt(sum_axis (dx / ra_axis)^2) <= cutoff (the
            point itself included, so D_i >= 1); ``None`` sums over all N points (exact).
            Pair terms below exp(-746) are exactly 0 in float64, so the exact sum skips
            groups of points that far apart without changing a bit of the result.
        allow_large_exact: permit ``cutoff=None`` above EXACT_POINT_LIMIT points.
        allow_large: permit a truncated density whose estimated pair count is far beyond
            ordinary use (a radius that puts the cloud in a few cells, see
            ``_guards.check_density``); refused with a ValueError stating the cost otherwise.

    Returns:
        (N,) float64 densities.
    """
    pts = _checks.points(xyz)
    r = _checks.radius3(ra, "ra")
    c = _checks.cutoff_value(cutoff)
    if c is None:
        _exact_allowed(pts.shape[0], _checks.flag(allow_large_exact, "allow_large_exact"))
    _guards.check_density(pts, r, c, _checks.flag(allow_large, "allow_large"))
    return np.asarray(_native.density(pts, r, c))


def subtractive_clustering(
    xyz: Any,
    ra: Radius = 0.02,
    rb: Optional[Radius] = None,
    t_min: float = DEFAULT_T_MIN,
    r: float = 0.04,
    cutoff: Optional[float] = 1.0,
    *,
    allow_large_exact: bool = False,
    allow_large: bool = False,
) -> Clusters:
    """Subtractive clustering (Chiu 1994) as in Eqs. 5-7 of the paper.

    Computes the Eq. 5 density, then repeatedly takes the point of highest current density
    as candidate: the loop stops when D_candidate / D_previous_centre <= ``t_min`` or
    D_candidate <= 0; a candidate within ``r`` (Euclidean, metres) of an accepted centre is
    discarded (its density set to 0); otherwise it is accepted and
    D_cl exp(-sum_axis (dx / (rb_axis / 2))^2) is subtracted from every density (Eq. 6;
    terms below 1e-12 D_cl are skipped). Ties break to the lowest index.

    Args:
        xyz: (N, 3) coordinates, metres.
        ra: density radius R_a (scalar or per axis), metres.
        rb: subtraction radius R_b (scalar or per axis), metres; default 1.5 ra.
        t_min: the Eq. 7 ratio threshold.
        r: minimum distance between centres, metres.
        cutoff: density truncation (see :func:`density`); ``None`` is exact.
        allow_large_exact, allow_large: as in :func:`density`.

    Returns:
        :class:`Clusters`.
    """
    pts = _checks.points(xyz)
    ra3 = _checks.radius3(ra, "ra")
    rb3 = [1.5 * v for v in ra3] if rb is None else _checks.radius3(rb, "rb")
    tm = _checks.real(t_min, "t_min", minimum=0.0)
    rr = _checks.real(r, "r", positive=True)
    c = _checks.cutoff_value(cutoff)
    if c is None:
        _exact_allowed(pts.shape[0], _checks.flag(allow_large_exact, "allow_large_exact"))
    _guards.check_density(pts, ra3, c, _checks.flag(allow_large, "allow_large"))
    _guards.check_subtraction(pts, ra3, rb3, tm, rr, c, _checks.flag(allow_large, "allow_large"))
    res = _native.subtractive_clustering(pts, ra3, rb3, tm, rr, c)
    idx = np.asarray(res.center_indices)
    centers = np.asarray(pts[idx], dtype=np.float64).reshape(-1, 3)
    return Clusters(centers=centers, center_indices=idx, potentials=np.asarray(res.potentials), labels=np.asarray(res.labels))


def voxel_downsample(xyz: Any, voxel_size: float) -> VoxelGrid:
    """Voxel-grid down-sampling: one centroid per occupied voxel of edge ``voxel_size`` metres.

    A point's voxel is floor(x / voxel_size) per axis; voxels come out in (i, j, k) order.
    """
    pts = _checks.points(xyz)
    v = _checks.real(voxel_size, "voxel_size", positive=True)
    _guards.check_voxels(pts, v)
    res = _native.voxel_downsample(pts, v)
    return VoxelGrid(xyz=np.asarray(res.centroids), inverse=np.asarray(res.inverse), counts=np.asarray(res.counts))
