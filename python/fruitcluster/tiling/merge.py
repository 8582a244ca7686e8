"""Fruits across tiles: each tile keeps the detections it owns (the fitted centre, or the
cluster centre without refinement, lies in its core: the cores partition the plane, so every
fruit is reported by exactly one tile), and the tiles' detections are merged into one list,
sorted as the in-memory run sorts them (by potential, highest first).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..results import Detection, FruitModels
from .plan import _in_core, _Lattice


def _owned(det: Detection, core: Tuple[int, int, int, int], lattice: _Lattice, inliers: int
           ) -> Dict[str, Any]:
    """The detections of one tile whose centre lies in its ``core`` (keys on ``lattice``), as
    a row of plain arrays (what a task returns): ``centers``, ``potentials``, ``fruits`` (the
    fruit-model columns, None without refinement) and the tile's owned ``inliers``."""
    centers = np.asarray(det.centers, dtype=np.float64).reshape(-1, 3)
    mine = _in_core(core, lattice.keys(centers))
    fruits = None if det.fruits is None else \
        {name: np.asarray(v)[mine] for name, v in det.fruits.columns().items()}
    return {"inliers": inliers, "centers": centers[mine],
            "potentials": np.asarray(det.potentials, dtype=np.float64)[mine], "fruits": fruits}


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
