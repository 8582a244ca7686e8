"""Reading and writing coloured point clouds.

Formats (chosen by file extension in :func:`read_cloud` / :func:`write_cloud`):

============  ==========================  =============================================
extension     format                      needs
============  ==========================  =============================================
``.ply``      PLY, ASCII or binary        ``plyfile`` (always installed)
``.pcd``      PCD v0.7, ascii / binary /  nothing (own reader; ``binary_compressed`` is
              binary_compressed           read, and written as uncompressed LZF runs)
``.las/.laz`` LAS 1.2 / 1.4, LAZ          ``laspy`` (extra ``las``)
``.npz``      NumPy archive, keys ``xyz``  nothing (loaded with ``allow_pickle=False``)
              and optionally ``rgb``
``.xyz`` ...  text: ``x y z [r g b]``      nothing (``.xyz``, ``.xyzrgb``, ``.txt``,
                                          ``.csv``)
============  ==========================  =============================================

Files are input from outside the program: nothing is ever executed or unpickled, and a malformed
file (truncated, a wrong header, counts that do not match the data, missing x/y/z) raises
:class:`CloudReadError` -- a :class:`ValueError` -- with a one-line message naming the file. Sizes
claimed by a header are checked against the size of the file *before* anything is allocated, so a
header claiming 10^12 points fails at once instead of exhausting memory.

Coordinates are returned as float64 (N, 3) in the file's units (metres for this package).
Colours are returned as uint8 (N, 3) on the 0..255 scale, converted by the type the file declares
for its colour fields (the file rule of :mod:`fruitcluster._checks`): 8-bit colours are kept,
16-bit colours are scaled by 255/65535 (rounded), other integer colours must lie in 0..255, float
colours must lie in [0, 1] and are scaled by 255 (rounded; a float colour above 1 is refused, not
guessed to be on the 0..255 scale); text files declare integers or floats by how the numbers are
written. A file without colour gives ``rgb = None`` (use :meth:`PointCloud.require_rgb` where
colour is needed). Colours given to the writers follow the rule of every function: uint8, or
float in [0, 1].

One module per format (``ply``, ``pcd``, ``las``, ``npz``, ``text``, ``open3d``); every writer goes
through :func:`fruitcluster.io.atomic.atomic_write`, so a failed write leaves no partial file.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from ._base import CloudReadError, PathLike, PointCloud, normalize_colors
from .atomic import atomic_write, atomic_write_text
from .las import read_las, write_las
from .npz import read_npz, write_npz
from .open3d import from_open3d, to_open3d
from .pcd import _lzf_decompress, _lzf_literal, read_pcd, write_pcd
from .ply import read_ply, write_ply
from .text import read_xyz, write_xyz

#: The name the writer had before io became a package (kept for code written against it).
_atomic_write = atomic_write

__all__ = [
    "CloudReadError",
    "PointCloud",
    "FORMATS",
    "read_cloud",
    "write_cloud",
    "read_ply",
    "write_ply",
    "read_pcd",
    "write_pcd",
    "read_las",
    "write_las",
    "read_npz",
    "write_npz",
    "read_xyz",
    "write_xyz",
    "from_open3d",
    "to_open3d",
    "normalize_colors",
    "atomic_write",
    "atomic_write_text",
]


FORMATS: Dict[str, str] = {
    ".ply": "ply", ".pcd": "pcd", ".las": "las", ".laz": "las", ".npz": "npz",
    ".xyz": "xyz", ".xyzrgb": "xyz", ".txt": "xyz", ".csv": "xyz",
}
"""Known file extensions and the format each one selects."""


def _format_of(path: PathLike, fmt: Optional[str]) -> str:
    if fmt is not None:
        if fmt not in set(FORMATS.values()):
            raise ValueError(f"format must be one of {sorted(set(FORMATS.values()))}, got {fmt!r}")
        return fmt
    ext = Path(os.fspath(path)).suffix.lower()
    if ext not in FORMATS:
        raise CloudReadError(f"cannot read {os.fspath(path)}: unknown point-cloud extension "
                             f"{ext or '(none)'!r} (known: {', '.join(sorted(FORMATS))})")
    return FORMATS[ext]


def read_cloud(path: PathLike, format: Optional[str] = None) -> PointCloud:
    """Read a point cloud, choosing the reader by extension (see :data:`FORMATS`) unless
    ``format`` (``"ply"``, ``"pcd"``, ``"las"``, ``"npz"``, ``"xyz"``) is given.

    Raises:
        CloudReadError: missing, malformed or of unknown extension (one line, naming the file).
    """
    kind = _format_of(path, format)
    readers: Dict[str, Callable[[PathLike], PointCloud]] = {
        "ply": read_ply, "pcd": read_pcd, "las": read_las, "npz": read_npz, "xyz": read_xyz}
    return readers[kind](path)


def write_cloud(path: PathLike, xyz: Any, rgb: Any = None, *, format: Optional[str] = None,
                binary: bool = True) -> None:
    """Write a point cloud in the format chosen by the extension (or ``format``).

    ``binary`` selects binary PLY / PCD (True, default) or ASCII; other formats ignore it.
    A :class:`PointCloud` may be passed as ``xyz``.
    """
    if isinstance(xyz, PointCloud):
        xyz, rgb = xyz.xyz, xyz.rgb if rgb is None else rgb
    try:
        kind = _format_of(path, format)
    except CloudReadError as exc:
        raise ValueError(str(exc).replace("cannot read", "cannot write")) from None
    if kind == "ply":
        write_ply(path, xyz, rgb, binary=binary)
    elif kind == "pcd":
        write_pcd(path, xyz, rgb, data="binary" if binary else "ascii")
    elif kind == "las":
        write_las(path, xyz, rgb)
    elif kind == "npz":
        write_npz(path, xyz, rgb)
    else:
        write_xyz(path, xyz, rgb)

