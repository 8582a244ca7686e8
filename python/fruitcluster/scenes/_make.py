"""make_scene, the embedded default scene and the legacy seed sets."""

from __future__ import annotations

from typing import Any, Optional

from ._model import Scene
from ._row import _generate, to_frame
from .families import make_family_scene


def make_scene(seed: int = 0, n_plants: int = 1, *, frame: str = "map", voxel_size: float = 0.004,
               resolution: float = 1.0, views: tuple[int, int] = (3, 2), camera_distance: float = 0.75,
               plant_spacing: float = 0.5, leaf_scale: float = 1.0, n_target: tuple[int, int] = (12, 18),
               n_green: tuple[int, int] = (2, 5), depth_sd: float = 0.0015, colour_sd: float = 5.0,
               outlier_rate: float = 0.004, flying_rate: float = 0.35, registration_sd: float = 0.001,
               progress: bool = False, family: Optional[str] = None) -> Scene:
    """Generate a seeded scan of a row of ``n_plants`` sweet-pepper plants with ground truth.

    Parameters (lengths in metres)
    ------------------------------
    seed: the scene seed (plant i uses the seed sequence [seed, i]; same seed, same scene).
    n_plants: plants in the row, ``plant_spacing`` apart along x.
    frame: "map" (z up) or "camera" (x right, y down, z depth of the row's reference camera).
    voxel_size: the fused scan is voxel down-sampled at this size (None or 0: no down-sampling).
    resolution: image size factor (1.0 = 640 x 480 per view); the surfaces are sampled finely
        enough for it.
    views: (nx, nz) grid of camera positions per plant, on the near side of the row.
    camera_distance: distance of the cameras from the row centreline.
    leaf_scale: multiplies the number of leaves (more leaves, more occlusion).
    n_target, n_green: ranges of target (red / bicolour) and green fruits per plant.
    depth_sd: depth noise sigma at 0.5 m (grows with depth); colour_sd: colour noise (0..255).
    outlier_rate, flying_rate: sparse outliers per measured pixel; probability that a pixel
        at a depth edge becomes a flying pixel. registration_sd: per-view shift sigma.
    progress: show a tqdm bar over plants.
    family: a scene family of :mod:`fruitcluster.scenes.families` (e.g. ``"bell/rgbd-multi"``):
        then the family's cultivar, sensor set-up and frame decide the scene and only ``seed``,
        ``n_plants`` and ``progress`` are used (``make_family_scene(family, seed, n_plants)``).
        None (the default): the original generator, exactly as before.

    Size (measured on a loaded 2-core machine): about 9e4 points per plant at the defaults
    (~3 s per plant; ``n_plants=10`` gives 8.6e5 points in 39 s); ``resolution=0.5`` gives
    ~4e4 points per plant; ``n_plants=15, resolution=2, voxel_size=0.0015`` gives 1.01e7 points
    in 350 s with a peak memory of 4.5 GB (the scan itself is done one plant window at a time;
    the peak is the fused output and its final voxel merge).
    """
    if family is not None:
        return make_family_scene(family, seed, n_plants=n_plants, progress=progress)
    if frame not in ("map", "camera"):
        raise ValueError(f"frame must be 'map' or 'camera', got {frame!r}")
    scene = _generate(int(seed), int(n_plants), voxel_size=voxel_size, resolution=resolution, views=views,
                      camera_distance=camera_distance, plant_spacing=plant_spacing, leaf_scale=leaf_scale,
                      n_target=n_target, n_green=n_green, depth_sd=depth_sd, colour_sd=colour_sd,
                      outlier_rate=outlier_rate, flying_rate=flying_rate, registration_sd=registration_sd,
                      progress=progress)
    if frame == "camera":
        scene = to_frame(scene, "camera")
    return scene


def default_scene() -> Scene:
    """The embedded demo scene: one plant, seed 0, map frame (deterministic, ~9.5e4 points)."""
    return make_scene(seed=0, n_plants=1)


#: Seeds of the 5 validation plants; never used for tuning (tuning uses TUNING_SEEDS).
VALIDATION_SEEDS = (9001, 9002, 9003, 9004, 9005)
TUNING_SEEDS = tuple(range(100, 112))


def validation_scenes(n: int = 5, frame: str = "map", **kwargs: Any) -> list[Scene]:
    """The validation plants (one scene per plant, seeds ``VALIDATION_SEEDS``)."""
    return [make_scene(seed=s, n_plants=1, frame=frame, **kwargs) for s in VALIDATION_SEEDS[:n]]
