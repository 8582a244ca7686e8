"""Scene and fruit ground-truth containers, part and kind codes (all lengths in metres)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

PART_NAMES = ("stem", "leaf", "fruit", "peduncle", "background", "outlier", "flying")
STEM, LEAF, FRUIT, PEDUNCLE, BACKGROUND, OUTLIER, FLYING = range(7)
KIND_NAMES = ("red", "bicolour", "green")
RED, BICOLOUR, GREEN = range(3)
#: A target fruit counts as ground truth when at least this share of its camera-facing
#: surface is seen ("at least partially visible", as the paper counts).
MIN_VISIBLE = 0.0
#: ... and it left at least this many points in the down-sampled scan.
MIN_POINTS = 10

_BASE_W, _BASE_H, _VFOV_DEG = 640, 480, 60.0


@dataclass(frozen=True)
class Fruits:
    """Ground truth of every fruit in a scene (F fruits; lengths in metres).

    ``centers`` (F, 3) true centres (inside the fruit: for the cultivar fruits the point of the
    fruit's centreline half way along its length); ``radii`` (F,) bounding radii (largest
    distance from the centre to the fruit surface: the radius the counting rule uses);
    ``mean_radii`` (F,) mean surface distance; ``axes`` (F, 3) unit main axes (blossom end
    to stalk); ``kind`` (F,) int64 index into ``KIND_NAMES``; ``target`` (F,) bool (ripe red or
    bicolour); ``visible_fraction`` (F,) in [0, 1]; ``n_points`` (F,) int64 points of the fruit
    in the scan; ``plant`` (F,) int64.

    ``lengths`` (F,) extent of the fruit surface along its main axis; ``widths`` (F,) the
    largest calliper diameter of the fruit across its main axis (of the straightened fruit for
    curved ones: the cross-section, not the bend); ``length >= width`` is not implied (a bell
    can be wider than long). ``group`` (F,) int64 touching-group id (fruits whose surface samples
    lie in the same or neighbouring cells of a 2 mm grid, i.e. surely within 2 mm and never
    more than 7 mm apart, share an id, transitively; a lone fruit has its own id);
    ``cultivar`` (F,) int64 index into ``scenes.CULTIVAR_NAMES`` (0 = the original generator's
    "legacy" fruit). Ground truth read from files written before these fields existed gets NaN
    lengths / widths, one group per fruit and cultivar 0.
    """

    centers: np.ndarray
    radii: np.ndarray
    mean_radii: np.ndarray
    axes: np.ndarray
    kind: np.ndarray
    target: np.ndarray
    visible_fraction: np.ndarray
    n_points: np.ndarray
    plant: np.ndarray
    lengths: Optional[np.ndarray] = None
    widths: Optional[np.ndarray] = None
    group: Optional[np.ndarray] = None
    cultivar: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        n = int(np.asarray(self.centers).shape[0])
        if self.lengths is None:
            object.__setattr__(self, "lengths", np.full(n, np.nan))
        if self.widths is None:
            object.__setattr__(self, "widths", np.full(n, np.nan))
        if self.group is None:
            object.__setattr__(self, "group", np.arange(n, dtype=np.int64))
        if self.cultivar is None:
            object.__setattr__(self, "cultivar", np.zeros(n, np.int64))

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def group_sizes(self) -> np.ndarray:
        """(F,) int64: how many fruits (green ones included) are in each fruit's touching group."""
        g = np.asarray(self.group, np.int64)
        if g.size == 0:
            return np.zeros(0, np.int64)
        _, inv, cnt = np.unique(g, return_inverse=True, return_counts=True)
        return cnt[inv].astype(np.int64)

    def to_dict(self) -> dict[str, list]:
        """JSON-able lists."""
        return {name: getattr(self, name).tolist() for name in self.__dataclass_fields__}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Fruits":
        """Inverse of ``to_dict`` (files without the newer fields are read too, see the class)."""
        def arr(name: str, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
            return np.asarray(d[name], dtype=dtype).reshape(shape)

        def opt(name: str, dtype: Any, n: int) -> Optional[np.ndarray]:
            return arr(name, dtype, (n,)) if name in d else None
        n = len(d["radii"])
        return Fruits(
            centers=arr("centers", np.float64, (n, 3)), radii=arr("radii", np.float64, (n,)),
            mean_radii=arr("mean_radii", np.float64, (n,)), axes=arr("axes", np.float64, (n, 3)),
            kind=arr("kind", np.int64, (n,)), target=arr("target", bool, (n,)),
            visible_fraction=arr("visible_fraction", np.float64, (n,)),
            n_points=arr("n_points", np.int64, (n,)), plant=arr("plant", np.int64, (n,)),
            lengths=opt("lengths", np.float64, n), widths=opt("widths", np.float64, n),
            group=opt("group", np.int64, n), cultivar=opt("cultivar", np.int64, n),
        )

    def transformed(self, t: np.ndarray) -> "Fruits":
        """The same fruits after the rigid transform ``t`` (4, 4) (centres and axes move)."""
        return Fruits(centers=self.centers @ t[:3, :3].T + t[:3, 3], radii=self.radii,
                      mean_radii=self.mean_radii, axes=self.axes @ t[:3, :3].T, kind=self.kind,
                      target=self.target, visible_fraction=self.visible_fraction,
                      n_points=self.n_points, plant=self.plant, lengths=self.lengths,
                      widths=self.widths, group=self.group, cultivar=self.cultivar)


@dataclass
class Scene:
    """A scanned scene with ground truth.

    ``xyz`` (N, 3) float64 metres; ``rgb`` (N, 3) uint8; ``fruit_id`` (N,) int64 index into
    ``fruits`` of the target fruit the point was measured on (-1 otherwise: leaves, green
    fruit, outliers, flying pixels ...); ``part`` (N,) int64 index into ``PART_NAMES``;
    ``fruits`` the per-fruit ground truth (in the same frame as ``xyz``); ``frame`` "map",
    "camera" or, for family scenes, "greenhouse" (a map frame tens of metres from the origin,
    yawed) or "rotated" (an arbitrary rigid frame far from the origin); ``to_map`` (4, 4) the
    rigid transform from this frame to the map frame; ``cameras`` (V, 4, 4) the poses of the scan views, camera to *this scene's* frame (camera
    axes x right, y down, z forward); ``params`` the generator's arguments.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    fruit_id: np.ndarray
    part: np.ndarray
    fruits: Fruits
    frame: str
    to_map: np.ndarray
    cameras: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def gt_mask(self, min_visible: float = MIN_VISIBLE, min_points: int = MIN_POINTS) -> np.ndarray:
        """Fruits the evaluation counts (F,) bool: targets at least partially visible."""
        f = self.fruits
        return f.target & (f.visible_fraction >= min_visible) & (f.n_points >= min_points)

    @property
    def gt_centers(self) -> np.ndarray:
        """(G, 3) centres of the counted fruits, metres."""
        return self.fruits.centers[self.gt_mask()]

    @property
    def gt_radii(self) -> np.ndarray:
        """(G,) bounding radii of the counted fruits, metres."""
        return self.fruits.radii[self.gt_mask()]

    @property
    def up(self) -> np.ndarray:
        """Unit 'up' vector of the map frame expressed in this scene's frame (for plotting)."""
        return self.to_map[:3, :3].T @ np.array([0.0, 0.0, 1.0])


@dataclass
class _FruitSet:
    """The fruits of one plant: surface samples and the geometry the ground truth needs."""

    xyz: np.ndarray      # (M, 3) fruit surface samples, map frame
    fi: np.ndarray       # (M,) local fruit index
    across: np.ndarray   # (M, 2) sample coordinates across the main axis (straightened fruit)
    along: np.ndarray    # (M,) sample coordinate along the main axis
    centers: np.ndarray  # (F, 3)
    axes: np.ndarray     # (F, 3) unit, blossom end to stalk
    kinds: np.ndarray    # (F,) int64
    cultivar: int        # index into CULTIVAR_NAMES
