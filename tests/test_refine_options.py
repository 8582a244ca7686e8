"""refine_detections' grouped settings (RefineOptions) and the single keywords over them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fruitcluster import refine as fr


def _spheres(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy caps of three spheres (one elongated) and a few centres on each."""
    rng = np.random.default_rng(seed)
    pts = []
    for c, a in (((0.0, 0.0, 0.0), (0.04, 0.04, 0.04)), ((0.2, 0.0, 0.0), (0.03, 0.03, 0.03)),
                 ((0.0, 0.25, 0.0), (0.08, 0.035, 0.035))):
        u = rng.normal(size=(1500, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        u = u[u[:, 2] > -0.3]
        pts.append(np.asarray(c) + u * np.asarray(a) + rng.normal(0, 0.001, u.shape))
    xyz = np.concatenate(pts)
    return xyz, xyz[rng.choice(len(xyz), 12, replace=False)]


def _same(a: fr.Refined, b: fr.Refined) -> None:
    for f in dataclasses.fields(fr.Refined):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            assert x is None and y is None, f.name
        else:
            np.testing.assert_array_equal(x, y, err_msg=f.name)


@pytest.mark.parametrize("model", ["sphere", "ellipsoid"])
def test_options_and_single_keywords_give_the_same_result(model: str) -> None:
    xyz, centres = _spheres(4)
    flat = fr.refine_detections(xyz, centers=centres, fruit_model=model, r_max=0.08,
                                min_points=20)
    opts = fr.RefineOptions(fruit_model=model, r_max=0.08, min_points=20)
    _same(fr.refine_detections(xyz, centers=centres, options=opts), flat)
    # single keywords replace those of the options
    base = fr.RefineOptions(fruit_model=model, r_max=0.05)
    _same(fr.refine_detections(xyz, centers=centres, options=base, r_max=0.08, min_points=20),
          flat)
    assert len(flat) >= 2


def test_options_are_checked_when_made() -> None:
    with pytest.raises(ValueError, match="fruit_model"):
        fr.RefineOptions(fruit_model="cube")
    with pytest.raises(ValueError, match="r_max"):
        fr.RefineOptions(r_max=float("nan"))
    with pytest.raises(ValueError, match="min_points"):
        fr.RefineOptions(min_points=-1)
    with pytest.raises(TypeError, match="reassign"):
        fr.RefineOptions(reassign=1.5)  # type: ignore[arg-type]
    xyz, centres = _spheres(1)
    with pytest.raises(TypeError, match="radius"):
        fr.refine_detections(xyz, centers=centres, radius=0.04)
    with pytest.raises(TypeError, match="options"):
        fr.refine_detections(xyz, centers=centres, options={"r_max": 0.08})  # type: ignore[arg-type]
    o = fr.RefineOptions(min_redness=np.float32(60))  # type: ignore[arg-type]
    assert type(o.min_redness) is float and o.min_redness == 60.0


def test_defaults_and_extent() -> None:
    assert fr.RefineOptions().fruit_model == "ellipsoid"
    o = fr.RefineOptions(fruit_model="sphere")
    assert o.native()["accept_rms"] == 0.006 and o.native()["merge_max_rms"] == 0.0045
    assert o.native()["reassign"] == 2
    e = fr.RefineOptions(fruit_model="ellipsoid")
    assert e.native()["accept_rms"] == 0.007 and e.native()["merge_max_rms"] == 0.0045
    assert o.native()["merge_fraction"] == 0.8 and e.native()["merge_fraction"] == 0.9
    assert o.native()["merge_rms_ratio"] == 1.6 and e.native()["merge_rms_ratio"] == 1.1
    assert e.native()["reassign"] == 1 and fr.RefineOptions(reassign=3).native()["reassign"] == 3
    assert e.native()["model"] == "ellipsoid" and "fruit_model" not in e.native()
    assert o.max_extent == o.r_max and e.max_extent == max(e.max_axis, e.r_max)
    # every setting is a keyword of the native refinement
    assert set(o.native()) == {f.name for f in dataclasses.fields(fr.RefineOptions)} - {"fruit_model"} | {"model"}
