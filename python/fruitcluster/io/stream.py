"""Streaming readers: any range of a scan's points, read in bounded chunks by any process.

:func:`open_source` reads only a scan's header and returns a :class:`ScanSource`, a small
picklable description (the path, the byte layout of a point record or the facts of a LAS header)
from which :func:`iter_chunks` reads points ``[start, stop)`` in chunks of at most ``chunk``
points. The tiled detector (:mod:`fruitcluster.tiling`) hands sources and point ranges to its
workers, which read their part of the file themselves: only paths and ranges travel.

Streamed (any size): binary PLY (little or big endian, the vertex element after elements of
fixed-size records only), binary PCD, LAS and LAZ (laspy's chunked reader, seeking to the start
of a range). Everything else that :func:`fruitcluster.io.read_cloud` reads (ASCII PLY or PCD,
``binary_compressed`` PCD, NPZ, text) is ``in memory``: read whole, and only when its estimated
reading cost (:attr:`ScanSource.read_bytes`) fits the caller's memory budget.

Each chunk gives float64 coordinates (metres, as the whole-file readers return them) and uint8
colours converted as :func:`fruitcluster.io.read_cloud` converts them, value by value by the
type the file declares (:func:`fruitcluster._checks.file_colors`). One rule depends on the whole
file: LAS 16-bit colours are kept as they are when no value exceeds 255 (writers that store 8-bit
values unscaled), scaled by 255/65535 otherwise. So a chunk carries two readings (``rgb_a`` for
"no value above :attr:`ScanSource.colour_limit`", ``rgb_b`` for the other) and the largest raw
colour value it saw, and the caller picks one reading once the whole file has been seen; for
every other encoding the two readings are the same array.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Iterator, List, Optional, Tuple

import numpy as np

from .. import _checks
from ._base import _COLOR_NAMES, CloudReadError, _fail, _file_size
from .pcd import _pcd_header, _pcd_layout
from .ply import _ply_header

__all__ = ["ScanSource", "Chunk", "open_source", "iter_chunks", "STREAMED"]

#: How the colour of a point record is encoded (:attr:`ScanSource.colour_kind`): colour fields
#: of the file's declared type, PCL's packed ``rgb``, or LAS 16-bit colour.
_COLOUR_KINDS = ("fields", "packed", "las16")

#: Formats read in ranges (any size): binary PLY, binary PCD, LAS/LAZ.
STREAMED = ("ply (binary)", "pcd (binary)", "las", "laz")

#: Reading a file whole costs about this many bytes of memory per byte of file: text formats
#: hold the text, its lines and a float64 table at once (measured ~6-8x for ASCII PLY), binary
#: ones the raw records and the converted columns.
_TEXT_READ_FACTOR = 10.0
_BINARY_READ_FACTOR = 3.0


@dataclass(frozen=True)
class ScanSource:
    """A scan opened for streaming (picklable: it travels to workers).

    Attributes:
        path: the file.
        layout: ``"records"`` (fixed-size binary records at ``offset``: binary PLY / PCD),
            ``"las"`` (laspy's chunked reader) or ``"memory"`` (read whole).
        n_points: number of points in the file.
        fmt: a short name of the format for messages (``"binary PLY"``, ``"LAZ"``...).
        offset: byte offset of the first record (``records``).
        dtype: the record layout as a numpy dtype description (``records``).
        xyz_names: the record fields holding x, y, z (``records``).
        colour_names: the colour fields (three names, or one packed PCD ``rgb`` field).
        colour_kind: the colour encoding, one of ``fields packed las16``.
        colour_limit: the largest raw colour value for which reading ``a`` applies (None when
            the two readings are the same).
        read_bytes: estimated memory (bytes) needed to read the file whole (``memory``), 0
            for the streamed layouts.
    """

    path: str
    layout: str
    n_points: int
    fmt: str
    offset: int = 0
    dtype: Any = None
    xyz_names: Tuple[str, str, str] = ("x", "y", "z")
    colour_names: Tuple[str, ...] = ()
    colour_kind: str = "fields"
    colour_limit: Optional[float] = None
    read_bytes: int = 0

    @property
    def record_dtype(self) -> np.dtype:
        """The numpy dtype of one record (``records`` layout)."""
        return np.dtype(self.dtype)

    @property
    def streamed(self) -> bool:
        """True when any range can be read without reading the whole file."""
        return self.layout != "memory"


@dataclass
class Chunk:
    """Points ``[start, start + len)`` of a scan.

    Attributes:
        start: index of the first point in the file.
        xyz: (c, 3) float64 coordinates, metres (NaN/inf as in the file).
        rgb_a, rgb_b: (c, 3) uint8 colours on the 0..255 scale under the two readings (the same
            array when the encoding needs no whole-file rule).
        colour_max: the largest raw colour value in the chunk (-inf when empty).
    """

    start: int
    xyz: np.ndarray
    rgb_a: np.ndarray
    rgb_b: np.ndarray
    colour_max: float

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def _colour_triple(names: List[str]) -> Optional[Tuple[str, str, str]]:
    for triple in _COLOR_NAMES:
        if all(c in names for c in triple):
            return triple
    return None


def _no_colour(path: str) -> CloudReadError:
    return CloudReadError(f"{path}: the point cloud has no colour (red/green/blue) and colour "
                          "is required")


def _memory_source(path: str, fmt: str, size: int, text: bool) -> ScanSource:
    factor = _TEXT_READ_FACTOR if text else _BINARY_READ_FACTOR
    return ScanSource(path=path, layout="memory", n_points=-1, fmt=fmt,
                      read_bytes=int(size * factor))


def open_source(path: "str | os.PathLike[str]") -> ScanSource:
    """Read a scan's header and describe how to stream it.

    Raises:
        CloudReadError: a missing or malformed file, or one without colour (one line, naming
            the file).
        ImportError: a LAS/LAZ file without laspy installed.
    """
    p = os.fspath(path)
    size = _file_size(p)
    ext = os.path.splitext(p)[1].lower()
    if ext == ".ply":
        return _open_ply(p, size)
    if ext == ".pcd":
        return _open_pcd(p, size)
    if ext in (".las", ".laz"):
        return _open_las(p, size)
    text = ext not in (".npz",)
    return _memory_source(p, ext.lstrip(".").upper() or "scan", size, text)


def _open_ply(path: str, size: int) -> ScanSource:
    with open(path, "rb") as fh:
        fmt, elements, header_len = _ply_header(path, fh)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise _fail(path, "PLY file has no 'vertex' element")
    names = [n for n, _ in vertex.scalars]
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise _fail(path, f"PLY vertex element has no {'/'.join(missing)} property")
    triple = _colour_triple(names)
    if triple is None:
        raise _no_colour(path)
    before = elements[:elements.index(vertex)]
    if fmt == "ascii" or vertex.lists or any(e.lists for e in before):
        return _memory_source(path, "ASCII PLY" if fmt == "ascii" else "PLY with list properties",
                              size, fmt == "ascii")
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = header_len + sum(e.count * e.min_record_bytes(True) for e in before)
    dtype = np.dtype([(n, order + code) for n, code in vertex.scalars])
    need = offset + vertex.count * dtype.itemsize
    if need > size:
        raise _fail(path, f"the header declares {vertex.count} vertices ({vertex.count * dtype.itemsize} "
                          f"bytes) but the file has only {size - offset} bytes of vertex data "
                          "(truncated?)")
    return ScanSource(path=path, layout="records", n_points=vertex.count,
                      fmt=f"binary PLY ({fmt.split('_')[1]} endian)", offset=offset,
                      dtype=dtype.descr, colour_names=triple)


def _open_pcd(path: str, size: int) -> ScanSource:
    with open(path, "rb") as fh:
        header, header_len = _pcd_header(path, fh)
    dtype, names, counts, npoints, kind = _pcd_layout(path, header)
    if kind != "binary":
        return _memory_source(path, f"{kind} PCD", size, kind == "ascii")
    if npoints * dtype.itemsize > size - header_len:
        raise _fail(path, f"the header declares {npoints} points ({npoints * dtype.itemsize} bytes) "
                          f"but the file has only {size - header_len} bytes of data (truncated?)")
    for c in ("x", "y", "z"):
        if dtype[c].shape:
            raise _fail(path, f"PCD field {c!r} must have COUNT 1")
    packed = next((p for p in ("rgb", "rgba") if p in names), None)
    if packed is not None and not dtype[packed].shape and dtype[packed].itemsize == 4:
        return ScanSource(path=path, layout="records", n_points=npoints, fmt="binary PCD",
                          offset=header_len, dtype=dtype.descr, colour_names=(packed,),
                          colour_kind="packed")
    triple = _colour_triple(names)
    if triple is None:
        raise _no_colour(path)
    return ScanSource(path=path, layout="records", n_points=npoints, fmt="binary PCD",
                      offset=header_len, dtype=dtype.descr, colour_names=triple)


def _laspy() -> Any:
    try:
        import laspy
    except ImportError:
        raise ImportError("reading and writing LAS/LAZ needs laspy: "
                          "pip install 'fruitcluster[las]'") from None
    return laspy


def _open_las(path: str, size: int) -> ScanSource:
    laspy = _laspy()
    try:
        with laspy.open(path) as reader:
            hdr = reader.header
            count = int(hdr.point_count)
            rec_len = int(hdr.point_format.size)
            compressed = bool(getattr(reader, "is_compressed", False)) or path.lower().endswith(".laz")
            room = size - int(hdr.offset_to_point_data)
            dims = set(hdr.point_format.dimension_names)
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    except Exception as exc:  # laspy.LaspyException and friends
        raise _fail(path, f"malformed LAS/LAZ data ({type(exc).__name__}: {exc})") from None
    if not compressed and count * rec_len > room:
        raise _fail(path, f"the header declares {count} points ({count * rec_len} bytes) but the "
                          f"file has only {room} bytes of point data (truncated?)")
    if not {"red", "green", "blue"} <= dims:
        raise _no_colour(path)
    return ScanSource(path=path, layout="las", n_points=count, fmt="LAZ" if compressed else "LAS",
                      colour_names=("red", "green", "blue"), colour_kind="las16",
                      colour_limit=255.0)


def bytes_per_point(src: ScanSource) -> int:
    """Memory (bytes) one point of a chunk costs while it is read and decoded (an upper bound:
    the raw record, float64 coordinates, both colour readings and the temporaries)."""
    raw = src.record_dtype.itemsize if src.layout == "records" else 64
    return raw + 24 + 6 + 8 * 3 * 2 + 16


def _decode(kind: str, cols: List[np.ndarray], path: str) -> Tuple[np.ndarray, np.ndarray, float]:
    """Raw colour columns -> (rgb_a, rgb_b, largest raw value), by the rules of the whole-file
    readers (:func:`fruitcluster._checks.file_colors`; PCL's packed rgb; the LAS rule)."""
    n = cols[0].shape[0] if cols else 0
    if n == 0:
        z = np.zeros((0, 3), np.uint8)
        return z, z, float("-inf")
    if kind == "packed":
        bits = np.ascontiguousarray(cols[0]).view(np.uint32)
        rgb = np.empty((n, 3), np.uint8)
        rgb[:, 0] = (bits >> 16) & 0xFF
        rgb[:, 1] = (bits >> 8) & 0xFF
        rgb[:, 2] = bits & 0xFF
        return rgb, rgb, 255.0
    raw = np.stack(cols, axis=1)
    if kind == "las16":
        hi16 = float(raw.max())
        a = np.minimum(raw, 255).astype(np.uint8)
        b = _checks.file_colors(raw.astype(np.uint16), "colour")
        return a, b, hi16
    try:
        rgb = _checks.file_colors(raw, "colour")
    except ValueError as exc:
        raise _fail(path, str(exc)) from None
    return rgb, rgb, 255.0


def iter_chunks(src: ScanSource, start: int = 0, stop: Optional[int] = None,
                chunk: int = 1 << 20) -> Iterator[Chunk]:
    """Points ``[start, stop)`` of ``src`` in chunks of at most ``chunk`` points.

    A ``memory`` source is read whole (only ``start = 0, stop = None`` is allowed).

    Raises:
        CloudReadError: malformed data (one line, naming the file).
    """
    chunk = max(1, int(chunk))
    if src.layout == "memory":
        if start != 0 or stop is not None:
            raise ValueError("a scan read in memory has a single range")
        yield from _memory_chunks(src, chunk)
        return
    end = src.n_points if stop is None else min(int(stop), src.n_points)
    if src.layout == "records":
        yield from _record_chunks(src, int(start), end, chunk)
    elif src.layout == "las":
        yield from _las_chunks(src, int(start), end, chunk)
    else:
        raise ValueError(f"unknown layout {src.layout!r}")


def _record_chunks(src: ScanSource, start: int, end: int, chunk: int) -> Iterator[Chunk]:
    dtype = src.record_dtype
    try:
        with open(src.path, "rb") as fh:
            pos = start
            while pos < end:
                m = min(chunk, end - pos)
                fh.seek(src.offset + pos * dtype.itemsize)
                rec = np.fromfile(fh, dtype=dtype, count=m)
                if rec.shape[0] != m:
                    raise _fail(src.path, f"expected {src.n_points} points, the data ends after "
                                          f"{pos + rec.shape[0]} (truncated?)")
                xyz = np.empty((m, 3), dtype=np.float64)
                for j, name in enumerate(src.xyz_names):
                    xyz[:, j] = rec[name]
                a, b, cmax = _decode(src.colour_kind, [rec[c] for c in src.colour_names], src.path)
                del rec
                yield Chunk(pos, xyz, a, b, cmax)
                pos += m
    except OSError as exc:
        raise _fail(src.path, exc.strerror or str(exc)) from None


def _las_chunks(src: ScanSource, start: int, end: int, chunk: int) -> Iterator[Chunk]:
    laspy = _laspy()
    try:
        with laspy.open(src.path) as reader:
            if start:
                reader.seek(start)
            pos = start
            while pos < end:
                m = min(chunk, end - pos)
                pts = reader.read_points(m)
                got = len(pts)
                if got == 0:
                    raise _fail(src.path, f"the header declares {src.n_points} points but the "
                                          f"data ends after {pos} (truncated?)")
                xyz = np.empty((got, 3), dtype=np.float64)
                xyz[:, 0], xyz[:, 1], xyz[:, 2] = pts.x, pts.y, pts.z
                a, b, cmax = _decode("las16", [np.asarray(getattr(pts, c), np.uint16)
                                               for c in src.colour_names], src.path)
                del pts
                yield Chunk(pos, xyz, a, b, cmax)
                pos += got
    except CloudReadError:
        raise
    except OSError as exc:
        raise _fail(src.path, exc.strerror or str(exc)) from None
    except Exception as exc:  # laspy.LaspyException, lazrs errors
        raise _fail(src.path, f"malformed LAS/LAZ data ({type(exc).__name__}: {exc})") from None


def _memory_chunks(src: ScanSource, chunk: int) -> Iterator[Chunk]:
    from . import read_cloud

    cloud = read_cloud(src.path)
    rgb = cloud.require_rgb()
    xyz = np.asarray(cloud.xyz, dtype=np.float64)
    del cloud
    for pos in range(0, xyz.shape[0], chunk):
        c = np.ascontiguousarray(rgb[pos:pos + chunk])
        yield Chunk(pos, np.ascontiguousarray(xyz[pos:pos + chunk]), c, c, 255.0)
