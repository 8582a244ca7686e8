"""The Rust refinement (rust/core/src/refine.rs) against the NumPy implementation it replaced
(tests/reference_refine.py): the same detections, decision for decision, on the inputs
`detect` hands to the refinement and on synthetic spheres that exercise every step."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import fruitcluster as fc
import fruitcluster.refine as fr
from fruitcluster import scenes

import reference_refine as ref

FIELDS = ["centers", "radii", "paper_centers", "potentials", "n_points", "rms", "inlier_fraction",
          "group", "labels", "redness"]


def assert_same(got: fr.Refined, want: fr.Refined) -> None:
    assert len(got) == len(want)
    for f in FIELDS:
        g, w = getattr(got, f), getattr(want, f)
        if w is None:
            assert g is None, f
            continue
        assert g.shape == w.shape, f
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-12, err_msg=f)


def _refine_inputs(monkeypatch: pytest.MonkeyPatch, xyz: np.ndarray, rgb: np.ndarray) -> tuple[Any, Any]:
    """The arguments detect passes to refine_detections."""
    seen: dict[str, Any] = {}
    real = fr.refine_detections

    def spy(*a: Any, **k: Any) -> fr.Refined:
        seen["a"], seen["k"] = a, k
        return real(*a, **k)

    monkeypatch.setattr(fr, "refine_detections", spy)
    fc.detect(xyz, rgb)
    monkeypatch.undo()
    return seen["a"], seen["k"]


@pytest.mark.parametrize("seed,plants", [(9001, 1), (101, 1), (6, 3)])
def test_same_detections_as_numpy_on_scenes(monkeypatch: pytest.MonkeyPatch, seed: int, plants: int) -> None:
    s = scenes.make_scene(seed, n_plants=plants)
    a, k = _refine_inputs(monkeypatch, s.xyz, s.rgb)
    k.pop("fruit_model")
    got = fr.refine_detections(*a, fruit_model="sphere", **k)
    assert len(got) >= 10 * plants  # a real scene: many fruits, many merges and fragments
    assert_same(got, ref.refine_detections(*a, **k))


def _synthetic(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Touching and separate noisy sphere caps, a flat patch, scattered points; cluster
    centres sprinkled over them (several per fruit) with random potentials."""
    rng = np.random.default_rng(seed)
    parts = []
    red = []
    for _ in range(rng.integers(3, 8)):
        c = rng.uniform(-0.15, 0.15, 3)
        r = rng.uniform(0.02, 0.045)
        n = int(rng.integers(60, 600))
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d = d[d[:, 2] > rng.uniform(-0.8, 0.3)]  # a visible cap
        parts.append(c + d * (r + rng.normal(0, 0.0008, (len(d), 1))))
        red.append(np.full(len(d), rng.uniform(30, 120)))
    flat = np.c_[rng.uniform(-0.1, 0.1, (300, 2)), np.full(300, rng.uniform(-0.2, 0.2))]
    noise = rng.uniform(-0.2, 0.2, (40, 3))
    xyz = np.concatenate(parts + [flat, noise])
    redness = np.concatenate(red + [np.full(len(flat), 80.0), np.full(len(noise), 70.0)])
    rgb = np.c_[redness + 50, np.full(len(xyz), 50.0), np.zeros(len(xyz))]
    centres = xyz[rng.choice(len(xyz), size=min(len(xyz), int(rng.integers(10, 60))), replace=False)]
    return xyz, rgb, centres, rng.uniform(1, 10, len(centres))


@pytest.mark.parametrize("seed", range(12))
def test_same_detections_as_numpy_on_synthetic_spheres(seed: int) -> None:
    xyz, rgb, centres, pot = _synthetic(seed)
    kw: dict[str, Any] = dict(centers=centres, potentials=pot, rgb=rgb, min_redness=40.0)
    assert_same(fr.refine_detections(xyz, fruit_model="sphere", **kw), ref.refine_detections(xyz, **kw))
    # without colours, and with other thresholds
    kw = dict(centers=centres, potentials=pot, merge_fraction=0.6, absorb_fraction=0.4, reassign=1)
    assert_same(fr.refine_detections(xyz, fruit_model="sphere", **kw), ref.refine_detections(xyz, **kw))


def test_bad_arguments_raise_value_error() -> None:
    xyz, rgb, centres, pot = _synthetic(0)
    with pytest.raises(ValueError, match="potentials"):
        fr.refine_detections(xyz, centers=centres, potentials=pot[:-1])
    with pytest.raises(ValueError, match="rgb"):
        fr.refine_detections(xyz, centers=centres, rgb=rgb[:-1])
    with pytest.raises(ValueError, match="min_points"):
        fr.refine_detections(xyz, centers=centres, min_points=-1)
    with pytest.raises(ValueError, match="r_max"):
        fr.refine_detections(xyz, centers=centres, r_max=float("nan"))
    with pytest.raises(ValueError, match="r_min"):
        fr.refine_detections(xyz, centers=centres, r_min=0.0)
    with pytest.raises(ValueError, match="xyz"):
        fr.refine_detections(np.full((5, 3), np.nan), centers=centres)
    with pytest.raises(ValueError, match="fruit_model"):
        fr.refine_detections(xyz, centers=centres, fruit_model="cube")
    with pytest.raises(ValueError, match="max_aspect"):
        fr.refine_detections(xyz, centers=centres, max_aspect=0.5)
    with pytest.raises(ValueError, match="max_axis"):
        fr.refine_detections(xyz, centers=centres, max_axis=-1.0)
