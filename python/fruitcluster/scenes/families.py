"""Scene families: a cultivar (fruit shape) x a sensor set-up (scan and frame), with honest splits.

A family is named ``"<cultivar>/<sensor>"``, e.g. ``"bell/rgbd-multi"``; build a scene with
``make_family_scene("bell/rgbd-multi", seed)`` or ``make_scene(seed, family="bell/rgbd-multi")``.
The plant (its fruits included) depends on the cultivar, the seed and the sampling density
(the sensor's resolution) only: ``bell/rgbd-multi`` and ``bell/rgbd-single`` with the same seed
are the same plant seen by two set-ups; the scan settings are drawn per (family, seed).

Cultivars (``CULTIVARS`` in :mod:`._fruit`; every range a uniform draw; fruits measured on the
generated surface, see ``Fruits``):

=========  ===========  ==========  =============================================================
cultivar   length (cm)  width (cm)  shape
=========  ===========  ==========  =============================================================
bell       7-11         7-10        blocky, 3-4 lobes (60 % four), flat lobed blossom end, deep
                                    stalk cavity; 20 % slightly curved
lamuyo     12-18        7-9         elongated blocky, slight taper, blunt lobed end; 35 % curved
pointed    15-25        4-6         Palermo / Ramiro-like: tapered to a point, weak lobes, 70 %
                                    curved (centreline end slope up to 0.45, about 24 degrees)
conical    10-16        6-8         cone: widest at the shoulder, tapering to a blunt point
legacy     6-10 (dia.)  6-10        the original generator's bells (``make_scene`` without family)
=========  ===========  ==========  =============================================================

All cultivars: fruits hang 0-60 degrees off vertical (``60 deg * U^1.5``: median 21 degrees),
in touching groups of 1-4 (group members press slightly into each other: each loses the
surface that lies inside its neighbour), 30-35 % of the targets partly ripe (red / green
bicolour with a soft boundary), 1-3 unripe green fruits per plant; a green calyx in the stalk
cavity and a stalk to the node; foliage density (``leaf_scale``) 0.8-1.3 of the original
plant's. Sizes: the issue-13 ranges, which agree with the cultivar-type
descriptors of the UPOV guideline TG/76/8 (2006) for Capsicum annuum ("fruit: length",
"fruit: diameter", "shape in longitudinal section": square / rectangular / triangular /
narrowly triangular / horn-shaped, "number of locules" 2-4, "curvature") and seed catalogues
(blocky 8-10 cm, lamuyo 15-18 x 8-9 cm, Ramiro / Palermo 20-25 x 5-6 cm).

Sensor set-ups (``SENSORS``; each scene draws its own values from the ranges with its seed):

===============  =====  ==========  ===========  =====================  ========================
sensor           views  voxel (mm)  depth sd     other                  frames
===============  =====  ==========  ===========  =====================  ========================
rgbd-multi       2-6    3-5         1-3 mm       flying pixels, 1e-3    map (z up), greenhouse
                                                 registration, 480 or   (map ~40 m away, yawed)
                                                 360 pixel rows         or camera (z depth)
rgbd-single      1      raw or 2-6  1.5-5 mm     more flying pixels,    camera, rotated
                                                 480, 360 or 240 rows   (arbitrary) or greenhouse
                                                 (raw: 1.5-4 mm apart)
photo            6-9    none (raw)  0.3-1 mm     photogrammetry-like    rotated (arbitrary
                                                 dense cloud: no flying rotation, 10-60 m
                                                 pixels, few outliers   away) or greenhouse
===============  =====  ==========  ===========  =====================  ========================

Depth noise is along each pixel ray with sigma ``depth_sd * (1 + 1.5 (z - 0.5)^2)`` (z in
metres: growing with the square of the distance, as Khoshelham & Elberink 2012, Sensors
12(2):1437-1454, measured for the Kinect: about 1.5 mm at 1 m, 4 cm at 5 m); the 1-5 mm range
at the working distance (0.5-1 m) spans Kinect v1/v2 and RealSense D4xx-class sensors
(Giancola et al. 2018, "A survey on 3D cameras", SpringerBriefs); multi-view photogrammetry
of plants reaches sub-millimetre noise at these distances (dense raw clouds, no depth-edge
flying pixels).

Splits (``TUNING_FAMILIES``, ``HELDOUT_FAMILIES``, ``FAMILY_TUNING_SEEDS``,
``FAMILY_VALIDATION_SEEDS``): choose parameters only on tuning families with tuning seeds;
report on validation seeds of every family; the held-out families (``pointed/rgbd-single``:
pointed fruit on a single-view sensor in a camera, greenhouse or arbitrary far frame;
``conical/photo``:
cones on a dense photogrammetry cloud) never appear in tuning at all.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ._fruit import CULTIVARS
from ._row import _generate, to_frame, transform_scene
from ._model import Scene

__all__ = [
    "Sensor", "SENSORS", "FAMILIES", "TUNING_FAMILIES", "HELDOUT_FAMILIES", "FAMILY_TUNING_SEEDS",
    "FAMILY_VALIDATION_SEEDS", "make_family_scene", "family_seeds", "family_split", "sensor_settings",
]


@dataclass(frozen=True)
class Sensor:
    """A scanner set-up: ranges the scene draws from (metres; ``voxel`` None entries: raw)."""

    name: str
    views: tuple[tuple[int, int], ...]        # (nx, nz) camera grids to pick from
    voxel: tuple[Optional[float], ...]       # voxel sizes to pick from (None = raw cloud)
    depth_sd: tuple[float, float]
    camera_distance: tuple[float, float]
    resolution: tuple[float, ...]            # image size factors to pick from (1 = 640 x 480)
    flying_rate: tuple[float, float]
    outlier_rate: tuple[float, float]
    registration_sd: tuple[float, float]
    frames: tuple[str, ...]                  # frames to pick from


SENSORS: dict[str, Sensor] = {
    "rgbd-multi": Sensor("rgbd-multi", views=((2, 1), (3, 1), (2, 2), (3, 2)), voxel=(0.003, 0.004, 0.005),
                         depth_sd=(0.001, 0.003), camera_distance=(0.6, 0.9), resolution=(0.75, 1.0),
                         flying_rate=(0.2, 0.45), outlier_rate=(0.002, 0.006), registration_sd=(0.0005, 0.0015),
                         frames=("map", "greenhouse", "camera")),
    "rgbd-single": Sensor("rgbd-single", views=((1, 1),), voxel=(None, 0.002, 0.004, 0.006),
                          depth_sd=(0.0015, 0.005), camera_distance=(0.55, 0.95), resolution=(0.5, 0.75, 1.0),
                          flying_rate=(0.3, 0.6), outlier_rate=(0.002, 0.008), registration_sd=(0.0, 0.0),
                          frames=("camera", "rotated", "greenhouse")),
    "photo": Sensor("photo", views=((3, 2), (3, 3)), voxel=(None,), depth_sd=(0.0003, 0.001),
                    camera_distance=(0.55, 0.8), resolution=(0.6,), flying_rate=(0.0, 0.0),
                    outlier_rate=(0.0005, 0.002), registration_sd=(0.0002, 0.0006),
                    frames=("rotated", "greenhouse")),
}

#: Every family: each cultivar on each sensor set-up.
FAMILIES: tuple[str, ...] = tuple(f"{c}/{s}" for c in ("bell", "lamuyo", "pointed", "conical") for s in SENSORS)
#: Never used for choosing anything (neither their tuning nor their validation seeds).
HELDOUT_FAMILIES: tuple[str, ...] = ("pointed/rgbd-single", "conical/photo")
#: The families parameters may be chosen on (with ``FAMILY_TUNING_SEEDS`` only).
TUNING_FAMILIES: tuple[str, ...] = tuple(f for f in FAMILIES if f not in HELDOUT_FAMILIES)
#: Seeds for choosing parameters on the tuning families.
FAMILY_TUNING_SEEDS: tuple[int, ...] = tuple(range(100, 108))
#: Seeds for reporting, on every family; never used for choosing.
FAMILY_VALIDATION_SEEDS: tuple[int, ...] = (9101, 9102, 9103, 9104)


def _key(name: str) -> int:
    return zlib.crc32(name.encode())


def _parse(family: str) -> tuple[str, str]:
    if not isinstance(family, str) or family.count("/") != 1:
        raise ValueError(f"family must be 'cultivar/sensor' (one of {', '.join(FAMILIES)}), got {family!r}")
    cultivar, sensor = family.split("/")
    if cultivar not in CULTIVARS or sensor not in SENSORS:
        raise ValueError(f"unknown family {family!r}; families: {', '.join(FAMILIES)}")
    return cultivar, sensor


def family_split(family: str) -> str:
    """"tuning" or "heldout"."""
    _parse(family)
    return "heldout" if family in HELDOUT_FAMILIES else "tuning"


def family_seeds(split: str) -> list[tuple[str, int]]:
    """(family, seed) pairs of a split: "tuning" (tuning families x tuning seeds),
    "validation" (every family x validation seeds) or "heldout" (held-out families x
    validation seeds)."""
    if split == "tuning":
        return [(f, s) for f in TUNING_FAMILIES for s in FAMILY_TUNING_SEEDS]
    if split == "validation":
        return [(f, s) for f in FAMILIES for s in FAMILY_VALIDATION_SEEDS]
    if split == "heldout":
        return [(f, s) for f in HELDOUT_FAMILIES for s in FAMILY_VALIDATION_SEEDS]
    raise ValueError(f"split must be 'tuning', 'validation' or 'heldout', got {split!r}")


def sensor_settings(family: str, seed: int) -> dict[str, Any]:
    """The scan settings a scene of ``family`` draws with ``seed`` from its sensor set-up's
    ranges (plain Python values: views, voxel_size, depth_sd, camera_distance, resolution,
    flying_rate, outlier_rate, registration_sd, frame)."""
    sn = SENSORS[_parse(family)[1]]
    rng = np.random.default_rng([_key(family), int(seed), 11])

    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))
    views = sn.views[int(rng.integers(0, len(sn.views)))]
    voxel = sn.voxel[int(rng.integers(0, len(sn.voxel)))]
    out = dict(views=tuple(int(v) for v in views), voxel_size=None if voxel is None else float(voxel),
               depth_sd=u(sn.depth_sd), camera_distance=u(sn.camera_distance), flying_rate=u(sn.flying_rate),
               outlier_rate=u(sn.outlier_rate), registration_sd=u(sn.registration_sd),
               frame=sn.frames[int(rng.integers(0, len(sn.frames)))])
    out["resolution"] = float(sn.resolution[int(rng.integers(0, len(sn.resolution)))])
    return out


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _frame_transform(frame: str, rng: np.random.Generator) -> np.ndarray:
    """Map -> ``frame`` (4, 4): greenhouse = yaw + an offset of tens of metres (z up kept);
    rotated = an arbitrary rotation + an offset of 10-60 m."""
    t = np.eye(4)
    if frame == "greenhouse":
        a = rng.uniform(0, 2 * np.pi)
        t[:3, :3] = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        t[:3, 3] = [rng.uniform(20, 50), rng.uniform(-30, -5), rng.uniform(0.5, 3)]
    elif frame == "rotated":
        t[:3, :3] = _random_rotation(rng)
        d = rng.normal(size=3)
        t[:3, 3] = d / np.linalg.norm(d) * rng.uniform(10, 60)
    else:
        raise ValueError(f"unknown family frame {frame!r}")
    return t


def make_family_scene(family: str, seed: int, n_plants: int = 1, *, progress: bool = False) -> Scene:
    """A seeded scan of ``n_plants`` plants of ``family`` (``"cultivar/sensor"``, see
    ``FAMILIES``), with ground truth, in the frame the sensor set-up drew (``scene.frame``;
    ``to_frame(scene, "map")`` gives the z-up map frame back). Deterministic per (family, seed).

    ``scene.params`` records the family, cultivar, sensor and every drawn scan setting.
    """
    cultivar, sensor = _parse(family)
    st = sensor_settings(family, seed)
    frame = st.pop("frame")
    cv = CULTIVARS[cultivar]
    # foliage density is the plant's (cultivar and seed), not the sensor's
    leaf_scale = float(np.random.default_rng([_key(cultivar), int(seed), 17]).uniform(0.8, 1.3))
    extra = dict(family=family, cultivar=cultivar, sensor=sensor)
    scene = _generate(int(seed), int(n_plants), voxel_size=st["voxel_size"], resolution=st["resolution"],
                      views=st["views"], camera_distance=st["camera_distance"], plant_spacing=0.6,
                      leaf_scale=leaf_scale, n_target=cv.n_target, n_green=cv.n_green, depth_sd=st["depth_sd"],
                      colour_sd=5.0, outlier_rate=st["outlier_rate"], flying_rate=st["flying_rate"],
                      registration_sd=st["registration_sd"], progress=progress,
                      plant_key=(_key(cultivar),), view_key=(_key(family),), cultivar=cv, extra_params=extra)
    if frame == "map":
        return scene
    if frame == "camera":
        return to_frame(scene, "camera")
    return transform_scene(scene, _frame_transform(frame, np.random.default_rng([_key(family), int(seed), 13])), frame)
