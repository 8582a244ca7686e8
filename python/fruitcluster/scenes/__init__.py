"""Seeded synthetic greenhouse scans of sweet-pepper plants, with ground truth.

The generator builds each plant as densely sampled surfaces (stem, branches, many leaves with
natural colour variation including yellowish and brownish ones, lobed irregular bell peppers in
touching groups with green stalks, and a white-wrapped grow slab on a floor), then simulates a
multi-view RGB-D scan from one side of the row:

* every view is a pinhole camera (640 x 480 pixels at ``resolution=1``, 60 degrees vertical
  field of view) placed about ``camera_distance`` metres in front of the row;
* visibility is a z-buffer per view (a coarse 2 x 2-pixel depth buffer for the occlusion test,
  then the nearest visible surface sample per pixel);
* each pixel's depth gets Gaussian noise along its ray (sigma growing with depth, as for
  consumer RGB-D sensors), each view a small registration error, its own brightness and white
  balance, and the surface colour Lambert shading plus specular highlights on the glossy fruit;
* flying pixels are put between foreground and background at depth edges, and sparse outliers
  with random colours are scattered in each view's frustum;
* all views are fused and voxel down-sampled (centroid, mean colour, majority label per voxel).

Ground truth: per point the target fruit it was measured on (``fruit_id``, -1 otherwise) and a
``part`` code (see ``PART_NAMES``); per fruit the true centre, bounding radius, mean radius, long
axis, colour class, target flag (ripe red or bicolour, as the paper counts) and visible fraction
(the share of its camera-facing surface seen by at least one view; a fruit with visible fraction
below 0.5 is "occluded > 50 %" in the paper's Table 1).

Scenes come in a map frame (z up, the row along x, cameras at negative y looking +y) or a camera
frame (the reference camera of the row: x right, y down, z depth; it is pitched, so no axis is
exactly vertical). All coordinates are metres. Everything is vectorised NumPy; a plant costs
a few seconds, memory stays bounded for rows of many plants (they are scanned one at a time
with their neighbours as occluders), so 1e4 to 1e7 points are a matter of ``n_plants``,
``resolution`` and ``voxel_size``.

Scene families (:mod:`fruitcluster.scenes.families`) add what real sweet peppers and scanners
look like: cultivars (blocky bell, lamuyo, pointed Palermo / Ramiro-like, conical) whose fruits
are lobed, tapered, curved surfaces with a shoulder, a stalk cavity and a flat or pointed tip,
hanging 0-60 degrees off vertical in touching groups of 1-4; sensor set-ups (single-view
RGB-D, fused multi-view RGB-D, photogrammetry-like dense raw clouds) and frames (map, camera,
a greenhouse map tens of metres away, an arbitrary rotation); with tuning / validation seeds
and held-out families. ``make_family_scene("pointed/rgbd-single", 9101)`` or
``make_scene(9101, family="pointed/rgbd-single")``.

The package: ``_model`` (Scene, Fruits, codes), ``_geometry`` (sampling helpers), ``_plant``
(the plant and the original fruits), ``_fruit`` (cultivar fruit shapes), ``_scan`` (cameras,
rendering, voxel merge), ``_row`` (the generator, frames), ``_make`` (make_scene), ``families`` (families and splits),
``_io`` (save / load).
"""

from __future__ import annotations

from ._fruit import CULTIVAR_NAMES, CULTIVARS, Cultivar
from ._geometry import (
    _calliper_widths, _colour_noise, _counts, _cylinders, _extent, _leaf_palette, _perp_basis,
    _Samples, _touch_groups, _unit,
)
from ._io import _gt_path, load_scene, save_scene
from ._make import TUNING_SEEDS, VALIDATION_SEEDS, default_scene, make_scene, validation_scenes
from ._row import _apply, reference_camera, to_frame, transform_scene
from ._model import (
    _BASE_H, _BASE_W, _VFOV_DEG, BACKGROUND, BICOLOUR, FLYING, FRUIT, GREEN, KIND_NAMES, LEAF,
    MIN_POINTS, MIN_VISIBLE, OUTLIER, PART_NAMES, PEDUNCLE, RED, STEM, Fruits, Scene,
)
from ._plant import _plant
from ._scan import _look_at, _plant_views, _render, _ViewResult, _voxel_merge
from .families import (
    FAMILIES, FAMILY_TUNING_SEEDS, FAMILY_VALIDATION_SEEDS, HELDOUT_FAMILIES, SENSORS,
    TUNING_FAMILIES, Sensor, family_seeds, family_split, make_family_scene, sensor_settings,
)

__all__ = [
    "Fruits", "Scene", "make_scene", "default_scene", "save_scene", "load_scene",
    "validation_scenes", "PART_NAMES", "KIND_NAMES", "MIN_VISIBLE",
    "MIN_POINTS", "VALIDATION_SEEDS", "TUNING_SEEDS", "to_frame", "transform_scene", "reference_camera",
    "STEM", "LEAF", "FRUIT", "PEDUNCLE", "BACKGROUND", "OUTLIER", "FLYING", "RED", "BICOLOUR", "GREEN",
    "Cultivar", "CULTIVARS", "CULTIVAR_NAMES", "Sensor", "SENSORS", "FAMILIES", "TUNING_FAMILIES",
    "HELDOUT_FAMILIES", "FAMILY_TUNING_SEEDS", "FAMILY_VALIDATION_SEEDS", "make_family_scene",
    "family_seeds", "family_split", "sensor_settings",
]
