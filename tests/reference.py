"""Plain-NumPy reference of every function in the public contract (../shared/CONTRACT.md).

Obviously correct rather than fast: float64 everywhere, brute force O(N^2) pairwise
arithmetic, no SciPy trees, no Rust. Only for small N (a few thousand points at most).

Every function takes the same arguments as its `fruitcluster` counterpart (minus the
options that only change speed) and returns plain NumPy arrays / simple objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _xyz(xyz) -> np.ndarray:
    return np.asarray(xyz, dtype=np.float64).reshape(-1, 3)


def _axes(v) -> np.ndarray:
    """A radius given as a scalar or a length-3 sequence -> float64 (3,)."""
    a = np.asarray(v, dtype=np.float64)
    return np.full(3, float(a)) if a.ndim == 0 else a.reshape(3)


def _sq_norm_dist(a: np.ndarray, b: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) matrix of sum_axis ((a - b) / scale)^2."""
    d = (a[:, None, :] - b[None, :, :]) / scale
    return np.einsum("ijk,ijk->ij", d, d)


# ---------------------------------------------------------------- Eq. 1
def color_filter(rgb, delta: float = 30.0) -> np.ndarray:
    """True where R - G > delta on the 0..255 scale (uint8 as is, floats times 255)."""
    rgb = np.asarray(rgb)
    c = rgb.astype(np.float64)
    if rgb.dtype.kind == "f":
        c = c * 255.0
    c = c.reshape(-1, 3)
    return (c[:, 0] - c[:, 1]) > delta


# ---------------------------------------------------------------- Eq. 2
def knn_mean_distance(xyz, k: int = 16) -> np.ndarray:
    """Mean Euclidean distance to the k nearest *other* points (self excluded by index,
    so a duplicate of the point counts at distance 0); k clamped to N-1.
    With N = 1 there is no other point: the mean over no neighbours is taken as 0."""
    p = _xyz(xyz)
    n = len(p)
    kk = min(int(k), n - 1)
    if n == 0 or kk <= 0:
        return np.zeros(n)
    d = np.sqrt(_sq_norm_dist(p, p, np.ones(3)))
    np.fill_diagonal(d, np.inf)  # exclude the point itself, not its duplicates
    d.sort(axis=1)
    return d[:, :kk].mean(axis=1)


# ---------------------------------------------------------------- Eqs. 3-4
def outlier_bounds(xyz, k: int = 16, alpha: float = 0.6):
    """(d, lo, hi): the Eq. 2 distances and mu -/+ alpha*sigma (population sigma)."""
    d = knn_mean_distance(xyz, k)
    if len(d) == 0:
        return d, 0.0, 0.0
    mu = d.mean()
    sigma = np.sqrt(np.mean((d - mu) ** 2))
    return d, mu - alpha * sigma, mu + alpha * sigma


def remove_outliers(xyz, k: int = 16, alpha: float = 0.6, two_sided: bool = True) -> np.ndarray:
    """Inlier mask: d in the open interval (mu - a*s, mu + a*s); one-sided: d < mu + a*s."""
    d, lo, hi = outlier_bounds(xyz, k, alpha)
    keep = d < hi
    if two_sided:
        keep &= d > lo
    return keep


# ---------------------------------------------------------------- Eq. 5
def density(xyz, ra=0.02, cutoff=1.0, band: float = 0.0) -> np.ndarray:
    """D_i = sum_j exp(-sum_axis (dx / (ra_axis/2))^2) over the j with
    sqrt(sum_axis (dx/ra_axis)^2) <= cutoff (self included); cutoff None = all j.

    band > 0 returns (lo, hi) instead: lo leaves out, hi keeps every pair whose
    normalised distance is within band (relative) of the cutoff, the honest bounds
    for an implementation whose rounding differs at the boundary."""
    p = _xyz(xyz)
    ra = _axes(ra)
    u2 = _sq_norm_dist(p, p, ra)          # (dx/ra)^2 summed over the axes
    terms = np.exp(-4.0 * u2)             # (dx/(ra/2))^2 = 4 (dx/ra)^2
    if cutoff is None:
        dens = terms.sum(axis=1)
        return (dens, dens) if band else dens
    u = np.sqrt(u2)
    if not band:
        return np.where(u <= cutoff, terms, 0.0).sum(axis=1)
    lo = np.where(u <= cutoff * (1 - band), terms, 0.0).sum(axis=1)
    hi = np.where(u <= cutoff * (1 + band), terms, 0.0).sum(axis=1)
    return lo, hi


# ---------------------------------------------------------------- Eqs. 5-7
@dataclass
class Clusters:
    centers: np.ndarray         # (K, 3) float64
    center_indices: np.ndarray  # (K,) int64
    potentials: np.ndarray      # (K,) float64
    labels: np.ndarray          # (N,) int64
    # How close each decision came to going the other way (for honest comparisons):
    # the smallest relative gap between an accepted centre and the best other eligible
    # point (not within r of a centre), the
    # smallest relative distance of a ratio test from t_min, of an r test from r.
    # An implementation with relative error e agrees exactly when these exceed ~e.
    min_argmax_gap: float = np.inf
    min_ratio_margin: float = np.inf
    min_r_margin: float = np.inf


def subtractive_clustering(xyz, ra=0.02, rb=None, t_min=0.15, r=0.04, cutoff=1.0,
                           dens=None) -> Clusters:
    """The loop of the contract, verbatim:

    candidate = argmax D (ties -> lowest index); stop when D_c <= 0, or (after the first
    centre) when D_c / D_last_accepted <= t_min; if the candidate is within r (Euclidean)
    of an accepted centre, set its D to 0 and go on; else accept it and subtract
    D_c * exp(-sum_axis (dx/(rb_axis/2))^2) from every D_i (no skipping here)."""
    p = _xyz(xyz)
    n = len(p)
    ra = _axes(ra)
    rb = 1.5 * ra if rb is None else _axes(rb)
    D = density(p, ra, cutoff) if dens is None else np.array(dens, dtype=np.float64)
    idx: list[int] = []
    pots: list[float] = []
    gap = ratio_m = r_m = np.inf
    while n:
        c = int(np.argmax(D))  # first maximum = lowest index
        dc = D[c]
        if dc <= 0:
            break
        if pots:
            ratio = dc / pots[-1]
            ratio_m = min(ratio_m, abs(ratio - t_min) / max(t_min, 1e-300))
            if ratio <= t_min:
                break
        if idx:
            dist = np.sqrt(((p[idx] - p[c]) ** 2).sum(axis=1))
            r_m = min(r_m, float(np.min(np.abs(dist - r))) / r)
            if np.any(dist <= r):
                D[c] = 0.0
                continue
        # a near-tie matters only between eligible points (not within r of a centre)
        elig = np.ones(n, dtype=bool) if not idx else \
            np.sqrt(((p[:, None, :] - p[idx][None]) ** 2).sum(-1)).min(axis=1) > r
        elig[c] = False
        if elig.any():
            gap = min(gap, (dc - D[elig].max()) / max(abs(dc), 1e-300))
        idx.append(c)
        pots.append(float(dc))
        D = D - dc * np.exp(-(((p - p[c]) / (rb / 2.0)) ** 2).sum(axis=1))
    ci = np.array(idx, dtype=np.int64)
    centers = p[ci].reshape(-1, 3)
    labels = nearest_center_labels(p, centers, rb)
    return Clusters(centers, ci, np.array(pots, dtype=np.float64), labels, gap, ratio_m, r_m)


def check_clustering_run(xyz, center_indices, potentials, ra=0.02, rb=None, t_min=0.15,
                         r=0.04, cutoff=1.0, rtol: float = 1e-9, dens=None) -> list[str]:
    """Check that a package's run (its centre sequence and potentials) is a run of the
    contract's loop when every density may carry a relative error rtol (of the largest
    initial density) and distances a relative error rtol. Returns the problems found.

    Follows the package's own choices, so near-ties may go either way: at every step
    the chosen centre must not be surely within r of an earlier centre, its density
    must be within tolerance of the best surely-eligible density, its potential must
    match, and the loop must stop exactly when the contract says it must.
    `dens` may pass in density(xyz, ra, cutoff) when already computed."""
    p = _xyz(xyz)
    ra = _axes(ra)
    rb = 1.5 * ra if rb is None else _axes(rb)
    D = density(p, ra, cutoff) if dens is None else np.array(dens, dtype=np.float64)
    atol = rtol * (D.max() if len(D) else 1.0) * 4
    idx = [int(i) for i in np.asarray(center_indices).reshape(-1)]
    pots = np.asarray(potentials, dtype=np.float64).reshape(-1)
    problems: list[str] = []
    if len(pots) != len(idx):
        return [f"{len(idx)} centres but {len(pots)} potentials"]
    for k in range(len(idx) + 1):
        if k:
            dist = np.sqrt(((p[:, None, :] - p[idx[:k]][None]) ** 2).sum(-1)).min(axis=1)
        else:
            dist = np.full(len(p), np.inf)
        sure = dist > r * (1 + rtol)
        maybe = dist > r * (1 - rtol)
        best = D[sure].max() if sure.any() else 0.0            # surely a candidate
        best_maybe = D[maybe].max() if maybe.any() else 0.0    # perhaps a candidate
        prev = pots[k - 1] if k else None
        slack = atol * (1 + t_min)
        must_stop = best_maybe < -atol or (prev is not None and best_maybe < t_min * prev - slack)
        may_stop = best <= atol or (prev is not None and best <= t_min * prev + slack)
        if k == len(idx):
            if not may_stop:
                problems.append(f"stopped after {k} centres, but point {int(np.flatnonzero(sure)[np.argmax(D[sure])])} "
                                f"with D={best!r} (last potential {prev!r}, t_min {t_min}) qualifies")
            break
        c = idx[k]
        if must_stop:
            problems.append(f"centre #{k} (index {c}) chosen although the loop must stop (best D={best!r})")
            break
        if not maybe[c]:
            problems.append(f"centre #{k} (index {c}) lies within r={r} of an earlier centre ({dist[c]!r})")
        if D[c] < best - atol - rtol * abs(best):
            problems.append(f"centre #{k} (index {c}) has D={D[c]!r} but the best eligible D is {best!r}")
        if abs(pots[k] - D[c]) > atol + rtol * abs(D[c]):
            problems.append(f"potential #{k} is {pots[k]!r}, reference {D[c]!r}")
        if problems:
            break
        D = D - D[c] * np.exp(-(((p - p[c]) / (rb / 2.0)) ** 2).sum(axis=1))
    return problems


def _center_dist(xyz, centers, rb) -> np.ndarray:
    """(N, K) normalised distances sqrt(sum_axis (dx/rb_axis)^2)."""
    return np.sqrt(_sq_norm_dist(_xyz(xyz), _xyz(centers), _axes(rb)))


def nearest_center_labels(xyz, centers, rb) -> np.ndarray:
    """Index of the nearest centre in the rb-normalised metric (ties -> lowest centre
    index), -1 where that normalised distance exceeds 1."""
    p = _xyz(xyz)
    if len(centers) == 0 or len(p) == 0:
        return np.full(len(p), -1, dtype=np.int64)
    dn = _center_dist(p, centers, rb)
    best = np.argmin(dn, axis=1)
    return np.where(dn[np.arange(len(p)), best] <= 1.0, best, -1).astype(np.int64)


def ambiguous_labels(xyz, centers, rb, eps: float) -> np.ndarray:
    """True for points whose label could change under a relative perturbation eps of the
    normalised distances: nearest distance within eps of 1, or two centres within eps."""
    p = _xyz(xyz)
    if len(centers) == 0 or len(p) == 0:
        return np.zeros(len(p), dtype=bool)
    dn = np.sort(_center_dist(p, centers, rb), axis=1)
    amb = np.abs(dn[:, 0] - 1.0) <= eps
    if dn.shape[1] > 1:
        amb |= (dn[:, 1] - dn[:, 0] <= eps * np.maximum(dn[:, 0], 1e-300)) & (dn[:, 0] <= 1 + eps)
    return amb


# ---------------------------------------------------------------- evaluation
@dataclass
class Score:
    tp: int
    fp: int
    fn: int
    tpr: float
    fpr: float
    fnr: float
    precision: float
    recall: float
    f1: float


def evaluate(centers, gt_centers, gt_radii, tolerance: float = 0.01) -> Score:
    """A detection within radius + tolerance of a fruit centre (the nearest such fruit
    if several) lies on that fruit; the first on a fruit is a TP, every further one and
    every detection on no fruit an FP; a fruit without detection an FN. Rates over the
    number of fruits; a rate with a zero denominator is taken as 0."""
    c = _xyz(centers)
    g = _xyz(gt_centers)
    rad = np.asarray(gt_radii, dtype=np.float64).reshape(-1)
    hit = np.zeros(len(g), dtype=bool)
    tp = fp = 0
    for x in c:
        dist = np.sqrt(((g - x) ** 2).sum(axis=1)) if len(g) else np.zeros(0)
        ok = np.flatnonzero(dist <= rad + tolerance)
        if len(ok) == 0:
            fp += 1
            continue
        j = ok[np.argmin(dist[ok])]
        if hit[j]:
            fp += 1
        else:
            hit[j] = True
            tp += 1
    n = len(g)
    fn = n - tp

    def div(a, b):
        return a / b if b else 0.0

    precision = div(tp, tp + fp)
    recall = div(tp, n)
    f1 = div(2 * precision * recall, precision + recall)
    return Score(tp, fp, fn, div(tp, n), div(fp, n), div(fn, n), precision, recall, f1)


# ---------------------------------------------------------------- voxel grid
def voxel_downsample(xyz, voxel_size: float):
    """Centroid of the points of every occupied voxel, voxel key floor(x / voxel_size)
    per axis. Returns, independent of any output order, (keys (N,3) int64 of each
    point, centroid (N,3) of each point's voxel, count (N,) of each point's voxel,
    number of occupied voxels)."""
    p = _xyz(xyz)
    keys = np.floor(p / float(voxel_size)).astype(np.int64)
    if len(p) == 0:
        return keys, np.zeros((0, 3)), np.zeros(0, dtype=np.int64), 0
    uniq, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inv, p)
    return keys, (sums / counts[:, None])[inv], counts[inv], len(uniq)
