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


# --------------------------------------------------------------------------- scene families

from fruitcluster.scenes import (  # noqa: E402
    CULTIVARS, FAMILIES, FAMILY_TUNING_SEEDS, FAMILY_VALIDATION_SEEDS, HELDOUT_FAMILIES, SENSORS,
    TUNING_FAMILIES, default_scene, family_seeds, family_split, make_family_scene, transform_scene,
)
from fruitcluster.scenes import _fruit  # noqa: E402

#: one cheap (single-view) family per cultivar
_SINGLE = {c: f"{c}/rgbd-single" for c in ("bell", "lamuyo", "pointed", "conical")}


@pytest.fixture(scope="module")
def family_scenes() -> dict[str, Scene]:
    return {c: make_family_scene(f, 9101) for c, f in _SINGLE.items()}


def test_legacy_ground_truth_has_sizes_and_groups() -> None:
    f = make_scene(seed=3, resolution=0.5).fruits
    assert np.all(np.isfinite(f.lengths)) and np.all(np.isfinite(f.widths))
    # the original fruits: radius 3-4.8 cm, up to 1.45x elongated
    assert np.all((f.widths > 0.05) & (f.widths < 0.11)) and np.all((f.lengths > 0.045) & (f.lengths < 0.15))
    assert np.all(f.cultivar == 0)
    # they are made in touching groups of 1-3: some groups have several fruits
    assert f.group_sizes().max() >= 2 and f.group_sizes().max() <= len(f)


def test_family_scene_is_deterministic_per_seed() -> None:
    a = make_family_scene("pointed/rgbd-single", 7)
    b = make_scene(7, family="pointed/rgbd-single")
    c = make_family_scene("pointed/rgbd-single", 8)
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb) and np.array_equal(a.fruit_id, b.fruit_id)
    assert np.array_equal(a.fruits.centers, b.fruits.centers) and a.params == b.params
    assert len(a) != len(c) or not np.array_equal(a.xyz, c.xyz)
    assert a.params["family"] == "pointed/rgbd-single" and a.params["cultivar"] == "pointed"


@pytest.mark.parametrize("cultivar", list(_SINGLE))
def test_family_ground_truth_is_consistent(family_scenes: dict[str, Scene], cultivar: str) -> None:
    s = family_scenes[cultivar]
    cv = CULTIVARS[cultivar]
    f = s.fruits
    assert len(f) >= 4 and s.gt_mask().sum() >= 3
    assert np.allclose(np.linalg.norm(f.axes, axis=1), 1.0)
    assert np.all(f.cultivar == cv.index)
    # measured sizes follow the cultivar's ranges (lobes, bumps and the stalk cavity move them a little)
    assert np.all((f.lengths >= 0.85 * cv.length[0]) & (f.lengths <= 1.05 * cv.length[1]))
    assert np.all((f.widths >= 0.85 * cv.width[0]) & (f.widths <= 1.08 * cv.width[1]))
    if cultivar != "bell":  # a blocky bell may be wider than long
        assert np.all(f.lengths >= f.widths)
    assert np.all(f.radii >= 0.5 * np.maximum(f.lengths, f.widths) - 1e-9)
    assert np.all(f.radii <= 0.5 * np.hypot(f.lengths, f.widths * 1.6) + 0.005)
    ids = s.fruit_id
    on = ids >= 0
    # fruit points lie on their fruit: within its bounding radius (+ noise), within its length
    # along the axis and its (bent) width across it; and far from the centre (inside the fruit)
    rel = s.xyz[on] - f.centers[ids[on]]
    d = np.linalg.norm(rel, axis=1)
    noise = 0.012  # depth noise at up to 1 m, voxel, flying-pixel-free fruit points
    assert np.quantile(d - f.radii[ids[on]], 0.99) <= noise
    along = np.abs((rel * f.axes[ids[on]]).sum(1))
    assert np.quantile(along - f.lengths[ids[on]] / 2, 0.99) <= noise
    for k in np.flatnonzero(s.gt_mask()):
        dk = d[ids[on] == k]
        if dk.size >= 50:
            # the centre is inside: no measured point of the fruit is near it
            assert dk.min() >= 0.3 * f.widths[k] / 2
    assert np.all(f.target[ids[on]]) and np.all(s.part[on] == FRUIT)
    counts = np.bincount(ids[on], minlength=len(f))
    assert np.array_equal(counts, f.n_points)


def test_cultivar_surface_model() -> None:
    """Samples lie on the analytic surface, the centre is inside, and the shape is no ellipsoid."""
    rng = np.random.default_rng(0)
    for name, cv in CULTIVARS.items():
        sh = _fruit._draw_shapes(rng, cv, 6)
        pts, nrm, fi, s, phi = _fruit._mesh_sample(rng, sh, 0.002)
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0)
        one = sh.take(fi)
        # normals point outward: a step out along the normal leaves the fruit, a step in enters
        # it (away from the poles, the stalk cavity and the blossom-end feet the test ignores)
        mid = np.abs(s) < 0.6
        out = _fruit._inside(one, pts + 0.003 * nrm)
        inn = _fruit._inside(one, pts - 0.003 * nrm)
        assert np.mean(out[mid]) < 0.02 and np.mean(inn[mid]) > 0.95, name
        assert np.all(_fruit._inside(sh, np.zeros((6, 3))))  # the centre is inside every fruit
        # not an ellipsoid: the best algebraic quadric through the samples leaves residuals of
        # several percent of the size (lobes, taper, shoulder, cavity)
        for k in range(2):
            p = pts[fi == k]
            x, y, z = p.T
            a = np.column_stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones_like(x)])
            _, sv, _ = np.linalg.svd(a / np.linalg.norm(a, axis=0), full_matrices=False)
            assert sv[-1] / sv[0] > 1e-3, name


def test_frames_transform_consistently() -> None:
    s = make_family_scene("bell/rgbd-single", 9102)
    assert s.frame in SENSORS["rgbd-single"].frames
    m = to_frame(s, "map")
    assert m.frame == "map" and np.allclose(m.up, [0, 0, 1])
    back = s.xyz @ s.to_map[:3, :3].T + s.to_map[:3, 3]
    assert np.allclose(back, m.xyz, atol=1e-9)
    assert np.allclose(s.fruits.axes @ s.to_map[:3, :3].T, m.fruits.axes, atol=1e-12)
    assert np.array_equal(s.fruits.lengths, m.fruits.lengths) and np.array_equal(s.fruits.group, m.fruits.group)
    # in the map frame the plant stands on the floor and its fruits hang 0-60 degrees off vertical
    assert np.median(m.fruits.centers[:, 2]) > 0.3
    assert np.all(m.fruits.axes[:, 2] >= np.cos(np.radians(60)) - 1e-9)
    # an arbitrary rigid transform and back
    t = np.eye(4)
    t[:3, :3] = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    if np.linalg.det(t[:3, :3]) < 0:
        t[:3, 0] *= -1
    t[:3, 3] = [35.0, -12.0, 2.0]
    g = transform_scene(m, t, "greenhouse")
    assert np.linalg.norm(g.xyz.mean(0)) > 30
    assert np.allclose(to_frame(g, "map").xyz, m.xyz, atol=1e-8)
    assert np.allclose(g.fruits.centers, m.fruits.centers @ t[:3, :3].T + t[:3, 3])
    assert np.allclose(to_frame(g, "camera").xyz, to_frame(m, "camera").xyz, atol=1e-8)


def test_family_frames(family_scenes: dict[str, Scene]) -> None:
    """Each scene is in one of its sensor's frames: far ones are tens of metres from the origin."""
    for cultivar, s in family_scenes.items():
        assert s.frame in SENSORS[s.params["sensor"]].frames
        if s.frame in ("greenhouse", "rotated"):
            assert np.linalg.norm(s.xyz.mean(axis=0)) > 9.0
        if s.frame == "greenhouse":  # a map frame: z stays up
            assert np.allclose(s.up, [0, 0, 1])
        if s.frame == "camera":  # depth along +z, in front of the camera
            assert np.median(s.xyz[:, 2]) > 0.3
        m = to_frame(s, "map")
        assert np.allclose(m.up, [0, 0, 1]) and np.median(m.fruits.centers[:, 2]) > 0.3


def test_registry_and_splits() -> None:
    assert len(FAMILIES) == len(set(FAMILIES)) >= 8
    assert len(HELDOUT_FAMILIES) >= 2 and not set(HELDOUT_FAMILIES) & set(TUNING_FAMILIES)
    assert set(HELDOUT_FAMILIES) | set(TUNING_FAMILIES) == set(FAMILIES)
    assert not set(FAMILY_TUNING_SEEDS) & set(FAMILY_VALIDATION_SEEDS)
    tuning = family_seeds("tuning")
    assert {f for f, _ in tuning} == set(TUNING_FAMILIES) and {s for _, s in tuning} == set(FAMILY_TUNING_SEEDS)
    val = family_seeds("validation")
    assert {f for f, _ in val} == set(FAMILIES) and {s for _, s in val} == set(FAMILY_VALIDATION_SEEDS)
    assert {f for f, _ in family_seeds("heldout")} == set(HELDOUT_FAMILIES)
    assert family_split(HELDOUT_FAMILIES[0]) == "heldout" and family_split(TUNING_FAMILIES[0]) == "tuning"
    # every cultivar and every sensor set-up is in tuning; the held-out combinations are not
    assert {f.split("/")[0] for f in TUNING_FAMILIES} == {f.split("/")[0] for f in FAMILIES}
    assert {f.split("/")[1] for f in TUNING_FAMILIES} == set(SENSORS)
    for bad in ("bell", "bell/lidar", "kiwi/rgbd-multi", 3):
        with pytest.raises(ValueError):
            make_family_scene(bad, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        family_seeds("test")


def test_family_save_load_keeps_new_fields(tmp_path: Path, family_scenes: dict[str, Scene]) -> None:
    s = family_scenes["lamuyo"]
    ply, _ = save_scene(s, tmp_path / "lamuyo.ply")
    t = load_scene(ply)
    assert t.frame == s.frame and np.allclose(t.to_map, s.to_map)
    for name in ("lengths", "widths", "group", "cultivar", "axes", "centers"):
        assert np.array_equal(getattr(t.fruits, name), getattr(s.fruits, name)), name
    assert t.params["family"] == "lamuyo/rgbd-single"


def test_default_scene_unchanged_by_the_families() -> None:
    """The demo scene is the original generator's seed-0 plant (the families use other RNG streams)."""
    d = default_scene()
    m = make_scene(seed=0, n_plants=1)
    assert np.array_equal(d.xyz, m.xyz) and np.array_equal(d.rgb, m.rgb)
    assert d.params.get("family") is None and np.all(d.fruits.cultivar == 0)


def test_touch_groups_and_sizes_on_hand_made_points() -> None:
    from fruitcluster.scenes import _calliper_widths, _extent, _touch_groups
    rng = np.random.default_rng(2)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    # spheres of radius 4 cm: 0 and 1 touch (centres 7.9 cm apart), 2 is 1 cm clear of 1, 3 far
    centres = np.array([[0.0, 0, 0], [0.079, 0, 0], [0.179, 0, 0], [1.0, 0, 0]])
    xyz = np.concatenate([c + 0.04 * u for c in centres])
    fi = np.repeat(np.arange(4), u.shape[0])
    assert _touch_groups(xyz, fi, 4).tolist() == [0, 0, 2, 3]
    # a chain links transitively
    chain = np.concatenate([c + 0.04 * u for c in centres[:2]] + [np.array([0.158, 0, 0]) + 0.04 * u])
    assert _touch_groups(chain, np.repeat(np.arange(3), u.shape[0]), 3).tolist() == [0, 0, 0]
    # sizes: a sphere's extent along any axis and its calliper width are its diameter
    assert np.allclose(_extent(xyz[:, 2], fi, 4), 0.08, atol=2e-3)
    assert np.allclose(_calliper_widths(xyz[:, :2], fi, 4), 0.08, atol=2e-3)
