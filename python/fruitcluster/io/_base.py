"""The types every reader and writer shares (PointCloud, CloudReadError) and their helpers:
the one-line file error, colour conversion, argument checks of the writers."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Set, Tuple, Union

import numpy as np

from .. import _checks


PathLike = Union[str, "os.PathLike[str]"]


class CloudReadError(ValueError):
    """A point-cloud file that cannot be read: missing, malformed, truncated or unsupported.

    The message is a single line that names the file.
    """


@dataclass
class PointCloud:
    """A coloured point cloud as read from a file.

    Attributes:
        xyz: (N, 3) float64 coordinates, metres.
        rgb: (N, 3) uint8 colours on the 0..255 scale, or None when the file has no colour.
        fields: other per-point properties of the file, name -> (N,) or (N, k) array
            (e.g. ``intensity``, ``nx``); formats without such properties give an empty dict.
        path: the file it was read from, when read from a file.
    """

    xyz: np.ndarray
    rgb: Optional[np.ndarray] = None
    fields: Dict[str, np.ndarray] = field(default_factory=dict)
    path: Optional[str] = None

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def require_rgb(self) -> np.ndarray:
        """Return ``rgb``, or raise :class:`CloudReadError` if the cloud has no colour."""
        if self.rgb is None:
            where = f"{self.path}: " if self.path else ""
            raise CloudReadError(
                f"{where}the point cloud has no colour (red/green/blue) and colour is required"
            )
        return self.rgb




def _fail(path: PathLike, reason: str) -> CloudReadError:
    """Make a one-line error naming the file."""
    text = " ".join(str(reason).split())
    return CloudReadError(f"cannot read {os.fspath(path)!s}: {text}")


def _file_size(path: PathLike) -> int:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise _fail(path, "no such file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    if not os.path.isfile(path):
        raise _fail(path, "not a regular file")
    return int(st.st_size)


def normalize_colors(values: np.ndarray, what: str = "colour") -> np.ndarray:
    """Convert colour fields read from a file to uint8 (N, 3) on the 0..255 scale, by their
    declared type (the file rule of :mod:`fruitcluster._checks`): uint8 is kept; uint16 is
    scaled by 255/65535; other integers must lie in 0..255; floats must lie in [0, 1] and are
    scaled by 255 (a float colour above 1 is refused, not guessed to be on the 0..255 scale);
    bool gives 0 / 255. Values are rounded to nearest.

    Raises:
        ValueError: naming ``what``, for NaN, negative or out-of-range values.
    """
    return _checks.file_colors(values, what)


def _as_xyz(xyz: Any) -> np.ndarray:
    """The coordinates given to a writer: (N, 3) of a numeric dtype (kept, so float32 is stored
    as float32); NaN is allowed (some formats store it)."""
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"xyz: expected shape (N, 3), got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"xyz: expected a numeric dtype, got {arr.dtype}")
    return arr


def _as_rgb(rgb: Any, n: int) -> Optional[np.ndarray]:
    """The colours given to a writer as uint8 (N, 3): uint8, or float in [0, 1] (the array rule
    of :mod:`fruitcluster._checks`); None stays None."""
    if rgb is None:
        return None
    return _checks.colors_uint8(rgb, "rgb", n=n)


def _as_fields(fields: Optional[Mapping[str, Any]], n: int) -> Dict[str, np.ndarray]:
    out: Dict[str, np.ndarray] = {}
    for name, values in (fields or {}).items():
        arr = np.asarray(values)
        if arr.ndim != 1 or arr.shape[0] != n:
            raise ValueError(f"fields[{name!r}]: expected shape ({n},), got {arr.shape}")
        if arr.dtype.kind not in "fiub":
            raise TypeError(f"fields[{name!r}]: expected a numeric dtype, got {arr.dtype}")
        out[str(name)] = arr
    return out


_MAX_HEADER = 1 << 20
_COLOR_NAMES: Tuple[Tuple[str, str, str], ...] = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)


def _named_colors(path: PathLike, names: Any, columns: Any, used: Set[str]) -> Optional[np.ndarray]:
    """The first colour triple of ``_COLOR_NAMES`` present in ``names`` as uint8 (N, 3), its
    names added to ``used``; None when the file has no colour."""
    for triple in _COLOR_NAMES:
        if all(c in names for c in triple):
            try:
                rgb = normalize_colors(np.stack([columns[c] for c in triple], axis=1), "colour")
            except ValueError as exc:
                raise _fail(path, str(exc)) from None
            used.update(triple)
            return rgb
    return None
