"""The benchmark peers (benches/peers.py) compute what fruitcluster computes.

Correctness of the peers, not timing: on tiny clouds every peer is compared with the
fruitcluster function it is timed against in benches/run.py, so a speed-up quoted in
benches/RESULTS.md is a speed-up on equal work. Peers whose library is not installed
(Open3D, scikit-learn) are skipped.
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import numpy as np
import pytest

import fruitcluster as fc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benches"))
import peers  # noqa: E402
import harness  # noqa: E402  (benches/harness/)

pytest.importorskip("scipy")


def cloud(seed: int, n: int = 1500) -> np.ndarray:
    """Noisy sphere shells (r 4 cm) and a plane patch in a 0.3 m box, plus 2 % outliers."""
    rng = np.random.default_rng(seed)
    m = n // 4
    centres = rng.uniform(0.05, 0.25, (3, 3))
    d = rng.normal(size=(3 * m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    shells = np.repeat(centres, m, axis=0) + d * (0.04 + rng.normal(0, 0.002, (3 * m, 1)))
    k = n - 3 * m - n // 50
    plane = np.column_stack([rng.uniform(0, 0.3, k), rng.uniform(0, 0.3, k),
                             0.02 + rng.normal(0, 0.002, k)])
    out = rng.uniform(0, 0.3, (n // 50, 3))
    x = np.concatenate([shells, plane, out])
    return x[rng.permutation(len(x))]


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


@pytest.mark.parametrize("seed", [0, 1])
def test_scipy_knn_and_outliers_match(seed: int) -> None:
    x = cloud(seed)
    d = peers.scipy_knn_mean_distance(x, 16)
    assert rel(d, fc.knn_mean_distance(x, k=16)) < 1e-9
    for two in (True, False):
        np.testing.assert_array_equal(peers.scipy_outliers(x, 16, 0.6, two),
                                      fc.remove_outliers(x, k=16, alpha=0.6, two_sided=two))


def test_open3d_outliers_rule() -> None:
    """Open3D with nb_neighbors = k + 1 is the one-sided rule with the sample sigma."""
    pytest.importorskip("open3d")
    x = cloud(2)
    got = peers.open3d_outliers(x, 17, 0.6)
    d = peers.scipy_knn_mean_distance(x, 16)
    hi_sample = d.mean() + 0.6 * d.std(ddof=1)
    hi_pop = d.mean() + 0.6 * d.std()
    np.testing.assert_array_equal(got, d < hi_sample)
    ours = fc.remove_outliers(x, k=16, alpha=0.6, two_sided=False)
    differ = got != ours
    # only points between the population and the sample bound may differ
    assert np.all((d[differ] >= hi_pop) & (d[differ] < hi_sample))
    assert 0.5 * len(x) < got.sum() < len(x)


@pytest.mark.parametrize("ra", [0.02, (0.02, 0.03, 0.015)])
@pytest.mark.parametrize("cutoff", [1.0, 2.5])
def test_scipy_truncated_density_matches(ra, cutoff) -> None:
    x = cloud(3)
    got = peers.scipy_density(x, ra, cutoff)
    assert rel(got, fc.density(x, ra=ra, cutoff=cutoff)) < 1e-9
    assert np.all(got >= 1.0)


def test_scipy_density_pair_chunks(monkeypatch) -> None:
    """The block-wise accumulation gives the same sums with tiny blocks."""
    x = cloud(4, 600)
    whole = peers.scipy_density(x, 0.02, 1.0)
    monkeypatch.setattr(peers, "PAIR_CHUNK", 7)
    assert rel(peers.scipy_density(x, 0.02, 1.0), whole) < 1e-12


@pytest.mark.parametrize("ra", [0.02, (0.02, 0.03, 0.015)])
def test_numpy_exact_density_matches(ra) -> None:
    x = cloud(5, 900)
    want = fc.density(x, ra=ra, cutoff=None)
    for kw in ({}, {"clamp": False}, {"threads": 2}, {"chunk": 1}, {"chunk": 10_000}):
        assert rel(peers.numpy_exact_density(x, ra, **kw), want) < 1e-9, kw
    assert rel(peers.numpy_exact_density_direct(x, ra), want) < 1e-9
    assert rel(peers.numpy_exact_density_direct(x, ra, clamp=False), want) < 1e-9


def test_numpy_exact_density_float32_input_close() -> None:
    x = cloud(6, 700).astype(np.float32)
    assert rel(fc.density(x, cutoff=None), peers.numpy_exact_density(x)) < 1e-4


def test_numpy_voxel_matches() -> None:
    x = cloud(7)
    a = peers.numpy_voxel_downsample(x, 0.01)
    b = fc.voxel_downsample(x, 0.01)
    assert len(a.counts) == len(b.counts)
    oa = np.lexsort(a.xyz.T)
    ob = np.lexsort(np.asarray(b.xyz).T)
    np.testing.assert_allclose(a.xyz[oa], np.asarray(b.xyz)[ob], rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(a.counts[oa], np.asarray(b.counts)[ob])
    # each point's voxel centroid is the same in both
    np.testing.assert_allclose(a.xyz[a.inverse], np.asarray(b.xyz)[np.asarray(b.inverse)],
                               rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("seed", [0, 8])
@pytest.mark.parametrize("r", [0.04, 0.1])   # 0.1: beyond the subtraction reach (2nd tree)
def test_scipy_subtractive_matches(seed: int, r: float) -> None:
    x = cloud(seed)
    a = peers.scipy_subtractive_clustering(x, ra=0.02, t_min=0.15, r=r)
    b = fc.subtractive_clustering(x, ra=0.02, t_min=0.15, r=r)
    np.testing.assert_array_equal(a.center_indices, b.center_indices)
    assert rel(a.potentials, np.asarray(b.potentials)) < 1e-9
    np.testing.assert_array_equal(a.labels, b.labels)
    assert len(a.center_indices) >= 3


def test_numpy_pipeline_matches_detect() -> None:
    rng = np.random.default_rng(9)
    x = cloud(9, 4000)
    rgb = np.where((x[:, 2] > 0.03)[:, None], [200, 30, 30], [60, 140, 50]).astype(np.uint8)
    rgb = np.clip(rgb + rng.integers(-10, 10, rgb.shape), 0, 255).astype(np.uint8)
    params = harness.detect_params(fc)
    a = peers.numpy_detect(x, rgb, **params)
    # the peer is the paper's pipeline: compare with detect's refinement stage switched off
    extra = {"refine": False} if "refine" in inspect.signature(fc.detect).parameters else {}
    b = fc.detect(x, rgb, **extra)
    np.testing.assert_array_equal(a.fruit_mask, np.asarray(b.fruit_mask))
    np.testing.assert_array_equal(a.inlier_mask, np.asarray(b.inlier_mask))
    assert len(a.centers) == len(b.centers) > 0
    sa = a.centers[np.lexsort(a.centers.T)]
    sb = np.asarray(b.centers)[np.lexsort(np.asarray(b.centers).T)]
    np.testing.assert_allclose(sa, sb, atol=1e-9)
    np.testing.assert_array_equal(a.labels, np.asarray(b.labels))


def two_blobs() -> np.ndarray:
    rng = np.random.default_rng(10)
    return np.concatenate([rng.normal(0.0, 0.005, (300, 3)), rng.normal(0.2, 0.005, (300, 3))])


def test_alternative_counters_count_two_blobs() -> None:
    x = two_blobs()
    assert len(fc.subtractive_clustering(x, ra=0.02, t_min=0.15, r=0.04).center_indices) == 2
    if pytest.importorskip("sklearn"):
        assert peers.sklearn_meanshift(x, 0.04) == 2
        assert peers.sklearn_dbscan(x, 0.01, 10) == 2


def test_open3d_dbscan_counts_two_blobs() -> None:
    pytest.importorskip("open3d")
    assert peers.open3d_dbscan(two_blobs(), 0.01, 10) == 2


def test_fallback_scene_shape_and_determinism() -> None:
    a = harness.fallback_scene(5000, seed=3)
    b = harness.fallback_scene(5000, seed=3)
    assert a.xyz.shape == (5000, 3) and a.xyz.dtype == np.float64
    assert a.rgb.shape == (5000, 3) and a.rgb.dtype == np.uint8
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert len(a.gt_radii) == 4 and np.all(np.isfinite(a.xyz))
    assert fc.color_filter(a.rgb).mean() > 0.05


def test_run_cell_alternates_and_reports_median_ratio() -> None:
    calls: list[str] = []

    def fn(name: str, value: float):
        def f():
            calls.append(name)
            return value
        return f

    impls = [harness.Impl("p", "project", fn("p", 1.0)), harness.Impl("q", "peer", fn("q", 2.0))]
    cell = harness.run_cell(impls, budget=1e9, max_rounds=4, min_rounds=1)
    assert calls == ["p", "q", "p", "q", "q", "p", "p", "q", "q", "p"]  # warm-up, ABBA...
    assert cell["rounds"] == 4
    assert len(cell["impls"]["p"]["times_s"]) == 4
    assert cell["ratio_project_over_peer"]["p"]["q"] > 0
