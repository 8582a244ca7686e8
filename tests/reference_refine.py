"""The NumPy refinement stage as first written (fruitcluster 0.1, before the Rust port): the
reference the Rust `refine` is checked against (tests/test_refine_reference.py).

Kept verbatim apart from the imports: the per-step semantics (merge order, fragment
absorption order, tie-breaks) are what the Rust port reproduces. Slow (Python loops over
groups, restarts after every absorption); only for test-sized scenes. Changed since, with
the Rust: segments are adjacent when two of their points lie within adjacency_distance
(exact distances; first: points in the same or neighbouring cells of that size).
"""

from __future__ import annotations

import heapq
from typing import Any, Optional

import numpy as np

from fruitcluster.refine import Refined, SphereFit, fit_sphere

_BAD = SphereFit(np.full(3, np.nan), float("nan"), float("inf"), 0.0, 0, False)


def _nearest(points: np.ndarray, sites: np.ndarray, max_dist: float,
             dist_fn: Any = None, reach: Optional[float] = None) -> tuple[np.ndarray, np.ndarray]:
    """Index (M,) of the nearest site to each point (-1 beyond ``max_dist``) and the distance.

    ``dist_fn(points_chunk, sites_subset_idx) -> (m, s)`` may replace the Euclidean distance
    (sites farther than ``reach``, default ``max_dist``, from a point are never considered).
    Work is split into spatial tiles so memory stays O(points) even for many sites.
    """
    reach = max_dist if reach is None else reach
    m = points.shape[0]
    best = np.full(m, -1, np.int64)
    bestd = np.full(m, np.inf)
    if m == 0 or sites.shape[0] == 0:
        return best, bestd
    tile = max(4 * reach, 0.25)
    key = np.floor(points / tile).astype(np.int64)
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, np.any(ks[1:] != ks[:-1], axis=1), True])
    for a, b in zip(starts[:-1], starts[1:]):
        idx = order[a:b]
        lo = ks[a] * tile - reach
        hi = (ks[a] + 1) * tile + reach
        cand = np.flatnonzero(np.all((sites >= lo) & (sites <= hi), axis=1))
        if cand.size == 0:
            continue
        if dist_fn is None:
            d = np.sqrt(((points[idx, None, :] - sites[None, cand, :]) ** 2).sum(axis=2))
        else:
            d = dist_fn(points[idx], cand)
        j = np.argmin(d, axis=1)
        dj = d[np.arange(idx.size), j]
        hit = dj <= max_dist
        best[idx[hit]] = cand[j[hit]]
        bestd[idx[hit]] = dj[hit]
    return best, bestd


def _plane_rms(xyz: np.ndarray) -> float:
    """RMS distance (metres) of points (n, 3) to their least-squares plane."""
    q = xyz - xyz.mean(axis=0)
    return float(np.sqrt(max(np.linalg.eigvalsh(q.T @ q / max(q.shape[0], 1))[0], 0.0)))


def _adjacent_pairs(points: np.ndarray, labels: np.ndarray, h: float) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b, of labels >= 0 with some point of a within distance h (metres) of
    some point of b (exact; cells of size h only gather the candidate point pairs)."""
    ok = np.flatnonzero(labels >= 0)
    if ok.size == 0:
        return set()
    cell = np.floor(points[ok] / h).astype(np.int64)
    cell -= cell.min(axis=0) - 1
    dims = cell.max(axis=0) + 2
    lin = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(lin, kind="stable")
    kc, pid = lin[order], ok[order]
    lab = labels[pid]
    nl = int(lab.max()) + 1
    found: list[np.ndarray] = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                off = (dx * dims[1] + dy) * dims[2] + dz
                if off < 0:
                    continue
                lo = np.searchsorted(kc, kc + off, side="left")
                hi = np.searchsorted(kc, kc + off, side="right")
                has = hi > lo
                if not np.any(has):
                    continue
                count = (hi - lo)[has]
                src = np.repeat(np.flatnonzero(has), count)
                # the ranges lo..hi of every source, concatenated without a Python loop
                first = np.repeat(lo[has] - np.cumsum(count) + count, count)
                dst = first + np.arange(int(count.sum()))
                la, lb = lab[src], lab[dst]
                diff = la != lb
                src, dst, la, lb = src[diff], dst[diff], la[diff], lb[diff]
                d = points[pid[src]] - points[pid[dst]]
                near = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]) <= h
                found.append(np.minimum(la, lb)[near] * nl + np.maximum(la, lb)[near])
    if not found:
        return set()
    pairs = np.unique(np.concatenate(found))
    return {(int(a), int(b)) for a, b in zip((pairs // nl).tolist(), (pairs % nl).tolist())}


def _cells(p: np.ndarray) -> list[np.ndarray]:
    """Sort keys of the points' cells of the 4 mm grid (as rust/core/src/refine/mod.rs
    `canonical_order`): z, y, x cell indices (np.lexsort's order of keys: x primary)."""
    return [np.floor(p[:, a] / 0.004).astype(np.int64) for a in (2, 1, 0)]


def refine_detections(xyz: np.ndarray, clusters: Any = None, *, centers: Optional[np.ndarray] = None,
                      potentials: Optional[np.ndarray] = None, r_min: float = 0.015, r_max: float = 0.075,
                      radius_prior: float = 0.04, prior_weight: float = 0.02, assign_radius: float = 0.06,
                      inlier_tol: float = 0.25, merge_fraction: float = 0.8, accept_fraction: float = 0.6,
                      min_points: int = 12, reassign: int = 2, adjacency_distance: float = 0.015,
                          duplicate_distance: float = 0.5, merge_rms_ratio: float = 1.6,
                      absorb_fraction: float = 0.6, accept_rms: float = 0.006,
                      rgb: Optional[np.ndarray] = None, min_redness: float = 0.0,
                      min_red_ratio: float = 0.0, flat_ratio: float = 0.8, merge_max_rms: float = 0.0045) -> Refined:
    """The NumPy refinement; arguments and result as fruitcluster.refine.refine_detections."""
    p = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64)).reshape(-1, 3)
    # the points in canonical order (by 4 mm cell, then x, y, z, redness, red share, then
    # index: the result does not depend on the input order), the labels mapped back at the end
    col_in = None if rgb is None else np.asarray(rgb, dtype=np.float64)
    keys = [p[:, 2], p[:, 1], p[:, 0]] + _cells(p)
    if col_in is not None and col_in.shape == (p.shape[0], 3):
        red_in = col_in[:, 0] - col_in[:, 1]
        keys = [red_in / np.maximum(col_in[:, 0], 1.0), red_in] + keys
        canon = np.lexsort(keys)
        rgb = col_in[canon]
    else:
        canon = np.lexsort(keys)
    p = np.ascontiguousarray(p[canon])
    if clusters is not None:
        centers = np.asarray(clusters.centers, np.float64)
        potentials = np.asarray(clusters.potentials, np.float64)
    centers = np.zeros((0, 3)) if centers is None else np.asarray(centers, np.float64).reshape(-1, 3)
    potentials = np.ones(centers.shape[0]) if potentials is None else np.asarray(potentials, np.float64)
    n_c, m = centers.shape[0], p.shape[0]
    fit_kw: dict[str, Any] = dict(radius_prior=radius_prior, prior_weight=prior_weight)
    redness = red_ratio = None
    if rgb is not None:
        col = np.asarray(rgb, dtype=np.float64)
        if col.shape != (m, 3):
            raise ValueError(f"rgb must have shape ({m}, 3) to match xyz, got {col.shape}")
        redness = col[:, 0] - col[:, 1]
        red_ratio = redness / np.maximum(col[:, 0], 1.0)  # the red share (R - G) / R

    def empty() -> Refined:
        z3, z = np.zeros((0, 3)), np.zeros(0)
        return Refined(z3, z, z3, z, np.zeros(0, np.int64), z, z, np.full(n_c, -1, np.int64),
                       np.full(m, -1, np.int64))

    if n_c == 0 or m == 0:
        return empty()

    seg, _ = _nearest(p, centers, assign_radius)
    members: dict[int, np.ndarray] = {}
    order = np.argsort(seg, kind="stable")
    ss = seg[order]
    bounds = np.flatnonzero(np.r_[True, ss[1:] != ss[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if ss[a] >= 0:
            members[int(ss[a])] = order[a:b]
    # groups: id -> (cluster ids, point indices, fit)
    groups: dict[int, tuple[list[int], np.ndarray, SphereFit]] = {}
    for cid, idx in members.items():
        groups[cid] = ([cid], idx, fit_sphere(p[idx], **fit_kw))

    def on_sphere(idx: np.ndarray, fit: SphereFit) -> float:
        e = np.abs(np.sqrt(((p[idx] - fit.center) ** 2).sum(axis=1)) - fit.radius)
        return float(np.mean(e <= inlier_tol * fit.radius))

    def try_merge(i: int, j: int) -> Optional[tuple[float, SphereFit]]:
        _, ia, _ = groups[i]
        _, ib, _ = groups[j]
        union = np.concatenate([ia, ib])
        fit = fit_sphere(p[union], max_points=400, **fit_kw)
        if not fit.ok or not (r_min <= fit.radius <= r_max):
            return None
        fa, fb = on_sphere(ia, fit), on_sphere(ib, fit)
        if min(fa, fb) < merge_fraction:
            return None
        own = [f.rms for f in (groups[i][2], groups[j][2]) if f.ok]
        if own and fit.rms > merge_rms_ratio * max(max(own), 0.0015):
            return None
        if fit.rms > merge_max_rms:
            return None  # never merge into a group that would then be rejected
        return fit.rms, fit

    # segments touch when two of their points come within adjacency_distance
    adjacency: dict[int, set[int]] = {g: set() for g in groups}
    for a, b in _adjacent_pairs(p, seg, adjacency_distance):
        if a in adjacency and b in adjacency:
            adjacency[a].add(b)
            adjacency[b].add(a)

    def neighbours(i: int) -> list[int]:
        return sorted(adjacency[i])

    # Greedy merging, best fit first: candidate merges in a heap, each entry stamped with the
    # versions of its two groups; an entry whose group has changed since is stale and skipped.
    version: dict[int, int] = {g: 0 for g in groups}
    heap: list[tuple[float, int, int, int, int, int, SphereFit]] = []
    pushed = 0

    def push(a: int, b: int) -> None:
        nonlocal pushed
        found = try_merge(a, b)
        if found is not None:
            heapq.heappush(heap, (found[0], a, b, version[a], version[b], pushed, found[1]))
            pushed += 1

    for i in list(groups):
        for j in neighbours(i):
            if i < j:
                push(i, j)
    while heap:
        _, i, j, vi, vj, _, fit = heapq.heappop(heap)
        if i not in groups or j not in groups or version[i] != vi or version[j] != vj:
            continue
        ids = groups[i][0] + groups[j][0]
        idx = np.concatenate([groups[i][1], groups[j][1]])
        del groups[j]
        groups[i] = (ids, idx, fit)
        version[i] += 1
        adjacency[i] = (adjacency[i] | adjacency.pop(j)) - {i, j}
        for nb in adjacency[i]:
            adjacency[nb].discard(j)
            adjacency[nb].add(i)
        for nb in neighbours(i):
            push(min(i, nb), max(i, nb))

    keys = sorted(groups)
    # re-assignment: each point to the fruit sphere it fits best (geometric residual)
    for _ in range(max(0, reassign)):
        fits = [groups[k][2] for k in keys]
        good = [i for i, f in enumerate(fits) if f.ok and r_min <= f.radius <= r_max]
        if not good:
            break
        cen = np.array([fits[i].center for i in good])
        rad = np.array([fits[i].radius for i in good])

        def resid(pts: np.ndarray, cand: np.ndarray) -> np.ndarray:
            d = np.sqrt(((pts[:, None, :] - cen[None, cand, :]) ** 2).sum(axis=2))
            return np.abs(d - rad[None, cand])

        near, _ = _nearest(p, cen, float(inlier_tol * r_max), dist_fn=resid,
                           reach=float((1 + inlier_tol) * r_max))
        new_groups: dict[int, tuple[list[int], np.ndarray, SphereFit]] = {}
        for gi, k in enumerate(keys):
            ids, idx, fit = groups[k]
            if gi in good:
                own = np.flatnonzero(near == good.index(gi))
                if own.size >= 4:
                    new_groups[k] = (ids, own, fit_sphere(p[own], **fit_kw))
                    continue
            # not a valid sphere: keep its points that no sphere claimed
            rest = idx[near[idx] < 0]
            new_groups[k] = (ids, rest, fit_sphere(p[rest], **fit_kw) if rest.size >= 4 else _BAD)
        groups = {k: v for k, v in new_groups.items() if v[1].size > 0}
        keys = sorted(groups)

    # fragments: a smaller group whose points lie mostly inside / on bigger valid spheres (one
    # or several: edges between touching fruits, flying pixels) is split among them
    changed = True
    while changed:
        changed = False
        valid = [k for k in keys if groups[k][2].ok and r_min <= groups[k][2].radius <= r_max]
        for kb in sorted(keys, key=lambda k: groups[k][1].size):
            ib = groups[kb][1]
            bigger = [k for k in valid if k != kb and groups[k][1].size > ib.size]
            if not bigger or ib.size == 0:
                continue
            cen = np.array([groups[k][2].center for k in bigger])
            rad = np.array([groups[k][2].radius for k in bigger])
            rel = np.sqrt(((p[ib][:, None, :] - cen[None, :, :]) ** 2).sum(axis=2)) / rad[None, :]
            owner = np.argmin(rel, axis=1)
            covered = rel[np.arange(ib.size), owner] <= 1 + inlier_tol
            if np.mean(covered) < absorb_fraction:
                continue
            for o in np.unique(owner[covered]):
                ka = bigger[int(o)]
                take = ib[covered & (owner == o)]
                ids = groups[ka][0] + (groups[kb][0] if o == owner[covered][0] else [])
                idx = np.concatenate([groups[ka][1], take])
                groups[ka] = (ids, idx, fit_sphere(p[idx], init=groups[ka][2], **fit_kw))
            del groups[kb]
            keys.remove(kb)
            changed = True
            break

    # duplicates: valid spheres whose centres nearly coincide describe one fruit
    while True:
        valid = [k for k in keys if groups[k][2].ok and r_min <= groups[k][2].radius <= r_max]
        if len(valid) < 2:
            break
        cen = np.array([groups[k][2].center for k in valid])
        rad = np.array([groups[k][2].radius for k in valid])
        d = np.sqrt(((cen[:, None, :] - cen[None, :, :]) ** 2).sum(axis=2))
        lim = duplicate_distance * np.minimum(rad[:, None], rad[None, :])
        np.fill_diagonal(d, np.inf)
        close = np.argwhere(d <= lim)
        if close.size == 0:
            break
        a, b = close[np.argmin(d[close[:, 0], close[:, 1]])]
        ka, kb = valid[a], valid[b]
        ids = groups[ka][0] + groups[kb][0]
        idx = np.concatenate([groups[ka][1], groups[kb][1]])
        groups[ka] = (ids, idx, fit_sphere(p[idx], **fit_kw))
        del groups[kb]
        keys.remove(kb)

    out_c: list[np.ndarray] = []
    out_pc: list[np.ndarray] = []
    out_r: list[float] = []
    out_pot: list[float] = []
    out_n: list[int] = []
    out_rms: list[float] = []
    out_frac: list[float] = []
    out_red: list[float] = []
    group_of = np.full(n_c, -1, np.int64)
    labels = np.full(m, -1, np.int64)
    for k in keys:
        ids, idx, fit = groups[k]
        if idx.size < min_points or not fit.ok or not (r_min <= fit.radius <= r_max):
            continue
        frac = on_sphere(idx, fit)
        if frac < accept_fraction or fit.rms > accept_rms:
            continue
        if flat_ratio > 0 and _plane_rms(p[idx]) < flat_ratio * fit.rms:
            continue  # a plane explains the points better than the sphere: not a fruit
        red = float(np.mean(redness[idx])) if redness is not None else float("nan")
        if redness is not None and red < min_redness:
            continue
        if red_ratio is not None and min_red_ratio > 0 and np.mean(red_ratio[idx]) < min_red_ratio:
            continue
        det = len(out_c)
        lead = ids[int(np.argmax(potentials[ids]))]
        out_c.append(fit.center)
        out_r.append(fit.radius)
        out_pc.append(centers[lead])
        out_pot.append(potentials[lead])
        out_n.append(idx.size)
        out_rms.append(fit.rms)
        out_frac.append(frac)
        out_red.append(red)
        group_of[ids] = det
        labels[idx] = det
    if not out_c:
        return empty()
    # order detections by potential (strongest first), like the clustering
    perm = np.argsort(-np.array(out_pot), kind="stable")
    inv = np.empty_like(perm)
    inv[perm] = np.arange(perm.size)
    group_of = np.where(group_of >= 0, inv[np.maximum(group_of, 0)], -1)
    labels = np.where(labels >= 0, inv[np.maximum(labels, 0)], -1)
    back = np.empty_like(labels)
    back[canon] = labels
    labels = back
    return Refined(
        centers=np.array(out_c)[perm], radii=np.array(out_r)[perm], paper_centers=np.array(out_pc)[perm],
        potentials=np.array(out_pot)[perm], n_points=np.array(out_n, np.int64)[perm],
        rms=np.array(out_rms)[perm], inlier_fraction=np.array(out_frac)[perm],
        group=group_of, labels=labels,
        redness=np.array(out_red)[perm] if redness is not None else None,
    )
