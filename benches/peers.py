"""The tools a user would pick instead of fruitcluster, written as well as we can.

Every peer computes the same quantity as the fruitcluster function it stands next to in
``benches/run.py`` (``tests/test_bench_smoke.py`` checks that on small clouds), so the
harness compares equal work. Coordinates are metres, point arrays are (N, 3).

The peers need SciPy, Open3D and scikit-learn: optional benchmark extras (the ``bench``
extra in pyproject.toml), never runtime dependencies of fruitcluster. Each optional import
happens inside the function that needs it; :func:`available` says which peers can run.

Notes on the individual peers:

* Open3D's ``remove_statistical_outlier(nb_neighbors, std_ratio)`` counts the point itself
  among its ``nb_neighbors`` and uses the sample (n - 1) standard deviation and a one-sided
  bound (checked empirically against SciPy in the smoke test). With ``nb_neighbors = k + 1``
  it therefore selects almost exactly ``remove_outliers(k, two_sided=False)``; the benchmark
  uses ``nb_neighbors=16`` as a user following the paper's k = 16 would.
* The SciPy outlier peer queries k + 1 neighbours (the first is the point itself, or a
  duplicate at distance 0, which gives the same mean) with ``workers=-1``.
* The truncated density peer normalises the axes by ``ra`` so the cutoff is a plain
  Euclidean radius, takes every unordered pair within it from ``cKDTree.query_pairs``
  (``output_type='ndarray'``, 16 bytes per pair: the memory that limits it) and scatters
  the Gaussian terms with two ``np.bincount`` per block of pairs.
* The exact density peer works in row chunks (never N x N memory), computes the exponent
  with the |a|^2 + |b|^2 - 2 a.b expansion in scaled coordinates (one small matmul per
  chunk), clamps it at -700 before ``np.exp`` (NumPy's SIMD exp drops to a slow path for
  arguments that underflow: see ``EXP_CLAMP``) and sums in float64.
* The subtractive clustering peer (and the clustering stage of ``numpy_detect``) is the
  strongest NumPy/SciPy loop found (benches/README.md, "The detect peer", lists what was
  tried, with times; ``benches/peer_alternatives.py`` times the alternatives): points within
  ``r`` of an accepted centre leave the candidate set when it is accepted (no discarded-
  candidate rounds), the next candidate comes from maintained block maxima, and each
  accepted centre touches only its neighbours. It returns fruitcluster's centres, potentials
  (to the density's rounding) and labels (ties and the boundary at rounding level as the
  tree of centres decides them).
* The voxel peer averages each voxel relative to its first point, summed in index order, as
  fruitcluster does: its centroids are bit-identical, so the stages after it get equal input.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np

Radius = Union[float, Sequence[float], np.ndarray]

#: Clamp of the exponent before np.exp. exp(-700) ~ 1e-304 is still a normal float64, far
#: below anything that can change a density >= 1, and keeps NumPy's vectorised exp on its
#: fast path (float64 arguments below about -708 underflow and are handled out of line).
EXP_CLAMP = -700.0

#: The subtraction of Eq. 6 may skip terms below 1e-12 * D_cl (contract): exp(-4 v^2) with v
#: the rb-normalised distance is below 1e-12 beyond v = sqrt(ln(1e12) / 4).
SUBTRACT_RADIUS = math.sqrt(math.log(1e12) / 4.0)

#: Pairs processed at a time by the truncated density peer (keeps its temporaries ~100 MB).
PAIR_CHUNK = 4_000_000

#: Points per block of the subtraction loop's maintained maxima (see :func:`subtract_loop`).
BLOCK = 256


def available() -> dict[str, bool]:
    """Which optional peer libraries are importable (without importing them)."""
    return {name: importlib.util.find_spec(mod) is not None
            for name, mod in (("scipy", "scipy"), ("open3d", "open3d"),
                              ("sklearn", "sklearn"))}


def _axes(v: Radius) -> np.ndarray:
    """A radius given as a scalar or a length-3 sequence -> float64 (3,)."""
    a = np.asarray(v, dtype=np.float64)
    return np.full(3, float(a)) if a.ndim == 0 else a.reshape(3)


def _as_f64(xyz: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)


# ------------------------------------------------------------------ outlier step
def open3d_outliers(xyz: np.ndarray, nb_neighbors: int = 16, std_ratio: float = 0.6
                    ) -> np.ndarray:
    """Open3D ``remove_statistical_outlier``; returns the inlier mask (N,) bool."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(_as_f64(xyz))
    _, ind = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    mask = np.zeros(len(xyz), dtype=bool)
    mask[np.asarray(ind, dtype=np.int64)] = True
    return mask


def scipy_knn_mean_distance(xyz: np.ndarray, k: int = 16) -> np.ndarray:
    """Mean distance to the k nearest other points (Eq. 2) with cKDTree, all cores."""
    from scipy.spatial import cKDTree

    p = _as_f64(xyz)
    n = len(p)
    kk = min(int(k), n - 1)
    if kk <= 0:
        return np.zeros(n)
    d, _ = cKDTree(p, leafsize=32, balanced_tree=False).query(p, k=kk + 1, workers=-1)
    # column 0 is the point itself (or a duplicate of it: distance 0 either way)
    return d[:, 1:].mean(axis=1)


def scipy_outliers(xyz: np.ndarray, k: int = 16, alpha: float = 0.6,
                   two_sided: bool = True) -> np.ndarray:
    """The contract's rule (Eqs. 3-4, population sigma) on cKDTree distances."""
    d = scipy_knn_mean_distance(xyz, k)
    if len(d) == 0:
        return np.zeros(0, dtype=bool)
    mu = d.mean()
    sigma = d.std()
    keep = d < mu + alpha * sigma
    if two_sided:
        keep &= d > mu - alpha * sigma
    return keep


# ------------------------------------------------------------------ density (Eq. 5)
def scipy_density(xyz: np.ndarray, ra: Radius = 0.02, cutoff: float = 1.0) -> np.ndarray:
    """Truncated density: pairs within the normalised cutoff from cKDTree.query_pairs.

    Memory is O(number of pairs) (about 24 bytes per unordered pair plus the terms)."""
    from scipy.spatial import cKDTree

    q = _as_f64(xyz) / _axes(ra)              # normalised: the cutoff is Euclidean
    n = len(q)
    dens = np.ones(n)                          # the point itself: exp(0)
    if n < 2:
        return dens
    pairs = cKDTree(q, balanced_tree=False).query_pairs(float(cutoff), output_type="ndarray")
    cols = [np.ascontiguousarray(q[:, ax]) for ax in range(3)]
    for a in range(0, len(pairs), PAIR_CHUNK):     # bounded temporaries
        i = pairs[a:a + PAIR_CHUNK, 0]
        j = pairs[a:a + PAIR_CHUNK, 1]
        u2 = np.zeros(len(i))
        for c in cols:
            d = c[i] - c[j]
            u2 += d * d
        w = np.exp(-4.0 * u2)
        dens += np.bincount(i, weights=w, minlength=n)
        dens += np.bincount(j, weights=w, minlength=n)
    return dens


def numpy_exact_density(xyz: np.ndarray, ra: Radius = 0.02, clamp: bool = True,
                        chunk: int = 16, threads: int = 1) -> np.ndarray:
    """Exact density over all pairs (cutoff=None), float64, in row chunks of ``chunk``.

    Scaled coordinates s = x / (ra/2) make the exponent -|s_i - s_j|^2
    = 2 s_i.s_j - |s_i|^2 - |s_j|^2, which one (chunk, 5) @ (5, N) matmul of augmented
    vectors [2s, -|s|^2, -1] . [s, 1, |s|^2] yields for a whole chunk. It is clipped to
    [EXP_CLAMP, 0] when ``clamp`` (the peer of record; 0 because rounding can make a self
    term slightly positive), exponentiated in place and summed. ``threads > 1`` splits the
    rows over a thread pool (NumPy releases the GIL in matmul/exp/sum; BLAS is held to one
    thread per worker)."""
    s = _as_f64(xyz) / (_axes(ra) / 2.0)
    n = len(s)
    out = np.empty(n)
    if n == 0:
        return out
    sq = np.einsum("ij,ij->i", s, s)
    lhs = np.empty((n, 5))
    lhs[:, :3] = 2.0 * s
    lhs[:, 3] = -sq
    lhs[:, 4] = -1.0
    rhs = np.empty((5, n))
    rhs[:3] = s.T
    rhs[3] = 1.0
    rhs[4] = sq
    chunk = max(1, min(int(chunk), n))

    def rows(lo: int, hi: int) -> None:
        buf = np.empty((chunk, n))
        for a in range(lo, hi, chunk):
            b = min(a + chunk, hi)
            arg = buf[: b - a]
            np.matmul(lhs[a:b], rhs, out=arg)
            if clamp:
                np.clip(arg, EXP_CLAMP, 0.0, out=arg)
            else:
                np.minimum(arg, 0.0, out=arg)
            np.exp(arg, out=arg)
            np.sum(arg, axis=1, out=out[a:b])

    from threadpoolctl import threadpool_limits

    if threads <= 1:
        # the (chunk, 5) @ (5, N) products are far too small for BLAS threads: an idle
        # OpenBLAS pool spinning next to the caller costs 5-20x on a loaded 2-core machine
        with threadpool_limits(limits=1, user_api="blas"):
            rows(0, n)
        return out
    from concurrent.futures import ThreadPoolExecutor

    step = -(-n // (threads * 8))                    # 8 blocks per thread: balance
    bounds = [(a, min(a + step, n)) for a in range(0, n, step)]
    with threadpool_limits(limits=1, user_api="blas"):
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(lambda ab: rows(*ab), bounds))
    return out


def numpy_exact_density_direct(xyz: np.ndarray, ra: Radius = 0.02, clamp: bool = True,
                               chunk: int = 64) -> np.ndarray:
    """Exact density with explicit per-axis differences (no matmul, so no BLAS at all)."""
    s = _as_f64(xyz) / (_axes(ra) / 2.0)
    n = len(s)
    out = np.empty(n)
    cols = [np.ascontiguousarray(s[:, ax]) for ax in range(3)]
    buf = np.empty((min(chunk, n), n))
    tmp = np.empty_like(buf)
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        arg, t = buf[: b - a], tmp[: b - a]
        np.subtract(cols[0][a:b, None], cols[0][None, :], out=arg)
        np.multiply(arg, arg, out=arg)
        for ax in (1, 2):
            np.subtract(cols[ax][a:b, None], cols[ax][None, :], out=t)
            np.multiply(t, t, out=t)
            arg += t
        np.negative(arg, out=arg)
        if clamp:
            np.maximum(arg, EXP_CLAMP, out=arg)
        np.exp(arg, out=arg)
        out[a:b] = arg.sum(axis=1)
    return out


# ------------------------------------------------------------------ voxel grid
@dataclass
class PeerVoxels:
    """Centroid per occupied voxel: xyz (M, 3), inverse (N,) voxel of each point, counts (M,)."""

    xyz: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray


def numpy_voxel_downsample(xyz: np.ndarray, voxel_size: float) -> PeerVoxels:
    """Voxel key floor(x / voxel_size), packed into one int64, ``np.unique`` (first index,
    inverse, counts) and one ``np.bincount`` per axis.

    Voxels come out sorted by the packed key, i.e. in (i, j, k) order as fruitcluster's. Each
    centroid is averaged relative to the voxel's first point (lowest index), with the
    differences summed in index order (``np.bincount`` adds sequentially): the arithmetic of
    fruitcluster's kernel, so the centroids are bit-identical to it."""
    p = _as_f64(xyz)
    n = len(p)
    if n == 0:
        return PeerVoxels(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    keys = np.floor(p / float(voxel_size)).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0 ** 62:
        packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, first, inv, counts = np.unique(packed, return_index=True, return_inverse=True,
                                          return_counts=True)
    else:                                       # enormous extent: unique on rows
        _, first, inv, counts = np.unique(keys, axis=0, return_index=True,
                                          return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    m = len(counts)
    cent = np.empty((m, 3))
    for ax in range(3):
        origin = p[first, ax]
        cent[:, ax] = origin + np.bincount(inv, weights=p[:, ax] - origin[inv],
                                           minlength=m) / counts
    return PeerVoxels(cent, inv.astype(np.int64), counts.astype(np.int64))


# ------------------------------------------------------------------ subtractive clustering
@dataclass
class PeerClusters:
    """Same fields as fruitcluster.Clusters."""

    centers: np.ndarray
    center_indices: np.ndarray
    potentials: np.ndarray
    labels: np.ndarray


def subtract_loop(p: np.ndarray, dens: np.ndarray, rb: Radius, t_min: float, r: float,
                  block: int = BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """The loop of Eqs. 6-7 on densities ``dens``: (centre indices, potentials).

    Two observations make it cost O(accepted centres), not O(candidates):

    * A candidate within ``r`` of an accepted centre is discarded; densities only fall (each
      subtraction term is positive), so every point within ``r`` of an accepted centre would
      only ever be discarded, or end the loop by the ratio test, which the next point not
      near a centre (whose density is lower) ends too. Such points leave the candidate set
      when the centre is accepted (their entry set to -inf): no discarded-candidate rounds.
      On the 1e6-point benchmark scene this removes 115k of the loop's 116k rounds.
    * The next candidate is an argmax over a maintained array of per-block maxima (blocks of
      ``block`` points, ties to the lowest index as np.argmax gives them), and only the
      blocks a subtraction touched are re-reduced.

    Each accepted centre queries a cKDTree (rb-normalised) once for the points within
    SUBTRACT_RADIUS; the same list gives the points within ``r`` (Euclidean) whenever that
    ball lies inside it (``r <= SUBTRACT_RADIUS * min(rb)``, the case of the defaults), else
    a second tree answers."""
    from scipy.spatial import cKDTree

    n = len(p)
    rb_v = _axes(rb)
    reach = SUBTRACT_RADIUS * (1.0 + 1e-9)
    nblk = -(-n // block)
    flat = np.full(nblk * block, -np.inf)
    flat[:n] = dens
    blocks = flat.reshape(nblk, block)
    bmax = blocks.max(axis=1)
    qb = p / rb_v
    tree_b = cKDTree(qb)
    tree_r = None if r <= SUBTRACT_RADIUS * float(rb_v.min()) else cKDTree(p)
    idx: list[int] = []
    pots: list[float] = []
    while True:
        b = int(bmax.argmax())
        c = b * block + int(blocks[b].argmax())
        dc = float(flat[c])
        if dc <= 0.0 or (pots and dc / pots[-1] <= t_min):   # (-inf: no candidate left)
            break
        idx.append(c)
        pots.append(dc)
        pc = p[c]
        nb = np.fromiter(tree_b.query_ball_point(qb[c], reach, return_sorted=False),
                         dtype=np.int64)
        diff = p[nb] - pc
        u = diff / rb_v
        flat[nb] -= dc * np.exp(-4.0 * (u * u).sum(axis=1))
        if tree_r is None:
            near = nb[np.sqrt((diff * diff).sum(axis=1)) <= r]
        else:
            near = np.fromiter(tree_r.query_ball_point(pc, r * (1.0 + 1e-9)), dtype=np.int64)
            near = near[np.sqrt(((p[near] - pc) ** 2).sum(axis=1)) <= r]
        flat[near] = -np.inf
        touched = np.unique(nb // block)
        bmax[touched] = blocks[touched].max(axis=1)
    return np.asarray(idx, dtype=np.int64), np.asarray(pots, dtype=np.float64)


def nearest_centre_labels(p: np.ndarray, centre_idx: np.ndarray, rb: Radius) -> np.ndarray:
    """Per point the nearest accepted centre in the rb-normalised metric, -1 beyond
    distance 1: a cKDTree of the centres (rb-normalised), ``query(k=1,
    distance_upper_bound=1, workers=-1)`` from every point. Exact ties and distances within
    rounding of 1 are decided by the tree's arithmetic, not the contract's formula (the
    formula-exact variant, a batched ball query from the centres, gave the same labels on
    the 1e6 scene and took 3.4x longer: benches/peer_alternatives.py)."""
    from scipy.spatial import cKDTree

    labels = np.full(len(p), -1, dtype=np.int64)
    if len(centre_idx) == 0:
        return labels
    qb = p / _axes(rb)
    dist, lab = cKDTree(qb[centre_idx]).query(qb, k=1, distance_upper_bound=1.0 + 1e-12,
                                              workers=-1)
    ok = dist <= 1.0
    labels[ok] = lab[ok]
    return labels


def scipy_subtractive_clustering(xyz: np.ndarray, ra: Radius = 0.02,
                                 rb: Optional[Radius] = None, t_min: float = 0.15,
                                 r: float = 0.04, cutoff: float = 1.0,
                                 dens: Optional[np.ndarray] = None) -> PeerClusters:
    """Subtractive clustering (Eqs. 5-7, the contract's loop) with NumPy and cKDTree:
    :func:`scipy_density`, :func:`subtract_loop`, :func:`nearest_centre_labels`."""
    p = _as_f64(xyz)
    n = len(p)
    ra_v = _axes(ra)
    rb_v = 1.5 * ra_v if rb is None else _axes(rb)
    if n == 0:
        return PeerClusters(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0),
                            np.zeros(0, np.int64))
    D = scipy_density(p, ra_v, cutoff) if dens is None else np.array(dens, dtype=np.float64)
    ci, pots = subtract_loop(p, D, rb_v, t_min, r)
    labels = nearest_centre_labels(p, ci, rb_v)
    return PeerClusters(p[ci].reshape(-1, 3), ci, pots, labels)


# ------------------------------------------------------------------ whole pipeline
@dataclass
class PeerDetection:
    """What the NumPy/SciPy pipeline produces (masks and labels over the input points)."""

    centers: np.ndarray
    potentials: np.ndarray
    fruit_mask: np.ndarray
    inlier_mask: np.ndarray
    labels: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


def numpy_color_filter(rgb: np.ndarray, delta: float = 30.0) -> np.ndarray:
    """Eq. 1 on the 0..255 scale (floats in [0, 1] are scaled by 255)."""
    rgb = np.asarray(rgb)
    if rgb.dtype.kind == "f":
        return (rgb[:, 0] - rgb[:, 1]) * 255.0 > delta
    return rgb[:, 0].astype(np.int16) - rgb[:, 1].astype(np.int16) > delta


def numpy_detect(xyz: np.ndarray, rgb: np.ndarray, *, delta: float = 30.0,
                 voxel_size: Optional[float] = 0.004, k: int = 16, alpha: Optional[float] = 0.6,
                 two_sided: bool = True, ra: Radius = 0.02, rb: Optional[Radius] = None,
                 t_min: float = 0.15, r: float = 0.04, cutoff: float = 1.0,
                 **_ignored: object) -> PeerDetection:
    """fruitcluster.detect's pipeline in NumPy/SciPy, in the same order: colour filter on
    the input, voxel centroids of the fruit points, outliers on the voxels, subtractive
    clustering on the inlier voxels; masks and labels mapped back to the input points."""
    import time

    t = {}
    t0 = time.perf_counter()
    p = _as_f64(xyz)
    n = len(p)
    fruit = numpy_color_filter(rgb, delta)
    fi = np.flatnonzero(fruit)
    t["color_filter"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if voxel_size:
        vg = numpy_voxel_downsample(p[fi], voxel_size)
        pts, inv = vg.xyz, vg.inverse
    else:
        pts, inv = p[fi], np.arange(len(fi))
    t["voxel"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    inl_v = (scipy_outliers(pts, k, alpha, two_sided) if alpha is not None
             else np.ones(len(pts), dtype=bool))
    t["outliers"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    vi = np.flatnonzero(inl_v)
    cl = scipy_subtractive_clustering(pts[vi], ra, rb, t_min, r, cutoff)
    t["clustering"] = time.perf_counter() - t0
    inlier = np.zeros(n, dtype=bool)
    inlier[fi] = inl_v[inv]
    lab_v = np.full(len(pts), -1, dtype=np.int64)
    lab_v[vi] = cl.labels
    labels = np.full(n, -1, dtype=np.int64)
    labels[fi] = lab_v[inv]
    return PeerDetection(cl.centers, cl.potentials, fruit, inlier, labels, t)


# ------------------------------------------------------------------ other fruit counters
def sklearn_meanshift(xyz: np.ndarray, bandwidth: float = 0.03) -> int:
    """Number of clusters found by scikit-learn MeanShift (bin seeding, all cores)."""
    from sklearn.cluster import MeanShift

    ms = MeanShift(bandwidth=bandwidth, bin_seeding=True, cluster_all=False, n_jobs=-1)
    ms.fit(_as_f64(xyz))
    return len(ms.cluster_centers_)


def sklearn_dbscan(xyz: np.ndarray, eps: float = 0.01, min_samples: int = 10) -> int:
    """Number of clusters (label -1 = noise excluded) found by scikit-learn DBSCAN."""
    from sklearn.cluster import DBSCAN

    lab = DBSCAN(eps=eps, min_samples=min_samples, n_jobs=-1).fit_predict(_as_f64(xyz))
    return int(lab.max() + 1) if len(lab) else 0


def open3d_dbscan(xyz: np.ndarray, eps: float = 0.01, min_points: int = 10) -> int:
    """Number of clusters found by Open3D ``cluster_dbscan``."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(_as_f64(xyz))
    lab = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False))
    return int(lab.max() + 1) if len(lab) else 0
