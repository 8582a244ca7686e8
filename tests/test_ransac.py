"""The RANSAC sphere-fitting baseline (the paper's Table 2)."""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc
from fruitcluster.ransac import detect_ransac, spheres_through


def _cap(rng: np.random.Generator, center: np.ndarray, radius: float, n: int, noise: float = 0.0005) -> np.ndarray:
    """Points on the half of a sphere facing -y (what one side of a scan sees)."""
    d = rng.normal(size=(4 * n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 1] < 0][:n]
    return center + d * (radius + rng.normal(0, noise, (d.shape[0], 1)))


def _two_fruit_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centers = np.array([[0.0, 0.0, 1.0], [0.2, 0.05, 0.8]])
    red = np.vstack([_cap(rng, c, 0.04, 1500) for c in centers])
    leaves = rng.uniform([-0.2, -0.1, 0.6], [0.4, 0.2, 1.2], (3000, 3))
    xyz = np.vstack([red, leaves])
    rgb = np.vstack([np.tile([200, 30, 30], (red.shape[0], 1)), np.tile([60, 140, 50], (leaves.shape[0], 1))])
    return xyz, rgb.astype(np.uint8), centers


def test_spheres_through_four_points() -> None:
    rng = np.random.default_rng(1)
    c0, r0 = np.array([0.1, -0.2, 0.3]), 0.05
    d = rng.normal(size=(10, 4, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    c, r = spheres_through(c0 + r0 * d)
    assert np.allclose(c, c0, atol=1e-9) and np.allclose(r, r0, atol=1e-9)
    flat = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]], dtype=float)
    c, r = spheres_through(flat)
    assert np.isnan(r[0])


def test_finds_two_separate_fruits() -> None:
    xyz, rgb, centers = _two_fruit_scene()
    det = detect_ransac(xyz, rgb, voxel_size=None, alpha=None)
    assert len(det) == 2
    d = np.linalg.norm(det.centers[:, None, :] - centers[None], axis=2).min(axis=0)
    assert np.all(d < 0.005)
    assert np.allclose(np.sort(det.radii), 0.04, atol=0.003)
    s = fc.evaluate(det.centers, centers, np.full(2, 0.04))
    assert (s.tp, s.fp, s.fn) == (2, 0, 0)
    # labels and masks are over the input points
    assert det.labels.shape == (xyz.shape[0],) and det.fruit_mask[:3000].all() and not det.fruit_mask[3000:].any()
    assert set(np.unique(det.labels[:3000])) <= {0, 1, -1}


def test_seeded_and_dispatched_from_detect() -> None:
    xyz, rgb, _ = _two_fruit_scene(2)
    a = detect_ransac(xyz, rgb, seed=5)
    b = detect_ransac(xyz, rgb, seed=5)
    assert np.array_equal(a.centers, b.centers)
    c = fc.detect(xyz, rgb, method="ransac", seed=5)
    assert np.array_equal(a.centers, c.centers) and c.params["method"] == "ransac"


def test_on_a_synthetic_plant() -> None:
    from fruitcluster.scenes import make_scene

    s = make_scene(seed=104, resolution=0.7)
    det = fc.detect(s.xyz, s.rgb, method="ransac")
    score = fc.evaluate(det.centers, s.gt_centers, s.gt_radii)
    assert score.tpr >= 0.6  # a working baseline, not a tuned method
    lo, hi = det.params["r_min"], det.params["r_max"]
    assert det.radii is not None and np.all((det.radii >= lo) & (det.radii <= hi))


def test_empty_and_no_fruit() -> None:
    det = detect_ransac(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert det.centers.shape == (0, 3) and det.labels.shape == (0,)
    xyz = np.random.default_rng(0).uniform(0, 1, (500, 3))
    det = detect_ransac(xyz, np.tile(np.array([[50, 150, 50]], np.uint8), (500, 1)))
    assert len(det) == 0


@pytest.mark.parametrize("kw, name", [(dict(r_min=0.05, r_max=0.04), "r_max"), (dict(threshold=0.0), "threshold"),
                                      (dict(min_inliers=2), "min_inliers"), (dict(iterations=0), "iterations")])
def test_bad_arguments(kw: dict, name: str) -> None:
    xyz, rgb, _ = _two_fruit_scene()
    with pytest.raises(ValueError, match=name):
        detect_ransac(xyz, rgb, **kw)
