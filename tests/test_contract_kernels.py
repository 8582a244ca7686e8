"""Contract functions against the plain-NumPy reference (tests/reference.py).

Several seeds, float32 and float64, C / Fortran / strided layouts, anisotropic ra,
cutoff None / 1 / 2.5. float64 to 1e-9 relative, float32 to 1e-4 relative of the
float64 formula evaluated on the same (float32-rounded) values.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import fruitcluster as fc
import reference as ref
from conftest import RTOL, as_layout, assert_rel, blob_cloud

SEEDS = [0, 1, 2]
RAS = [0.02, (0.02, 0.03, 0.015)]
CUTOFFS = [None, 1.0, 2.5]


@functools.lru_cache(maxsize=None)
def values(seed: int, dtype, n: int = 700) -> np.ndarray:
    """The test cloud rounded to dtype, returned as float64 (the 'same values');
    cached (read-only) so each layout reuses one reference computation."""
    v = blob_cloud(seed, n).astype(dtype).astype(np.float64)
    v.setflags(write=False)
    return v


@functools.lru_cache(maxsize=None)
def ref_knn(seed: int, dtype, k: int) -> np.ndarray:
    return ref.knn_mean_distance(values(seed, dtype), k)


@functools.lru_cache(maxsize=None)
def ref_bounds(seed: int, dtype, k: int, alpha: float):
    d = ref_knn(seed, dtype, k)
    mu = d.mean()
    sigma = np.sqrt(np.mean((d - mu) ** 2))
    return d, mu - alpha * sigma, mu + alpha * sigma


@functools.lru_cache(maxsize=None)
def ref_density_band(seed: int, dtype, ra, cutoff, band: float):
    return ref.density(values(seed, dtype, 500), ra, cutoff, band=band)


# ------------------------------------------------------------------ color_filter
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", ["uint8", "float32", "float64"])
@pytest.mark.parametrize("delta", [30.0, 0.0, 77.5])
def test_color_filter_matches_reference(seed, kind, delta, layout):
    rng = np.random.default_rng(seed)
    if kind == "uint8":
        rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
        base = rgb
    else:
        base = rng.random((500, 3)).astype(kind)
    rgb = as_layout(base, layout, dtype=base.dtype)
    got = fc.color_filter(rgb, delta=delta)
    assert got.dtype == np.bool_ and got.shape == (500,)
    np.testing.assert_array_equal(got, ref.color_filter(base, delta))


def test_color_filter_uint8_is_strict_and_does_not_wrap():
    rgb = np.array([[130, 100, 0], [131, 100, 0], [10, 200, 0], [255, 0, 255], [0, 0, 0]],
                   dtype=np.uint8)
    np.testing.assert_array_equal(fc.color_filter(rgb, delta=30.0),
                                  [False, True, False, True, False])
    np.testing.assert_array_equal(fc.color_filter(rgb), ref.color_filter(rgb))


def test_color_filter_float_scale_is_255():
    # R - G = 0.2 on the [0, 1] scale = 51 on the 0..255 scale.
    rgb = np.array([[0.5, 0.3, 0.0]])
    assert fc.color_filter(rgb, delta=50.0)[0]
    assert not fc.color_filter(rgb, delta=52.0)[0]
    rgb = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 0.0]], dtype=np.float32)
    np.testing.assert_array_equal(fc.color_filter(rgb), [True, False])


# ------------------------------------------------------------------ knn_mean_distance
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("k", [1, 5, 16])
def test_knn_mean_distance_matches_reference(seed, k, dtype, layout):
    v = values(seed, dtype)
    got = fc.knn_mean_distance(as_layout(v, layout, dtype), k=k)
    assert got.dtype == np.float64 and got.shape == (len(v),)
    assert_rel(got, ref_knn(seed, dtype, k), RTOL[np.dtype(dtype)], "knn_mean_distance")


def test_knn_mean_distance_default_k_is_16():
    v = values(3, np.float64, 300)
    assert_rel(fc.knn_mean_distance(v), ref.knn_mean_distance(v, 16), 1e-9, "default k")


@pytest.mark.parametrize("k", [299, 300, 301, 10_000])
def test_knn_mean_distance_k_clamped_to_n_minus_1(k):
    v = values(4, np.float64, 300)
    assert_rel(fc.knn_mean_distance(v, k=k), ref.knn_mean_distance(v, 299), 1e-9, f"k={k}")


# ------------------------------------------------------------------ remove_outliers
def _mask_agrees(got, xyz, k, alpha, two_sided, rtol, bounds=None):
    """Masks must agree except where d is within rtol of a bound (rounding may flip it)."""
    d, lo, hi = ref.outlier_bounds(xyz, k, alpha) if bounds is None else bounds
    want = (d < hi) & ((d > lo) if two_sided else True)
    tol = rtol * max(float(np.max(d)) if len(d) else 1.0, 1e-300) * 4
    near = (np.abs(d - hi) <= tol) | ((np.abs(d - lo) <= tol) if two_sided else False)
    assert got.dtype == np.bool_ and got.shape == want.shape
    bad = np.flatnonzero((got != want) & ~near)
    assert len(bad) == 0, (f"{len(bad)} points differ from the reference mask (first {bad[:5]}; "
                           f"d={d[bad[:5]]}, bounds=({lo!r}, {hi!r}))")


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("two_sided", [True, False])
@pytest.mark.parametrize("k,alpha", [(16, 0.6), (8, 1.0), (3, 0.2)])
def test_remove_outliers_matches_reference(seed, two_sided, k, alpha, dtype, layout):
    v = values(seed, dtype)
    got = fc.remove_outliers(as_layout(v, layout, dtype), k=k, alpha=alpha, two_sided=two_sided)
    _mask_agrees(got, v, k, alpha, two_sided, RTOL[np.dtype(dtype)], ref_bounds(seed, dtype, k, alpha))


def test_remove_outliers_defaults_are_k16_alpha06_two_sided():
    v = values(5, np.float64)
    _mask_agrees(fc.remove_outliers(v), v, 16, 0.6, True, 1e-9)


def test_remove_outliers_two_sided_drops_suspiciously_dense_points():
    """The paper's rule is two-sided: a point much closer to its neighbours than
    average (d < mu - alpha*sigma) is dropped, the PCL/Open3D one-sided rule keeps it."""
    v = blob_cloud(6, 700, clutter=0.0)  # far clutter would push mu - alpha*sigma below 0
    d, lo, _ = ref.outlier_bounds(v, 16, 0.6)
    low = d <= lo
    assert low.any(), "test cloud needs points below mu - alpha*sigma"
    assert not fc.remove_outliers(v, two_sided=True)[low].any()
    assert fc.remove_outliers(v, two_sided=False)[low].all()


# ------------------------------------------------------------------ density
def _density_agrees(got, v, ra, cutoff, rtol, bands=None):
    lo, hi = ref.density(v, ra, cutoff, band=max(rtol, 1e-12) * 10) if bands is None else bands
    assert got.dtype == np.float64 and got.shape == (len(v),)
    assert np.all(got >= 1.0 - rtol), "D_i >= 1 (the point itself is included)"
    # inside [lo, hi] widened by rtol: the exact value when no pair is near the cutoff
    tol = rtol * np.maximum(hi, 1.0)
    bad = np.flatnonzero((got < lo - tol) | (got > hi + tol))
    assert len(bad) == 0, (f"density off at {bad[:5]}: got {got[bad[:5]]}, reference "
                           f"[{lo[bad[:5]]}, {hi[bad[:5]]}]")
    same = hi - lo == 0
    if same.any():
        assert_rel(got[same], lo[same], rtol, "density")


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("ra", RAS, ids=["iso", "aniso"])
@pytest.mark.parametrize("cutoff", CUTOFFS, ids=["exact", "c1", "c2.5"])
def test_density_matches_reference(seed, ra, cutoff, dtype, layout):
    v = values(seed, dtype, 500)
    got = fc.density(as_layout(v, layout, dtype), ra=ra, cutoff=cutoff)
    rtol = RTOL[np.dtype(dtype)]
    _density_agrees(got, v, ra, cutoff, rtol, ref_density_band(seed, dtype, ra, cutoff, rtol * 10))


@pytest.mark.parametrize("ra", [0.02, [0.02, 0.03, 0.015], (0.01, 0.01, 0.04),
                                np.array([0.03, 0.02, 0.02])], ids=["float", "list", "tuple", "array"])
def test_density_ra_forms(ra):
    v = values(7, np.float64, 400)
    _density_agrees(fc.density(v, ra=ra), v, ra, 1.0, 1e-9)


def test_density_defaults_are_ra002_cutoff1():
    v = values(8, np.float64, 400)
    _density_agrees(fc.density(v), v, 0.02, 1.0, 1e-9)


def test_density_cutoff_is_inclusive():
    # Two points exactly 1 * ra apart along x (dyadic values: exact in binary).
    ra = 0.25
    v = np.array([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]])
    both = 1.0 + np.exp(-4.0)
    np.testing.assert_allclose(fc.density(v, ra=ra, cutoff=1.0), [both, both], rtol=1e-12)
    np.testing.assert_allclose(fc.density(v, ra=ra, cutoff=0.5), [1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(fc.density(v, ra=ra, cutoff=None), [both, both], rtol=1e-12)


def test_density_anisotropic_axes_are_not_swapped():
    # The neighbour is 0.02 away along z only: only ra_z matters.
    v = np.array([[0.1, 0.1, 0.1], [0.1, 0.1, 0.12]])
    got = fc.density(v, ra=(0.01, 0.02, 0.04), cutoff=None)
    want = 1.0 + np.exp(-((0.02 / 0.02) ** 2))  # (dz / (ra_z/2))^2 = (0.02/0.02)^2
    np.testing.assert_allclose(got, [want, want], rtol=1e-12)


# ------------------------------------------------------------------ voxel_downsample
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("voxel", [0.004, 0.01, 0.05])
def test_voxel_downsample_matches_reference(seed, voxel, dtype, layout):
    v = values(seed, dtype, 1500)
    g = fc.voxel_downsample(as_layout(v, layout, dtype), voxel)
    _, cen, cnt, m = ref.voxel_downsample(v, voxel)
    assert g.xyz.shape == (m, 3) and g.xyz.dtype == np.float64
    assert g.counts.shape == (m,) and g.inverse.shape == (len(v),)
    assert g.counts.sum() == len(v)
    inv = np.asarray(g.inverse)
    np.testing.assert_array_equal(np.asarray(g.counts)[inv], cnt)
    assert_rel(np.asarray(g.xyz)[inv], cen, RTOL[np.dtype(dtype)], "voxel centroids")


def test_voxel_key_is_floor_also_for_negative_coordinates():
    # floor, not truncation toward zero: -0.001 and +0.001 fall in different voxels.
    v = np.array([[-0.001, 0.0, 0.0], [0.001, 0.0, 0.0], [0.003, 0.0, 0.0]])
    g = fc.voxel_downsample(v, 0.004)
    assert len(g.counts) == 2
    inv = np.asarray(g.inverse)
    assert inv[1] == inv[2] != inv[0]
    np.testing.assert_allclose(np.asarray(g.xyz)[inv[1]], [0.002, 0.0, 0.0], rtol=1e-12)


# ------------------------------------------------------------------ evaluate
@pytest.mark.parametrize("seed", range(6))
def test_evaluate_matches_reference(seed):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0, 1, (12, 3))
    radii = rng.uniform(0.03, 0.05, 12)
    near = gt[rng.integers(0, 12, 15)] + rng.normal(0, 0.03, (15, 3))
    far = rng.uniform(0, 1, (5, 3))
    det = np.concatenate([near, far])
    for tol in (0.0, 0.01, 0.05):
        s = fc.evaluate(det, gt, radii, tolerance=tol)
        w = ref.evaluate(det, gt, radii, tol)
        assert (s.tp, s.fp, s.fn) == (w.tp, w.fp, w.fn), f"tolerance {tol}"
        for f in ("tpr", "fpr", "fnr", "precision", "recall", "f1"):
            assert getattr(s, f) == pytest.approx(getattr(w, f), rel=1e-12, abs=1e-15), f


def test_evaluate_counting_rule_by_hand():
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    radii = np.array([0.25, 0.25])
    det = np.array([
        [0.375, 0.0, 0.0],   # exactly radius + tolerance from fruit 0: on it (inclusive)
        [0.0, 0.1, 0.0],     # a second detection on fruit 0: FP
        [3.0, 3.0, 3.0],     # on no fruit: FP
    ])
    s = fc.evaluate(det, gt, radii, tolerance=0.125)
    assert (s.tp, s.fp, s.fn) == (1, 2, 1)
    assert s.tpr == pytest.approx(0.5) and s.fpr == pytest.approx(1.0) and s.fnr == pytest.approx(0.5)
    assert s.precision == pytest.approx(1 / 3) and s.recall == pytest.approx(0.5)
    assert s.f1 == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5))


def test_evaluate_assigns_to_the_nearest_fruit():
    """A detection qualifying for two fruits counts for the nearer one, so a second
    detection that only qualifies for that nearer fruit is an FP (no global matching)."""
    gt = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    radii = np.array([0.06, 0.06])
    det = np.array([[0.06, 0.0, 0.0],    # 0.06 from A, 0.04 from B -> B
                    [0.14, 0.0, 0.0]])   # only on B -> second on B: FP
    s = fc.evaluate(det, gt, radii, tolerance=0.0)
    w = ref.evaluate(det, gt, radii, 0.0)
    assert (s.tp, s.fp, s.fn) == (w.tp, w.fp, w.fn) == (1, 1, 1)
