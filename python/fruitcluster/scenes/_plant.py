"""The plant model: stem, branches, leaves, petioles, fruits on the nodes, grow slab, floor.

``_plant`` builds one plant (map frame, z up, the row along x) as dense surface samples. The
fruits are either the original generator's lobed bells (``cultivar=None``: kept exactly, RNG
draw for draw, so ``default_scene()`` and every legacy seed stay the same scene bit for bit) or
a cultivar's fruits from :mod:`._fruit`.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ._geometry import (
    _calliper_widths, _colour_noise, _counts, _cylinders, _extent, _leaf_palette, _perp_basis,
    _Samples, _touch_groups, _unit,
)
from ._model import BACKGROUND, BICOLOUR, FRUIT, GREEN, LEAF, PEDUNCLE, RED, STEM, _FruitSet




def _plant(rng: np.random.Generator, x0: float, spacing: float, fruit_base: int,
           leaf_scale: float, n_target: tuple[int, int], n_green: tuple[int, int],
           half_row: float, cultivar: Optional[Any] = None) -> tuple[_Samples, dict[str, np.ndarray]]:
    """One plant at x = x0 (map frame, z up), its surface samples and fruit ground truth.

    ``cultivar`` None: the original generator's fruits (``n_target`` / ``n_green`` ranges);
    else a :class:`fruitcluster.scenes._fruit.Cultivar` (its own fruit numbers and shapes).
    """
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

    if cultivar is None:
        fs = _legacy_fruits(rng, parts, node, az, x0, spacing, fruit_base, n_target, n_green, half_row)
    else:
        from ._fruit import cultivar_fruits
        fs = cultivar_fruits(rng, cultivar, parts, node, az, x0, spacing, fruit_base, half_row,
                             (x0, 0.0), 0.009)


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
    # fruit ground truth: bounding and mean radius, length, width, touching groups from the samples
    fp, fi, C, n_f = fs.xyz, fs.fi, fs.centers, fs.centers.shape[0]
    bound = np.zeros(n_f)
    mean_r = np.zeros(n_f)
    if n_f:
        dist = np.linalg.norm(fp - C[fi], axis=1)
        np.maximum.at(bound, fi, dist)
        mean_r = np.bincount(fi, weights=dist, minlength=n_f) / np.maximum(np.bincount(fi, minlength=n_f), 1)
    gt = {"centers": C, "radii": bound, "mean_radii": mean_r, "axes": fs.axes, "kind": fs.kinds,
          "lengths": _extent(fs.along, fi, n_f), "widths": _calliper_widths(fs.across, fi, n_f),
          "group": _touch_groups(fp, fi, n_f) + fruit_base,
          "cultivar": np.full(n_f, fs.cultivar, np.int64)}
    return samples, gt


def _legacy_fruits(rng: np.random.Generator, parts: list[_Samples], node: np.ndarray, az: np.ndarray,
                   x0: float, spacing: float, fruit_base: int, n_target: tuple[int, int],
                   n_green: tuple[int, int], half_row: float) -> _FruitSet:
    """The original generator's fruits (draw for draw as before): lobed bells of radius
    3-4.8 cm, a third elongated up to 1.45x, in touching groups of 1-3, with stalks."""
    n_nodes = node.shape[0]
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
    return _FruitSet(xyz=fp, fi=fi, across=q[:, :2], along=q[:, 2], centers=C, axes=A,
                     kinds=kinds.astype(np.int64), cultivar=0)
