"""LAS / LAZ through laspy (the ``las`` extra)."""

from __future__ import annotations

import os
from typing import Any, Optional

import numpy as np

from ._base import PathLike, PointCloud, CloudReadError, _as_rgb, _as_xyz, _fail, _file_size, normalize_colors
from .atomic import atomic_write


def _laspy() -> Any:
    try:
        import laspy
    except ImportError:
        raise ImportError("reading and writing LAS/LAZ needs laspy: "
                          "pip install 'fruitcluster[las]'") from None
    return laspy


def read_las(path: PathLike) -> PointCloud:
    """Read a LAS or LAZ file with laspy (extra ``las``; LAZ needs its ``lazrs`` backend).

    Coordinates are the scaled x/y/z (float64). Colour comes from the RGB point formats;
    LAS stores 16-bit colour, scaled here to 0..255 -- unless every value is at most 255, the
    common case of writers that store 8-bit values unscaled, which are then kept as they are.
    ``intensity`` and ``classification`` go into ``fields``.

    Raises:
        CloudReadError: a missing, truncated or malformed file (one line, naming the file).
        ImportError: laspy is not installed.
    """
    laspy = _laspy()
    size = _file_size(path)
    try:
        with laspy.open(os.fspath(path)) as reader:
            hdr = reader.header
            count = int(hdr.point_count)
            rec_len = int(hdr.point_format.size)
            compressed = bool(getattr(reader, "is_compressed", False)) or \
                str(path).lower().endswith(".laz")
            room = size - int(hdr.offset_to_point_data)
            if not compressed and count * rec_len > room:
                raise _fail(path, f"the header declares {count} points "
                                  f"({count * rec_len} bytes) but the file has only {room} "
                                  "bytes of point data (truncated?)")
            # read in chunks so memory follows the data actually present, not the header
            chunks = list(reader.chunk_iterator(1_000_000))
    except CloudReadError:
        raise
    except MemoryError:
        raise _fail(path, "not enough memory to read the file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    except Exception as exc:  # laspy.LaspyException and friends
        raise _fail(path, f"malformed LAS/LAZ data ({type(exc).__name__}: {exc})") from None
    got = sum(len(c) for c in chunks)
    if got != count:
        raise _fail(path, f"the header declares {count} points but {got} were read (truncated?)")
    dims = set(hdr.point_format.dimension_names)

    def column(name: str, dtype: Any) -> np.ndarray:
        if not chunks:
            return np.zeros(0, dtype=dtype)
        return np.concatenate([np.asarray(getattr(c, name), dtype=dtype) for c in chunks])

    xyz = np.stack([column("x", np.float64), column("y", np.float64), column("z", np.float64)],
                   axis=1) if count else np.zeros((0, 3))
    rgb: Optional[np.ndarray] = None
    if {"red", "green", "blue"} <= dims:
        c16 = np.stack([column(c, np.uint16) for c in ("red", "green", "blue")], axis=1) \
            if count else np.zeros((0, 3), np.uint16)
        rgb = c16.astype(np.uint8) if c16.size == 0 or int(c16.max()) <= 255 \
            else normalize_colors(c16)
    fields = {name: column(name, dtype) for name, dtype in
              (("intensity", np.uint16), ("classification", np.uint8)) if name in dims}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields, path=os.fspath(path))


def write_las(path: PathLike, xyz: Any, rgb: Any = None, *, scale: Optional[float] = None
              ) -> None:
    """Write a LAS (``.las``) or LAZ (``.laz``, compressed with lazrs) file.

    Args:
        path: destination; the extension chooses compression. Written atomically.
        xyz: (N, 3) coordinates, metres. LAS stores integers: each coordinate is quantised to
            ``scale`` (default 1e-6 m, coarser only if the extent needs it), offset at the
            minimum, so a read gives back xyz within scale / 2.
        rgb: optional (N, 3) colours; stored 16-bit (value * 257, so 255 -> 65535), point
            format 2 (format 0 without colour).
        scale: quantum in metres, or None for the default.
    """
    laspy = _laspy()
    pts = np.asarray(_as_xyz(xyz), dtype=np.float64)
    n = pts.shape[0]
    colors = _as_rgb(rgb, n)
    if n and not np.all(np.isfinite(pts)):
        raise ValueError("xyz must be finite to be stored in LAS")
    lo = pts.min(axis=0) if n else np.zeros(3)
    span = float((pts.max(axis=0) - lo).max()) if n else 0.0
    q = scale if scale is not None else max(1e-6, span / 2.0e9)
    if q <= 0:
        raise ValueError(f"scale must be positive, got {q}")
    header = laspy.LasHeader(point_format=2 if colors is not None else 0, version="1.2")
    header.offsets = lo
    header.scales = np.array([q, q, q])
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c16 = colors.astype(np.uint16) * np.uint16(257)
        las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    compress = os.fspath(path).lower().endswith(".laz")
    atomic_write(path, lambda tmp: las.write(tmp, do_compress=compress))
