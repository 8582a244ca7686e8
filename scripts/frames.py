"""How much detect() moves with the frame (docs/ACCURACY.md, "Frames").

Each tuning plant is moved by one random rigid transform (seeded), detect() runs in the new
frame, its detections are mapped back and compared with those of the scene's own frame:
scores, plants whose count changed, and how far each original detection is from the nearest
moved-back one. Modes:

* ``trans``: a shift uniform in +-50 m per axis; ``trans-voxel`` / ``trans-12mm``: the shift
  rounded to whole 4 mm voxels / whole 12 mm cells (the voxel grid's and the refinement's
  former touching-segment cells, now exact distances); ``trans-novox``: any shift, no voxel grid (``voxel_size=None``);
* ``rot``: a uniform random rotation and a shift; ``rot-novox``: the same without voxel grid;
* ``perm``: a quarter turn about x (z up -> z as depth: cells onto cells) and a whole-cell shift;
* ``shuffle``: the same frame, the refinement's input points (and their colours) in a random
  order (its labels mapped back).

    python scripts/frames.py rot
"""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import Any

import numpy as np

import fruitcluster.refine as fr
from fruitcluster import detect
from fruitcluster.scenes._row import transform_scene
from fruitcluster.validation import Tally, cached_scene, score_scene, select

MODES = ("trans", "trans-voxel", "trans-12mm", "trans-novox", "rot", "rot-novox", "perm", "shuffle")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniform random rotation (3, 3) (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def transform(mode: str, rng: np.random.Generator) -> np.ndarray:
    """The rigid transform (4, 4) of ``mode`` (see the module docstring)."""
    t = np.eye(4)
    if mode.startswith("rot"):
        t[:3, :3] = random_rotation(rng)
    t[:3, 3] = rng.uniform(-50, 50, 3)
    if mode == "trans-voxel":
        t[:3, 3] = np.round(t[:3, 3] / 0.004) * 0.004
    if mode in ("trans-12mm", "perm"):
        t[:3, 3] = np.round(t[:3, 3] / 0.012) * 0.012
    if mode == "perm":
        t[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    return t


def nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each row of ``a`` (K, 3) the distance to the nearest row of ``b`` (inf if none)."""
    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), np.inf)
    return np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)


def detect_shuffled(xyz: np.ndarray, rgb: np.ndarray, rng: np.random.Generator) -> Any:
    """detect() with the points handed to the refinement (and their colours) in a random order
    (the refinement's labels mapped back to the original order)."""
    real = fr.refine_detections

    def shuffled(points: np.ndarray, *a: Any, rgb: Any = None, **k: Any) -> Any:
        perm = rng.permutation(len(points))
        r = real(np.asarray(points)[perm], *a, rgb=None if rgb is None else np.asarray(rgb)[perm], **k)
        labels = np.empty_like(r.labels)
        labels[perm] = r.labels
        return replace(r, labels=labels)

    fr.refine_detections = shuffled  # type: ignore[assignment]
    try:
        return detect(xyz, rgb)
    finally:
        fr.refine_detections = real  # type: ignore[assignment]


def measure(mode: str, seed: int = 13) -> dict[str, Any]:
    """The frame measurement of ``mode`` on the tuning split."""
    kw: dict[str, Any] = {"voxel_size": None} if mode.endswith("novox") else {}
    rng = np.random.default_rng(seed)
    own, moved = Tally(), Tally()
    changed, shifts = 0, []
    for fam, s in select("tuning"):
        scene = cached_scene(fam, s)
        d0 = detect(scene.xyz, scene.rgb, **kw)
        own.add(score_scene(scene, d0.centers))
        if mode == "shuffle":
            t, other = np.eye(4), scene
            d1 = detect_shuffled(scene.xyz, scene.rgb, rng)
        else:
            t = transform(mode, rng)
            other = transform_scene(scene, t, "test")
            d1 = detect(other.xyz, other.rgb, **kw)
        moved.add(score_scene(other, d1.centers))
        back = (d1.centers - t[:3, 3]) @ t[:3, :3]  # x' = R x + t  ->  x = R^T (x' - t)
        changed += len(d1) != len(d0)
        shifts.extend(nearest(d0.centers, back).tolist())
    return dict(own=own, moved=moved, changed=changed, shifts=np.array(shifts))


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0] not in MODES:
        print(__doc__, file=sys.stderr)
        return 2
    r = measure(argv[0])
    own, moved, d = r["own"], r["moved"], r["shifts"]
    fin = d[np.isfinite(d)]
    print(f"{argv[0]}: own frame TP/FP/FN {own.tp}/{own.fp}/{own.fn}, moved {moved.tp}/{moved.fp}/{moved.fn}; "
          f"plants with another count {r['changed']} of {own.n_scenes}; centre shift median "
          f"{1e3 * np.median(fin):.3g} mm, p90 {1e3 * np.quantile(fin, 0.9):.3g} mm, "
          f"within 1 um {100 * np.mean(d < 1e-6):.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
