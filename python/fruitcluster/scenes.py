"""Seeded synthetic greenhouse scans of sweet-pepper plants, with ground truth.

The generator builds each plant as densely sampled surfaces (stem, branches, many leaves with
natural colour variation including yellowish and brownish ones, lobed irregular bell peppers in
touching groups with green stalks, and a white-wrapped grow slab on a floor), then simulates a
multi-view RGB-D scan from one side of the row:

* every view is a pinhole camera (640 x 480 pixels at ``resolution=1``, 60 degrees vertical
  field of view) placed about ``camera_distance`` metres in front of the row;
* visibility is a z-buffer per view (a coarse 2 x 2-pixel depth buffer for the occlusion test,
  then the nearest visible surface sample per pixel);
* each pixel's depth gets Gaussian noise along its ray (sigma growing with depth, as for
  consumer RGB-D sensors), each view a small registration error, its own brightness and white
  balance, and the surface colour Lambert shading plus specular highlights on the glossy fruit;
* flying pixels are put between foreground and background at depth edges, and sparse outliers
  with random colours are scattered in each view's frustum;
* all views are fused and voxel down-sampled (centroid, mean colour, majority label per voxel).

Ground truth: per point the target fruit it was measured on (``fruit_id``, -1 otherwise) and a
``part`` code (see ``PART_NAMES``); per fruit the true centre, bounding radius, mean radius, long
axis, colour class, target flag (ripe red or bicolour, as the paper counts) and visible fraction
(the share of its camera-facing surface seen by at least one view; a fruit with visible fraction
below 0.5 is "occluded > 50 %" in the paper's Table 1).

Scenes come in a map frame (z up, the row along x, cameras at negative y looking +y) or a camera
frame (the reference camera of the row: x right, y down, z depth; it is pitched, so no axis is
exactly vertical). All coordinates are metres. Everything is vectorised NumPy; a plant costs
a few seconds, memory stays bounded for rows of many plants (they are scanned one at a time
with their neighbours as occluders), so 1e4 to 1e7 points are a matter of ``n_plants``,
``resolution`` and ``voxel_size``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

__all__ = [
    "Fruits", "Scene", "make_scene", "default_scene", "save_scene", "load_scene",
    "validation_scenes", "PART_NAMES", "KIND_NAMES", "MIN_VISIBLE",
]

PART_NAMES = ("stem", "leaf", "fruit", "peduncle", "background", "outlier", "flying")
STEM, LEAF, FRUIT, PEDUNCLE, BACKGROUND, OUTLIER, FLYING = range(7)
KIND_NAMES = ("red", "bicolour", "green")
RED, BICOLOUR, GREEN = range(3)
#: A target fruit counts as ground truth when at least this share of its camera-facing
#: surface is seen ("at least partially visible", as the paper counts).
MIN_VISIBLE = 0.0
#: ... and it left at least this many points in the down-sampled scan.
MIN_POINTS = 10

_BASE_W, _BASE_H, _VFOV_DEG = 640, 480, 60.0


@dataclass(frozen=True)
class Fruits:
    """Ground truth of every fruit in a scene (F fruits; lengths in metres).

    ``centers`` (F, 3) true centres; ``radii`` (F,) bounding radii (largest distance from the
    centre to the fruit surface: the radius the counting rule uses); ``mean_radii`` (F,) mean
    surface distance; ``axes`` (F, 3) unit long axes (base to stalk); ``kind`` (F,) int64 index
    into ``KIND_NAMES``; ``target`` (F,) bool (ripe red or bicolour); ``visible_fraction`` (F,)
    in [0, 1]; ``n_points`` (F,) int64 points of the fruit in the scan; ``plant`` (F,) int64.
    """

    centers: np.ndarray
    radii: np.ndarray
    mean_radii: np.ndarray
    axes: np.ndarray
    kind: np.ndarray
    target: np.ndarray
    visible_fraction: np.ndarray
    n_points: np.ndarray
    plant: np.ndarray

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def to_dict(self) -> dict[str, list]:
        """JSON-able lists."""
        return {name: getattr(self, name).tolist() for name in self.__dataclass_fields__}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Fruits":
        """Inverse of ``to_dict``."""
        def arr(name: str, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
            return np.asarray(d[name], dtype=dtype).reshape(shape)
        n = len(d["radii"])
        return Fruits(
            centers=arr("centers", np.float64, (n, 3)), radii=arr("radii", np.float64, (n,)),
            mean_radii=arr("mean_radii", np.float64, (n,)), axes=arr("axes", np.float64, (n, 3)),
            kind=arr("kind", np.int64, (n,)), target=arr("target", bool, (n,)),
            visible_fraction=arr("visible_fraction", np.float64, (n,)),
            n_points=arr("n_points", np.int64, (n,)), plant=arr("plant", np.int64, (n,)),
        )


@dataclass
class Scene:
    """A scanned scene with ground truth.

    ``xyz`` (N, 3) float64 metres; ``rgb`` (N, 3) uint8; ``fruit_id`` (N,) int64 index into
    ``fruits`` of the target fruit the point was measured on (-1 otherwise: leaves, green
    fruit, outliers, flying pixels ...); ``part`` (N,) int64 index into ``PART_NAMES``;
    ``fruits`` the per-fruit ground truth (in the same frame as ``xyz``); ``frame`` "map" or
    "camera"; ``to_map`` (4, 4) the rigid transform from this frame to the map frame;
    ``cameras`` (V, 4, 4) the poses of the scan views, camera to *this scene's* frame (camera
    axes x right, y down, z forward); ``params`` the generator's arguments.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    fruit_id: np.ndarray
    part: np.ndarray
    fruits: Fruits
    frame: str
    to_map: np.ndarray
    cameras: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def gt_mask(self, min_visible: float = MIN_VISIBLE, min_points: int = MIN_POINTS) -> np.ndarray:
        """Fruits the evaluation counts (F,) bool: targets at least partially visible."""
        f = self.fruits
        return f.target & (f.visible_fraction >= min_visible) & (f.n_points >= min_points)

    @property
    def gt_centers(self) -> np.ndarray:
        """(G, 3) centres of the counted fruits, metres."""
        return self.fruits.centers[self.gt_mask()]

    @property
    def gt_radii(self) -> np.ndarray:
        """(G,) bounding radii of the counted fruits, metres."""
        return self.fruits.radii[self.gt_mask()]

    @property
    def up(self) -> np.ndarray:
        """Unit 'up' vector of the map frame expressed in this scene's frame (for plotting)."""
        return self.to_map[:3, :3].T @ np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- geometry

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


def _plant(rng: np.random.Generator, x0: float, spacing: float, fruit_base: int,
           leaf_scale: float, n_target: tuple[int, int], n_green: tuple[int, int],
           half_row: float) -> tuple[_Samples, dict[str, np.ndarray]]:
    """One plant at x = x0 (map frame, z up), its surface samples and fruit ground truth."""
    parts: list[_Samples] = []
    height = rng.uniform(1.35, 1.75)

    # --- stem: a gently wobbling polyline.
    n_seg = 14
    zs = np.linspace(0.15, height, n_seg + 1)
    wob = np.cumsum(rng.normal(0.0, 0.012, (n_seg + 1, 2)), axis=0)
    stem_pts = np.column_stack([x0 + wob[:, 0], wob[:, 1], zs])
    stem_r = np.linspace(0.009, 0.005, n_seg)
    # --- branches at nodes, alternating azimuth (golden angle).
    n_nodes = int(rng.integers(9, 13))
    node_z = np.sort(rng.uniform(0.35, height - 0.05, n_nodes))
    az = rng.uniform(0, 2 * np.pi) + np.arange(n_nodes) * 2.4 + rng.normal(0, 0.3, n_nodes)
    elev = rng.uniform(0.25, 0.8, n_nodes)
    blen = rng.uniform(0.12, 0.30, n_nodes)
    node = np.column_stack([np.interp(node_z, zs, stem_pts[:, 0]), np.interp(node_z, zs, stem_pts[:, 1]), node_z])
    bdir = np.column_stack([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
    btip = node + blen[:, None] * bdir
    cyl_a = np.vstack([stem_pts[:-1], node])
    cyl_b = np.vstack([stem_pts[1:], btip])
    cyl_r = np.concatenate([stem_r, rng.uniform(0.0028, 0.0042, n_nodes)])
    p, nrm, idx = _cylinders(rng, cyl_a, cyl_b, cyl_r, spacing)
    base = np.column_stack([rng.uniform(45, 80, idx.size), rng.uniform(95, 135, idx.size), rng.uniform(35, 60, idx.size)])
    parts.append(_Samples(p, nrm.astype(np.float32), _colour_noise(rng, base, 6), np.full(idx.size, STEM, np.int8),
                          np.full(idx.size, -1, np.int64), np.full(idx.size, 0.05, np.float32)))

    # --- leaves: several per branch (tip and along) plus some on the stem.
    n_leaf = int(round(n_nodes * rng.uniform(9.0, 11.0) * leaf_scale))
    host = rng.integers(0, n_nodes, n_leaf)
    along = rng.uniform(0.35, 1.0, n_leaf)
    attach = node[host] + (along * blen[host])[:, None] * bdir[host]
    laz = az[host] + rng.normal(0.0, 0.9, n_leaf)
    ldrop = rng.uniform(-1.25, 0.3, n_leaf)
    ldir = np.column_stack([np.cos(laz) * np.cos(ldrop), np.sin(laz) * np.cos(ldrop), np.sin(ldrop)])
    llen = rng.uniform(0.10, 0.20, n_leaf)
    lwid = llen * rng.uniform(0.42, 0.6, n_leaf)
    pet = rng.uniform(0.015, 0.04, n_leaf)
    w_ax = _unit(np.cross(ldir, np.array([0.0, 0.0, 1.0])) + rng.normal(0, 0.25, (n_leaf, 3)))
    w_ax = _unit(w_ax - (w_ax * ldir).sum(1, keepdims=True) * ldir)
    n_ax = np.cross(ldir, w_ax)
    cnt = _counts(rng, 0.68 * llen * lwid / 0.95, spacing)  # ellipse-ish area, rejection below
    li = np.repeat(np.arange(n_leaf), cnt)
    u = rng.random(li.size)
    t = rng.uniform(-1, 1, li.size)
    keep = np.abs(t) <= np.sin(np.pi * u) ** 0.7 * (1.0 - 0.25 * u)
    li, u, t = li[keep], u[keep], t[keep]
    cup = rng.uniform(0.05, 0.2, n_leaf)[li]
    droop = rng.uniform(0.0, 0.35, n_leaf)[li]
    off_w = t * lwid[li] / 2
    lp = (attach[li] + (pet[li] + u * llen[li])[:, None] * ldir[li] + off_w[:, None] * w_ax[li]
          + ((cup * t**2) * lwid[li] * 0.5 - droop * u**2 * llen[li])[:, None] * n_ax[li])
    pal = _leaf_palette(rng, n_leaf)
    col = pal[li] * (0.85 + 0.25 * u)[:, None] * (1.0 - 0.12 * np.abs(t))[:, None]
    # brown / yellow spots on some leaves
    spotty = rng.random(n_leaf) < 0.2
    spot_c = np.array([150.0, 110.0, 55.0])
    spot_mask = spotty[li] & (np.sin(u * 23 + li) * np.sin(t * 17 + 3 * li) > 0.6)
    col[spot_mask] = 0.5 * col[spot_mask] + 0.5 * spot_c
    parts.append(_Samples(lp, n_ax[li].astype(np.float32), _colour_noise(rng, col, 7), np.full(li.size, LEAF, np.int8),
                          np.full(li.size, -1, np.int64), np.full(li.size, 0.15, np.float32)))
    # petioles
    p, nrm, idx = _cylinders(rng, attach, attach + pet[:, None] * ldir, np.full(n_leaf, 0.0015), spacing)
    parts.append(_Samples(p, nrm.astype(np.float32), _colour_noise(rng, np.tile([70.0, 120.0, 50.0], (idx.size, 1)), 6),
                          np.full(idx.size, STEM, np.int8), np.full(idx.size, -1, np.int64), np.full(idx.size, 0.05, np.float32)))

    # --- fruits: groups of 1-3 touching peppers hanging below nodes.
    n_t = int(rng.integers(n_target[0], n_target[1] + 1))
    n_g = int(rng.integers(n_green[0], n_green[1] + 1))
    kinds = np.concatenate([rng.choice([RED, BICOLOUR], size=n_t, p=[0.7, 0.3]), np.full(n_g, GREEN)])
    rng.shuffle(kinds)
    centers: list[np.ndarray] = []
    radius_eq: list[float] = []
    elong: list[float] = []
    axes: list[np.ndarray] = []
    attach_pts: list[np.ndarray] = []
    tries = 0
    while len(centers) < kinds.size and tries < 4000:
        tries += 1
        k = int(rng.integers(0, n_nodes))
        group = int(rng.choice([1, 2, 3], p=[0.35, 0.4, 0.25]))
        phi = az[k] + rng.normal(0, 0.7)
        hdir = np.array([np.cos(phi), np.sin(phi), 0.0])
        side = np.array([-hdir[1], hdir[0], 0.0])
        for g in range(min(group, kinds.size - len(centers))):
            req = rng.uniform(0.03, 0.048)
            e = rng.uniform(1.0, 1.45) if rng.random() < 0.35 else rng.uniform(0.85, 1.08)
            ax = _unit(np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.25, 3))
            if g == 0:
                c = node[k] + hdir * (req + 0.012 + rng.uniform(0, 0.02)) - np.array([0, 0, req * e + 0.02])
            else:
                prev_c, prev_r = centers[-1], radius_eq[-1]
                sgn = 1.0 if g == 1 else -1.0
                dvec = _unit(sgn * side + 0.3 * hdir + rng.normal(0, 0.2, 3) * np.array([1, 1, 0.5]))
                c = prev_c + dvec * (prev_r + req) * rng.uniform(0.9, 1.0)
            if c[2] - req * e < 0.2 or abs(c[1]) > half_row:
                break
            clash = any(np.linalg.norm(c - oc) < 0.88 * (req + orr) for oc, orr in zip(centers, radius_eq))
            near_stem = np.linalg.norm((c - np.array([x0, 0, 0]))[:2]) < req + 0.006
            if clash or near_stem:
                break
            centers.append(c)
            radius_eq.append(req)
            elong.append(e)
            axes.append(ax)
            attach_pts.append(node[k])
    n_f = len(centers)
    kinds = kinds[:n_f]
    C = np.array(centers).reshape(n_f, 3)
    R = np.array(radius_eq)
    E = np.array(elong)
    A = np.array(axes).reshape(n_f, 3)
    ex, ey = _perp_basis(A) if n_f else (np.zeros((0, 3)), np.zeros((0, 3)))
    area = 4 * np.pi * R**2 * (1 + 0.6 * (E - 1)) * 1.1
    cnt = _counts(rng, area, spacing) if n_f else np.zeros(0, np.int64)
    fi = np.repeat(np.arange(n_f), cnt)
    s = _unit(rng.normal(size=(fi.size, 3)))
    cos_t = s[:, 2]
    phi_s = np.arctan2(s[:, 1], s[:, 0])
    nlobe = rng.choice([3, 4], size=n_f, p=[0.4, 0.6])
    lobe_a = rng.uniform(0.05, 0.11, n_f)
    lobe_p = rng.uniform(0, 2 * np.pi, n_f)
    dent = rng.uniform(0.2, 0.35, n_f)
    bump_dir = _unit(rng.normal(size=(n_f, 3, 3)))
    bump_a = rng.uniform(0.0, 0.035, (n_f, 3))
    bump_f = rng.uniform(2.0, 4.0, (n_f, 3))
    lobe_w = 0.45 + 0.55 * (1 - cos_t) / 2
    rr = 1 + lobe_a[fi] * np.cos(nlobe[fi] * phi_s + lobe_p[fi]) * lobe_w
    rr *= 1 - dent[fi] * np.exp(-(1 - cos_t) / 0.06)
    for j in range(3):
        rr += bump_a[fi, j] * np.cos(bump_f[fi, j] * (s * bump_dir[fi, j]).sum(1))
    q = s * rr[:, None] * R[fi, None]
    q[:, 2] *= E[fi]
    q[:, 2] = np.maximum(q[:, 2], -R[fi] * E[fi] * 0.9)  # slightly flattened base
    fp = C[fi] + q[:, :1] * ex[fi] + q[:, 1:2] * ey[fi] + q[:, 2:3] * A[fi]
    nl = _unit(np.column_stack([s[:, 0], s[:, 1], s[:, 2] / E[fi]]))
    fn = nl[:, :1] * ex[fi] + nl[:, 1:2] * ey[fi] + nl[:, 2:3] * A[fi]
    red = np.column_stack([rng.uniform(165, 215, n_f), rng.uniform(12, 45, n_f), rng.uniform(12, 40, n_f)])
    grn = np.column_stack([rng.uniform(45, 90, n_f), rng.uniform(100, 150, n_f), rng.uniform(25, 60, n_f)])
    mix_dir = _unit(rng.normal(size=(n_f, 3)))
    mix_off = rng.uniform(-0.35, 0.35, n_f)
    frac_green = np.where(kinds[fi] == GREEN, 1.0,
                          np.where(kinds[fi] == BICOLOUR,
                                   1 / (1 + np.exp(-((s * mix_dir[fi]).sum(1) - mix_off[fi]) / 0.12)), 0.0))
    fcol = (1 - frac_green)[:, None] * red[fi] + frac_green[:, None] * grn[fi]
    parts.append(_Samples(fp, fn.astype(np.float32), _colour_noise(rng, fcol, 6), np.full(fi.size, FRUIT, np.int8),
                          fruit_base + fi, np.full(fi.size, 0.9, np.float32)))
    # stalks (peduncles): fruit top to its node
    if n_f:
        top = C + A * (R * E * 0.7)[:, None]
        tip = top + A * 0.025
        p, nrm, idx = _cylinders(rng, np.vstack([top, tip]), np.vstack([tip, np.array(attach_pts)]),
                                 np.full(2 * n_f, 0.0045), spacing)
        parts.append(_Samples(p, nrm.astype(np.float32), _colour_noise(rng, np.tile([60.0, 125.0, 45.0], (idx.size, 1)), 6),
                              np.full(idx.size, PEDUNCLE, np.int8), np.full(idx.size, -1, np.int64),
                              np.full(idx.size, 0.1, np.float32)))

    # --- grow slab wrapped in white plastic, and the floor (coarser sampling).
    sx = spacing * 1.6
    xs = (x0 - 0.25, x0 + 0.25)
    nf = _counts(rng, np.array([0.5 * 0.15, 0.5 * 0.2]), sx)
    front = np.column_stack([rng.uniform(*xs, nf[0]), np.full(nf[0], -0.1), rng.uniform(0.0, 0.15, nf[0])])
    topf = np.column_stack([rng.uniform(*xs, nf[1]), rng.uniform(-0.1, 0.1, nf[1]), np.full(nf[1], 0.15)])
    nfl = _counts(rng, np.array([0.5 * 0.6]), sx * 1.5)[0]
    floor = np.column_stack([rng.uniform(*xs, nfl), rng.uniform(-0.3, 0.3, nfl), np.zeros(nfl)])
    floor = floor[~((np.abs(floor[:, 1]) < 0.1))]
    bg = np.vstack([front, topf, floor])
    bn = np.vstack([np.tile([0, -1.0, 0], (nf[0], 1)), np.tile([0, 0, 1.0], (nf[1] + floor.shape[0], 1))])
    bcol = np.vstack([np.tile([222.0, 222.0, 215.0], (nf[0] + nf[1], 1)), np.tile([190.0, 192.0, 188.0], (floor.shape[0], 1))])
    parts.append(_Samples(bg, bn.astype(np.float32), _colour_noise(rng, bcol, 8), np.full(bg.shape[0], BACKGROUND, np.int8),
                          np.full(bg.shape[0], -1, np.int64), np.full(bg.shape[0], 0.2, np.float32)))

    samples = _Samples(*(np.concatenate([getattr(p_, f) for p_ in parts]) for f in
                         ("xyz", "normal", "albedo", "part", "fruit", "gloss")))
    # fruit ground truth: bounding and mean radius from the samples
    bound = np.zeros(n_f)
    mean_r = np.zeros(n_f)
    if n_f:
        dist = np.linalg.norm(fp - C[fi], axis=1)
        np.maximum.at(bound, fi, dist)
        mean_r = np.bincount(fi, weights=dist, minlength=n_f) / np.maximum(np.bincount(fi, minlength=n_f), 1)
    gt = {"centers": C, "radii": bound, "mean_radii": mean_r, "axes": A, "kind": kinds.astype(np.int64)}
    return samples, gt


# --------------------------------------------------------------------------- cameras

def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-map pose (4, 4): camera x right, y down, z forward (map z up)."""
    fwd = _unit(target - eye)
    right = _unit(np.cross(fwd, np.array([0.0, 0.0, 1.0])))
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, eye
    return pose


def _plant_views(rng: np.random.Generator, x0: float, distance: float, grid: tuple[int, int]) -> list[np.ndarray]:
    """Camera poses for one plant: a grid of positions on the near side (y < 0) of the row."""
    nx, nz = grid
    xs = np.linspace(-0.22, 0.22, nx) if nx > 1 else np.zeros(1)
    zs = np.linspace(0.5, 1.25, nz) if nz > 1 else np.array([0.9])
    poses = []
    for dz in zs:
        for dx in xs:
            eye = np.array([x0 + dx, -distance, dz]) + rng.normal(0, 0.02, 3)
            target = np.array([x0 + 0.3 * dx, 0.0, dz + rng.uniform(-0.08, 0.08)])
            poses.append(_look_at(eye, target))
    return poses


@dataclass
class _ViewResult:
    xyz: np.ndarray
    rgb: np.ndarray
    part: np.ndarray
    fruit: np.ndarray
    owner: np.ndarray


def _render(rng: np.random.Generator, s: _Samples, owner: np.ndarray, pose: np.ndarray, f_px: float,
            width: int, height: int, light: np.ndarray, noise: dict[str, float],
            seen: np.ndarray, facing: np.ndarray) -> _ViewResult:
    """One RGB-D view: z-buffer, noisy depth along each pixel ray, shading, flying pixels,
    sparse outliers. Updates ``seen`` / ``facing`` (per sample bool) in place."""
    rot, eye = pose[:3, :3], pose[:3, 3]
    rel = s.xyz - eye
    z = np.einsum("ij,j->i", rel, rot[:, 2])
    idx = np.flatnonzero(z > 0.15)
    pc = np.einsum("ij,jk->ik", rel[idx], rot[:, :2])  # camera x, y of the points in front
    zz = z[idx]
    u = f_px * pc[:, 0] / zz + width / 2
    v = f_px * pc[:, 1] / zz + height / 2
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    idx, zz = idx[ok], zz[ok]
    iu, iv = u[ok].astype(np.int64), v[ok].astype(np.int64)
    # coarse 2x2 z-buffer for the occlusion test
    cw = (width + 1) // 2
    cpix = (iv // 2) * cw + iu // 2
    zc = np.full(cw * ((height + 1) // 2), np.inf)
    np.minimum.at(zc, cpix, zz)
    eps = 0.004 + 0.006 * zz
    vis = zz <= zc[cpix] + eps
    to_cam = eye - s.xyz[idx]
    front = np.einsum("ij,ij->i", s.normal[idx], to_cam) > 0
    facing[idx[front]] = True
    seen[idx[vis & front]] = True
    idx, iu, iv, zz = idx[vis], iu[vis], iv[vis], zz[vis]
    pix = iv * width + iu
    order = np.argsort(pix * 8.0 + np.minimum(zz, 7.9))  # by pixel, then depth
    pix_s = pix[order]
    first = np.ones(order.size, bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    win = order[first]
    sid, pix, depth = idx[win], pix[win], zz[win]
    n = sid.size
    # depth image for edge detection (before noise)
    dimg = np.full(width * height, np.inf)
    dimg[pix] = depth
    # colour: albedo * shading * per-view gain / white balance, plus fruit specular highlights
    nrm = s.normal[sid].astype(np.float64)
    view_dir = _unit(eye - s.xyz[sid])
    nrm = np.where(((nrm * view_dir).sum(1) < 0)[:, None], -nrm, nrm)
    lam = np.clip((nrm * light).sum(1), 0, 1)
    shade = 0.5 + 0.55 * lam
    gain = rng.uniform(0.85, 1.15) * rng.normal(1.0, 0.015, 3)
    col = s.albedo[sid] * shade[:, None] * gain[None, :]
    half = _unit(light[None, :] + view_dir)
    spec = s.gloss[sid] * np.clip((nrm * half).sum(1), 0, 1) ** 60 * 170
    col = col + spec[:, None]
    col += rng.normal(0, noise["colour_sd"], col.shape)
    # noisy depth along the pixel ray (Kinect-like sigma growing with depth)
    sig = noise["depth_sd"] * (1 + 1.5 * (depth - 0.5) ** 2)
    dn = depth + rng.normal(0, 1, n) * sig
    pu, pv = pix % width + 0.5, pix // width + 0.5
    ray = np.column_stack([(pu - width / 2) / f_px, (pv - height / 2) / f_px, np.ones(n)])
    pts_c = ray * dn[:, None]
    part = s.part[sid].astype(np.int64)
    fruit = s.fruit[sid]
    own = owner[sid]
    # flying pixels: at depth edges, with some probability, put the pixel between fg and bg
    x_right = np.minimum(pix % width + 1, width - 1) + (pix // width) * width
    x_down = pix % width + np.minimum(pix // width + 1, height - 1) * width
    nb = np.maximum(np.where(np.isfinite(dimg[x_right]), dimg[x_right], depth),
                    np.where(np.isfinite(dimg[x_down]), dimg[x_down], depth))
    edge = (nb - depth > 0.03) & (rng.random(n) < noise["flying_rate"])
    if np.any(edge):
        frac = rng.uniform(0.15, 0.85, int(edge.sum()))
        pts_c[edge] = ray[edge] * (depth[edge] + frac * (nb[edge] - depth[edge]))[:, None]
        col[edge] *= rng.uniform(0.6, 1.0, (int(edge.sum()), 1))
        part[edge] = FLYING
        fruit[edge] = -1
    # sparse outliers with random colours, inside the frustum
    n_out = rng.poisson(noise["outlier_rate"] * n)
    if n_out:
        ou, ov = rng.uniform(0, width, n_out), rng.uniform(0, height, n_out)
        od = rng.uniform(0.3, 1.3, n_out)
        opts = np.column_stack([(ou - width / 2) / f_px, (ov - height / 2) / f_px, np.ones(n_out)]) * od[:, None]
        pts_c = np.vstack([pts_c, opts])
        col = np.vstack([col, rng.uniform(0, 255, (n_out, 3))])
        part = np.concatenate([part, np.full(n_out, OUTLIER)])
        fruit = np.concatenate([fruit, np.full(n_out, -1)])
        # an outlier belongs to the plant the view was made for (owner of the median sample)
        own = np.concatenate([own, np.full(n_out, int(np.median(own)) if own.size else 0)])
    # registration error of the view (small rigid shift)
    xyz = pts_c @ rot.T + eye + rng.normal(0, noise["registration_sd"], 3)
    return _ViewResult(xyz, np.clip(col, 0, 255), part, fruit, own)


def _voxel_merge(xyz: np.ndarray, rgb: np.ndarray, part: np.ndarray, fruit: np.ndarray,
                 weight: np.ndarray, voxel: float) -> tuple[np.ndarray, ...]:
    """Weighted centroid / mean colour / majority label per occupied voxel."""
    if xyz.shape[0] == 0:
        return xyz, rgb, part, fruit, weight
    key = np.floor(xyz / voxel).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv = np.unique(lin, return_inverse=True)
    m = uniq.size
    w = np.bincount(inv, weights=weight, minlength=m)
    cxyz = np.column_stack([np.bincount(inv, weights=xyz[:, j] * weight, minlength=m) for j in range(3)]) / w[:, None]
    crgb = np.column_stack([np.bincount(inv, weights=rgb[:, j] * weight, minlength=m) for j in range(3)]) / w[:, None]
    # majority (weighted) of the (fruit, part) label pair in each voxel
    lab = (fruit + 1) * 8 + part
    pair, pinv = np.unique(inv * (lab.max() + 1) + lab, return_inverse=True)
    pw = np.bincount(pinv, weights=weight)
    pvox = pair // (lab.max() + 1)
    plab = pair % (lab.max() + 1)
    order = np.lexsort((-pw, pvox))
    firsts = order[np.r_[True, pvox[order][1:] != pvox[order][:-1]]]
    best = np.empty(m, np.int64)
    best[pvox[firsts]] = plab[firsts]
    return cxyz, crgb, best % 8, best // 8 - 1, w


def make_scene(seed: int = 0, n_plants: int = 1, *, frame: str = "map", voxel_size: float = 0.004,
               resolution: float = 1.0, views: tuple[int, int] = (3, 2), camera_distance: float = 0.75,
               plant_spacing: float = 0.5, leaf_scale: float = 1.0, n_target: tuple[int, int] = (12, 18),
               n_green: tuple[int, int] = (2, 5), depth_sd: float = 0.0015, colour_sd: float = 5.0,
               outlier_rate: float = 0.004, flying_rate: float = 0.35, registration_sd: float = 0.001,
               progress: bool = False) -> Scene:
    """Generate a seeded scan of a row of ``n_plants`` sweet-pepper plants with ground truth.

    Parameters (lengths in metres)
    ------------------------------
    seed: the scene seed (plant i uses the seed sequence [seed, i]; same seed, same scene).
    n_plants: plants in the row, ``plant_spacing`` apart along x.
    frame: "map" (z up) or "camera" (x right, y down, z depth of the row's reference camera).
    voxel_size: the fused scan is voxel down-sampled at this size (None or 0: no down-sampling).
    resolution: image size factor (1.0 = 640 x 480 per view); the surfaces are sampled finely
        enough for it.
    views: (nx, nz) grid of camera positions per plant, on the near side of the row.
    camera_distance: distance of the cameras from the row centreline.
    leaf_scale: multiplies the number of leaves (more leaves, more occlusion).
    n_target, n_green: ranges of target (red / bicolour) and green fruits per plant.
    depth_sd: depth noise sigma at 0.5 m (grows with depth); colour_sd: colour noise (0..255).
    outlier_rate, flying_rate: sparse outliers per measured pixel; probability that a pixel
        at a depth edge becomes a flying pixel. registration_sd: per-view shift sigma.
    progress: show a tqdm bar over plants.

    Size (measured on a loaded 2-core machine): about 9e4 points per plant at the defaults
    (~3 s per plant; ``n_plants=10`` gives 8.6e5 points in 39 s); ``resolution=0.5`` gives
    ~4e4 points per plant; ``n_plants=15, resolution=2, voxel_size=0.0015`` gives 1.01e7 points
    in 350 s with a peak memory of 4.5 GB (the scan itself is done one plant window at a time;
    the peak is the fused output and its final voxel merge).
    """
    if frame not in ("map", "camera"):
        raise ValueError(f"frame must be 'map' or 'camera', got {frame!r}")
    if int(n_plants) < 1:
        raise ValueError(f"n_plants must be >= 1, got {n_plants}")
    if resolution <= 0:
        raise ValueError(f"resolution must be > 0, got {resolution}")
    n_plants = int(n_plants)
    params = dict(seed=int(seed), n_plants=n_plants, frame=frame, voxel_size=voxel_size, resolution=resolution,
                  views=list(views), camera_distance=camera_distance, plant_spacing=plant_spacing,
                  leaf_scale=leaf_scale, n_target=list(n_target), n_green=list(n_green), depth_sd=depth_sd,
                  colour_sd=colour_sd, outlier_rate=outlier_rate, flying_rate=flying_rate,
                  registration_sd=registration_sd)
    width, height = int(round(_BASE_W * resolution)), int(round(_BASE_H * resolution))
    f_px = (height / 2) / np.tan(np.radians(_VFOV_DEG / 2))
    spacing = 0.55 / f_px * 1.1  # about one sample per pixel footprint at 0.5 m
    noise = dict(depth_sd=depth_sd, colour_sd=colour_sd, outlier_rate=outlier_rate,
                 flying_rate=flying_rate, registration_sd=registration_sd)
    scene_rng = np.random.default_rng([int(seed), 1_000_003])
    light = _unit(np.array([scene_rng.uniform(-0.4, 0.4), -0.6, 1.0]))
    half_row = 0.45

    # plants one at a time; keep a window of geometry (i-1, i, i+1) for occlusion
    geo: dict[int, tuple[_Samples, dict[str, np.ndarray]]] = {}
    fruit_base = [0] * (n_plants + 1)

    def plant_geo(i: int) -> tuple[_Samples, dict[str, np.ndarray]]:
        if i not in geo:
            rng = np.random.default_rng([int(seed), i])
            geo[i] = _plant(rng, i * plant_spacing, spacing, fruit_base[i], leaf_scale, n_target, n_green, half_row)
            fruit_base[i + 1] = fruit_base[i] + geo[i][1]["centers"].shape[0]
        return geo[i]

    out_xyz, out_rgb, out_part, out_fruit, out_w = [], [], [], [], []
    gts: list[dict[str, np.ndarray]] = []
    cameras: list[np.ndarray] = []
    it = range(n_plants)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="plants", unit="plant")
    for i in it:
        for j in (i, i + 1):
            if j < n_plants:
                plant_geo(j)
        window = [j for j in (i - 1, i, i + 1) if 0 <= j < n_plants]
        for j in list(geo):
            if j < i - 1:
                del geo[j]
        s = _Samples(*(np.concatenate([getattr(geo[j][0], f) for j in window]) for f in
                       ("xyz", "normal", "albedo", "part", "fruit", "gloss")))
        owner = np.concatenate([np.full(geo[j][0].xyz.shape[0], j, np.int64) for j in window])
        seen = np.zeros(owner.size, bool)
        facing = np.zeros(owner.size, bool)
        view_rng = np.random.default_rng([int(seed), i, 7])
        vx, vr, vp, vf, vw = [], [], [], [], []
        for pose in _plant_views(view_rng, i * plant_spacing, camera_distance, views):
            cameras.append(pose)
            r = _render(view_rng, s, owner, pose, f_px, width, height, light, noise, seen, facing)
            keep = r.owner == i
            vx.append(r.xyz[keep]); vr.append(r.rgb[keep]); vp.append(r.part[keep]); vf.append(r.fruit[keep])
            vw.append(np.ones(int(keep.sum())))
        xyz, rgb, part, fruit, w = (np.concatenate(a) for a in (vx, vr, vp, vf, vw))
        if voxel_size:
            xyz, rgb, part, fruit, w = _voxel_merge(xyz, rgb, part, fruit, w, voxel_size)
        out_xyz.append(xyz); out_rgb.append(rgb); out_part.append(part); out_fruit.append(fruit); out_w.append(w)
        # visible fraction of this plant's fruits (seen by any view of this plant)
        g = dict(geo[i][1])
        mine = (owner == i) & (s.fruit >= 0)
        local = s.fruit[mine] - fruit_base[i]
        nf = g["centers"].shape[0]
        fac = np.bincount(local, weights=facing[mine], minlength=nf)
        vis = np.bincount(local, weights=seen[mine], minlength=nf)
        g["visible_fraction"] = np.where(fac > 0, vis / np.maximum(fac, 1), 0.0)
        g["plant"] = np.full(nf, i, np.int64)
        gts.append(g)

    xyz, rgb, part, fruit, w = (np.concatenate(a) for a in (out_xyz, out_rgb, out_part, out_fruit, out_w))
    if voxel_size and n_plants > 1:  # merge voxels shared by neighbouring plants' scans
        xyz, rgb, part, fruit, w = _voxel_merge(xyz, rgb, part, fruit, w, voxel_size)
    cat = {k: np.concatenate([g[k] for g in gts]) for k in gts[0]}
    n_f = cat["centers"].shape[0]
    kind = cat["kind"]
    target = kind != GREEN
    fruit = np.where((fruit >= 0) & target[np.maximum(fruit, 0)], fruit, -1).astype(np.int64)
    n_points = np.bincount(fruit[fruit >= 0], minlength=n_f).astype(np.int64)
    fruits = Fruits(centers=cat["centers"].reshape(n_f, 3), radii=cat["radii"], mean_radii=cat["mean_radii"],
                    axes=cat["axes"].reshape(n_f, 3), kind=kind, target=target,
                    visible_fraction=cat["visible_fraction"], n_points=n_points, plant=cat["plant"])
    scene = Scene(xyz=xyz, rgb=np.clip(np.rint(rgb), 0, 255).astype(np.uint8), fruit_id=fruit,
                  part=part.astype(np.int64), fruits=fruits, frame="map", to_map=np.eye(4),
                  cameras=np.array(cameras).reshape(-1, 4, 4), params=params)
    if frame == "camera":
        scene = to_frame(scene, "camera")
    return scene


def reference_camera(scene: Scene) -> np.ndarray:
    """Camera-to-map pose (4, 4) of the row's reference camera: in front of the middle of the
    row at 0.9 m height, pitched down by 12 degrees and yawed by 5 degrees."""
    n = int(scene.params.get("n_plants", 1))
    xm = 0.5 * (n - 1) * float(scene.params.get("plant_spacing", 0.5))
    d = float(scene.params.get("camera_distance", 0.75))
    eye = np.array([xm, -d, 0.9])
    target = eye + np.array([np.sin(np.radians(5)), np.cos(np.radians(5)), -np.tan(np.radians(12))])
    return _look_at(eye, target)


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def to_frame(scene: Scene, frame: str) -> Scene:
    """The same scene expressed in the "map" or the "camera" frame (points, fruits, cameras)."""
    if frame not in ("map", "camera"):
        raise ValueError(f"frame must be 'map' or 'camera', got {frame!r}")
    if frame == scene.frame:
        return scene
    to_map_new = np.eye(4) if frame == "map" else reference_camera(scene)
    t = np.linalg.inv(to_map_new) @ scene.to_map  # current frame -> new frame
    f = scene.fruits
    fruits = Fruits(centers=_apply(t, f.centers), radii=f.radii, mean_radii=f.mean_radii,
                    axes=f.axes @ t[:3, :3].T, kind=f.kind, target=f.target,
                    visible_fraction=f.visible_fraction, n_points=f.n_points, plant=f.plant)
    cams = np.einsum("ij,vjk->vik", t, scene.cameras) if scene.cameras.size else scene.cameras
    params = dict(scene.params, frame=frame)
    return Scene(xyz=_apply(t, scene.xyz), rgb=scene.rgb, fruit_id=scene.fruit_id, part=scene.part,
                 fruits=fruits, frame=frame, to_map=to_map_new, cameras=cams, params=params)


def default_scene() -> Scene:
    """The embedded demo scene: one plant, seed 0, map frame (deterministic, ~9.5e4 points)."""
    return make_scene(seed=0, n_plants=1)


#: Seeds of the 5 validation plants; never used for tuning (tuning uses TUNING_SEEDS).
VALIDATION_SEEDS = (9001, 9002, 9003, 9004, 9005)
TUNING_SEEDS = tuple(range(100, 112))


def validation_scenes(n: int = 5, frame: str = "map", **kwargs: Any) -> list[Scene]:
    """The validation plants (one scene per plant, seeds ``VALIDATION_SEEDS``)."""
    return [make_scene(seed=s, n_plants=1, frame=frame, **kwargs) for s in VALIDATION_SEEDS[:n]]


# --------------------------------------------------------------------------- save / load

def _gt_path(path: Path) -> Path:
    return path.with_name(path.name + ".gt.json") if path.suffix.lower() != ".ply" else path.with_suffix(".gt.json")


def save_scene(scene: Scene, path: Union[str, Path], *, text: bool = False) -> tuple[Path, Path]:
    """Write ``path`` (PLY: x, y, z as double, red, green, blue uchar, fruit_id int, part uchar)
    and the ground truth beside it (``path`` with suffix ``.gt.json``), each atomically (a failed
    write, e.g. a full disk, leaves no partial file). Returns both paths."""
    from plyfile import PlyData, PlyElement

    from .io.atomic import atomic_write, atomic_write_text

    path = Path(path)
    n = len(scene)
    vert = np.empty(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"),
                              ("blue", "u1"), ("fruit_id", "i4"), ("part", "u1")])
    vert["x"], vert["y"], vert["z"] = scene.xyz[:, 0], scene.xyz[:, 1], scene.xyz[:, 2]
    vert["red"], vert["green"], vert["blue"] = scene.rgb[:, 0], scene.rgb[:, 1], scene.rgb[:, 2]
    vert["fruit_id"], vert["part"] = scene.fruit_id, scene.part
    ply = PlyData([PlyElement.describe(vert, "vertex")], text=text,
                  comments=[f"fruitcluster synthetic scene, frame={scene.frame}, seed={scene.params.get('seed')}"])
    gt = {"format": "fruitcluster-scene-gt/1", "frame": scene.frame, "n_points": n,
          "to_map": scene.to_map.tolist(), "cameras": scene.cameras.tolist(), "params": scene.params,
          "fruits": scene.fruits.to_dict(), "part_names": list(PART_NAMES), "kind_names": list(KIND_NAMES)}
    gpath = _gt_path(path)
    text_gt = json.dumps(gt)
    atomic_write(path, lambda tmp: ply.write(tmp))
    try:
        atomic_write_text(gpath, text_gt)
    except BaseException:
        path.unlink(missing_ok=True)  # no scene without its ground truth
        raise
    return path, gpath


def load_scene(path: Union[str, Path], gt_path: Optional[Union[str, Path]] = None) -> Scene:
    """Read a scene written by ``save_scene`` (the PLY and its ``.gt.json`` side file). The PLY
    goes through the checked reader (:func:`fruitcluster.io.read_ply`: sizes checked against
    the file before anything is allocated); a malformed file raises ``CloudReadError``."""
    from .io import read_ply

    path = Path(path)
    cloud = read_ply(path)
    xyz = cloud.xyz
    rgb = cloud.require_rgb()
    v = cloud.fields
    gt = json.loads(Path(gt_path or _gt_path(path)).read_text())
    if gt.get("n_points") != xyz.shape[0]:
        raise ValueError(f"gt_path does not match {path}: {gt.get('n_points')} != {xyz.shape[0]} points")
    names = tuple(v)
    fruit_id = np.asarray(v["fruit_id"], np.int64) if "fruit_id" in names else np.full(xyz.shape[0], -1, np.int64)
    part = np.asarray(v["part"], np.int64) if "part" in names else np.zeros(xyz.shape[0], np.int64)
    return Scene(xyz=xyz, rgb=rgb, fruit_id=fruit_id, part=part, fruits=Fruits.from_dict(gt["fruits"]),
                 frame=gt["frame"], to_map=np.asarray(gt["to_map"], np.float64),
                 cameras=np.asarray(gt["cameras"], np.float64).reshape(-1, 4, 4), params=gt["params"])
