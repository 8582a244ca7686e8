"""The scan: camera poses, one RGB-D view (z-buffer, noise, shading, flying pixels, outliers),
and the voxel merge of the fused views."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._geometry import _Samples, _unit
from ._model import FLYING, OUTLIER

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


