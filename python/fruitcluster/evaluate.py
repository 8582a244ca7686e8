"""The paper's counting rule (Zhao et al. 2020, Section 3.2, Tables 1-2).

A detection lying on or in a ground-truth fruit (Euclidean distance to the fruit's centre at
most its radius plus ``tolerance``; the nearest such fruit when several qualify) is a true
positive; every further detection on the same fruit is a false positive (a duplicate); a
detection on no fruit is a false positive; a fruit with no detection is a false negative.
Rates are over the number of ground-truth fruits, as in the paper's tables.
"""

from __future__ import annotations

import numpy as np

from . import _checks
from .results import Score

__all__ = ["Score", "evaluate", "match_detections"]


def match_detections(centers: np.ndarray, gt_centers: np.ndarray, gt_radii: np.ndarray,
                     tolerance: float = 0.01) -> np.ndarray:
    """Fruit index (K,) int64 each detection lies on, -1 where it lies on no fruit.

    A detection lies on fruit f when ``|c - gt_centers[f]| <= gt_radii[f] + tolerance``; of
    several such fruits the one with the nearest centre is taken (ties to the lowest index).
    Inputs must already be validated float64 arrays (K, 3), (F, 3), (F,).
    """
    k, f = centers.shape[0], gt_centers.shape[0]
    out = np.full(k, -1, dtype=np.int64)
    if k == 0 or f == 0:
        return out
    # Chunk over detections so memory stays O(chunk * F).
    chunk = max(1, 4_000_000 // max(f, 1))
    for start in range(0, k, chunk):
        c = centers[start:start + chunk]
        d = np.sqrt(((c[:, None, :] - gt_centers[None, :, :]) ** 2).sum(axis=2))
        d = np.where(d <= gt_radii[None, :] + tolerance, d, np.inf)
        best = np.argmin(d, axis=1)
        hit = np.isfinite(d[np.arange(c.shape[0]), best])
        out[start:start + chunk] = np.where(hit, best, -1)
    return out


def evaluate(centers: object, gt_centers: object, gt_radii: object,
             tolerance: float = 0.01) -> Score:
    """Score detections against ground truth with the paper's counting rule.

    Parameters
    ----------
    centers:
        (K, 3) detected fruit positions, metres (any float dtype; K = 0 allowed).
    gt_centers:
        (F, 3) true fruit centres, metres, in the same frame as ``centers`` (F = 0 allowed).
    gt_radii:
        (F,) true fruit radii, metres, positive.
    tolerance:
        Extra distance allowed beyond a fruit's radius, metres (>= 0).

    Returns
    -------
    Score
        ``tp``, ``fp``, ``fn`` and rates over the number of ground-truth fruits. With no
        ground-truth fruits every rate over F (tpr, fpr, fnr, recall) is 0.0, not NaN; with no
        detections precision is 0.0; f1 is 0.0 when precision + recall is 0.

    Raises
    ------
    ValueError
        Naming the argument, for a wrong shape, NaN/inf values, non-positive radii, mismatched
        lengths or a negative/non-finite tolerance.
    TypeError
        For a value that is not an array at all.
    """
    c = _checks.coordinates(centers, "centers")
    g = _checks.coordinates(gt_centers, "gt_centers")
    r = _checks.positive_values(gt_radii, "gt_radii", g.shape[0], "gt_centers")
    tol = _checks.real(tolerance, "tolerance", minimum=0.0)

    det_fruit = match_detections(c, g, r, tol)
    n_fruits, n_det = g.shape[0], c.shape[0]
    fruit_det = np.full(n_fruits, -1, dtype=np.int64)
    on_fruit = np.flatnonzero(det_fruit >= 0)
    if on_fruit.size:
        # The first detection (in the given order) on each fruit is its true positive.
        fruits, first = np.unique(det_fruit[on_fruit], return_index=True)
        fruit_det[fruits] = on_fruit[first]
    tp = int(np.count_nonzero(fruit_det >= 0))
    fp = n_det - tp
    fn = n_fruits - tp

    def ratio(a: int, b: int) -> float:
        return float(a) / float(b) if b > 0 else 0.0

    precision = ratio(tp, tp + fp)
    recall = ratio(tp, tp + fn)
    f1 = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Score(
        tp=tp, fp=fp, fn=fn,
        tpr=ratio(tp, n_fruits), fpr=ratio(fp, n_fruits), fnr=ratio(fn, n_fruits),
        precision=precision, recall=recall, f1=f1,
        n_fruits=n_fruits, n_detections=n_det,
        detection_fruit=det_fruit, fruit_detection=fruit_det,
    )
