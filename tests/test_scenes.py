"""Ground-truth consistency of the synthetic scenes, both frames, save / load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fruitcluster.scenes import (
    BICOLOUR, FRUIT, GREEN, LEAF, RED, Scene, load_scene, make_scene, save_scene, to_frame,
)


@pytest.fixture(scope="module")
def small() -> Scene:
    return make_scene(seed=3, resolution=0.6)


def test_shapes_and_dtypes(small: Scene) -> None:
    n = len(small)
    assert 1e4 <= n <= 1e5
    assert small.xyz.shape == (n, 3) and small.xyz.dtype == np.float64
    assert small.rgb.shape == (n, 3) and small.rgb.dtype == np.uint8
    assert small.fruit_id.shape == (n,) and small.fruit_id.dtype == np.int64
    assert small.part.shape == (n,)
    f = small.fruits
    k = len(f)
    assert k >= 10
    assert f.centers.shape == (k, 3) and f.radii.shape == (k,) and f.visible_fraction.shape == (k,)
    assert np.all(np.isfinite(small.xyz))


def test_deterministic() -> None:
    a = make_scene(seed=5, resolution=0.5)
    b = make_scene(seed=5, resolution=0.5)
    c = make_scene(seed=6, resolution=0.5)
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(a.fruits.centers, b.fruits.centers)
    assert len(a) != len(c) or not np.array_equal(a.xyz, c.xyz)


def test_fruit_points_lie_on_their_fruit(small: Scene) -> None:
    f = small.fruits
    ids = small.fruit_id
    on = ids >= 0
    assert on.sum() > 1000
    d = np.linalg.norm(small.xyz[on] - f.centers[ids[on]], axis=1)
    # measured points lie on the surface: within the bounding radius plus noise and voxel size
    assert np.quantile(d / (f.radii[ids[on]] + 0.01), 0.99) <= 1.0
    assert np.median(d / f.mean_radii[ids[on]]) > 0.7
    # fruit_id only marks target (red / bicolour) fruit, and their points are mostly red
    assert np.all(f.target[ids[on]])
    assert set(np.unique(f.kind)) <= {RED, BICOLOUR, GREEN}
    assert np.array_equal(f.target, f.kind != GREEN)
    r = small.rgb.astype(int)
    assert np.mean(r[on, 0] - r[on, 1] > 30) > 0.7
    assert np.all(small.part[on] == FRUIT)
    leaf = small.part == LEAF
    assert np.mean(r[leaf, 0] - r[leaf, 1] > 30) < 0.05


def test_per_fruit_ground_truth(small: Scene) -> None:
    f = small.fruits
    assert np.all((f.radii >= 0.025) & (f.radii <= 0.08))
    assert np.all(f.mean_radii <= f.radii)
    assert np.all((f.visible_fraction >= 0) & (f.visible_fraction <= 1))
    assert np.allclose(np.linalg.norm(f.axes, axis=1), 1.0)
    counts = np.bincount(small.fruit_id[small.fruit_id >= 0], minlength=len(f))
    assert np.array_equal(counts, f.n_points)
    assert np.all(f.n_points[~f.target] == 0)
    g = small.gt_mask()
    assert g.sum() >= 5 and np.all(f.target[g])
    assert small.gt_centers.shape == (g.sum(), 3) and small.gt_radii.shape == (g.sum(),)
    # fruits with more points tend to be more visible
    t = f.target & (f.n_points > 0)
    assert np.corrcoef(f.visible_fraction[t], f.n_points[t])[0, 1] > 0


def test_map_frame_is_z_up(small: Scene) -> None:
    assert small.frame == "map"
    assert np.allclose(small.up, [0, 0, 1])
    # the floor / slab is at the bottom, fruit hangs above it
    assert np.median(small.fruits.centers[:, 2]) > 0.3


def test_camera_frame_is_the_same_scene() -> None:
    m = make_scene(seed=4, resolution=0.5)
    c = make_scene(seed=4, resolution=0.5, frame="camera")
    assert c.frame == "camera" and c.params["frame"] == "camera"
    assert np.array_equal(m.rgb, c.rgb) and np.array_equal(m.fruit_id, c.fruit_id)
    back = c.xyz @ c.to_map[:3, :3].T + c.to_map[:3, 3]
    assert np.allclose(back, m.xyz, atol=1e-9)
    backc = c.fruits.centers @ c.to_map[:3, :3].T + c.to_map[:3, 3]
    assert np.allclose(backc, m.fruits.centers, atol=1e-9)
    # camera convention: depth z is positive for everything in front; "up" is roughly -y
    # but no axis is exactly vertical.
    assert np.median(c.xyz[:, 2]) > 0.3
    up = c.up
    assert up[1] < -0.9 and abs(up[1]) < 0.999
    # distances between points are preserved
    i = np.arange(0, len(m), 997)
    assert np.allclose(np.linalg.norm(np.diff(m.xyz[i], axis=0), axis=1),
                       np.linalg.norm(np.diff(c.xyz[i], axis=0), axis=1))
    assert np.allclose(to_frame(c, "map").xyz, m.xyz, atol=1e-9)


def test_save_load_round_trip(tmp_path: Path) -> None:
    s = make_scene(seed=2, resolution=0.5, frame="camera")
    ply, gt = save_scene(s, tmp_path / "scene.ply")
    assert ply.exists() and gt.exists() and gt.name == "scene.gt.json"
    t = load_scene(ply)
    assert t.frame == "camera"
    assert np.array_equal(t.xyz, s.xyz) and np.array_equal(t.rgb, s.rgb)
    assert np.array_equal(t.fruit_id, s.fruit_id) and np.array_equal(t.part, s.part)
    for name in ("centers", "radii", "visible_fraction", "target", "kind", "n_points"):
        assert np.array_equal(getattr(t.fruits, name), getattr(s.fruits, name)), name
    assert np.allclose(t.to_map, s.to_map) and t.cameras.shape == s.cameras.shape
    assert np.array_equal(t.gt_centers, s.gt_centers)
    # the PLY is plain: x/y/z + red/green/blue readable by plyfile
    from plyfile import PlyData
    v = PlyData.read(str(ply))["vertex"]
    assert {"x", "y", "z", "red", "green", "blue"} <= set(v.data.dtype.names)


def test_size_knobs() -> None:
    one = make_scene(seed=1, resolution=0.5)
    two = make_scene(seed=1, n_plants=2, resolution=0.5)
    assert len(two) > 1.5 * len(one)
    assert set(np.unique(two.fruits.plant)) == {0, 1}
    # plant 0 of a row is the same plant as the single-plant scene
    assert np.allclose(two.fruits.centers[two.fruits.plant == 0], one.fruits.centers)


@pytest.mark.parametrize("bad", [dict(frame="world"), dict(n_plants=0), dict(resolution=0)])
def test_bad_arguments(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        make_scene(**bad)
