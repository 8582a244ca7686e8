"""Open3D legacy and tensor point clouds in and out, and detect() on anything array-like."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import fruitcluster as fc
from fruitcluster import _checks
from fruitcluster.io import from_open3d, to_open3d


@pytest.fixture(scope="module")
def scene() -> Any:
    from fruitcluster.scenes import make_scene

    return make_scene(seed=5, resolution=0.4)


class _DLPackOnly:
    """An array that offers nothing but DLPack (as some tensor libraries do)."""

    def __init__(self, arr: np.ndarray) -> None:
        self._arr = arr

    def __dlpack__(self, **kwargs: Any) -> Any:
        return self._arr.__dlpack__(**kwargs)

    def __dlpack_device__(self) -> Any:
        return self._arr.__dlpack_device__()


def test_detect_takes_array_likes_without_a_copy(scene: Any) -> None:
    ref = fc.detect(scene.xyz, scene.rgb)
    for xyz in (memoryview(scene.xyz), _DLPackOnly(scene.xyz)):
        got = fc.detect(xyz, scene.rgb)
        np.testing.assert_array_equal(got.centers, ref.centers)
        assert np.shares_memory(_checks.points(xyz), scene.xyz)  # a view, not a copy
    got = fc.detect(scene.xyz.tolist(), scene.rgb)
    np.testing.assert_array_equal(got.centers, ref.centers)
    for bad in ("points", b"\x00" * 24, None, 3.0):
        with pytest.raises(TypeError, match="xyz"):
            fc.detect(bad, scene.rgb)


@pytest.fixture(scope="module")
def o3d() -> Any:
    """Open3D, or the test is skipped (it is not in the test extra: a big wheel)."""
    return pytest.importorskip("open3d")


def test_legacy_round_trip_and_detect_on_its_vectors(scene: Any, o3d: Any) -> None:
    pcd = to_open3d(scene.xyz, scene.rgb)
    assert isinstance(pcd, o3d.geometry.PointCloud)
    back = from_open3d(pcd)
    np.testing.assert_array_equal(back.xyz, scene.xyz)
    np.testing.assert_array_equal(back.rgb, scene.rgb)
    # detect straight on the Vector3dVectors: the same result, the points viewed in place
    ref = fc.detect(scene.xyz, scene.rgb)
    got = fc.detect(pcd.points, pcd.colors)
    np.testing.assert_array_equal(got.centers, ref.centers)
    assert np.shares_memory(_checks.points(pcd.points), np.asarray(pcd.points))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_tensor_round_trip_keeps_dtype_and_attributes(scene: Any, dtype: Any, o3d: Any) -> None:
    xyz = scene.xyz.astype(dtype)
    t = to_open3d(xyz, scene.rgb, tensor=True, fields={"fruit": scene.fruit_id,
                                                       "part": scene.part.astype(np.uint8)})
    assert isinstance(t, o3d.t.geometry.PointCloud)
    assert t.point["positions"].numpy().dtype == dtype
    back = from_open3d(t)
    assert back.xyz.dtype == dtype
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.rgb, scene.rgb)
    np.testing.assert_array_equal(back.fields["fruit"], scene.fruit_id)
    np.testing.assert_array_equal(back.fields["part"], scene.part)
    det = fc.detect(back.xyz, back.rgb)
    assert len(det) == len(fc.detect(xyz, scene.rgb))


def test_tensor_cloud_with_uint8_colours_and_normals(o3d: Any) -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    t.point["colors"] = o3d.core.Tensor(rng.integers(0, 256, (50, 3), dtype=np.uint8))
    t.point["normals"] = o3d.core.Tensor(np.tile(np.float32([0, 0, 1]), (50, 1)))
    back = from_open3d(t)
    np.testing.assert_array_equal(back.rgb, t.point["colors"].numpy())
    np.testing.assert_array_equal(back.fields["nz"], np.ones(50, np.float32))
    empty = from_open3d(o3d.t.geometry.PointCloud())
    assert empty.xyz.shape == (0, 3) and empty.rgb is None
