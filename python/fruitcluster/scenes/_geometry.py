"""Surface-sampling helpers shared by the plant and fruit models (metres, NumPy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

@dataclass
class _Samples:
    """Dense surface samples of one plant (M samples)."""

    xyz: np.ndarray      # (M, 3) float64, map frame
    normal: np.ndarray   # (M, 3) float32 unit
    albedo: np.ndarray   # (M, 3) float32 in 0..255
    part: np.ndarray     # (M,) int8
    fruit: np.ndarray    # (M,) int64 global fruit index or -1 (any fruit, green included)
    gloss: np.ndarray    # (M,) float32 specular weight


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (n, 3) perpendicular to unit d (n, 3) and to each other."""
    ref = np.where(np.abs(d[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    a = _unit(np.cross(d, ref))
    return a, np.cross(d, a)


def _counts(rng: np.random.Generator, areas: np.ndarray, spacing: float) -> np.ndarray:
    """Samples per surface for a target spacing (metres), Poisson-rounded, at least 1."""
    lam = np.maximum(areas, 0.0) / spacing**2
    return np.maximum(rng.poisson(lam), 1).astype(np.int64)


def _cylinders(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, radius: np.ndarray,
               spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample the side surfaces of S cylinders from a (S, 3) to b (S, 3), radius (S,).

    Returns points (M, 3), unit normals (M, 3) and the cylinder index (M,).
    """
    axis = b - a
    length = np.linalg.norm(axis, axis=1)
    d = axis / np.maximum(length, 1e-12)[:, None]
    n = _counts(rng, 2 * np.pi * radius * length, spacing)
    idx = np.repeat(np.arange(a.shape[0]), n)
    u, v = _perp_basis(d)
    t = rng.random(idx.size)
    ang = rng.random(idx.size) * 2 * np.pi
    normal = np.cos(ang)[:, None] * u[idx] + np.sin(ang)[:, None] * v[idx]
    pts = a[idx] + t[:, None] * axis[idx] + radius[idx, None] * normal
    return pts, normal, idx


def _colour_noise(rng: np.random.Generator, base: np.ndarray, sd: float) -> np.ndarray:
    return np.clip(base + rng.normal(0.0, sd, base.shape), 0, 255).astype(np.float32)


def _leaf_palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """Per-leaf base colours (n, 3): mostly green, some yellowish, a few brownish."""
    kind = rng.choice(3, size=n, p=[0.78, 0.13, 0.09])
    green = np.column_stack([rng.uniform(35, 95, n), rng.uniform(95, 165, n), rng.uniform(25, 75, n)])
    yellow = np.column_stack([rng.uniform(150, 195, n), rng.uniform(145, 190, n), rng.uniform(40, 90, n)])
    yellow[:, 1] = yellow[:, 0] - rng.uniform(-12, 18, n)
    brown = np.column_stack([rng.uniform(110, 160, n), np.zeros(n), rng.uniform(35, 65, n)])
    brown[:, 1] = brown[:, 0] - rng.uniform(8, 34, n)
    return np.where(kind[:, None] == 0, green, np.where(kind[:, None] == 1, yellow, brown))


def _calliper_widths(xy: np.ndarray, fi: np.ndarray, n_f: int, n_dir: int = 36) -> np.ndarray:
    """Largest calliper diameter (n_f,) of each fruit's cross-section coordinates xy (M, 2)
    (the extent over ``n_dir`` directions in the plane across the main axis)."""
    out = np.zeros(n_f)
    if fi.size == 0:
        return out
    ang = np.arange(n_dir) * (np.pi / n_dir)
    proj = xy @ np.vstack([np.cos(ang), np.sin(ang)])  # (M, n_dir)
    hi = np.full((n_f, n_dir), -np.inf)
    lo = np.full((n_f, n_dir), np.inf)
    np.maximum.at(hi, fi, proj)
    np.minimum.at(lo, fi, proj)
    ext = np.where(np.isfinite(hi), hi - lo, 0.0)
    return ext.max(axis=1)


def _extent(v: np.ndarray, fi: np.ndarray, n_f: int) -> np.ndarray:
    """max - min (n_f,) of the values v (M,) of each fruit."""
    hi = np.full(n_f, -np.inf)
    lo = np.full(n_f, np.inf)
    np.maximum.at(hi, fi, v)
    np.minimum.at(lo, fi, v)
    return np.where(np.isfinite(hi), hi - lo, 0.0)


def _touch_groups(xyz: np.ndarray, fi: np.ndarray, n_f: int, cell: float = 0.002) -> np.ndarray:
    """Touching-group id (n_f,) int64: fruits with surface samples in the same or neighbouring
    cells of a ``cell``-metre grid (so surely touching within ``cell``, never more than
    ``2 sqrt(3) cell`` apart) share the id, transitively (the smallest fruit index of the group)."""
    parent = np.arange(n_f)
    if n_f < 2 or fi.size == 0:
        return parent.astype(np.int64)
    key = np.floor(xyz / cell).astype(np.int64)
    key -= key.min(axis=0) - 1
    dims = key.max(axis=0) + 2
    lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    pair = np.unique(lin * n_f + fi)
    ulin, ufi = pair // n_f, pair % n_f  # sorted by cell
    found = []
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            for c in (0, 1):
                if c == 0 and (a, b) < (0, 0):
                    continue  # half of the neighbourhood: the other half finds the same pairs
                q = ulin + (a * dims[1] + b) * dims[2] + c
                lo = np.searchsorted(ulin, q, side="left")
                hi = np.searchsorted(ulin, q, side="right")
                cnt = hi - lo
                src = np.repeat(np.arange(ulin.size), cnt)
                start = np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
                dst = start + np.arange(src.size)
                fa, fb = ufi[src], ufi[dst]
                keep = fa != fb
                found.append(np.stack([np.minimum(fa, fb)[keep], np.maximum(fa, fb)[keep]], axis=1))
    edges = np.unique(np.concatenate(found), axis=0)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    for i, j in edges.tolist():
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return np.array([root(i) for i in range(n_f)], np.int64)
