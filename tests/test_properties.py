"""Issue 6, property-based tests (hypothesis) against the NumPy reference: random clouds,
duplicate points, collinear and coplanar points, 1e6 m offsets, tiny and huge radii.

Tolerances. The contract promises 1e-9 relative (float64) of the exact formula on the
same values. With coordinates near 1e6 m one float64 ulp is 1.2e-10 m, so the
difference of two coordinates is exact (Sterbenz) but any reasonable implementation
that shifts or scales coordinates first (a tree over x/ra, a centred cloud) rounds each
coordinate by ~1 ulp. We therefore allow, on top of 1e-9 relative, the effect of a few
ulps of the largest coordinate: an absolute slack of C * ulp(max|x|) on distances and of
C * N * ulp(max|x|) / ra on densities (the Gaussian term changes by at most ~1.7 * du).
With no offset this slack is ~1e-14 and the test is the contract's 1e-9.
Discrete outcomes (masks, centres, labels, voxel keys) are compared except where the
reference is within that slack of a decision boundary.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import fruitcluster as fc
import reference as ref
from conftest import assert_rel

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
ULPS = 16.0


@st.composite
def clouds(draw, max_n: int = 40, min_n: int = 0):
    """(xyz float64 (N, 3), offset) with a random geometry kind and optional offset."""
    n = draw(st.integers(min_n, max_n))
    seed = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["uniform", "blobs", "duplicates", "collinear", "coplanar",
                                 "identical", "grid"]))
    scale = draw(st.sampled_from([0.3, 0.05, 1e-4, 30.0]))
    offset = draw(st.sampled_from([0.0, 0.0, -7.5, 1e3, 1e6, -1e6]))
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        p = rng.random((n, 3))
    elif kind == "blobs":
        c = rng.random((3, 3))
        p = c[rng.integers(0, 3, n)] + rng.normal(0, 0.05, (n, 3))
    elif kind == "duplicates":
        base = rng.random((max(1, n // 3), 3))
        p = base[rng.integers(0, len(base), n)]
    elif kind == "collinear":
        d = rng.normal(size=3)
        p = rng.random(3) + rng.random((n, 1)) * d
    elif kind == "coplanar":
        a, b = rng.normal(size=(2, 3))
        uv = rng.random((n, 2))
        p = rng.random(3) + uv[:, :1] * a + uv[:, 1:] * b
    elif kind == "identical":
        p = np.tile(rng.random(3), (n, 1))
    else:  # a jittered grid: many equal distances, nothing exactly on a boundary
        g = np.stack(np.meshgrid(*[np.arange(4)] * 3), -1).reshape(-1, 3)[:n] / 4.0
        p = g + rng.normal(0, 1e-3, g.shape)
        n = len(p)
    p = (p.reshape(n, 3) * scale + offset).astype(np.float64)
    return p


RADII = st.one_of(st.sampled_from([1e-6, 0.004, 0.02, 0.05, 1e3]),
                  st.floats(1e-6, 1e3).map(float),
                  st.tuples(st.floats(1e-3, 0.1), st.floats(1e-3, 0.1), st.floats(1e-3, 0.1)))


def slack(p: np.ndarray) -> float:
    """Absolute rounding slack (metres) allowed on coordinate differences."""
    return ULPS * float(np.spacing(np.max(np.abs(p)))) if len(p) else 0.0


def min_radius(ra) -> float:
    return float(np.min(np.broadcast_to(np.asarray(ra, dtype=float), 3)))


# ------------------------------------------------------------------ Eq. 1
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 60),
       delta=st.floats(-300, 300, allow_nan=False), as_float=st.booleans())
def test_color_filter_property(seed, n, delta, as_float):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    if as_float:
        rgb = rgb / 255.0
    got = fc.color_filter(rgb, delta=delta)
    want = ref.color_filter(rgb, delta)
    c = rgb.astype(float) * (255.0 if as_float else 1.0)
    near = np.abs(c[:, 0] - c[:, 1] - delta) < 1e-9 * 255
    np.testing.assert_array_equal(got[~near], want[~near])


# ------------------------------------------------------------------ Eq. 2
@SETTINGS
@given(p=clouds(), k=st.integers(1, 50))
def test_knn_mean_distance_property(p, k):
    got = fc.knn_mean_distance(p, k=k)
    want = ref.knn_mean_distance(p, k)
    assert got.shape == want.shape and got.dtype == np.float64
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=slack(p) + 1e-300)


@SETTINGS
@given(p=clouds(min_n=2), k=st.integers(1, 20), alpha=st.floats(0.0, 3.0),
       two_sided=st.booleans())
def test_remove_outliers_property(p, k, alpha, two_sided):
    got = fc.remove_outliers(p, k=k, alpha=alpha, two_sided=two_sided)
    want = ref.remove_outliers(p, k, alpha, two_sided)
    d, lo, hi = ref.outlier_bounds(p, k, alpha)
    tol = 1e-9 * float(np.max(d)) + 4 * slack(p)
    near = np.abs(d - hi) <= tol
    if two_sided:
        near |= np.abs(d - lo) <= tol
    assert got.dtype == np.bool_
    np.testing.assert_array_equal(got[~near], want[~near])


# ------------------------------------------------------------------ Eq. 5
@SETTINGS
@given(p=clouds(), ra=RADII, cutoff=st.sampled_from([None, 0.5, 1.0, 2.5, 10.0]))
def test_density_property(p, ra, cutoff):
    got = fc.density(p, ra=ra, cutoff=cutoff)
    du = slack(p) / min_radius(ra)              # slack in normalised units
    band = 1e-9 + (du / cutoff if cutoff else 0.0)
    lo, hi = ref.density(p, ra, cutoff, band=band * 10)
    tol = 1e-9 * np.maximum(hi, 1.0) + 2.0 * len(p) * du
    assert got.shape == (len(p),) and got.dtype == np.float64
    assert np.all(got >= 1.0 - tol)
    assert np.all(got >= lo - tol) and np.all(got <= hi + tol), (
        f"max excess {np.max(np.maximum(lo - tol - got, got - hi - tol)):.3g}")


@SETTINGS
@given(p=clouds(max_n=30), ra=RADII, cutoff=st.sampled_from([None, 1.0, 2.5]))
def test_density_float32_property(p, ra, cutoff):
    p32 = p.astype(np.float32)
    assume(np.all(np.isfinite(p32)))
    v = p32.astype(np.float64)
    got = fc.density(p32, ra=ra, cutoff=cutoff)
    du = 16 * float(np.spacing(np.float32(np.max(np.abs(v)) if len(v) else 1.0))) / min_radius(ra)
    lo, hi = ref.density(v, ra, cutoff, band=(1e-4 + (du / cutoff if cutoff else 0.0)) * 10)
    tol = 1e-4 * np.maximum(hi, 1.0) + 2.0 * len(v) * du
    assert np.all(got >= lo - tol) and np.all(got <= hi + tol)


# ------------------------------------------------------------------ Eqs. 5-7
@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(p=clouds(max_n=50), ra=RADII, t_min=st.sampled_from([0.0, 0.05, 0.15, 0.5]),
       r=st.sampled_from([1e-6, 0.01, 0.04, 0.2]), cutoff=st.sampled_from([None, 1.0, 2.5]))
def test_subtractive_clustering_property(p, ra, t_min, r, cutoff):
    c = fc.subtractive_clustering(p, ra=ra, t_min=t_min, r=r, cutoff=cutoff)
    n = len(p)
    k = len(c.center_indices)
    assert c.centers.shape == (k, 3) and c.labels.shape == (n,)
    if n:
        assert k >= 1, "a non-empty cloud has at least one centre (D_max >= 1 > 0)"
    np.testing.assert_array_equal(c.centers, p[c.center_indices])
    assert len(set(c.center_indices.tolist())) == k
    rtol = 1e-9 + 4.0 * n * slack(p) / min_radius(ra)
    assume(rtol < 1e-3)  # beyond that the problem is too ill-conditioned to check decisions
    problems = ref.check_clustering_run(p, c.center_indices, c.potentials, ra=ra, t_min=t_min,
                                        r=r, cutoff=cutoff, rtol=rtol)
    assert not problems, "\n".join(problems)
    rb = 1.5 * np.broadcast_to(np.asarray(ra, dtype=float), 3)
    want = ref.nearest_center_labels(p, c.centers, rb)
    amb = ref.ambiguous_labels(p, c.centers, rb, eps=rtol * 10 + slack(p) / float(rb.min()))
    np.testing.assert_array_equal(c.labels[~amb], want[~amb])


# ------------------------------------------------------------------ voxel grid
@SETTINGS
@given(p=clouds(max_n=60, min_n=1), voxel=st.sampled_from([1e-3, 0.004, 0.01, 0.1, 1.0]))
def test_voxel_downsample_property(p, voxel):
    q = p / voxel
    frac = np.abs(q - np.round(q))
    assume(np.all(frac > 1e-7 + 8 * np.spacing(np.abs(q))))  # no point on a voxel face
    g = fc.voxel_downsample(p, voxel)
    keys, cen, cnt, m = ref.voxel_downsample(p, voxel)
    assert len(g.counts) == m and int(np.sum(g.counts)) == len(p)
    inv = np.asarray(g.inverse)
    np.testing.assert_array_equal(np.asarray(g.counts)[inv], cnt)
    np.testing.assert_allclose(np.asarray(g.xyz)[inv], cen, rtol=1e-9, atol=slack(p))


# ------------------------------------------------------------------ evaluation
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), nd=st.integers(0, 15), ng=st.integers(0, 8),
       tol=st.sampled_from([0.0, 0.01, 0.05]))
def test_evaluate_property(seed, nd, ng, tol):
    rng = np.random.default_rng(seed)
    gt = rng.random((ng, 3)) * 0.5
    radii = rng.uniform(0.02, 0.06, ng)
    det = rng.random((nd, 3)) * 0.5
    if ng and nd:
        det[: nd // 2] = gt[rng.integers(0, ng, nd // 2)] + rng.normal(0, 0.03, (nd // 2, 3))
        dist = np.linalg.norm(det[:, None] - gt[None], axis=-1)
        assume(np.all(np.abs(dist - radii - tol) > 1e-9))
        srt = np.sort(dist, axis=1)
        assume(ng < 2 or np.all(srt[:, 1] - srt[:, 0] > 1e-9))
    s = fc.evaluate(det, gt, radii, tolerance=tol)
    w = ref.evaluate(det, gt, radii, tol)
    assert (s.tp, s.fp, s.fn) == (w.tp, w.fp, w.fn)
    assert s.tp + s.fp == nd and s.tp + s.fn == ng
