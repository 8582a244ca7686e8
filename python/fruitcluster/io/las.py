"""LAS / LAZ through laspy (the ``las`` extra)."""

from __future__ import annotations

import os
import struct
from typing import Any, Dict, Mapping, Optional

import numpy as np

from ._base import (PathLike, PointCloud, CloudReadError, _as_fields, _as_rgb, _as_xyz, _fail, _file_size,
                    normalize_colors)
from .atomic import atomic_write


def _laspy() -> Any:
    try:
        import laspy
    except ImportError:
        raise ImportError("reading and writing LAS/LAZ needs laspy: "
                          "pip install 'fruitcluster[las]'") from None
    return laspy


def _check_las_header(path: PathLike, size: int) -> None:
    """Check the counts and offsets a LAS/LAZ header declares against the file's length before
    laspy reads anything: the VLRs (54-byte headers each) must fit between the header and the
    point data, the point data must start inside the file, and LAS 1.4's EVLRs (60-byte headers
    each) must fit after their declared start."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(375)
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    if len(head) < 227 or head[:4] != b"LASF":
        raise _fail(path, "not a LAS/LAZ file (no 'LASF' signature or a header shorter than "
                          "227 bytes)")
    minor = head[25]
    (header_size,) = struct.unpack_from("<H", head, 94)
    offset, n_vlrs = struct.unpack_from("<II", head, 96)
    if header_size < 227 or header_size > size:
        raise _fail(path, f"the LAS header declares a header size of {header_size} bytes "
                          f"(the file has {size})")
    if offset < header_size or offset > size:
        raise _fail(path, f"the LAS header puts the point data at byte {offset} but the file has "
                          f"{size} bytes and a {header_size}-byte header")
    room = offset - header_size
    if n_vlrs * 54 > room:
        raise _fail(path, f"the LAS header declares {n_vlrs} VLRs (at least {n_vlrs * 54} "
                          f"bytes) but only {room} bytes lie between the header and the points")
    if minor >= 4 and len(head) >= 247:
        (start,) = struct.unpack_from("<Q", head, 235)
        (n_evlrs,) = struct.unpack_from("<I", head, 243)
        if n_evlrs and (start < offset or start > size):
            raise _fail(path, f"the LAS header puts {n_evlrs} EVLRs at byte {start} but the "
                              f"file has {size} bytes")
        if n_evlrs and n_evlrs * 60 > size - start:
            raise _fail(path, f"the LAS header declares {n_evlrs} EVLRs (at least "
                              f"{n_evlrs * 60} bytes) but only {size - start} bytes follow "
                              f"byte {start}")


def read_las(path: PathLike) -> PointCloud:
    """Read a LAS or LAZ file with laspy (extra ``las``; LAZ needs its ``lazrs`` backend).

    Coordinates are the scaled x/y/z (float64). Colour comes from the RGB point formats;
    LAS stores 16-bit colour, scaled here to 0..255 -- unless every value is at most 255, the
    common case of writers that store 8-bit values unscaled, which are then kept as they are.
    ``intensity``, ``classification`` and every extra-bytes dimension (e.g. the ``fruit`` id
    of ``fruitcluster detect --labels``) go into ``fields``.

    Raises:
        CloudReadError: a missing, truncated or malformed file (one line, naming the file).
        ImportError: laspy is not installed.
    """
    laspy = _laspy()
    size = _file_size(path)
    _check_las_header(path, size)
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
    for name in getattr(hdr.point_format, "extra_dimension_names", ()):
        sample = np.asarray(getattr(chunks[0], name)) if chunks else np.zeros(0)
        if sample.ndim == 1:
            fields[str(name)] = column(name, sample.dtype)
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields, path=os.fspath(path))


def write_las(path: PathLike, xyz: Any, rgb: Any = None, *, scale: Optional[float] = None,
              fields: Optional[Mapping[str, Any]] = None) -> None:
    """Write a LAS (``.las``) or LAZ (``.laz``, compressed with lazrs) file.

    Args:
        path: destination; the extension chooses compression. Written atomically.
        xyz: (N, 3) coordinates, metres. LAS stores integers: each coordinate is quantised to
            ``scale`` (default 1e-6 m, coarser only if the extent needs it), offset at the
            minimum, so a read gives back xyz within scale / 2.
        rgb: optional (N, 3) colours; stored 16-bit (value * 257, so 255 -> 65535), point
            format 2 (format 0 without colour).
        scale: quantum in metres, or None for the default.
        fields: per-point (N,) arrays: ``classification`` (0..255) and ``intensity``
            (0..65535) fill the standard dimensions, any other name becomes an extra-bytes
            dimension of its dtype (int64 stored as int32 when it fits). With fields the file
            is LAS 1.4, point format 7 (6 without colour), whose classification has 8 bits
            (64..255 are user classes).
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
    extra = _as_fields(fields, n)
    if extra:
        header = laspy.LasHeader(point_format=7 if colors is not None else 6, version="1.4")
    else:
        header = laspy.LasHeader(point_format=2 if colors is not None else 0, version="1.2")
    header.offsets = lo
    header.scales = np.array([q, q, q])
    standard = {"classification": (np.uint8, 255), "intensity": (np.uint16, 65535)}
    stored: Dict[str, np.ndarray] = {}
    for name, values in extra.items():
        arr = np.asarray(values)
        if name in standard:
            dtype, top = standard[name]
            if arr.size and (arr.min() < 0 or arr.max() > top):
                raise ValueError(f"fields[{name!r}]: LAS {name} must lie in 0..{top}")
            stored[name] = arr.astype(dtype)
            continue
        if arr.dtype.kind == "b":
            arr = arr.astype(np.uint8)
        if arr.dtype.itemsize == 8 and arr.dtype.kind in "iu" and (
                not arr.size or (arr.min() >= np.iinfo(np.int32).min and arr.max() <= np.iinfo(np.int32).max)):
            arr = arr.astype(np.int32)
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=arr.dtype))
        stored[name] = arr
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c16 = colors.astype(np.uint16) * np.uint16(257)
        las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    for name, arr in stored.items():
        las[name] = arr
    compress = os.fspath(path).lower().endswith(".laz")
    atomic_write(path, lambda tmp: las.write(tmp, do_compress=compress))
