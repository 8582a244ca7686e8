"""The benchmark clouds: plant rows of exactly N points in scanner order, cached as .npz."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np


@dataclass
class Scene:
    """A coloured cloud: xyz (N, 3) float64 metres, rgb (N, 3) uint8, fruit ground truth."""

    xyz: np.ndarray
    rgb: np.ndarray
    gt_centers: np.ndarray
    gt_radii: np.ndarray
    source: str
    pairs: float = float("nan")    # unordered pairs within the density cutoff (estimate)


def estimate_pairs(xyz: np.ndarray, ra: Any, cutoff: float, sample: int = 2000,
                   seed: int = 0) -> float:
    """Unordered pairs within the ra-normalised cutoff, from a random sample of points."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n < 2:
        return 0.0
    q = xyz / np.broadcast_to(np.asarray(ra, dtype=np.float64), (3,))
    idx = np.random.default_rng(seed).choice(n, size=min(sample, n), replace=False)
    cnt = cKDTree(q).query_ball_point(q[idx], cutoff, return_length=True, workers=-1)
    return n * (float(np.mean(cnt)) - 1.0) / 2.0


def pair_bytes(sc: Scene) -> float:
    """Memory of a (pairs, 2) int64 pair list for this scene (inf when unknown)."""
    return 16.0 * sc.pairs if math.isfinite(sc.pairs) else float("inf")


#: Points per plant in the fallback scene: keeps the surface density (~3e5 points/m^2,
#: ~1.8 mm spacing, a few hundred neighbours within ra = 2 cm) the same at every N, so the
#: scene grows in extent with N as a greenhouse row does.
POINTS_PER_PLANT = 120_000


def _rotations(rng: np.random.Generator, m: int) -> np.ndarray:
    """m random rotation matrices (m, 3, 3) from normalised quaternions."""
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def fallback_scene(n: int, seed: int = 0) -> Scene:
    """A plant row seen by a camera at z = 0 looking along +z (z depth, y down, x along the
    row): per plant 4 sweet peppers (visible hemispheres, r 3.5-5 cm) and 30 elliptic
    leaves, 1 mm noise, 1 % uniform outliers; points in scanner order (frames of 0.5 m
    along x, raster rows of 2 mm in y inside a frame)."""
    rng = np.random.default_rng(seed)
    plants = max(1, round(n / POINTS_PER_PLANT))
    nf, nl = 4 * plants, 30 * plants
    px = 0.45 * np.repeat(np.arange(plants), 4)
    fc = np.column_stack([px + rng.uniform(-0.12, 0.12, nf), rng.uniform(0.2, 1.0, nf),
                          rng.uniform(0.9, 1.1, nf)])
    fr = rng.uniform(0.035, 0.05, nf)
    lx = 0.45 * np.repeat(np.arange(plants), 30)
    lc = np.column_stack([lx + rng.uniform(-0.2, 0.2, nl), rng.uniform(0.0, 1.2, nl),
                          rng.uniform(0.85, 1.25, nl)])
    la, lb = rng.uniform(0.03, 0.06, nl), rng.uniform(0.06, 0.1, nl)
    rot = _rotations(rng, nl)
    area = np.concatenate([2 * np.pi * fr ** 2, np.pi * la * lb])
    n_out = n // 100
    counts = rng.multinomial(n - n_out, area / area.sum())
    cf, cl = counts[:nf], counts[nf:]
    # fruit: directions on the hemisphere facing the camera
    fi = np.repeat(np.arange(nf), cf)
    d = rng.normal(size=(len(fi), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = -np.abs(d[:, 2])
    fruit = fc[fi] + d * (fr[fi] + rng.normal(0, 0.001, len(fi)))[:, None]
    # leaves: uniform in an ellipse, rotated, noisy along the normal
    li = np.repeat(np.arange(nl), cl)
    rad, ang = np.sqrt(rng.random(len(li))), rng.uniform(0, 2 * np.pi, len(li))
    loc = np.column_stack([la[li] * rad * np.cos(ang), lb[li] * rad * np.sin(ang),
                           rng.normal(0, 0.001, len(li))])
    leaf = lc[li] + np.einsum("nij,nj->ni", rot[li], loc)
    lo = np.minimum(fruit.min(0), leaf.min(0))
    hi = np.maximum(fruit.max(0), leaf.max(0))
    outl = lo + rng.random((n_out, 3)) * (hi - lo)
    xyz = np.concatenate([fruit, leaf, outl])

    def colours(m: int, mean: tuple, sd: tuple) -> np.ndarray:
        return np.clip(rng.normal(mean, sd, (m, 3)), 0, 255).astype(np.uint8)

    rgb = np.concatenate([colours(len(fruit), (190, 35, 30), (20, 12, 10)),
                          colours(len(leaf), (60, 130, 50), (15, 20, 15)),
                          rng.integers(0, 256, (n_out, 3)).astype(np.uint8)])
    order = np.lexsort((xyz[:, 0], np.floor(xyz[:, 1] / 0.002), np.floor(xyz[:, 0] / 0.5)))
    return Scene(np.ascontiguousarray(xyz[order]), np.ascontiguousarray(rgb[order]), fc, fr,
                 "benches/run.py fallback_scene")


#: Points per plant of fruitcluster.scenes.make_scene at its defaults (measured: ~9.5e4).
SCENES_POINTS_PER_PLANT = 90_000


def raster_order(xyz: np.ndarray, up: int, frame_len: float = 0.5, row: float = 0.002
                 ) -> np.ndarray:
    """Scanner-like order: frames of frame_len m along x, rows of `row` m along the up
    axis inside a frame, x within a row (as a camera sweeping the row delivers points)."""
    x = xyz[:, 0]
    return np.lexsort((x, np.floor(xyz[:, up] / row), np.floor(x / frame_len)))


def scenes_scene(n: int, seed: int = 0) -> Scene:
    """n points of a plant row from fruitcluster.scenes.make_scene (map frame, defaults):
    ceil(n / SCENES_POINTS_PER_PLANT) plants (a plant is ~1-4 s to make), a random subset
    of exactly n points (so the surface density stays within 2x of the generator's above
    one plant's worth), put in raster_order."""
    from fruitcluster import scenes

    plants = max(1, math.ceil(n / SCENES_POINTS_PER_PLANT))
    while True:
        s = scenes.make_scene(seed=seed, n_plants=plants)
        if len(s) >= n:
            break
        plants = math.ceil(plants * 1.1 * n / len(s))
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(len(s), size=n, replace=False)) if len(s) > n else \
        np.arange(n)
    xyz, rgb = s.xyz[keep], s.rgb[keep]
    order = raster_order(xyz, up=2)
    return Scene(np.ascontiguousarray(xyz[order]), np.ascontiguousarray(rgb[order]),
                 s.gt_centers, s.gt_radii,
                 f"fruitcluster.scenes.make_scene(seed={seed}, n_plants={plants}): "
                 f"{len(s)} points, {n} kept at random, raster order")


def make_scene(n: int, seed: int = 0, source: str = "auto",
               cache_dir: Optional[Path] = None) -> Scene:
    """The benchmark cloud of exactly n points, cached as cache_dir/scene-<source>-<n>.npz.

    source "scenes" = scenes_scene, "fallback" = fallback_scene, "auto" = scenes if the
    module imports, else fallback."""
    if source == "auto":
        try:
            import fruitcluster.scenes  # noqa: F401

            source = "scenes"
        except ImportError:
            source = "fallback"
    path = cache_dir / f"scene-{source}-{seed}-{n}.npz" if cache_dir else None
    if path is not None and path.exists():
        d = np.load(path, allow_pickle=False)
        return Scene(d["xyz"], d["rgb"], d["gt_centers"], d["gt_radii"], str(d["source"]))
    sc = scenes_scene(n, seed) if source == "scenes" else fallback_scene(n, seed)
    if path is not None:
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, xyz=sc.xyz, rgb=sc.rgb, gt_centers=sc.gt_centers,
                 gt_radii=sc.gt_radii, source=np.array(sc.source))
        tmp.replace(path)
    return sc
