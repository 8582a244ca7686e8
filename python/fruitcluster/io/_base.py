"""The types every reader and writer shares (PointCloud, CloudReadError) and their helpers:
the one-line file error, colour conversion, argument checks of the writers."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Set, Tuple, Union

import numpy as np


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
    """Convert colour channels to uint8 on the 0..255 scale.

    Args:
        values: (N, 3) colour array of any numeric dtype.
        what: name used in error messages.

    Returns:
        (N, 3) uint8. uint8 is kept; uint16 is scaled by 255/65535; other integers must lie in
        0..255; floats in [0, 1] are scaled by 255, floats with a maximum above 1 that lie in
        [0, 255] are taken as already on the 0..255 scale. Values are rounded to nearest.

    Raises:
        ValueError: for NaN, negative or out-of-range values.
    """
    arr = np.asarray(values)
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if arr.size == 0:
        return np.zeros(arr.shape, dtype=np.uint8)
    if arr.dtype == np.uint16:
        scaled = np.rint(arr.astype(np.float64) * (255.0 / 65535.0))
        return scaled.astype(np.uint8)
    if arr.dtype.kind in "iu":
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"{what} integer values must lie in 0..255 (found {lo}..{hi})")
        return arr.astype(np.uint8)
    if arr.dtype.kind == "f":
        f = arr.astype(np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError(f"{what} contains NaN or infinite values")
        flo, fhi = float(f.min()), float(f.max())
        if flo < 0.0 or fhi > 255.0:
            raise ValueError(f"{what} float values must lie in [0, 1] or [0, 255] "
                             f"(found {flo:g}..{fhi:g})")
        if fhi <= 1.0:
            f = f * 255.0
        return np.rint(f).astype(np.uint8)
    if arr.dtype.kind == "b":
        return arr.astype(np.uint8) * np.uint8(255)
    raise ValueError(f"{what} has unsupported dtype {arr.dtype}")


def _as_xyz(xyz: Any) -> np.ndarray:
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"xyz must be numeric, got dtype {arr.dtype}")
    return arr


def _as_rgb(rgb: Any, n: int) -> Optional[np.ndarray]:
    if rgb is None:
        return None
    arr = np.asarray(rgb)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"rgb must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] != n:
        raise ValueError(f"rgb has {arr.shape[0]} rows but xyz has {n}")
    return normalize_colors(arr, "rgb")


def _as_fields(fields: Optional[Mapping[str, Any]], n: int) -> Dict[str, np.ndarray]:
    out: Dict[str, np.ndarray] = {}
    for name, values in (fields or {}).items():
        arr = np.asarray(values)
        if arr.ndim != 1 or arr.shape[0] != n:
            raise ValueError(f"field {name!r} must have shape ({n},), got {arr.shape}")
        if arr.dtype.kind not in "fiub":
            raise TypeError(f"field {name!r} must be numeric, got dtype {arr.dtype}")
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
