"""A scikit-learn estimator for subtractive clustering (needs the ``sklearn`` extra).

``SubtractiveClustering`` follows the scikit-learn clusterer conventions (``fit``, ``predict``,
``fit_predict``, ``cluster_centers_``, ``labels_``, ``get_params`` / ``set_params``), so it can be
used in a ``Pipeline``, cloned, grid-searched and pickled::

    from fruitcluster import SubtractiveClustering
    model = SubtractiveClustering(ra=0.02).fit(fruit_xyz)      # (N, 3) metres
    model.cluster_centers_                                     # (K, 3)

For data with up to three features it calls the Rust core (``fruitcluster._native`` through
:func:`fruitcluster.clustering.subtractive_clustering`: Eqs. 5-7, the truncated or exact density,
the subtraction loop and the labels), the same code as :func:`fruitcluster.detect`. Data with
fewer than three features is padded with zero columns (radius 1), which changes no distance.

Data with more than three features (never a point cloud, but scikit-learn's generic checks use
it) cannot go to the core: its kernels are written for 3-D points (``[f64; 3]`` coordinates and
per-axis radii, Morton-ordered 3-D cells, 3-D kiddo trees, 3-lane SIMD tiles), so a d-dimensional
point has no representation there. Those inputs are clustered by a plain NumPy version of the same
equations: exact (O(N^2) time), its memory bounded by working in row blocks of at most
``_BLOCK_ELEMENTS`` array elements (never an N x N array), and meant for small inputs only:
past ``_guards.NUMPY_PAIR_LIMIT`` pair x feature evaluations (2e4 samples of 5 features) it
refuses with a ValueError stating the cost, unless ``allow_large=True``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np

try:
    from sklearn.base import BaseEstimator, ClusterMixin
    from sklearn.utils.validation import check_is_fitted, validate_data
except ImportError as exc:  # pragma: no cover - exercised only without scikit-learn
    raise ImportError("fruitcluster.SubtractiveClustering needs scikit-learn >= 1.6: "
                      "pip install 'fruitcluster[sklearn]'") from exc

from . import _checks, _guards
from .clustering import DEFAULT_T_MIN, subtractive_clustering

__all__ = ["EXPECTED_FAILED_CHECKS", "SubtractiveClustering"]

#: scikit-learn's generic checks that fail with the defaults, and why (pass it to
#: ``check_estimator(SubtractiveClustering(), expected_failed_checks=EXPECTED_FAILED_CHECKS)``).
#: Every check passes with a radius at the data's scale (``SubtractiveClustering(ra=1.0)``).
EXPECTED_FAILED_CHECKS = {
    "check_clustering": (
        "ra defaults to 0.02, a sweet pepper's radius in metres (the estimator is for point "
        "clouds in metres); the check clusters standardised blobs of unit scale, where a 0.02 "
        "neighbourhood holds one sample and every sample becomes its own cluster. A "
        "scale-free default (a fraction of the data's extent) would be wrong for the point "
        "clouds this is for: a plant row's extent says nothing about a fruit's size."),
}

Radius = Union[float, Sequence[float]]

#: Array elements (rows x columns x features) per block of the NumPy fallback: 2^22 float64
#: values, 32 MB per temporary, whatever N.
_BLOCK_ELEMENTS = 1 << 22


def _rows_per_block(cols: int, d: int) -> int:
    """Rows per block so that a (rows, cols, d) temporary holds at most _BLOCK_ELEMENTS values."""
    return max(1, min(1024, _BLOCK_ELEMENTS // max(1, cols * d)))


def _subtractive_numpy(x: np.ndarray, ra: np.ndarray, rb: np.ndarray, t_min: float, r: float,
                       cutoff: Optional[float]) -> Tuple[np.ndarray, np.ndarray]:
    """Subtractive clustering (Eqs. 5-7 of the contract) for any number of features.

    Returns (center_indices (K,) int64, potentials (K,) float64).
    """
    n = x.shape[0]
    dens = np.zeros(n)
    ha = ra / 2.0
    step = _rows_per_block(n, x.shape[1])
    for start in range(0, n, step):
        block = x[start:start + step]
        diff = block[:, None, :] - x[None, :, :]
        terms = np.exp(-np.sum((diff / ha) ** 2, axis=2))
        if cutoff is not None:
            terms[np.sqrt(np.sum((diff / ra) ** 2, axis=2)) > cutoff] = 0.0
        dens[start:start + step] = terms.sum(axis=1)
    hb = rb / 2.0
    centers: list[int] = []
    potentials: list[float] = []
    for _ in range(n):
        c = int(np.argmax(dens))  # first maximum: ties go to the lowest index
        dc = float(dens[c])
        if dc <= 0.0 or (potentials and dc / potentials[-1] <= t_min):
            break
        if centers and np.min(np.linalg.norm(x[centers] - x[c], axis=1)) <= r:
            dens[c] = 0.0
            continue
        centers.append(c)
        potentials.append(dc)
        dens -= dc * np.exp(-np.sum(((x - x[c]) / hb) ** 2, axis=1))
        dens[c] = 0.0
    return np.asarray(centers, dtype=np.int64), np.asarray(potentials, dtype=np.float64)


def _assign(x: np.ndarray, centers: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Index of the nearest centre in the rb-normalised metric, -1 where it is farther than 1.

    x: (N, d); centers: (K, d); returns (N,) int64.
    """
    labels = np.full(x.shape[0], -1, dtype=np.int64)
    if centers.shape[0] == 0:
        return labels
    step = _rows_per_block(centers.shape[0], x.shape[1])
    for start in range(0, x.shape[0], step):
        block = x[start:start + step]
        d2 = np.sum(((block[:, None, :] - centers[None, :, :]) / rb) ** 2, axis=2)
        best = np.argmin(d2, axis=1)
        ok = d2[np.arange(block.shape[0]), best] <= 1.0
        labels[start:start + step] = np.where(ok, best, -1)
    return labels


class SubtractiveClustering(ClusterMixin, BaseEstimator):  # type: ignore[misc]
    """Subtractive clustering (Zhao et al. 2020, Eqs. 5-7) as a scikit-learn clusterer.

    Parameters:
        ra: neighbourhood radius of the density (Eq. 5), in data units (metres for point
            clouds); a scalar or one value per feature. The paper's sweet peppers use 0.02 m.
        rb: radius of the subtraction (Eq. 6) and of the label assignment; None = 1.5 * ra.
        t_min: stop when a candidate's density over the last accepted centre's density is at
            most ``t_min`` (Eq. 7); None = the default of
            :func:`fruitcluster.subtractive_clustering`.
        r: a candidate within this Euclidean distance of an accepted centre is discarded;
            None = 2 * ra (the largest value when ``ra`` is per feature).
        cutoff: density truncation in ra-normalised distance (None = exact, all pairs).
        allow_large: run work past the cost guards (the k-NN / density / subtraction guards of
            :func:`fruitcluster.subtractive_clustering`, and the exact NumPy path of data with
            more than three features, refused past 2e9 pair x feature evaluations).

    Attributes:
        cluster_centers_: (K, n_features) float64, each one a sample of the fitted data.
        center_indices_: (K,) int64 indices of the centres in the fitted data.
        potentials_: (K,) float64 density of each centre when it was chosen.
        labels_: (n_samples,) int64 nearest centre in the rb-normalised metric, -1 where that
            distance exceeds 1 (noise).
        n_clusters_: K.
        n_features_in_: number of features seen in ``fit``.
    """

    def __init__(self, ra: Radius = 0.02, rb: Optional[Radius] = None,
                 t_min: Optional[float] = None, r: Optional[float] = None,
                 cutoff: Optional[float] = 1.0, allow_large: bool = False) -> None:
        self.ra = ra
        self.rb = rb
        self.t_min = t_min
        self.r = r
        self.cutoff = cutoff
        self.allow_large = allow_large

    def _radii(self, d: int) -> Tuple[np.ndarray, np.ndarray, float]:
        ra = _checks.per_feature(self.ra, "ra", d)
        rb = _checks.per_feature(self.rb, "rb", d) if self.rb is not None else 1.5 * ra
        r = _checks.real(self.r, "r", positive=True) if self.r is not None else 2.0 * float(ra.max())
        return ra, rb, r

    def fit(self, X: Any, y: Any = None) -> "SubtractiveClustering":
        """Cluster X, (n_samples, n_features); ``y`` is ignored."""
        x = validate_data(self, X, dtype=[np.float64, np.float32], ensure_min_samples=1)
        n, d = x.shape
        ra, rb, r = self._radii(d)
        _checks.cutoff_value(self.cutoff)
        allow_large = _checks.flag(self.allow_large, "allow_large")
        if d <= 3:
            pad = 3 - d
            x3 = np.hstack([x, np.zeros((n, pad), dtype=x.dtype)]) if pad else x
            ra3 = np.concatenate([ra, np.ones(pad)])
            rb3 = np.concatenate([rb, np.ones(pad)])
            kwargs: dict[str, Any] = {"ra": tuple(ra3), "rb": tuple(rb3), "r": r,
                                      "cutoff": self.cutoff, "allow_large": allow_large}
            if self.t_min is not None:
                kwargs["t_min"] = float(self.t_min)
            res = subtractive_clustering(x3, **kwargs)
            idx = np.asarray(res.center_indices, dtype=np.int64)
            pot = np.asarray(res.potentials, dtype=np.float64)
            labels = np.asarray(res.labels, dtype=np.int64)
        else:
            t_min = DEFAULT_T_MIN if self.t_min is None else self.t_min
            _guards.check_numpy_clustering(n, d, allow_large)
            idx, pot = _subtractive_numpy(np.asarray(x, dtype=np.float64), ra, rb,
                                          float(t_min), r, self.cutoff)
            labels = _assign(np.asarray(x, dtype=np.float64), x[idx].astype(np.float64), rb)
        self.center_indices_ = idx
        self.potentials_ = pot
        self.cluster_centers_ = np.asarray(x[idx], dtype=np.float64)
        self.labels_ = labels
        self.n_clusters_ = int(idx.shape[0])
        self.rb_ = rb
        return self

    def predict(self, X: Any) -> np.ndarray:
        """Label new samples, (n_samples, n_features): nearest centre in the rb-normalised
        metric, -1 where it is farther than 1. Returns (n_samples,) int64."""
        check_is_fitted(self, "cluster_centers_")
        x = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return _assign(np.asarray(x, dtype=np.float64), self.cluster_centers_, self.rb_)
