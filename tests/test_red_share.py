"""The red-share acceptance test of the refinement (``min_red_ratio``, docs/ACCURACY.md
"Misses on single-view scans"): a fruit is red by its chromaticity (R - G) / R, which shading
does not change, not by R - G, which it does."""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc


def _cap(centre: tuple[float, float, float], rgb: tuple[int, int, int], seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera-facing half of a noisy 4 cm sphere (about 2 mm spacing), one colour."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < 0.0]
    xyz = np.asarray(centre) + d * (0.04 + rng.normal(0.0, 0.0008, (len(d), 1)))
    col = np.clip(np.asarray(rgb) + rng.normal(0.0, 3.0, (len(d), 3)), 0, 255).astype(np.uint8)
    return xyz, col


def test_a_shaded_ripe_fruit_counts_and_a_brown_body_does_not() -> None:
    dark, dark_rgb = _cap((0.0, 0.0, 0.8), (70, 12, 10), 1)        # R - G 58, share 0.83
    brown, brown_rgb = _cap((0.25, 0.0, 0.8), (160, 110, 60), 2)   # R - G 50, share 0.31
    xyz, rgb = np.vstack([dark, brown]), np.vstack([dark_rgb, brown_rgb])
    assert fc.color_filter(rgb, delta=40.0).mean() > 0.95          # both pass the colour filter
    det = fc.detect(xyz, rgb)
    truth = np.array([[0.0, 0.0, 0.8]])
    s = fc.evaluate(det.centers, truth, np.array([0.04]))
    assert (s.tp, s.fp, s.fn) == (1, 0, 0)
    # the mean R - G of the old default rejects the shaded fruit; both off keep the brown body
    assert len(fc.detect(xyz, rgb, min_redness=60.0, min_red_ratio=0.0)) == 0
    assert len(fc.detect(xyz, rgb, min_red_ratio=0.0)) == 2


@pytest.mark.parametrize("scale", [1.0, 0.6, 0.35])
def test_the_share_does_not_change_with_the_light(scale: float) -> None:
    xyz, rgb = _cap((0.0, 0.0, 0.8), (200, 30, 25), 3)
    shaded = np.round(rgb * scale).astype(np.uint8)
    det = fc.detect(xyz, shaded)
    assert len(det) == 1
    assert np.linalg.norm(det.centers[0] - [0.0, 0.0, 0.8]) < 0.01
