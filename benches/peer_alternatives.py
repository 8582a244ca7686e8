"""The ways of writing each stage of the NumPy/SciPy detect pipeline that were tried for the peer.

    python benches/peer_alternatives.py [--scene benches/out/scene-scenes-0-1000000.npz]
                                        [--rounds 5]

benches/peers.py's ``numpy_detect`` uses, per stage, the fastest way found here (see the
README's "The detect peer"). Each alternative computes the same thing (the script checks it
against the chosen one) and all of them run alternately, round by round (order reversed every
other round), on the stage's real input from the scene: the fruit points, their voxels, the
inlier voxels. Prints the median and the minimum of each.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import peers  # noqa: E402


def vox_argsort(p: np.ndarray, size: float) -> np.ndarray:
    """Voxel centroids with a stable argsort and the key changes instead of np.unique."""
    keys = np.floor(p / size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    order = np.argsort(packed, kind="stable")
    sk = packed[order]
    new = np.empty(len(sk), dtype=bool)
    new[0] = True
    np.not_equal(sk[1:], sk[:-1], out=new[1:])
    inv = np.empty(len(p), dtype=np.int64)
    inv[order] = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    first = order[starts]
    counts = np.diff(np.append(starts, len(sk)))
    m = len(starts)
    cent = np.empty((m, 3))
    for a in range(3):
        o = p[first, a]
        cent[:, a] = o + np.bincount(inv, weights=p[:, a] - o[inv], minlength=m) / counts
    return cent


def knn(p: np.ndarray, **tree: Any) -> np.ndarray:
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p, **tree).query(p, k=17, workers=-1)
    return d[:, 1:].mean(axis=1)


def den_rows(p: np.ndarray, ra: float) -> np.ndarray:
    """query_pairs on a default tree, differences of (n, 3) rows, einsum."""
    from scipy.spatial import cKDTree

    q = p / ra
    n = len(q)
    pr = cKDTree(q).query_pairs(1.0, output_type="ndarray")
    dq = q[pr[:, 0]] - q[pr[:, 1]]
    w = np.exp(-4.0 * np.einsum("ij,ij->i", dq, dq))
    return 1.0 + np.bincount(pr[:, 0], w, n) + np.bincount(pr[:, 1], w, n)


def den_sparse(p: np.ndarray, ra: float) -> np.ndarray:
    """sparse_distance_matrix of the tree with itself (every ordered pair, self included)."""
    from scipy.spatial import cKDTree

    q = p / ra
    t = cKDTree(q)
    s = t.sparse_distance_matrix(t, 1.0, output_type="ndarray")
    v = s["v"]
    return np.bincount(s["i"], np.exp(-4.0 * v * v), len(q))


def den_ball(p: np.ndarray, ra: float) -> np.ndarray:
    """query_ball_point(workers=-1, return_sorted=False) for every point, lists flattened."""
    from scipy.spatial import cKDTree

    q = p / ra
    n = len(q)
    nb = cKDTree(q).query_ball_point(q, 1.0, workers=-1, return_sorted=False)
    lens = np.fromiter(map(len, nb), np.int64, n)
    j = np.fromiter(itertools.chain.from_iterable(nb), np.int64, int(lens.sum()))
    i = np.repeat(np.arange(n), lens)
    dq = q[i] - q[j]
    return np.bincount(i, np.exp(-4.0 * np.einsum("ij,ij->i", dq, dq)), n)


def den_knn(p: np.ndarray, ra: float) -> np.ndarray:
    """query(k=K, distance_upper_bound=cutoff, workers=-1), K the largest neighbour count."""
    from scipy.spatial import cKDTree

    q = p / ra
    t = cKDTree(q)
    k = int(t.query_ball_point(q, 1.0, return_length=True, workers=-1).max())
    d, _ = t.query(q, k=k, distance_upper_bound=1.0 + 1e-12, workers=-1)
    return np.exp(-4.0 * d * d).sum(axis=1)


def loop_argmax_all(p: np.ndarray, D: np.ndarray, rb: float, t_min: float, r: float
                    ) -> np.ndarray:
    """The previous peer: np.argmax over all N for every candidate, discarded ones too."""
    from scipy.spatial import cKDTree

    D = D.copy()
    qb = p / rb
    tree = cKDTree(qb)
    idx: list[int] = []
    pots: list[float] = []
    while True:
        c = int(np.argmax(D))
        dc = float(D[c])
        if dc <= 0.0 or (pots and dc / pots[-1] <= t_min):
            break
        if idx and np.any(np.sqrt(((p[idx] - p[c]) ** 2).sum(axis=1)) <= r):
            D[c] = 0.0
            continue
        idx.append(c)
        pots.append(dc)
        nb = np.asarray(tree.query_ball_point(qb[c], peers.SUBTRACT_RADIUS), dtype=np.int64)
        u = (p[nb] - p[c]) / rb
        D[nb] -= dc * np.exp(-4.0 * (u * u).sum(axis=1))
    return np.asarray(idx, dtype=np.int64)


def loop_heap(p: np.ndarray, D: np.ndarray, rb: float, t_min: float, r: float
              ) -> np.ndarray:
    """Every candidate in turn (as the contract's loop), from a heap with lazy
    re-evaluation (densities only fall: a popped entry whose density fell is pushed back)."""
    from scipy.spatial import cKDTree

    D = D.copy()
    qb = p / rb
    tb, te = cKDTree(qb), cKDTree(p)
    blocked = np.zeros(len(p), dtype=bool)
    heap = list(zip((-D).tolist(), range(len(D))))
    heapq.heapify(heap)
    idx: list[int] = []
    pots: list[float] = []
    while heap:
        negv, c = heap[0]
        if -negv != D[c]:
            heapq.heapreplace(heap, (-float(D[c]), c))
            continue
        dc = float(D[c])
        if dc <= 0.0 or (pots and dc / pots[-1] <= t_min):
            break
        heapq.heappop(heap)
        if blocked[c]:
            D[c] = 0.0
            heapq.heappush(heap, (-0.0, c))
            continue
        idx.append(c)
        pots.append(dc)
        pc = p[c]
        near = np.asarray(te.query_ball_point(pc, r * (1 + 1e-9)), dtype=np.int64)
        blocked[near[np.sqrt(((p[near] - pc) ** 2).sum(axis=1)) <= r]] = True
        nb = np.asarray(tb.query_ball_point(qb[c], peers.SUBTRACT_RADIUS), dtype=np.int64)
        u = (p[nb] - pc) / rb
        D[nb] -= dc * np.exp(-4.0 * (u * u).sum(axis=1))
        heapq.heappush(heap, (-float(D[c]), c))
    return np.asarray(idx, dtype=np.int64)


def loop_flat_argmax(p: np.ndarray, D: np.ndarray, rb: float, t_min: float, r: float
                     ) -> np.ndarray:
    """Points near a centre leave the candidate set (as the peer's loop), but the next
    candidate is np.argmax over all N once per accepted centre."""
    from scipy.spatial import cKDTree

    D = D.copy()
    qb = p / rb
    tb = cKDTree(qb)
    idx: list[int] = []
    pots: list[float] = []
    while True:
        c = int(D.argmax())
        dc = float(D[c])
        if dc <= 0.0 or (pots and dc / pots[-1] <= t_min):
            break
        idx.append(c)
        pots.append(dc)
        pc = p[c]
        nb = np.fromiter(tb.query_ball_point(qb[c], peers.SUBTRACT_RADIUS * (1 + 1e-9),
                                             return_sorted=False), dtype=np.int64)
        diff = p[nb] - pc
        u = diff / rb
        D[nb] -= dc * np.exp(-4.0 * (u * u).sum(axis=1))
        D[nb[np.sqrt((diff * diff).sum(axis=1)) <= r]] = -np.inf
    return np.asarray(idx, dtype=np.int64)


def labels_ball(p: np.ndarray, ci: np.ndarray, rb: float) -> np.ndarray:
    """One batched ball query from the centres (workers=-1), the contract's formula on each
    (centre, point) pair found, a lexsort keeping each point's nearest (ties to the earlier
    centre): exact to the formula, slower than the peer's tree of centres."""
    from scipy.spatial import cKDTree

    labels = np.full(len(p), -1, dtype=np.int64)
    qb = p / rb
    lists = cKDTree(qb).query_ball_point(qb[ci], 1.0 + 1e-9, workers=-1, return_sorted=False)
    lens = np.fromiter(map(len, lists), np.int64, len(ci))
    q = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(lens.sum()))
    k = np.repeat(np.arange(len(ci)), lens)
    u = (p[ci][k] - p[q]) / rb
    e = (u * u).sum(axis=1)
    ok = np.sqrt(e) <= 1.0
    q, k, e = q[ok], k[ok], e[ok]
    o = np.lexsort((k, e, q))
    q, k = q[o], k[o]
    first = np.ones(len(q), dtype=bool)
    first[1:] = q[1:] != q[:-1]
    labels[q[first]] = k[first]
    return labels


def alternate(cands: dict[str, Callable[[], Any]], rounds: int) -> None:
    times: dict[str, list[float]] = {k: [] for k in cands}
    for r in range(rounds):
        for k in (list(cands) if r % 2 == 0 else list(cands)[::-1]):
            t = time.perf_counter()
            cands[k]()
            times[k].append(time.perf_counter() - t)
    for k, v in times.items():
        print(f"   {k:<58} median {statistics.median(v) * 1e3:8.1f} ms   min "
              f"{min(v) * 1e3:8.1f} ms", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(HERE / "out" / "scene-scenes-0-1000000.npz"))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--slow", action="store_true",
                    help="also the previous peer's loop (an argmax over all N per candidate)")
    args = ap.parse_args()
    import fruitcluster as fc
    from harness.cases import detect_params

    prm = detect_params(fc)
    ra = float(prm["ra"])
    rb = 1.5 * ra
    d = np.load(args.scene)
    xyz, rgb = d["xyz"], d["rgb"]
    fruit = peers.numpy_color_filter(rgb, prm["delta"])
    fp = np.ascontiguousarray(xyz[fruit])
    vox = peers.numpy_voxel_downsample(fp, prm["voxel_size"]).xyz
    keep = peers.scipy_outliers(vox, prm["k"], prm["alpha"], prm["two_sided"])
    x = np.ascontiguousarray(vox[keep])
    D = peers.scipy_density(x, ra, prm["cutoff"])
    ci, _ = peers.subtract_loop(x, D, rb, prm["t_min"], prm["r"])
    print(f"{len(xyz)} points, {len(fp)} fruit-coloured, {len(vox)} voxels, {len(x)} inliers, "
          f"{len(ci)} centres; {args.rounds} alternated rounds", flush=True)
    assert np.array_equal(vox_argsort(fp, prm["voxel_size"]), vox)
    for f in (den_rows, den_sparse, den_ball, den_knn):
        assert np.allclose(f(x, ra), D, rtol=1e-12), f.__name__
    for loop in (loop_heap, loop_flat_argmax):
        assert np.array_equal(loop(x, D, rb, prm["t_min"], prm["r"]), ci), loop.__name__
    lab = peers.nearest_centre_labels(x, ci, rb)
    print(f"   (labels by the contract's formula differ from the tree of centres' on "
          f"{int((labels_ball(x, ci, rb) != lab).sum())} points)")
    print("voxel centroids")
    alternate({"np.unique(return_index/inverse/counts) + bincount [peer]":
               lambda: peers.numpy_voxel_downsample(fp, prm["voxel_size"]),
               "stable argsort + key changes + bincount": lambda: vox_argsort(fp, prm["voxel_size"])},
              args.rounds)
    print("k-NN of the outlier rule (k = 16)")
    alternate({"cKDTree(leafsize=32, balanced_tree=False) [peer]":
               lambda: peers.scipy_knn_mean_distance(vox, prm["k"]),
               "cKDTree() defaults": lambda: knn(vox),
               "cKDTree(balanced_tree=False)": lambda: knn(vox, balanced_tree=False)},
              args.rounds)
    print("truncated density")
    alternate({"query_pairs, balanced_tree=False, per-axis columns [peer]":
               lambda: peers.scipy_density(x, ra, prm["cutoff"]),
               "query_pairs, default tree, (n, 3) rows + einsum": lambda: den_rows(x, ra),
               "sparse_distance_matrix(output_type='ndarray')": lambda: den_sparse(x, ra),
               "query_ball_point(workers=-1), lists flattened": lambda: den_ball(x, ra),
               "query(k=max count, distance_upper_bound, workers=-1)": lambda: den_knn(x, ra)},
              args.rounds)
    print("subtraction loop (from the same densities)")
    loops = {"near-centre points leave; block maxima [peer]":
             lambda: peers.subtract_loop(x, D, rb, prm["t_min"], prm["r"]),
             "near-centre points leave; np.argmax over N per centre":
             lambda: loop_flat_argmax(x, D, rb, prm["t_min"], prm["r"]),
             "every candidate; heap with lazy re-evaluation":
             lambda: loop_heap(x, D, rb, prm["t_min"], prm["r"])}
    if args.slow:
        loops["every candidate; np.argmax over N each (the previous peer)"] = \
            lambda: loop_argmax_all(x, D, rb, prm["t_min"], prm["r"])
    alternate(loops, args.rounds)
    print("labels")
    alternate({"cKDTree of the centres, query(k=1) from every point [peer]":
               lambda: peers.nearest_centre_labels(x, ci, rb),
               "ball query from the centres + the formula + lexsort":
               lambda: labels_ball(x, ci, rb)}, args.rounds)


if __name__ == "__main__":
    main()
