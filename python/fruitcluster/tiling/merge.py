"""Fruits across tiles: each tile keeps the detections it owns (the fitted centre, or the
cluster centre without refinement, lies in its core: the cores partition the plane, so every
fruit is reported by exactly one tile), and the tiles' detections are merged into one list,
sorted as the in-memory run sorts them (by potential, highest first).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..results import Detection, FruitModels
from .plan import _BIG, _in_core, _Lattice


def _owned(det: Detection, core: Tuple[int, int, int, int], lattice: _Lattice, inliers: int,
           margin_keys: int = 0, reach: Optional[Tuple[float, float]] = None) -> Dict[str, Any]:
    """The detections of one tile whose centre lies in its ``core`` (keys on ``lattice``), as
    a row of plain arrays (what a task returns): ``centers``, ``potentials``, ``fruits`` (the
    fruit-model columns, None without refinement), the tile's owned ``inliers`` and
    ``edge_fruits``.

    ``edge_fruits`` counts the owned fruits that may differ from the in-memory run: with
    ``reach = (a, b)``, a fruit of bounding radius R is decided by points up to a R + b from
    its centre (see :func:`fruitcluster.tiling.plan._body_reach`), and the tile holds the
    points within ``margin_keys`` of its core only. None at the default margin, which holds
    the largest body (a fruit's R is at most the body's largest extent).
    """
    centers = np.asarray(det.centers, dtype=np.float64).reshape(-1, 3)
    mine = _in_core(core, lattice.keys(centers))
    fruits = None if det.fruits is None else \
        {name: np.asarray(v)[mine] for name, v in det.fruits.columns().items()}
    edge = 0
    if reach is not None and fruits is not None:
        edge = int(np.count_nonzero(_edge_distance(centers[mine], core, lattice, margin_keys)
                                    < reach[0] * fruits["radii"] + reach[1]))
    return {"inliers": inliers, "centers": centers[mine],
            "potentials": np.asarray(det.potentials, dtype=np.float64)[mine], "fruits": fruits,
            "edge_fruits": edge}


def _edge_distance(centers: np.ndarray, core: Tuple[int, int, int, int], lattice: _Lattice,
                   margin_keys: int) -> np.ndarray:
    """(n,) distance (metres, on the tiling axes) from each centre to the outer edge of the
    points its tile holds (its core grown by ``margin_keys``; inf where the tile is unbounded)."""
    u, v = lattice.axes
    out = np.full(centers.shape[0], np.inf)
    for axis, lo, hi in ((u, core[0], core[1]), (v, core[2], core[3])):
        x = centers[:, axis]
        if abs(lo) < _BIG:
            out = np.minimum(out, x - (lo - margin_keys) * lattice.unit)
        if abs(hi) < _BIG:
            out = np.minimum(out, (hi + margin_keys) * lattice.unit - x)
    return out


def merge_tiles(rows: Sequence[Dict[str, Any]], refine: bool
                ) -> Tuple[np.ndarray, np.ndarray, Optional[FruitModels]]:
    """The owned detections of every tile (rows of :func:`_owned`) as one list: (K, 3) centres,
    (K,) potentials and the fruit models (None without refinement), sorted by potential,
    highest first (ties by x, y, z)."""
    det_rows: List[Dict[str, Any]] = list(rows)
    centers = np.concatenate([r["centers"] for r in det_rows]) if det_rows else np.zeros((0, 3))
    pot = np.concatenate([r["potentials"] for r in det_rows]) if det_rows else np.zeros(0)
    order = np.lexsort((centers[:, 2], centers[:, 1], centers[:, 0], -pot))
    centers, pot = centers[order], pot[order]
    fruits: Optional[FruitModels] = None
    if refine:
        if det_rows and all(r["fruits"] is not None for r in det_rows):
            cols = {name: np.concatenate([r["fruits"][name] for r in det_rows])[order]
                    for name in det_rows[0]["fruits"]}
            fruits = FruitModels(**cols)
        elif not det_rows:
            fruits = FruitModels(centers=np.zeros((0, 3)), radii=np.zeros(0),
                                 n_points=np.zeros(0, np.int64), paper_centers=np.zeros((0, 3)))
    return centers, pot, fruits
