"""detect() in other frames: what must not move when the scan's coordinates do (issue 13).

The voxel grid (4 mm) is an axis-aligned grid anchored at the origin, so a general rotation
or a shift by a fraction of a voxel changes which points share a voxel, and with it the
result (measured in docs/ACCURACY.md, "Frames"; the refinement's touching segments, once
cells of 12 mm too, are now exact distances). What must hold:

* a shift by whole cells of both grids (a multiple of 12 mm), however far from the origin
  (tens of metres: a greenhouse map), gives the same detections moved by the shift: the same
  count, the same labels, centres within a micrometre (no stage may lose precision on
  coordinates far from the origin: squared coordinates, float32, sums of raw coordinates);
* float32 input far from the origin stays within float32's own resolution there;
* the front end (colour filter, voxel grid, outlier removal) is isotropic: a quarter turn,
  which maps grid cells onto grid cells, keeps the same voxels and inliers;
* the refinement does not depend on the order of its points (it refines them in a canonical
  order): the same detections bit for bit, the labels permuted with the points.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import fruitcluster as fc
import fruitcluster.refine as fr
from fruitcluster import scenes
from fruitcluster.frontend import run_front_end
from fruitcluster.params import FrontEndParams

#: Whole cells of the 4 mm voxel grid and of the 12 mm touching-segment cells.
CELL = 0.012


@pytest.fixture(scope="module")
def plant() -> scenes.Scene:
    return scenes.default_scene()


def _moved(det: fc.Detection, shift: np.ndarray) -> np.ndarray:
    return np.asarray(det.centers) - shift


@pytest.mark.parametrize("cells", [(1, 0, 0), (3000, -4000, 250), (-1500, 2500, -5000)])
def test_a_shift_by_whole_cells_moves_the_detections_with_it(plant: scenes.Scene, cells: tuple) -> None:
    shift = CELL * np.array(cells, dtype=np.float64)   # up to 60 m from the origin
    base = fc.detect(plant.xyz, plant.rgb)
    far = fc.detect(plant.xyz + shift, plant.rgb)
    assert len(base) >= 10 and len(far) == len(base)
    np.testing.assert_array_equal(far.labels, base.labels)
    np.testing.assert_array_equal(far.inlier_mask, base.inlier_mask)
    assert np.abs(_moved(far, shift) - base.centers).max() < 1e-6
    assert np.abs(np.asarray(far.paper_centers) - shift - base.paper_centers).max() < 1e-6
    assert np.abs(np.asarray(far.radii) - base.radii).max() < 1e-6
    assert far.fruits is not None and base.fruits is not None
    assert np.abs(np.asarray(far.fruits.lengths) - base.fruits.lengths).max() < 1e-6
    # the score is the frame's too
    s0 = fc.evaluate(base.centers, plant.gt_centers, plant.gt_radii)
    s1 = fc.evaluate(far.centers, plant.gt_centers + shift, plant.gt_radii)
    assert (s1.tp, s1.fp, s1.fn) == (s0.tp, s0.fp, s0.fn)


def test_float32_far_from_the_origin_keeps_its_resolution(plant: scenes.Scene) -> None:
    shift = CELL * np.array([2000.0, -1000.0, 500.0])   # 24 m, -12 m, 6 m
    base = fc.detect(plant.xyz + shift, plant.rgb)
    f32 = fc.detect((plant.xyz + shift).astype(np.float32), plant.rgb)
    # float32 spacing at 24 m is 2 um: the rounded scan is another scan, but one detection
    # per fruit must stay where it was (within a millimetre) for nearly every fruit
    assert abs(len(f32) - len(base)) <= 1
    d = np.linalg.norm(base.centers[:, None] - f32.centers[None], axis=2).min(axis=1)
    assert np.mean(d < 1e-3) >= 0.9


def test_the_front_end_is_isotropic_under_a_quarter_turn(plant: scenes.Scene) -> None:
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # z up -> z as depth
    prm = FrontEndParams()
    a = run_front_end(plant.xyz, plant.rgb, prm, {})
    b = run_front_end(plant.xyz @ turn.T, plant.rgb, prm, {})
    np.testing.assert_array_equal(a.fruit_mask, b.fruit_mask)
    # the same voxels (as sets of input points; their row order follows the grid keys)
    assert a.cloud.shape == b.cloud.shape
    # each voxel named by the first fruit point it holds
    ra = np.argsort(np.unique(a.inverse, return_index=True)[1])
    rb = np.argsort(np.unique(b.inverse, return_index=True)[1])
    np.testing.assert_allclose(b.cloud[rb] @ turn, a.cloud[ra], atol=1e-12)
    np.testing.assert_array_equal(b.keep[rb], a.keep[ra])
    np.testing.assert_array_equal(b.inlier_mask(), a.inlier_mask())
    assert 0 < np.count_nonzero(a.keep) < a.keep.size


def test_the_refinement_does_not_depend_on_the_order_of_its_points(plant: scenes.Scene) -> None:
    seen: dict[str, Any] = {}
    real = fr.refine_detections

    def spy(*a: Any, **k: Any) -> fr.Refined:
        seen["a"], seen["k"] = a, k
        return real(*a, **k)

    fr.refine_detections = spy  # type: ignore[assignment]
    try:
        fc.detect(plant.xyz, plant.rgb)
    finally:
        fr.refine_detections = real  # type: ignore[assignment]
    (xyz, clusters), kw = seen["a"], dict(seen["k"])
    rgb = kw.pop("rgb")
    base = real(xyz, clusters, rgb=rgb, **kw)
    assert len(base) >= 10
    rng = np.random.default_rng(5)
    for perm in (np.arange(len(xyz))[::-1], rng.permutation(len(xyz))):
        got = real(xyz[perm], clusters, rgb=rgb[perm], **kw)
        for f in ("centers", "radii", "paper_centers", "n_points", "rms", "inlier_fraction", "group",
                  "redness", "lengths", "widths", "semi_axes", "volumes"):
            np.testing.assert_array_equal(getattr(got, f), getattr(base, f), err_msg=f)
        np.testing.assert_array_equal(got.labels, base.labels[perm])
