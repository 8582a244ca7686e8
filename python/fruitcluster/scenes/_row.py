"""The generator behind make_scene (a row of plants scanned view by view) and the frames."""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ._geometry import _Samples, _unit
from ._model import _BASE_H, _BASE_W, _VFOV_DEG, GREEN, Fruits, Scene
from ._plant import _plant
from ._scan import _look_at, _plant_views, _render, _voxel_merge


def _generate(seed: int, n_plants: int, *, voxel_size: Optional[float], resolution: float,
              views: tuple[int, int], camera_distance: float, plant_spacing: float, leaf_scale: float,
              n_target: tuple[int, int], n_green: tuple[int, int], depth_sd: float, colour_sd: float,
              outlier_rate: float, flying_rate: float, registration_sd: float, progress: bool,
              plant_key: tuple[int, ...] = (), view_key: tuple[int, ...] = (), cultivar: Any = None,
              extra_params: Optional[dict[str, Any]] = None) -> Scene:
    """The generator behind ``make_scene`` (map frame). ``plant_key`` / ``view_key`` prefix the
    seed sequences of the plants and of the scan (empty: the original seeds, [seed, i]);
    ``cultivar`` None: the original fruits, else a ``Cultivar``."""
    frame = "map"
    if int(n_plants) < 1:
        raise ValueError(f"n_plants must be >= 1, got {n_plants}")
    if resolution <= 0:
        raise ValueError(f"resolution must be > 0, got {resolution}")
    n_plants = int(n_plants)
    params = dict(seed=int(seed), n_plants=n_plants, frame=frame, voxel_size=voxel_size, resolution=resolution,
                  views=list(views), camera_distance=camera_distance, plant_spacing=plant_spacing,
                  leaf_scale=leaf_scale, n_target=list(n_target), n_green=list(n_green), depth_sd=depth_sd,
                  colour_sd=colour_sd, outlier_rate=outlier_rate, flying_rate=flying_rate,
                  registration_sd=registration_sd)
    if extra_params:
        params.update(extra_params)
    width, height = int(round(_BASE_W * resolution)), int(round(_BASE_H * resolution))
    f_px = (height / 2) / np.tan(np.radians(_VFOV_DEG / 2))
    spacing = 0.55 / f_px * 1.1  # about one sample per pixel footprint at 0.5 m
    noise = dict(depth_sd=depth_sd, colour_sd=colour_sd, outlier_rate=outlier_rate,
                 flying_rate=flying_rate, registration_sd=registration_sd)
    scene_rng = np.random.default_rng([*view_key, int(seed), 1_000_003])
    light = _unit(np.array([scene_rng.uniform(-0.4, 0.4), -0.6, 1.0]))
    half_row = 0.45

    # plants one at a time; keep a window of geometry (i-1, i, i+1) for occlusion
    geo: dict[int, tuple[_Samples, dict[str, np.ndarray]]] = {}
    fruit_base = [0] * (n_plants + 1)

    def plant_geo(i: int) -> tuple[_Samples, dict[str, np.ndarray]]:
        if i not in geo:
            rng = np.random.default_rng([*plant_key, int(seed), i])
            geo[i] = _plant(rng, i * plant_spacing, spacing, fruit_base[i], leaf_scale, n_target, n_green, half_row,
                            cultivar)
            fruit_base[i + 1] = fruit_base[i] + geo[i][1]["centers"].shape[0]
        return geo[i]

    out_xyz, out_rgb, out_part, out_fruit, out_w = [], [], [], [], []
    gts: list[dict[str, np.ndarray]] = []
    cameras: list[np.ndarray] = []
    it = range(n_plants)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="plants", unit="plant")
    for i in it:
        for j in (i, i + 1):
            if j < n_plants:
                plant_geo(j)
        window = [j for j in (i - 1, i, i + 1) if 0 <= j < n_plants]
        for j in list(geo):
            if j < i - 1:
                del geo[j]
        s = _Samples(*(np.concatenate([getattr(geo[j][0], f) for j in window]) for f in
                       ("xyz", "normal", "albedo", "part", "fruit", "gloss")))
        owner = np.concatenate([np.full(geo[j][0].xyz.shape[0], j, np.int64) for j in window])
        seen = np.zeros(owner.size, bool)
        facing = np.zeros(owner.size, bool)
        view_rng = np.random.default_rng([*view_key, int(seed), i, 7])
        vx, vr, vp, vf, vw = [], [], [], [], []
        for pose in _plant_views(view_rng, i * plant_spacing, camera_distance, views):
            cameras.append(pose)
            r = _render(view_rng, s, owner, pose, f_px, width, height, light, noise, seen, facing)
            keep = r.owner == i
            vx.append(r.xyz[keep]); vr.append(r.rgb[keep]); vp.append(r.part[keep]); vf.append(r.fruit[keep])
            vw.append(np.ones(int(keep.sum())))
        xyz, rgb, part, fruit, w = (np.concatenate(a) for a in (vx, vr, vp, vf, vw))
        if voxel_size:
            xyz, rgb, part, fruit, w = _voxel_merge(xyz, rgb, part, fruit, w, voxel_size)
        out_xyz.append(xyz); out_rgb.append(rgb); out_part.append(part); out_fruit.append(fruit); out_w.append(w)
        # visible fraction of this plant's fruits (seen by any view of this plant)
        g = dict(geo[i][1])
        mine = (owner == i) & (s.fruit >= 0)
        local = s.fruit[mine] - fruit_base[i]
        nf = g["centers"].shape[0]
        fac = np.bincount(local, weights=facing[mine], minlength=nf)
        vis = np.bincount(local, weights=seen[mine], minlength=nf)
        g["visible_fraction"] = np.where(fac > 0, vis / np.maximum(fac, 1), 0.0)
        g["plant"] = np.full(nf, i, np.int64)
        gts.append(g)

    xyz, rgb, part, fruit, w = (np.concatenate(a) for a in (out_xyz, out_rgb, out_part, out_fruit, out_w))
    if voxel_size and n_plants > 1:  # merge voxels shared by neighbouring plants' scans
        xyz, rgb, part, fruit, w = _voxel_merge(xyz, rgb, part, fruit, w, voxel_size)
    cat = {k: np.concatenate([g[k] for g in gts]) for k in gts[0]}
    n_f = cat["centers"].shape[0]
    kind = cat["kind"]
    target = kind != GREEN
    fruit = np.where((fruit >= 0) & target[np.maximum(fruit, 0)], fruit, -1).astype(np.int64)
    n_points = np.bincount(fruit[fruit >= 0], minlength=n_f).astype(np.int64)
    fruits = Fruits(centers=cat["centers"].reshape(n_f, 3), radii=cat["radii"], mean_radii=cat["mean_radii"],
                    axes=cat["axes"].reshape(n_f, 3), kind=kind, target=target,
                    visible_fraction=cat["visible_fraction"], n_points=n_points, plant=cat["plant"],
                    lengths=cat["lengths"], widths=cat["widths"], group=cat["group"].astype(np.int64),
                    cultivar=cat["cultivar"].astype(np.int64))
    scene = Scene(xyz=xyz, rgb=np.clip(np.rint(rgb), 0, 255).astype(np.uint8), fruit_id=fruit,
                  part=part.astype(np.int64), fruits=fruits, frame="map", to_map=np.eye(4),
                  cameras=np.array(cameras).reshape(-1, 4, 4), params=params)
    return scene


def reference_camera(scene: Scene) -> np.ndarray:
    """Camera-to-map pose (4, 4) of the row's reference camera: in front of the middle of the
    row at 0.9 m height, pitched down by 12 degrees and yawed by 5 degrees."""
    n = int(scene.params.get("n_plants", 1))
    xm = 0.5 * (n - 1) * float(scene.params.get("plant_spacing", 0.5))
    d = float(scene.params.get("camera_distance", 0.75))
    eye = np.array([xm, -d, 0.9])
    target = eye + np.array([np.sin(np.radians(5)), np.cos(np.radians(5)), -np.tan(np.radians(12))])
    return _look_at(eye, target)


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def to_frame(scene: Scene, frame: str) -> Scene:
    """The same scene expressed in the "map" or the "camera" frame (points, fruits, cameras),
    from whatever frame it is in (family scenes also come in "greenhouse" and "rotated")."""
    if frame not in ("map", "camera"):
        raise ValueError(f"frame must be 'map' or 'camera', got {frame!r}")
    if frame == scene.frame:
        return scene
    to_map_new = np.eye(4) if frame == "map" else reference_camera(scene)
    t = np.linalg.inv(to_map_new) @ scene.to_map  # current frame -> new frame
    return transform_scene(scene, t, frame, to_map=to_map_new)


def transform_scene(scene: Scene, t: np.ndarray, frame: str, *, to_map: Optional[np.ndarray] = None) -> Scene:
    """The same scene after the rigid transform ``t`` (4, 4) from its frame to a new frame
    named ``frame``: points, fruit centres and axes, camera poses move; ``to_map`` follows
    (``scene.to_map @ inv(t)``, or the given exact value)."""
    t = np.asarray(t, np.float64)
    if to_map is None:
        to_map = scene.to_map @ np.linalg.inv(t)
    cams = np.einsum("ij,vjk->vik", t, scene.cameras) if scene.cameras.size else scene.cameras
    params = dict(scene.params, frame=frame)
    return Scene(xyz=_apply(t, scene.xyz), rgb=scene.rgb, fruit_id=scene.fruit_id, part=scene.part,
                 fruits=scene.fruits.transformed(t), frame=frame, to_map=to_map,
                 cameras=cams, params=params)
