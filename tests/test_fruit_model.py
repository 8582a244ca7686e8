"""The ellipsoid fruit model (rust/core/src/ellipsoid.rs) through Python: fit_ellipsoid on
synthetic fruit against the shapes that made them, and the per-fruit description that
refine_detections / detect report with each fruit model."""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc
import fruitcluster.refine as fr


def _rotation(axis: np.ndarray) -> np.ndarray:
    """Rows: axis, then two unit vectors perpendicular to it."""
    a = axis / np.linalg.norm(axis)
    b = np.cross(a, [0.3, 1.0, 0.1])
    b /= np.linalg.norm(b)
    return np.vstack([a, b, np.cross(a, b)])


def _ellipsoid(rng: np.random.Generator, c: np.ndarray, semi: np.ndarray, axis: np.ndarray, n: int,
               noise: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    local = d * semi * (1 + rng.normal(0, noise, (n, 1)) / semi[1])
    return c + local @ _rotation(axis)


@pytest.mark.parametrize("seed", range(4))
def test_fit_ellipsoid_recovers_random_fruit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    c = rng.uniform(-5, 5, 3)  # far from the origin: any frame
    width = rng.uniform(0.03, 0.045)
    semi = np.array([width * rng.uniform(1.0, 2.2), width, width])
    axis = rng.normal(size=3)
    f = fr.fit_ellipsoid(_ellipsoid(rng, c, semi, axis, 2000, 0.0005))
    assert f.ok and f.n == 2000
    assert np.linalg.norm(f.center - c) < 2e-3
    np.testing.assert_allclose(f.semi_axes, semi, rtol=0.06)
    assert abs(f.length - 2 * semi[0]) / (2 * semi[0]) < 0.06
    assert abs(f.width - 2 * width) / (2 * width) < 0.06
    if semi[0] > 1.2 * width:  # a round fruit has no main axis to recover
        assert abs(f.axis @ axis) / np.linalg.norm(axis) > 0.98
    np.testing.assert_allclose(f.rotation @ f.rotation.T, np.eye(3), atol=1e-9)
    assert f.volume == pytest.approx(4 / 3 * np.pi * np.prod(f.semi_axes))


def test_fit_ellipsoid_degenerate_and_bad_arguments() -> None:
    assert not fr.fit_ellipsoid(np.zeros((5, 3))).ok
    assert not fr.fit_ellipsoid(np.ones((50, 3))).ok
    with pytest.raises(ValueError, match="max_aspect"):
        fr.fit_ellipsoid(np.zeros((20, 3)), max_aspect=0.5)
    with pytest.raises(ValueError, match="min_axis"):
        fr.fit_ellipsoid(np.zeros((20, 3)), min_axis=0.0)


def _two_fruits() -> tuple[np.ndarray, np.ndarray]:
    """A long fruit (16 x 7 cm) and a round one touching it side by side."""
    rng = np.random.default_rng(3)
    long_ = _ellipsoid(rng, np.array([0.0, 0.0, 1.0]), np.array([0.08, 0.035, 0.035]),
                       np.array([0.2, 0.1, 1.0]), 2500, 0.0005)
    round_ = _ellipsoid(rng, np.array([0.075, 0.0, 1.0]), np.array([0.04, 0.04, 0.04]),
                        np.array([0.0, 0.0, 1.0]), 1500, 0.0005)
    return np.vstack([long_, round_]), rng.choice(4000, 12, replace=False)


def test_refine_reports_the_fruit_model_per_fruit() -> None:
    xyz, pick = _two_fruits()
    ell = fr.refine_detections(xyz, centers=xyz[pick], fruit_model="ellipsoid")
    assert len(ell) == 2
    k = int(np.argmax(ell.lengths))
    assert abs(ell.lengths[k] - 0.16) < 0.01 and abs(ell.widths[k] - 0.07) < 0.007
    assert abs(ell.axes[k] @ np.array([0.2, 0.1, 1.0])) / np.linalg.norm([0.2, 0.1, 1.0]) > 0.98
    assert np.allclose(np.linalg.norm(ell.axes, axis=1), 1.0)
    np.testing.assert_allclose(ell.volumes, 4 / 3 * np.pi * np.prod(ell.semi_axes, axis=1))
    np.testing.assert_allclose(ell.radii, ell.semi_axes.max(axis=1))
    assert ell.rms.shape == (2,) and np.all(ell.rms < 0.002)
    sph = fr.refine_detections(xyz, centers=xyz[pick], fruit_model="sphere")
    np.testing.assert_allclose(sph.lengths, 2 * sph.radii)
    np.testing.assert_allclose(sph.widths, 2 * sph.radii)
    assert np.all(np.isnan(sph.axes))


def test_detect_puts_the_fruit_model_on_the_detection() -> None:
    xyz, _ = _two_fruits()
    rgb = np.tile(np.array([[200, 30, 30]], np.uint8), (len(xyz), 1))
    for model in ("ellipsoid", "sphere"):
        det = fc.detect(xyz, rgb, fruit_model=model)
        assert det.params["fruit_model"] == model
        k, fm = len(det), det.fruits
        assert k >= 1 and fm is not None and fm.lengths.shape == (k,) and fm.axes.shape == (k, 3)
        assert fm.widths.shape == fm.volumes.shape == fm.rms.shape == (k,)
    assert len(fc.detect(xyz, rgb, fruit_model="ellipsoid")) == 2  # two fruits, one of them long
    with pytest.raises(ValueError, match="fruit_model"):
        fc.detect(xyz, rgb, fruit_model="box")
    paper = fc.detect(xyz, rgb, refine=False)  # the paper's method as published
    assert paper.fruits is None and len(paper) >= 1
