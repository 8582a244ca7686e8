"""The one native pass behind the coordinate checks (_native.extent, _checks.points): the same
NaN/inf row count and bounding box as NumPy's, for every dtype and memory layout."""

from __future__ import annotations

import numpy as np
import pytest

from fruitcluster import _checks, _native


def _numpy_extent(a: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    finite = np.isfinite(a).all(axis=1)
    good = a[finite].astype(np.float64)
    lo = good.min(axis=0) if good.size else np.full(3, np.inf)
    hi = good.max(axis=0) if good.size else np.full(3, -np.inf)
    return int((~finite).sum()), lo, hi


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("layout", ["C", "F", "strided"])
def test_extent_matches_numpy(dtype: type, layout: str) -> None:
    rng = np.random.default_rng(3)
    base = rng.normal(size=(50_001, 3)) * 10.0
    base[[5, 777, 50_000], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    a = base.astype(dtype)
    if layout == "F":
        a = np.asfortranarray(a)
    elif layout == "strided":
        a = np.repeat(a, 2, axis=0)[::2]
    bad, lo, hi = _native.extent(a)
    want = _numpy_extent(a)
    assert bad == want[0] == 3
    np.testing.assert_array_equal(lo, want[1])
    np.testing.assert_array_equal(hi, want[2])


def test_extent_of_nothing_finite() -> None:
    bad, lo, hi = _native.extent(np.full((4, 3), np.nan))
    assert bad == 4 and lo == [np.inf] * 3 and hi == [-np.inf] * 3
    assert _native.extent(np.zeros((0, 3)))[0] == 0


def test_points_messages_unchanged() -> None:
    a = np.zeros((10, 3))
    a[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"xyz: expected finite coordinates, got NaN or inf in 1 of 10 rows "
                                         r"\(first: row 4"):
        _checks.points(a)
    assert _checks.points(a, allow_nonfinite=True) is a
    np.testing.assert_array_equal(_checks.finite_rows(a), np.isfinite(a).all(axis=1))
    assert _checks.finite_rows(np.zeros((3, 3))).all()
    wide = np.array([[0.0, 0, 0], [1e151, 0, 0]])
    with pytest.raises(ValueError, match="xyz: coordinates span 1e"):
        _checks.points(wide)
    assert _checks.spread(np.array([[0.0, 0, 0], [2.0, -1, 0.5]], np.float32)) == 2.0
