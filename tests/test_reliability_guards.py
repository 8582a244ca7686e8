"""Issue 16, findings 7, 8 and 10: work guards and numeric honesty.

* Super-quadratic paths are refused before they start, with a ValueError naming the parameter
  and stating the cost, unless ``allow_large=True`` (finding 7): ``knn_mean_distance(x, k=N)``
  on 3e4 points ran > 300 s; ``density(x, ra=1e3)`` put every point in one cell; a subtraction
  loop that must place more centres than the limit allows (``r`` tiny in a filled volume).
* Extreme finite input is an error naming the argument, not garbage (finding 8): coordinates
  whose differences overflow, radii that underflow, integers that overflow, ``r_min > r_max``;
  every message is one line under 200 characters; a scan in millimetres is warned about.
* The scikit-learn estimator with more than 3 features never builds an N x N block (finding 10).
"""

from __future__ import annotations

import re
import sys
import time
import warnings

import numpy as np
import pytest

import fruitcluster as fc
from conftest import blob_cloud
from reliability_tools import python


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert "\n" not in msg, msg
    assert len(msg) < 200, f"{len(msg)} characters: {msg}"
    return msg


def _cost_refusal(excinfo, name: str) -> str:
    msg = _one_line(excinfo.value)
    assert re.search(rf"\b{name}\b", msg), f"{name!r} not named: {msg}"
    assert "allow_large" in msg, f"no way out named: {msg}"
    assert re.search(r"\d", msg), f"no cost stated: {msg}"
    return msg


# ------------------------------------------------------------------------------ finding 7


def test_knn_with_huge_k_refused_with_its_cost():
    xyz = np.random.default_rng(0).random((30_000, 3))
    with pytest.raises(ValueError) as e:
        fc.knn_mean_distance(xyz, k=30_000)
    print("\n" + _cost_refusal(e, "k"))
    with pytest.raises(ValueError) as e:
        fc.remove_outliers(xyz, k=30_000)
    _cost_refusal(e, "k")


def test_huge_k_allowed_on_request_and_small_clouds_unaffected():
    xyz = blob_cloud(0, 600)
    # k >= N is clamped to N - 1 (the contract); on 600 points that is cheap: no refusal
    assert fc.knn_mean_distance(xyz, k=10_000).shape == (600,)
    xyz = np.random.default_rng(1).random((3000, 3))
    d = fc.knn_mean_distance(xyz, k=2999, allow_large=True)
    full = np.sqrt(((xyz[:, None, :] - xyz[None, :, :]) ** 2).sum(-1)).sum(1) / 2999
    np.testing.assert_allclose(d, full, rtol=1e-9)


def test_density_radius_putting_the_cloud_in_one_cell_refused():
    xyz = np.random.default_rng(2).random((200_000, 3))
    with pytest.raises(ValueError) as e:
        fc.density(xyz, ra=1e3, cutoff=1.0)
    print("\n" + _cost_refusal(e, "ra"))
    with pytest.raises(ValueError) as e:
        fc.subtractive_clustering(xyz, ra=1e3)
    _cost_refusal(e, "ra")


def test_density_guard_leaves_ordinary_scans_alone():
    xyz = blob_cloud(3, 20_000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fc.density(xyz, ra=0.02).shape == (20_000,)
        # a coarse radius on a small cloud is cheap however few the cells
        assert fc.density(xyz[:2000], ra=1e3).shape == (2000,)
        assert fc.density(xyz[:3000], ra=1e3, allow_large=True).min() >= 1.0


# The subtraction loop: each accepted centre updates the points within SUBTRACT_REACH rb of it,
# and every centre drives its neighbours' density to <= 0, so the centres a cloud carries are
# set by the space it fills (and r), not by its number of points: the loop is linear in N,
# but with a constant of ~1600 updates per point in a filled volume when r is tiny.

def _filled_cube(n: int, density: float = 2.4e7) -> np.ndarray:
    """n uniform points filling a cube at ``density`` points per m^3 (0.5 m for 3e6)."""
    return np.random.default_rng(7).random((n, 3)) * (n / density) ** (1 / 3)


def test_subtraction_loop_over_more_centres_than_the_limit_refused():
    xyz = _filled_cube(3_000_000)
    with pytest.raises(ValueError) as e:
        fc.subtractive_clustering(xyz, ra=0.015, r=1e-6, t_min=0.0)
    msg = _cost_refusal(e, "r")
    print("\n" + msg)
    assert "centres" in msg, msg
    # the default r on the same cloud is an ordinary run (~3e8 updates): not refused
    from fruitcluster import _guards

    _guards.check_subtraction(xyz, [0.015] * 3, [0.0225] * 3, 0.15, 0.04, 1.0, False)
    cost, centres, visited = _guards.subtraction_cost(xyz, [0.015] * 3, [0.0225] * 3, 0.15,
                                                      0.04, 1.0)
    assert cost < _guards.SUBTRACT_LIMIT / 2, (cost, centres, visited)


@pytest.mark.parametrize("shape", ["cube", "plane"])
@pytest.mark.parametrize("r,t_min", [(1e-6, 0.0), (0.04, 0.15)])
def test_centres_estimate_is_near_the_loops_own_count(shape, r, t_min):
    """The estimate the guard multiplies by the work per centre: the clustering run on a few
    windows of the cloud at its full density, scaled to the whole."""
    from fruitcluster import _guards

    rng = np.random.default_rng(8)
    if shape == "cube":
        xyz = rng.random((50_000, 3)) * 0.3
    else:
        xyz = np.c_[rng.random((100_000, 2)) * 0.5, 0.001 * rng.random(100_000)]
    got = len(fc.subtractive_clustering(xyz, ra=0.015, r=r, t_min=t_min).centers)
    est = _guards.centres_per_point(xyz, [0.015] * 3, [0.0225] * 3, t_min, r, 1.0) * len(xyz)
    print(f"\n{shape}, r={r}: {got} centres, estimated {est:.0f}")
    assert got / 2 <= est <= 2 * got, (got, est)


def test_subtraction_guard_leaves_ordinary_scans_alone():
    xyz = blob_cloud(5, 60_000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # every point a centre would still be cheap here: no estimate, no refusal
        assert fc.subtractive_clustering(xyz, r=1e-6, t_min=0.0).centers.shape[1] == 3
    # allow_large skips the estimate altogether
    from fruitcluster import _guards

    _guards.check_subtraction(_filled_cube(3_000_000), [0.015] * 3, [0.0225] * 3, 0.0, 1e-6,
                              1.0, True)


def test_tiny_voxels_refused_in_one_short_line():
    xyz = np.random.default_rng(4).random((1000, 3))
    with pytest.raises(ValueError) as e:
        fc.voxel_downsample(xyz, 1e-300)
    msg = _one_line(e.value)
    assert "voxel_size" in msg, msg
    with pytest.raises(ValueError) as e:
        fc.detect(xyz, np.tile(np.array([[220, 30, 30]], np.uint8), (1000, 1)), voxel_size=1e-300)
    assert "voxel_size" in _one_line(e.value)


# ------------------------------------------------------------------------------ finding 8


def test_coordinates_whose_differences_overflow_are_refused():
    xyz = np.zeros((100, 3))
    xyz[:50] = 1.7e308
    xyz[50:] = -1.7e308
    for call in (lambda: fc.density(xyz), lambda: fc.density(xyz, cutoff=None),
                 lambda: fc.knn_mean_distance(xyz), lambda: fc.subtractive_clustering(xyz)):
        with pytest.raises(ValueError) as e:
            call()
        assert "xyz" in _one_line(e.value)


def test_coordinates_at_1e200_refused_not_clustered_into_garbage():
    xyz = blob_cloud(5, 2000) * 1e200
    rgb = np.full((2000, 3), [220, 30, 30], np.uint8)
    with pytest.raises(ValueError) as e:
        fc.detect(xyz, rgb)
    assert "xyz" in _one_line(e.value)
    with pytest.raises(ValueError):
        fc.knn_mean_distance(xyz)


@pytest.mark.parametrize("ra", [5e-324, 1e-320, 1e-200])
def test_radii_that_underflow_are_refused(ra):
    xyz = blob_cloud(6, 200)
    with pytest.raises(ValueError) as e:
        fc.density(xyz, ra=ra)
    assert "ra" in _one_line(e.value)
    with pytest.raises(ValueError):
        fc.density(xyz, ra=ra, cutoff=None)
    with pytest.raises(ValueError):
        fc.subtractive_clustering(xyz, ra=ra)


INTS = [
    ("knn_mean_distance", "k"), ("remove_outliers", "k"), ("detect", "k"),
    ("detect", "seed"),
]
FLOATS = [
    ("density", "ra"), ("density", "cutoff"), ("subtractive_clustering", "r"),
    ("subtractive_clustering", "t_min"), ("subtractive_clustering", "rb"),
    ("remove_outliers", "alpha"), ("detect", "delta"), ("detect", "voxel_size"),
    ("detect", "r"), ("detect", "r_min"), ("detect", "r_max"), ("color_filter", "delta"),
    ("voxel_downsample", "voxel_size"),
]


def _call(func: str, **kw):
    xyz = blob_cloud(7, 300)
    rgb = np.full((300, 3), [220, 30, 30], np.uint8)
    f = getattr(fc, func)
    if func == "color_filter":
        return f(rgb, **kw)
    if func == "detect":
        return f(xyz, rgb, **kw)
    if func == "voxel_downsample":
        return f(xyz, **kw)
    return f(xyz, **kw)


@pytest.mark.parametrize("func,name", INTS)
@pytest.mark.parametrize("value", [2**64, -(2**64), 10**400])
def test_integer_overflow_names_the_argument(func, name, value):
    if name == "seed" and value > 0:
        kw = {name: value, "method": "ransac"}
    else:
        kw = {name: value}
    try:
        _call(func, **kw)
    except (ValueError, TypeError) as exc:
        assert re.search(rf"\b{name}\b", _one_line(exc)), str(exc)
    # k above N - 1 is clamped (the contract), so a huge positive k may simply work


@pytest.mark.parametrize("func,name", FLOATS)
@pytest.mark.parametrize("value", [10**400, -(10**400)])
def test_float_argument_overflow_names_the_argument(func, name, value):
    with pytest.raises((ValueError, TypeError)) as e:
        _call(func, **{name: value})
    assert re.search(rf"\b{name}\b", _one_line(e.value)), str(e.value)


def test_r_min_above_r_max_refused():
    xyz = blob_cloud(8, 500)
    rgb = np.full((500, 3), [220, 30, 30], np.uint8)
    with pytest.raises(ValueError) as e:
        fc.detect(xyz, rgb, r_min=0.08, r_max=0.02)
    msg = _one_line(e.value)
    assert "r_min" in msg and "r_max" in msg, msg


def test_scan_in_millimetres_is_warned_about():
    from fruitcluster.scenes import default_scene

    scene = default_scene()
    with pytest.warns(UserWarning, match=r"(?i)millimet"):
        fc.detect(scene.xyz * 1000.0, scene.rgb)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(fc.detect(scene.xyz, scene.rgb).centers) > 0


# ------------------------------------------------------------------------------ finding 10

ESTIMATOR = r"""
import numpy as np
from fruitcluster.estimator import SubtractiveClustering
x = np.random.default_rng(0).random((15_000, 5))
est = SubtractiveClustering(ra=0.5).fit(x)
assert est.labels_.shape == (15_000,)
print("OK", len(est.cluster_centers_))
"""


@pytest.mark.timeout(300)
@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS is Linux")
def test_estimator_with_five_features_never_builds_n_by_n():
    """Finding 10: 1e5 points with > 3 features asked for an N x N block and failed with a raw
    MemoryError. Here 1.5e4 points x 5 features under a 1 GiB address-space limit: blocks of
    1024 rows against all points (614 MB per temporary) do not fit; bounded blocks do."""
    pytest.importorskip("sklearn")
    r = python(ESTIMATOR, timeout=240, limit_as=1 << 30)
    print(f"\nestimator 1.5e4 x 5: {r.line()} {r.out.strip()} {r.err.strip()[-300:]}")
    assert not r.killed
    assert r.status == 0 and r.out.startswith("OK"), r.err[-2000:]
    assert r.peak_mb < 600


def test_estimator_with_five_features_refuses_quadratic_work_past_its_guard():
    """Finding 10, the cost half: 1e5 samples x 5 features would run the exact NumPy fallback
    for ~30 min (2e4 x 5: 75 s); past 2e9 pair x feature evaluations it is refused at once
    with the cost and the way out, and ``allow_large=True`` is a parameter like the others."""
    pytest.importorskip("sklearn")
    from sklearn.base import clone

    from fruitcluster import SubtractiveClustering
    from fruitcluster._guards import NUMPY_PAIR_LIMIT

    x = np.random.default_rng(0).random((100_000, 5))
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"^X: 100000 samples of 5 features .*allow_large=True$") as e:
        SubtractiveClustering(ra=0.5).fit(x)
    print(f"\nestimator 1e5 x 5: refused in {time.perf_counter() - t0:.2f} s: {e.value}")
    assert len(str(e.value)) < 200
    assert 100_000 ** 2 * 5 > NUMPY_PAIR_LIMIT >= 15_000 ** 2 * 5  # the 1.5e4 x 5 test still runs
    model = clone(SubtractiveClustering(allow_large=True))
    assert model.get_params()["allow_large"] is True
    small = SubtractiveClustering(ra=0.5).fit(x[:300])  # under the guard: clustered as before
    assert small.n_clusters_ >= 1
