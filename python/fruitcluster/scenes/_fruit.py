"""Cultivar fruit shapes (metres): a pepper that is not an ellipsoid.

Each fruit is a closed surface around a (possibly curved) centreline, meshed on an (s, phi)
grid (s from -1 at the blossom end to +1 at the stalk, phi around the axis) and sampled by
area. In the fruit's own frame (z the main axis, the bend in the x-z plane)::

    profile  g(s)   = (1 - |s|^p)^(1/p) * (tau + (1 - tau) ((1 + s) / 2)^q),  max g = 1
                      p = p_tip for s < 0 (1 pointed, 2 round, > 3 flat blossom end),
                      p_shoulder for s > 0 (2.5-4: square shoulders); tau: width left at the
                      blossom end (taper), q its curve
    radius   R      = W/2 g(s) (1 - a(s) (1 - |cos(n (phi - phi0) / 2)|)^1.5) (1 + bumps)
                      n = 3 or 4 lobes with grooves of relative depth a(s), deeper at the
                      blossom end; bumps: three low-frequency ripples of up to 2.5 %
    axis     z      = s L/2 + feet (lobes reach further down than the grooves at a flat
                      blossom end) - cavity (the stalk sits in a dent of depth ``dent`` W/2)
    centre-  x_c(s) = -kappa L s^2 / 4 (a banana bend with end slope kappa); the fruit's
    line              centre is the centreline point at s = 0 (inside the fruit)

A green calyx disk sits in the cavity, a stalk runs from it to the plant node. The ground
truth length / width are measured on the samples (see ``Fruits``). The distributions per
cultivar (``CULTIVARS``) and their sources are in the docstring of :mod:`.families` and in
docs/ACCURACY.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._geometry import _colour_noise, _counts, _cylinders, _perp_basis, _Samples, _unit
from ._model import BICOLOUR, FRUIT, GREEN, PEDUNCLE, RED, _FruitSet

#: Cultivar index (``Fruits.cultivar``) -> name; 0 is the original generator's fruit.
CULTIVAR_NAMES = ("legacy", "bell", "lamuyo", "pointed", "conical")

_NV, _NPHI = 96, 72  # mesh rows (s) and columns (phi) per fruit


@dataclass(frozen=True)
class Cultivar:
    """Shape and crop distributions of one cultivar type (ranges are uniform draws, metres).

    ``length`` / ``width``: fruit length along the main axis and largest width; ``tip_width``:
    tau, the share of the width left at the blossom end before it closes (1 blocky, 0
    pointed); ``taper_power``: q; ``tip_power`` / ``shoulder_power``: p of the blossom end and
    the shoulder; ``bend``: kappa (end slope of the centreline) for the ``bend_share`` of
    fruits that are curved; ``p_four_lobes``: share of 4-lobed fruit (others 3);
    ``lobe_depth``: groove depth a at the blossom end (a quarter less at the shoulder);
    ``feet``: how far the lobes reach below the grooves at the blossom end (share of L/2);
    ``dent``: stalk-cavity depth (share of W/2); ``n_target`` / ``n_green``: red or bicolour
    / unripe green fruits per plant; ``group_p``: probabilities of touching groups of 1..4
    fruits; ``bicolour_share``: share of target fruits that are partly ripe; ``tilt_max_deg``:
    hanging angle off vertical, drawn as ``tilt_max_deg * U^1.5`` (most fruits hang near
    vertical, a few far off it).
    """

    name: str
    length: tuple[float, float]
    width: tuple[float, float]
    tip_width: tuple[float, float]
    taper_power: tuple[float, float]
    tip_power: tuple[float, float]
    shoulder_power: tuple[float, float]
    bend: tuple[float, float]
    bend_share: float
    p_four_lobes: float
    lobe_depth: tuple[float, float]
    feet: tuple[float, float]
    dent: tuple[float, float]
    n_target: tuple[int, int]
    n_green: tuple[int, int]
    group_p: tuple[float, float, float, float]
    bicolour_share: float
    tilt_max_deg: float = 60.0

    @property
    def index(self) -> int:
        """Index into ``CULTIVAR_NAMES``."""
        return CULTIVAR_NAMES.index(self.name)


CULTIVARS: dict[str, Cultivar] = {
    # blocky bell (California / Dutch blocky): 7-10 cm wide, 7-11 cm long, 3-4 lobes, flat
    # lobed blossom end, deep stalk cavity
    "bell": Cultivar("bell", length=(0.07, 0.11), width=(0.07, 0.10), tip_width=(0.8, 0.95),
                     taper_power=(0.8, 1.2), tip_power=(3.0, 5.0), shoulder_power=(2.5, 4.0),
                     bend=(0.0, 0.08), bend_share=0.2, p_four_lobes=0.6, lobe_depth=(0.06, 0.14),
                     feet=(0.05, 0.14), dent=(0.25, 0.45), n_target=(6, 10), n_green=(1, 3),
                     group_p=(0.4, 0.32, 0.18, 0.1), bicolour_share=0.3),
    # lamuyo (elongated blocky): 12-18 cm long, 7-9 cm wide, slight taper, blunt lobed end
    "lamuyo": Cultivar("lamuyo", length=(0.12, 0.18), width=(0.07, 0.09), tip_width=(0.6, 0.85),
                       taper_power=(0.8, 1.4), tip_power=(2.2, 3.5), shoulder_power=(2.5, 4.0),
                       bend=(0.02, 0.15), bend_share=0.35, p_four_lobes=0.55,
                       lobe_depth=(0.05, 0.12), feet=(0.02, 0.08), dent=(0.2, 0.4), n_target=(5, 9),
                       n_green=(1, 3), group_p=(0.45, 0.3, 0.17, 0.08), bicolour_share=0.3),
    # pointed / elongated (Palermo, Ramiro-like): 15-25 cm long, 4-6 cm wide, tapered to a
    # point, often curved, weak lobes
    "pointed": Cultivar("pointed", length=(0.15, 0.25), width=(0.04, 0.06), tip_width=(0.08, 0.3),
                        taper_power=(0.6, 1.1), tip_power=(1.1, 1.7), shoulder_power=(2.2, 3.2),
                        bend=(0.08, 0.45), bend_share=0.7, p_four_lobes=0.3,
                        lobe_depth=(0.02, 0.07), feet=(0.0, 0.0), dent=(0.1, 0.25), n_target=(6, 11),
                        n_green=(1, 3), group_p=(0.45, 0.3, 0.17, 0.08), bicolour_share=0.35),
    # conical / tapered (Kapia-like cone): 10-16 cm long, 6-8 cm wide at the shoulder, blunt point
    "conical": Cultivar("conical", length=(0.10, 0.16), width=(0.06, 0.08), tip_width=(0.2, 0.45),
                        taper_power=(0.8, 1.3), tip_power=(1.5, 2.3), shoulder_power=(2.5, 3.5),
                        bend=(0.03, 0.2), bend_share=0.35, p_four_lobes=0.45,
                        lobe_depth=(0.04, 0.1), feet=(0.0, 0.04), dent=(0.15, 0.35), n_target=(6, 10),
                        n_green=(1, 3), group_p=(0.45, 0.3, 0.17, 0.08), bicolour_share=0.3),
}


@dataclass
class _Shapes:
    """Per-fruit shape parameters (F,) arrays (see the module docstring)."""

    L: np.ndarray
    W: np.ndarray
    tau: np.ndarray
    q: np.ndarray
    p_tip: np.ndarray
    p_sh: np.ndarray
    kappa: np.ndarray
    n_lobe: np.ndarray
    lobe_a: np.ndarray
    lobe_p: np.ndarray
    feet: np.ndarray
    dent: np.ndarray
    bump_a: np.ndarray  # (F, 3)
    bump_f: np.ndarray  # (F, 3)
    bump_m: np.ndarray  # (F, 3)
    bump_p: np.ndarray  # (F, 3)
    g_max: np.ndarray

    def take(self, idx: np.ndarray) -> "_Shapes":
        return _Shapes(**{k: v[idx] for k, v in self.__dict__.items()})


def _draw_shapes(rng: np.random.Generator, cv: Cultivar, n: int) -> _Shapes:
    def u(r: tuple[float, float]) -> np.ndarray:
        return rng.uniform(r[0], r[1], n)
    L, W = u(cv.length), u(cv.width)
    tau, q, p_tip, p_sh = u(cv.tip_width), u(cv.taper_power), u(cv.tip_power), u(cv.shoulder_power)
    kappa = np.where(rng.random(n) < cv.bend_share, u(cv.bend), 0.0)
    n_lobe = np.where(rng.random(n) < cv.p_four_lobes, 4, 3).astype(np.float64)
    lobe_a, lobe_p = u(cv.lobe_depth), rng.uniform(0, 2 * np.pi, n)
    feet, dent = u(cv.feet), u(cv.dent)
    bump_a = rng.uniform(0.0, 0.025, (n, 3))
    bump_f = rng.uniform(1.5, 4.0, (n, 3))
    bump_m = rng.integers(0, 3, (n, 3)).astype(np.float64)
    bump_p = rng.uniform(0, 2 * np.pi, (n, 3))
    sg = np.linspace(-1, 1, 801)
    g = _profile(sg[None, :], tau[:, None], q[:, None], p_tip[:, None], p_sh[:, None])
    # lengths / widths are nominal: the measured ones (ground truth) come from the samples
    return _Shapes(L, W, tau, q, p_tip, p_sh, kappa, n_lobe, lobe_a, lobe_p, feet, dent,
                   bump_a, bump_f, bump_m, bump_p, g.max(axis=1))


def _profile(s: np.ndarray, tau: np.ndarray, q: np.ndarray, p_tip: np.ndarray,
             p_sh: np.ndarray) -> np.ndarray:
    p = np.where(s < 0, p_tip, p_sh)
    e = np.clip(1.0 - np.abs(s) ** p, 0.0, 1.0) ** (1.0 / p)
    return e * (tau + (1.0 - tau) * ((1.0 + s) / 2.0) ** q)


def _radius(sh: _Shapes, s: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cross-section radius R, relative profile g and groove weight (1 - |cos|) at (s, phi)."""
    g = _profile(s, sh.tau, sh.q, sh.p_tip, sh.p_sh) / sh.g_max
    groove = 1.0 - np.abs(np.cos(sh.n_lobe * (phi - sh.lobe_p) / 2.0))
    a = sh.lobe_a * (1.0 - 0.25 * (1.0 + s) / 2.0)
    bump = 1.0 + (sh.bump_a * np.cos(sh.bump_f * s[..., None] + sh.bump_m * phi[..., None] + sh.bump_p)).sum(-1)
    return sh.W / 2 * g * (1.0 - a * groove**1.5) * bump, g, groove


def _surface(sh: _Shapes, s: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Points (..., 3) of the fruit surfaces in their own frames (z main axis, centre at 0)."""
    R, g, groove = _radius(sh, s, phi)
    xc = -sh.kappa * sh.L * s**2 / 4.0
    z = s * sh.L / 2.0
    z = z + sh.feet * sh.L / 2.0 * np.clip(-s, 0.0, 1.0) ** 6 * groove
    z = z - sh.dent * sh.W / 2.0 * np.exp(-(g / 0.35) ** 2) * np.clip((s - 0.3) / 0.3, 0.0, 1.0)
    return np.stack([xc + R * np.cos(phi), R * np.sin(phi), z], axis=-1)


def _inside(sh: _Shapes, p: np.ndarray) -> np.ndarray:
    """Whether points p (M, 3), each in the frame of its own fruit sh (M,), lie inside it
    (approximate: the cavity and the feet are ignored)."""
    s = p[:, 2] / (sh.L / 2.0)
    ok = np.abs(s) < 1.0
    s = np.clip(s, -1.0, 1.0)
    x = p[:, 0] + sh.kappa * sh.L * s**2 / 4.0
    phi = np.arctan2(p[:, 1], x)
    R, _, _ = _radius(sh, s, phi)
    return ok & (np.hypot(x, p[:, 1]) < 0.99 * R)


def _mesh_sample(rng: np.random.Generator, sh: _Shapes, spacing: float) -> tuple[np.ndarray, ...]:
    """Area-uniform samples of F fruit surfaces: local points (M, 3), local unit normals
    (M, 3), fruit index (M,), s (M,) and phi (M,)."""
    n_f = sh.L.shape[0]
    v = np.linspace(0.0, 1.0, _NV + 1)
    s_row = -np.cos(np.pi * v)  # rows denser at the poles
    phi_col = np.arange(_NPHI) * (2 * np.pi / _NPHI)
    S = np.broadcast_to(s_row[None, :, None], (n_f, _NV + 1, _NPHI))
    P = np.broadcast_to(phi_col[None, None, :], (n_f, _NV + 1, _NPHI))
    shb = _Shapes(**{k: (val.reshape(n_f, 1, 1) if val.ndim == 1 else val.reshape(n_f, 1, 1, -1))
                     for k, val in sh.__dict__.items()})
    V = _surface(shb, S, P)  # (F, NV+1, NPHI, 3)
    j1 = (np.arange(_NPHI) + 1) % _NPHI
    jm = (np.arange(_NPHI) - 1) % _NPHI
    a, b, c, d = V[:, :-1, :], V[:, 1:, :], V[:, 1:, j1], V[:, :-1, j1]
    area = np.stack([0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1),
                     0.5 * np.linalg.norm(np.cross(c - a, d - a), axis=-1)], axis=-1)  # (F, NV, NPHI, 2)
    # vertex normals from central differences: outward = d/dphi x d/ds (the mesh runs from the
    # blossom end to the stalk along s, counter-clockwise in phi); the poles point along the axis
    rows = np.arange(_NV + 1)
    ds = V[:, np.minimum(rows + 1, _NV)] - V[:, np.maximum(rows - 1, 0)]
    dphi = V[:, :, j1] - V[:, :, jm]
    vn = np.cross(dphi, ds)
    vn[:, 0] = np.array([0.0, 0.0, -1.0])
    vn[:, -1] = np.array([0.0, 0.0, 1.0])
    vn = vn / np.maximum(np.linalg.norm(vn, axis=-1, keepdims=True), 1e-15)
    fruit_area = area.reshape(n_f, -1).sum(axis=1)
    cnt = _counts(rng, fruit_area, spacing)
    flat_area = area.reshape(-1)
    cum = np.cumsum(flat_area)
    start = np.concatenate([[0.0], cum[:-1]]).reshape(n_f, -1)[:, 0]
    fi = np.repeat(np.arange(n_f), cnt)
    pick = np.searchsorted(cum, start[fi] + rng.random(fi.size) * fruit_area[fi], side="right")
    pick = np.minimum(pick, flat_area.size - 1)
    f_, rest = np.divmod(pick, _NV * _NPHI * 2)
    row, rest = np.divmod(rest, _NPHI * 2)
    col, which = np.divmod(rest, 2)
    col1 = (col + 1) % _NPHI
    # the triangle's corner (row, col) indices: a=(r,c) b=(r+1,c) c=(r+1,c+1) d=(r,c+1)
    r0 = np.stack([row, row + 1, np.where(which == 0, row + 1, row)], axis=1)
    c0 = np.stack([col, np.where(which == 0, col, col1), col1], axis=1)
    r1 = np.sqrt(rng.random(fi.size))
    r2 = rng.random(fi.size)
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    pts = np.einsum("mk,mkj->mj", w, V[fi[:, None], r0, c0])
    nrm = _unit(np.einsum("mk,mkj->mj", w, vn[fi[:, None], r0, c0]))
    s_smp = (w * s_row[r0]).sum(1)
    phi_smp = np.angle((w * np.exp(1j * phi_col[c0])).sum(1))
    return pts, nrm, fi, s_smp, phi_smp


def _segment_distance(c1: np.ndarray, a1: np.ndarray, h1: float, c2: np.ndarray, a2: np.ndarray,
                      h2: float) -> float:
    """Smallest distance between the segments c1 +- h1 a1 and c2 +- h2 a2 (sampled, metres)."""
    t = np.linspace(-1.0, 1.0, 9)
    p = c1 + (t * h1)[:, None] * a1
    q = c2 + (t * h2)[:, None] * a2
    return float(np.sqrt(((p[:, None, :] - q[None, :, :]) ** 2).sum(-1)).min())


def _tilted(rng: np.random.Generator, tilt: float, azimuth: float) -> np.ndarray:
    return np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])


def cultivar_fruits(rng: np.random.Generator, cv: Cultivar, parts: list[_Samples], node: np.ndarray,
                    az: np.ndarray, x0: float, spacing: float, fruit_base: int, half_row: float,
                    stem_xy: tuple[float, float], stem_r: float) -> Any:
    """Place and sample a plant's fruits of cultivar ``cv`` (appends fruit, calyx and stalk
    samples to ``parts``); returns the plant's ``_FruitSet``."""
    n_t = int(rng.integers(cv.n_target[0], cv.n_target[1] + 1))
    n_g = int(rng.integers(cv.n_green[0], cv.n_green[1] + 1))
    kinds = np.concatenate([np.where(rng.random(n_t) < cv.bicolour_share, BICOLOUR, RED), np.full(n_g, GREEN)])
    rng.shuffle(kinds)
    n_all = kinds.size
    shapes = _draw_shapes(rng, cv, n_all)
    tmax = np.radians(cv.tilt_max_deg)
    centers: list[np.ndarray] = []
    axes: list[np.ndarray] = []
    tops: list[np.ndarray] = []
    attach: list[np.ndarray] = []
    n_nodes = node.shape[0]
    tries = 0
    stem = np.array([stem_xy[0], stem_xy[1]])
    while len(centers) < n_all and tries < 3000:
        tries += 1
        k = int(rng.integers(0, n_nodes))
        size = int(rng.choice(4, p=np.asarray(cv.group_p) / np.sum(cv.group_p))) + 1
        phi = az[k] + rng.normal(0, 0.7)
        hdir = np.array([np.cos(phi), np.sin(phi), 0.0])
        side = np.array([-hdir[1], hdir[0], 0.0])
        tilt0 = tmax * rng.random() ** 1.5
        taz0 = rng.uniform(0, 2 * np.pi)
        members: list[int] = []
        for g in range(min(size, n_all - len(centers))):
            i = len(centers)
            L, W = float(shapes.L[i]), float(shapes.W[i])
            tilt = float(np.clip(tilt0 + rng.normal(0, np.radians(8)), 0.0, tmax))
            A = _tilted(rng, tilt, taz0 + rng.normal(0, 0.3))
            if g == 0:
                top = node[k] + hdir * (W / 2 + rng.uniform(0.005, 0.02)) - np.array([0, 0, rng.uniform(0.015, 0.04)])
                c = top - A * (L / 2)
            else:
                # the 2nd and 3rd fruits on either side of the 1st, the 4th outward of the 2nd
                j = members[1] if g == 3 else members[0]
                dvec = {1: side, 2: -side, 3: hdir}[g] + 0.3 * (hdir if g < 3 else side) \
                    + rng.normal(0, 0.2, 3) * np.array([1, 1, 0.3])
                dvec = _unit(dvec - (dvec @ A) * A)
                c = centers[j] + dvec * (float(shapes.W[j]) + W) / 2 * rng.uniform(0.9, 0.98)
                c = c + A * rng.uniform(-0.15, 0.15) * min(L, float(shapes.L[j]))
                top = c + A * (L / 2)
            low = min(c[2] - A[2] * L / 2, c[2] + A[2] * L / 2) - W / 2
            if low < 0.2 or abs(c[1]) + W / 2 > half_row:
                break
            h = max(L / 2 - W / 2, 0.0)
            if _segment_distance(c, A, h, np.array([stem[0], stem[1], c[2]]), np.array([0.0, 0, 1]),
                                 0.3) < W / 2 + stem_r + 0.004:
                break
            clash = False
            for o in range(len(centers)):
                ho = max(float(shapes.L[o]) / 2 - float(shapes.W[o]) / 2, 0.0)
                dmin = _segment_distance(c, A, h, centers[o], axes[o], ho)
                need = (W + float(shapes.W[o])) / 2
                # fruits of a group touch (and press a little into each other), others keep clear
                clash = dmin < (0.8 * need if o in members else 1.12 * need + 0.006)
                if clash:
                    break
            if clash:
                break
            centers.append(c)
            axes.append(A)
            tops.append(top)
            attach.append(node[k])
            members.append(i)
    n_f = len(centers)
    kinds = kinds[:n_f]
    sh = shapes.take(np.arange(n_f))
    C = np.array(centers).reshape(n_f, 3)
    A = np.array(axes).reshape(n_f, 3)
    if n_f == 0:
        z3 = np.zeros((0, 3))
        return _FruitSet(xyz=z3, fi=np.zeros(0, np.int64), across=np.zeros((0, 2)), along=np.zeros(0),
                         centers=z3, axes=z3, kinds=kinds.astype(np.int64), cultivar=cv.index)
    # fruit frame: z = main axis, x = bend direction (random about the axis)
    ex, ey = _perp_basis(A)
    beta = rng.uniform(0, 2 * np.pi, n_f)
    U = np.cos(beta)[:, None] * ex + np.sin(beta)[:, None] * ey
    V = np.cross(A, U)
    rot = np.stack([U, V, A], axis=2)  # (F, 3, 3): columns = local axes in the map frame
    loc, nloc, fi, s_smp, phi_smp = _mesh_sample(rng, sh, spacing)
    xyz = C[fi] + np.einsum("mij,mj->mi", rot[fi], loc)
    nrm = np.einsum("mij,mj->mi", rot[fi], nloc)
    # fruits of a touching group press into each other: drop samples inside another fruit
    keep = np.ones(fi.size, bool)
    bound = np.sqrt((sh.L / 2) ** 2 + (sh.W / 2) ** 2) * 1.2
    for i in range(n_f):
        for j in range(n_f):
            if i == j or np.linalg.norm(C[i] - C[j]) > bound[i] + bound[j]:
                continue
            m = np.flatnonzero((fi == i) & keep)
            if m.size == 0:
                continue
            pl = (xyz[m] - C[j]) @ rot[j]
            ins = _inside(sh.take(np.full(m.size, j)), pl)
            keep[m[ins]] = False
    loc, xyz, nrm, fi, s_smp, phi_smp = loc[keep], xyz[keep], nrm[keep], fi[keep], s_smp[keep], phi_smp[keep]
    # colour: red / green / bicolour (a soft boundary across the fruit, as in the legacy fruit)
    # ripe red from dark to orange-red: G 6-25 % of R (R - G 105-207 before shading)
    red_r = rng.uniform(140, 220, n_f)
    red = np.column_stack([red_r, red_r * rng.uniform(0.06, 0.25, n_f), rng.uniform(10, 45, n_f)])
    grn = np.column_stack([rng.uniform(40, 90, n_f), rng.uniform(95, 150, n_f), rng.uniform(25, 60, n_f)])
    mix_dir = _unit(rng.normal(size=(n_f, 3)))
    mix_off = rng.uniform(-0.35, 0.35, n_f)
    rel = _unit(loc / np.column_stack([sh.W / 2, sh.W / 2, sh.L / 2])[fi])
    frac_green = np.where(kinds[fi] == GREEN, 1.0,
                          np.where(kinds[fi] == BICOLOUR,
                                   1 / (1 + np.exp(-((rel * mix_dir[fi]).sum(1) - mix_off[fi]) / 0.12)), 0.0))
    fcol = (1 - frac_green)[:, None] * red[fi] + frac_green[:, None] * grn[fi]
    parts.append(_Samples(xyz, nrm.astype(np.float32), _colour_noise(rng, fcol, 6), np.full(fi.size, FRUIT, np.int8),
                          fruit_base + fi, np.full(fi.size, 0.9, np.float32)))
    # calyx (a green disk in the stalk cavity) and the stalk up to the node
    z_cav = sh.L / 2 - sh.dent * sh.W / 2
    x_cav = -sh.kappa * sh.L / 4  # the centreline at the stalk end (s = 1)
    rc = sh.W / 2 * rng.uniform(0.22, 0.38, n_f)
    nc = _counts(rng, np.pi * rc**2, spacing)
    ci = np.repeat(np.arange(n_f), nc)
    rr = rc[ci] * np.sqrt(rng.random(ci.size))
    th = rng.uniform(0, 2 * np.pi, ci.size)
    cav_local = np.column_stack([x_cav[ci] + rr * np.cos(th), rr * np.sin(th), z_cav[ci] + 0.002 + 0.15 * rr])
    cav = C[ci] + np.einsum("mij,mj->mi", rot[ci], cav_local)
    top = C + np.einsum("fij,fj->fi", rot, np.column_stack([x_cav, np.zeros(n_f), z_cav + 0.004]))
    tip = top + A * rng.uniform(0.02, 0.035, n_f)[:, None]
    p, n_, idx = _cylinders(rng, np.vstack([top, tip]), np.vstack([tip, np.array(attach)]),
                            np.tile(rng.uniform(0.0035, 0.006, n_f), 2), spacing)
    stalk_xyz = np.vstack([cav, p])
    stalk_n = np.vstack([np.repeat(A, nc, axis=0), n_])
    stalk_c = np.tile([60.0, 125.0, 45.0], (stalk_xyz.shape[0], 1))
    parts.append(_Samples(stalk_xyz, stalk_n.astype(np.float32), _colour_noise(rng, stalk_c, 6),
                          np.full(stalk_xyz.shape[0], PEDUNCLE, np.int8), np.full(stalk_xyz.shape[0], -1, np.int64),
                          np.full(stalk_xyz.shape[0], 0.1, np.float32)))
    across = np.column_stack([loc[:, 0] + sh.kappa[fi] * sh.L[fi] * s_smp**2 / 4.0, loc[:, 1]])
    return _FruitSet(xyz=xyz, fi=fi, across=across, along=loc[:, 2], centers=C, axes=A,
                     kinds=kinds.astype(np.int64), cultivar=cv.index)
