"""Edge cases of the contract: N = 0, 1, 2, duplicate points, all points identical, k >= N."""

from __future__ import annotations

import numpy as np
import pytest

import fruitcluster as fc
import reference as ref
from conftest import DTYPES, assert_rel, blob_cloud

EMPTY = [np.zeros((0, 3), dtype=d) for d in DTYPES]


@pytest.mark.parametrize("xyz", EMPTY, ids=["f64", "f32"])
def test_empty_input_gives_empty_results(xyz):
    for v in (fc.knn_mean_distance(xyz), fc.knn_mean_distance(xyz, k=1),
              fc.density(xyz), fc.density(xyz, cutoff=None), fc.density(xyz, ra=(0.01, 0.02, 0.03))):
        assert v.shape == (0,) and v.dtype == np.float64
    for two_sided in (True, False):
        m = fc.remove_outliers(xyz, two_sided=two_sided)
        assert m.shape == (0,) and m.dtype == np.bool_
    c = fc.subtractive_clustering(xyz)
    assert c.centers.shape == (0, 3) and c.centers.dtype == np.float64
    assert c.center_indices.shape == (0,) and c.center_indices.dtype == np.int64
    assert c.potentials.shape == (0,) and c.potentials.dtype == np.float64
    assert c.labels.shape == (0,) and c.labels.dtype == np.int64
    g = fc.voxel_downsample(xyz, 0.01)
    assert g.xyz.shape == (0, 3) and g.xyz.dtype == np.float64
    assert g.inverse.shape == (0,) and g.counts.shape == (0,)


@pytest.mark.parametrize("kind", [np.uint8, np.float32, np.float64])
def test_empty_colours(kind):
    m = fc.color_filter(np.zeros((0, 3), dtype=kind))
    assert m.shape == (0,) and m.dtype == np.bool_


def test_detect_on_empty_scene():
    d = fc.detect(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8))
    assert d.centers.shape == (0, 3) and d.centers.dtype == np.float64
    assert d.fruit_mask.shape == (0,) and d.fruit_mask.dtype == np.bool_
    assert d.inlier_mask.shape == (0,) and d.inlier_mask.dtype == np.bool_
    assert d.labels.shape == (0,) and d.labels.dtype == np.int64


def test_evaluate_empty_sides():
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    s = fc.evaluate(np.zeros((0, 3)), gt, [0.04, 0.04])
    assert (s.tp, s.fp, s.fn) == (0, 0, 2)
    s = fc.evaluate(gt, np.zeros((0, 3)), np.zeros(0))
    assert (s.tp, s.fp, s.fn) == (0, 2, 0)
    s = fc.evaluate(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    assert (s.tp, s.fp, s.fn) == (0, 0, 0)


@pytest.mark.parametrize("dtype", DTYPES, ids=["f64", "f32"])
def test_single_point(dtype):
    p = np.array([[0.1, 0.2, 0.3]], dtype=dtype)
    d = fc.knn_mean_distance(p, k=16)
    assert d.shape == (1,) and d.dtype == np.float64
    np.testing.assert_array_equal(d, ref.knn_mean_distance(p, 16))  # no other point: 0
    np.testing.assert_array_equal(fc.remove_outliers(p), ref.remove_outliers(p))
    for cutoff in (None, 1.0):
        np.testing.assert_array_equal(fc.density(p, cutoff=cutoff), [1.0])
    c = fc.subtractive_clustering(p)
    np.testing.assert_array_equal(c.center_indices, [0])
    np.testing.assert_array_equal(c.potentials, [1.0])
    np.testing.assert_array_equal(c.labels, [0])
    np.testing.assert_array_equal(c.centers, p.astype(np.float64))


@pytest.mark.parametrize("gap", [0.001, 0.01, 0.03, 0.2])
def test_two_points(gap):
    p = np.array([[0.1, 0.1, 0.1], [0.1 + gap, 0.1, 0.1]])
    assert_rel(fc.knn_mean_distance(p), [gap, gap], 1e-9, "knn")
    for cutoff in (None, 1.0, 2.5):
        assert_rel(fc.density(p, cutoff=cutoff), ref.density(p, 0.02, cutoff), 1e-9, "density")
    c = fc.subtractive_clustering(p, t_min=0.15)
    w = ref.subtractive_clustering(p, t_min=0.15)
    np.testing.assert_array_equal(c.center_indices, w.center_indices)  # tie -> index 0 first
    np.testing.assert_allclose(c.potentials, w.potentials, rtol=1e-9)
    np.testing.assert_array_equal(c.labels, w.labels)


@pytest.mark.parametrize("n", [2, 3, 50])
@pytest.mark.parametrize("dtype", DTYPES, ids=["f64", "f32"])
def test_all_points_identical(n, dtype):
    p = np.tile(np.array([[0.11, 0.07, 0.52]], dtype=dtype), (n, 1))
    np.testing.assert_array_equal(fc.knn_mean_distance(p), np.zeros(n))
    for two_sided in (True, False):
        np.testing.assert_array_equal(fc.remove_outliers(p, two_sided=two_sided),
                                      ref.remove_outliers(p, two_sided=two_sided))
    for cutoff in (None, 1.0, 2.5):
        assert_rel(fc.density(p, cutoff=cutoff), np.full(n, float(n)), 1e-12, "density")
    c = fc.subtractive_clustering(p)
    np.testing.assert_array_equal(c.center_indices, [0])
    assert c.potentials[0] == pytest.approx(n, rel=1e-12)
    np.testing.assert_array_equal(c.labels, np.zeros(n, dtype=np.int64))
    g = fc.voxel_downsample(p, 0.01)
    assert len(g.counts) == 1 and g.counts[0] == n


def test_duplicate_points():
    base = blob_cloud(3, 400, clutter=0.0)
    rng = np.random.default_rng(3)
    p = np.concatenate([base, base[rng.integers(0, 400, 100)]])
    assert_rel(fc.knn_mean_distance(p, k=4), ref.knn_mean_distance(p, 4), 1e-9, "knn")
    for cutoff in (None, 1.0):
        assert_rel(fc.density(p, cutoff=cutoff), ref.density(p, 0.02, cutoff), 1e-9, "density")
    dup_pairs = {tuple(r) for r in p[400:]}
    d = fc.knn_mean_distance(p, k=1)
    assert np.all(d[[tuple(r) in dup_pairs for r in p]] == 0.0), "a duplicate is a neighbour at 0"


@pytest.mark.parametrize("where", ["after", "before"])
def test_tie_on_density_breaks_to_lowest_index(where):
    """Two copies of the densest point have bit-identical densities: the lower index wins."""
    base = blob_cloud(5, 500, clutter=0.0)
    top = int(np.argmax(ref.density(base)))
    if where == "after":
        p = np.concatenate([base, base[top:top + 1]])
        first = top
    else:
        p = np.concatenate([base[top:top + 1], base])
        first = 0
    d = fc.density(p)
    dup = len(base) if where == "after" else top + 1
    assert d[first] == d[dup], "duplicate points must get bit-identical densities"
    c = fc.subtractive_clustering(p)
    assert c.center_indices[0] == first
    assert dup not in set(c.center_indices.tolist())


def test_k_at_least_n():
    p = blob_cloud(9, 40)
    for k in (39, 40, 41, 1000):
        assert_rel(fc.knn_mean_distance(p, k=k), ref.knn_mean_distance(p, 39), 1e-9, f"k={k}")
        np.testing.assert_array_equal(fc.remove_outliers(p, k=k, alpha=0.6),
                                      ref.remove_outliers(p, 39, 0.6))
