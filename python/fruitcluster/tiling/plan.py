"""The tile plan: the overlap (``margin``) a tile needs, the global voxel lattice on the two
tiling axes, the coarse count histogram over them, and the recursive halving of that histogram
into tiles whose core plus margin holds at most the points the budget allows.

Tile edges lie on the voxel lattice (floor(x / voxel_size) per axis, the rule of
:func:`fruitcluster.voxel_downsample`), so every voxel lies wholly in one tile's core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

import numpy as np

from ..params import DetectParams
from ..refine import RefineOptions
from .budget import BYTES_PER_TILE_POINT, MemoryBudgetError, _mib

__all__ = ["DEFAULT_FRUIT_SIZE", "default_margin"]


#: The smallest overlap (metres) before the clustering reach: the length of the largest fruit
#: (elongated sweet peppers are up to 25 cm long). The fruit body can ask for more (see
#: :func:`default_margin`).
DEFAULT_FRUIT_SIZE = 0.25

#: At most this many histogram cells per tiling axis.
_MAX_CELLS = 512

#: A big key standing for "unbounded" at the outer edges of the outer tiles.
_BIG = 1 << 62


def _refine_options(params: DetectParams) -> RefineOptions:
    """Every setting of the refinement detect() runs with ``params`` (its own keywords over
    :class:`fruitcluster.refine.RefineOptions`' defaults)."""
    return RefineOptions(**params.refinement.kwargs())


def _reach(params: DetectParams) -> float:
    """How far (metres) one voxel's presence changes another's result in detect(): the density
    cutoff, the subtraction's skip radius (terms below 1e-12 D are skipped: 2.63 rb), the
    minimum centre distance and the refinement's reach (its 6 cm assignment radius)."""
    cp = params.clustering
    ra = float(np.max(np.asarray(cp.ra, dtype=np.float64)))
    rb = float(np.max(np.asarray(cp.rb, dtype=np.float64)))
    dens = ra * (cp.cutoff if cp.cutoff is not None else 10.0)
    sub = rb / 2.0 * math.sqrt(-math.log(1e-12))
    return float(max(dens, sub, cp.r, _refine_options(params).assign_radius))


def _body_reach(opts: RefineOptions, extent: float) -> float:
    """How far (metres) from a fruit's fitted centre the points that decide it can lie, for a
    body reaching ``extent`` from its centre: the re-assignment hands a point to a body within
    (1 + ``inlier_tol``) of its extent, and the point's segment came from a cluster centre
    within ``assign_radius`` of it."""
    return (1.0 + opts.inlier_tol) * extent + opts.assign_radius


def _fruit_reach(params: DetectParams) -> Optional[Tuple[float, float]]:
    """(a, b): a fruit of bounding radius R (metres) is decided by the points within a R + b of
    its fitted centre (:func:`_body_reach` plus the clustering reach); None without refinement."""
    if not params.refine:
        return None
    opts = _refine_options(params)
    return 1.0 + opts.inlier_tol, opts.assign_radius + _reach(params)


def _margin(params: DetectParams) -> float:
    """The default overlap of :func:`default_margin` for resolved parameters."""
    body = DEFAULT_FRUIT_SIZE
    if params.refine:
        opts = _refine_options(params)
        body = max(body, _body_reach(opts, opts.max_extent))
    return body + _reach(params)


def default_margin(**detect_params: Any) -> float:
    """The default tile overlap (metres) for the given :func:`fruitcluster.detect` parameters:
    the fruit's reach plus the clustering reach.

    A fruit is kept by the tile whose core holds its fitted centre, so the tile must hold every
    point that decides it. With refinement, those lie within (1 + ``inlier_tol``) times the
    body's largest extent of the centre (:attr:`fruitcluster.refine.RefineOptions.max_extent`:
    ``r_max`` for the sphere, ``max_axis`` for the ellipsoid), plus the ``assign_radius`` of the
    segments that bring them; at least :data:`DEFAULT_FRUIT_SIZE`. On top of that the
    clustering reach (density cutoff, subtraction radius, minimum centre distance, assignment
    radius), which makes the centres near those points the in-memory run's. 0.31 m with the
    sphere at the defaults (the 0.25 m floor holds), 0.32 m with the ellipsoid (its 16 cm
    main semi-axis: 1.25 x 0.16 + 0.06 = 0.26 m).

    This covers one fruit and the segments that bring its points, not chains of touching
    fruits (a neighbour's body competing for a fruit's points could itself be cut at the
    tile's edge); measured, the influence is far shorter: on a 3-plant row of pointed peppers
    (up to 24 cm) tiled and in-memory ellipsoid runs were identical down to a 0.18 m margin."""
    return _margin(DetectParams.from_kwargs(**detect_params))


@dataclass(frozen=True)
class _Lattice:
    """Keys of the global voxel lattice on the two tiling axes: floor(x / unit)."""

    unit: float
    axes: Tuple[int, int]

    def keys(self, xyz: np.ndarray) -> np.ndarray:
        """(n, 2) int64 keys on the tiling axes (the voxel_downsample rule: floor(x / size))."""
        u, v = self.axes
        out = np.empty((xyz.shape[0], 2), dtype=np.int64)
        out[:, 0] = np.floor(xyz[:, u] / self.unit)
        out[:, 1] = np.floor(xyz[:, v] / self.unit)
        return out


@dataclass(frozen=True)
class _Grid:
    """The coarse count histogram over the tiling axes: cells of ``g`` keys from ``kmin``."""

    lattice: _Lattice
    kmin: Tuple[int, int]
    g: Tuple[int, int]
    n: Tuple[int, int]

    def cells(self, keys: np.ndarray) -> np.ndarray:
        """(n,) flat cell index of each key pair (clipped to the grid)."""
        cu = np.clip((keys[:, 0] - self.kmin[0]) // self.g[0], 0, self.n[0] - 1)
        cv = np.clip((keys[:, 1] - self.kmin[1]) // self.g[1], 0, self.n[1] - 1)
        return cu * self.n[1] + cv


@dataclass(frozen=True)
class _Tiles:
    """Tile cores (keys, half-open, outer edges unbounded) and the cell -> candidate tiles map."""

    core: np.ndarray      # (T, 4) int64: u0, u1, v0, v1
    margin_keys: int
    ptr: np.ndarray       # (cells + 1,) int64
    idx: np.ndarray       # (ptr[-1],) int32

    @property
    def ext(self) -> np.ndarray:
        m = self.margin_keys
        e = self.core.copy()
        e[:, 0] -= m
        e[:, 1] += m
        e[:, 2] -= m
        e[:, 3] += m
        return e


def _in_core(core: Tuple[int, int, int, int], keys: np.ndarray) -> np.ndarray:
    u0, u1, v0, v1 = core
    return ((keys[:, 0] >= u0) & (keys[:, 0] < u1) & (keys[:, 1] >= v0) & (keys[:, 1] < v1))


def _plan_tiles(hist: np.ndarray, grid: _Grid, margin_keys: int, cap: int,
                target: Optional[int] = None) -> Tuple[List[Tuple[int, int, int, int]], int]:
    """Recursive halving of the cell grid until each tile plus its margin holds <= cap points
    (or <= ``target`` points, when given and the densest tile allows it: smaller tiles for
    spreading the work over workers).

    Returns (tiles as cell rectangles (a0, a1, b0, b1), largest estimated points of a tile).
    Raises MemoryBudgetError (message, points) when one cell with its margin holds more than
    cap: every tile holding that cell holds at least those points.
    """
    nu, nv = grid.n
    h = hist.reshape(nu, nv)
    sat = np.zeros((nu + 1, nv + 1), dtype=np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(h, axis=0), axis=1)
    mu_c = -(-margin_keys // grid.g[0])
    mv_c = -(-margin_keys // grid.g[1])

    def total(a0: int, a1: int, b0: int, b1: int) -> int:
        a0, b0 = max(a0, 0), max(b0, 0)
        a1, b1 = min(a1, nu), min(b1, nv)
        return int(sat[a1, b1] - sat[a0, b1] - sat[a1, b0] + sat[a0, b0])

    # the smallest tile holding a cell is that cell with its margin: the densest one decides
    # whether the budget can work at all
    ia = np.arange(nu)
    ib = np.arange(nv)
    a0s, a1s = np.maximum(ia - mu_c, 0), np.minimum(ia + 1 + mu_c, nu)
    b0s, b1s = np.maximum(ib - mv_c, 0), np.minimum(ib + 1 + mv_c, nv)
    ext_cells = (sat[a1s][:, b1s] - sat[a0s][:, b1s] - sat[a1s][:, b0s] + sat[a0s][:, b0s])
    densest = int(ext_cells.max()) if ext_cells.size else 0
    if densest > cap:
        unit = grid.lattice.unit
        side_u = (grid.g[0] + 2 * margin_keys) * unit
        side_v = (grid.g[1] + 2 * margin_keys) * unit
        raise MemoryBudgetError(
            f"the densest tile possible ({side_u:.2f} x {side_v:.2f} m with its overlap) "
            f"holds {densest} fruit-coloured points, about "
            f"{_mib(densest * BYTES_PER_TILE_POINT)} to detect, but the budget leaves room for "
            f"{cap} points", densest)
    limit = cap if target is None else max(densest, min(cap, int(target)))
    out: List[Tuple[int, int, int, int]] = []
    largest = 0
    stack = [(0, nu, 0, nv)]
    unit = grid.lattice.unit
    while stack:
        a0, a1, b0, b1 = stack.pop()
        ext = total(a0 - mu_c, a1 + mu_c, b0 - mv_c, b1 + mv_c)
        if ext <= limit or (a1 - a0 == 1 and b1 - b0 == 1):
            if ext > 0:
                out.append((a0, a1, b0, b1))
                largest = max(largest, ext)
            continue
        len_u = (a1 - a0) * grid.g[0] * unit
        len_v = (b1 - b0) * grid.g[1] * unit
        split_u = (a1 - a0 > 1) and (len_u >= len_v or b1 - b0 == 1)
        if split_u:
            w = h[a0:a1, b0:b1].sum(axis=1)
            c = np.cumsum(w)
            s = a0 + 1 + int(np.searchsorted(c[:-1], c[-1] / 2.0)) if c[-1] > 0 else (a0 + a1) // 2
            s = min(max(s, a0 + 1), a1 - 1)
            stack.extend([(s, a1, b0, b1), (a0, s, b0, b1)])
        else:
            w = h[a0:a1, b0:b1].sum(axis=0)
            c = np.cumsum(w)
            s = b0 + 1 + int(np.searchsorted(c[:-1], c[-1] / 2.0)) if c[-1] > 0 else (b0 + b1) // 2
            s = min(max(s, b0 + 1), b1 - 1)
            stack.extend([(a0, a1, s, b1), (a0, a1, b0, s)])
    out.sort()
    return out, largest


def _tiles_from_cells(rects: List[Tuple[int, int, int, int]], grid: _Grid, margin_keys: int
                      ) -> _Tiles:
    nu, nv = grid.n
    core = np.empty((len(rects), 4), dtype=np.int64)
    members: List[np.ndarray] = []
    owners: List[np.ndarray] = []
    for t, (a0, a1, b0, b1) in enumerate(rects):
        u0 = -_BIG if a0 == 0 else grid.kmin[0] + a0 * grid.g[0]
        u1 = _BIG if a1 == nu else grid.kmin[0] + a1 * grid.g[0]
        v0 = -_BIG if b0 == 0 else grid.kmin[1] + b0 * grid.g[1]
        v1 = _BIG if b1 == nv else grid.kmin[1] + b1 * grid.g[1]
        core[t] = (u0, u1, v0, v1)
        # the cells that the extended rectangle [u0 - m, u1 + m) x [v0 - m, v1 + m) touches
        ku_end = grid.kmin[0] + nu * grid.g[0]
        kv_end = grid.kmin[1] + nv * grid.g[1]
        ca0 = (max(u0 - margin_keys, grid.kmin[0]) - grid.kmin[0]) // grid.g[0]
        ca1 = (min(u1 + margin_keys, ku_end) - 1 - grid.kmin[0]) // grid.g[0] + 1
        cb0 = (max(v0 - margin_keys, grid.kmin[1]) - grid.kmin[1]) // grid.g[1]
        cb1 = (min(v1 + margin_keys, kv_end) - 1 - grid.kmin[1]) // grid.g[1] + 1
        cu, cv = np.meshgrid(np.arange(ca0, ca1), np.arange(cb0, cb1), indexing="ij")
        cells = (cu * nv + cv).ravel()
        members.append(cells)
        owners.append(np.full(cells.size, t, dtype=np.int32))
    cells_all = np.concatenate(members) if members else np.zeros(0, np.int64)
    owner_all = np.concatenate(owners) if owners else np.zeros(0, np.int32)
    order = np.argsort(cells_all, kind="stable")
    counts = np.bincount(cells_all, minlength=nu * nv)
    ptr = np.zeros(nu * nv + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    return _Tiles(core=core, margin_keys=margin_keys, ptr=ptr, idx=owner_all[order])
