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
Colours are returned as uint8 (N, 3) on the 0..255 scale: 8-bit colours are kept, 16-bit colours
are scaled by 255/65535 (rounded) and float colours in [0, 1] by 255 (rounded); a file without
colour gives ``rgb = None`` (use :meth:`PointCloud.require_rgb` where colour is needed).
"""

from __future__ import annotations

import os
import secrets
import struct
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, IO, List, Mapping, Optional, Set, Tuple, Union

import numpy as np

PathLike = Union[str, "os.PathLike[str]"]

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
]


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


# --------------------------------------------------------------------------------------------
# helpers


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


def _temp_name(target: str) -> str:
    """A fresh name next to ``target`` for a temporary file (created later by the writer, so
    it gets the usual permissions)."""
    directory = os.path.dirname(os.path.abspath(target))
    base = os.path.basename(target)
    return os.path.join(directory, f".{base}.{secrets.token_hex(6)}.tmp{Path(target).suffix}")


def _atomic_write(path: PathLike, writer: Callable[[str], None]) -> None:
    """Write via ``writer(tmp_path)`` into a temporary file next to ``path``, then rename.

    A failed write leaves no partial file at ``path`` (and no temporary file).
    """
    target = os.fspath(path)
    tmp = _temp_name(target)
    try:
        writer(tmp)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


# --------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES: Dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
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


@dataclass
class _PlyElement:
    name: str
    count: int
    scalars: List[Tuple[str, str]] = field(default_factory=list)   # (name, numpy code)
    lists: List[Tuple[str, str, str]] = field(default_factory=list)  # (name, len code, item code)

    def min_record_bytes(self, binary: bool) -> int:
        if binary:
            return (sum(int(code[1]) for _, code in self.scalars)
                    + sum(int(lc[1]) for _, lc, _ in self.lists))
        # ASCII: every value is at least one character followed by a separator
        return 2 * (len(self.scalars) + len(self.lists))


def _ply_header(path: PathLike, fh: IO[bytes]) -> Tuple[str, List[_PlyElement], int]:
    """Parse and sanity-check a PLY header; return (format, elements, header length in bytes)."""
    head = fh.read(_MAX_HEADER)
    if not head.startswith(b"ply\n") and not head.startswith(b"ply\r\n"):
        raise _fail(path, "not a PLY file (it does not start with 'ply')")
    end = -1
    pos = 0
    while pos < len(head):
        nl = head.find(b"\n", pos)
        if nl < 0:
            break
        if head[pos:nl].strip() == b"end_header":
            end = nl + 1
            break
        pos = nl + 1
    if end < 0:
        raise _fail(path, "PLY header has no 'end_header' line (truncated or not a PLY file)")
    try:
        text = head[:end].decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "PLY header is not ASCII text") from None
    fmt: Optional[str] = None
    elements: List[_PlyElement] = []
    for lineno, raw in enumerate(text.splitlines()[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise _fail(path, f"PLY header line {lineno}: unknown format {' '.join(words[1:])!r}")
            if words[2] not in ("1.0", "1"):
                raise _fail(path, f"PLY header line {lineno}: unsupported version {words[2]!r}")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3:
                raise _fail(path, f"PLY header line {lineno}: malformed element line")
            try:
                count = int(words[2])
            except ValueError:
                raise _fail(path, f"PLY header line {lineno}: element count {words[2]!r} "
                                  "is not an integer") from None
            if count < 0:
                raise _fail(path, f"PLY header line {lineno}: negative element count {count}")
            elements.append(_PlyElement(words[1], count))
        elif key == "property":
            if not elements:
                raise _fail(path, f"PLY header line {lineno}: property before any element")
            el = elements[-1]
            if len(words) == 3 and words[1] in _PLY_TYPES:
                el.scalars.append((words[2], _PLY_TYPES[words[1]]))
            elif (len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES
                  and words[3] in _PLY_TYPES and _PLY_TYPES[words[2]][0] in "iu"):
                el.lists.append((words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            else:
                raise _fail(path, f"PLY header line {lineno}: malformed property {raw.strip()!r}")
        else:
            raise _fail(path, f"PLY header line {lineno}: unknown keyword {key!r}")
    if fmt is None:
        raise _fail(path, "PLY header has no 'format' line")
    return fmt, elements, end


def read_ply(path: PathLike) -> PointCloud:
    """Read the ``vertex`` element of a PLY file (ASCII, binary little- or big-endian).

    Args:
        path: the ``.ply`` file.

    Returns:
        A :class:`PointCloud`: ``xyz`` (N, 3) float64 from the x/y/z properties; ``rgb`` (N, 3)
        uint8 from red/green/blue (or r/g/b, diffuse_*) when present, else None; every other
        scalar vertex property in ``fields``.

    Raises:
        CloudReadError: a missing, truncated or malformed file (one line, naming the file).
    """
    from plyfile import PlyData

    size = _file_size(path)
    try:
        with open(path, "rb") as fh:
            fmt, elements, header_len = _ply_header(path, fh)
            vertex = next((e for e in elements if e.name == "vertex"), None)
            if vertex is None:
                raise _fail(path, "PLY file has no 'vertex' element")
            names = [n for n, _ in vertex.scalars]
            missing = [c for c in ("x", "y", "z") if c not in names]
            if missing:
                raise _fail(path, f"PLY vertex element has no {'/'.join(missing)} property")
            binary = fmt != "ascii"
            body = size - header_len
            need = 0
            for el in elements:
                per = el.min_record_bytes(binary)
                need += el.count * per
                if need > body + 1:
                    raise _fail(path, f"the header declares {el.count} '{el.name}' records "
                                      f"(at least {el.count * per} bytes) but the file has only "
                                      f"{body} bytes after the header (truncated?)")
            if binary or vertex.lists:
                # plyfile memory-maps binary data (copy-on-write); the columns are copied below
                fh.seek(0)
                data = PlyData.read(fh)["vertex"].data
            else:
                fh.seek(header_len)
                data = _ply_ascii_vertices(path, fh.read(), elements, vertex)
    except CloudReadError:
        raise
    except MemoryError:
        raise _fail(path, "not enough memory to read the file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    except Exception as exc:  # plyfile raises its own parse errors, ValueError, struct errors...
        raise _fail(path, f"malformed PLY data ({type(exc).__name__}: {exc})") from None
    if data.shape[0] != vertex.count:
        raise _fail(path, f"expected {vertex.count} vertices, read {data.shape[0]}")
    xyz = np.empty((data.shape[0], 3), dtype=np.float64)
    for j, c in enumerate(("x", "y", "z")):
        xyz[:, j] = data[c]
    used = {"x", "y", "z"}
    rgb = _named_colors(path, names, data, used)
    fields = {n: np.array(data[n], dtype=np.dtype(data[n].dtype).newbyteorder("="))
              for n in names if n not in used}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields, path=os.fspath(path))


def _text_table(lines: List[str], ncols: int) -> Optional[np.ndarray]:
    """Parse whitespace-separated numeric rows into (len(lines), ncols) float64 with NumPy,
    or return None if any row is malformed (the caller then finds and reports it)."""
    if not lines:
        return np.zeros((0, ncols))
    try:
        table = np.loadtxt(lines, dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    if table.shape != (len(lines), ncols):
        return None
    return table


def _ply_ascii_vertices(path: PathLike, body: bytes, elements: List[_PlyElement],
                        vertex: _PlyElement) -> np.ndarray:
    """The vertex records of an ASCII PLY body (one record per line) as a structured array."""
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "ASCII PLY data holds non-ASCII bytes") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    start = 0
    for el in elements:
        if el is vertex:
            break
        start += el.count
    rows = lines[start:start + vertex.count]
    if len(rows) != vertex.count:
        raise _fail(path, f"the header declares {vertex.count} vertices but the data has only "
                          f"{len(rows)} vertex lines (truncated?)")
    ncols = len(vertex.scalars)
    table = _text_table(rows, ncols)
    if table is None:
        for i, row in enumerate(rows):
            tokens = row.split()
            try:
                [float(t) for t in tokens]
            except ValueError:
                raise _fail(path, f"vertex {i}: not a row of numbers: {row[:60]!r}") from None
            if len(tokens) != ncols:
                raise _fail(path, f"vertex {i}: expected {ncols} values, found {len(tokens)}")
        raise _fail(path, "malformed ASCII vertex data")
    rec = np.empty(vertex.count, dtype=[(n, code) for n, code in vertex.scalars])
    for j, (name, code) in enumerate(vertex.scalars):
        col = table[:, j]
        if np.dtype(code).kind in "iu":
            info = np.iinfo(np.dtype(code))
            if col.size and (np.any(col != np.floor(col)) or col.min() < info.min
                             or col.max() > info.max):
                raise _fail(path, f"vertex property {name!r} holds values that are not "
                                  f"{np.dtype(code).name}")
        rec[name] = col
    return rec


def _write_ascii_rows(out: IO[str], columns: List[np.ndarray], sep: str = " ") -> None:
    """Write one line per row of the (N,) columns: floats as their shortest round-trip repr
    (float64 and float32 read back exactly), integers as integers; 65536 rows at a time."""
    n = columns[0].shape[0] if columns else 0
    fmt = sep.join("%r" if c.dtype.kind == "f" else "%d" for c in columns) + "\n"
    for start in range(0, n, 65536):
        stop = min(n, start + 65536)
        parts = [c[start:stop].tolist() for c in columns]
        out.write("".join(fmt % row for row in zip(*parts)))


def write_ply(path: PathLike, xyz: Any, rgb: Any = None, *, binary: bool = True,
              fields: Optional[Mapping[str, Any]] = None) -> None:
    """Write a PLY file with one ``vertex`` element.

    Args:
        path: destination; written atomically (no partial file on error).
        xyz: (N, 3) coordinates, metres; float32 is stored as ``float``, anything else as
            ``double`` so float64 round-trips exactly.
        rgb: optional (N, 3) colours (uint8, or float in [0, 1]), stored as uchar
            red/green/blue.
        binary: binary little-endian (default) or ASCII.
        fields: optional extra per-point scalar properties, name -> (N,) array.
    """
    from plyfile import PlyData, PlyElement

    pts = _as_xyz(xyz)
    n = pts.shape[0]
    colors = _as_rgb(rgb, n)
    extra = _as_fields(fields, n)
    cdt = "f4" if pts.dtype == np.float32 else "f8"
    dtype: List[Tuple[str, str]] = [("x", cdt), ("y", cdt), ("z", cdt)]
    if colors is not None:
        dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name, arr in extra.items():
        code = arr.dtype.newbyteorder("<").str[1:] if arr.dtype.kind != "b" else "u1"
        if code not in _PLY_TYPES.values():
            code = "f8" if arr.dtype.kind == "f" else "i4"
        dtype.append((name, code))
    rec = np.empty(n, dtype=dtype)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    for name, arr in extra.items():
        rec[name] = arr
    if binary:
        ply = PlyData([PlyElement.describe(rec, "vertex")], text=False, byte_order="<")
        _atomic_write(path, lambda tmp: ply.write(tmp))
        return
    names = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "u2": "ushort",
             "i2": "short", "u4": "uint", "i4": "int"}
    header = "".join(["ply\nformat ascii 1.0\n", f"element vertex {n}\n"]
                     + [f"property {names[code]} {name}\n" for name, code in dtype]
                     + ["end_header\n"])

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="ascii", newline="\n") as out:
            out.write(header)
            _write_ascii_rows(out, [rec[name] for name, _ in dtype])

    _atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# PCD (Point Cloud Library format, v0.7)

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")


def _lzf_decompress(src: bytes, expected: int) -> bytes:
    """Decompress LZF data (the codec of PCD ``binary_compressed``) into exactly ``expected``
    bytes; raise ValueError on corrupt input."""
    out = bytearray(expected)
    ip, op, n = 0, 0, len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n or op + length > expected:
                raise ValueError("corrupt LZF data (literal run past the end)")
            out[op:op + length] = src[ip:ip + length]
            ip += length
            op += length
        else:  # back reference
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise ValueError("corrupt LZF data (truncated back reference)")
                length += src[ip]
                ip += 1
            if ip >= n:
                raise ValueError("corrupt LZF data (truncated back reference)")
            ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
            ip += 1
            length += 2
            if ref < 0 or op + length > expected:
                raise ValueError("corrupt LZF data (bad back reference)")
            if ref + length <= op:
                out[op:op + length] = out[ref:ref + length]
            else:  # overlapping copy repeats the pattern
                for k in range(length):
                    out[op + k] = out[ref + k]
            op += length
    if op != expected:
        raise ValueError(f"LZF data decompressed to {op} bytes, expected {expected}")
    return bytes(out)


def _lzf_literal(data: bytes) -> bytes:
    """Encode ``data`` as LZF literal runs only (valid LZF that any decoder reads; no
    compression, 1 byte overhead per 32)."""
    parts = []
    for start in range(0, len(data), 32):
        chunk = data[start:start + 32]
        parts.append(bytes([len(chunk) - 1]))
        parts.append(chunk)
    return b"".join(parts)


def read_pcd(path: PathLike) -> PointCloud:
    """Read a PCD file (``DATA ascii``, ``binary`` or ``binary_compressed``).

    Colour is taken from a packed ``rgb``/``rgba`` field (float32 or uint32 holding
    0x00RRGGBB, as PCL writes it) or from separate ``r``/``g``/``b`` (or red/green/blue)
    fields. Points with NaN coordinates (PCL's organised clouds) are kept as they are.

    Raises:
        CloudReadError: a missing, truncated or malformed file (one line, naming the file).
    """
    size = _file_size(path)
    try:
        with open(path, "rb") as fh:
            header: Dict[str, List[str]] = {}
            header_len = 0
            while "DATA" not in header:
                line = fh.readline(4096)
                if not line:
                    raise _fail(path, "PCD header has no DATA line (truncated or not a PCD file)")
                header_len += len(line)
                if header_len > _MAX_HEADER:
                    raise _fail(path, "PCD header is too long (not a PCD file?)")
                try:
                    text = line.decode("ascii").strip()
                except UnicodeDecodeError:
                    raise _fail(path, "PCD header is not ASCII text (not a PCD file?)") from None
                if not text or text.startswith("#"):
                    continue
                words = text.split()
                if words[0] not in _PCD_KEYS:
                    raise _fail(path, f"unknown PCD header keyword {words[0]!r} (not a PCD file?)")
                header[words[0]] = words[1:]
            body = fh.read() if header["DATA"][:1] != ["binary"] else None
            dtype, names, counts, npoints, data_kind = _pcd_layout(path, header)
            rec_size = dtype.itemsize
            remaining = size - header_len
            if data_kind == "ascii":
                assert body is not None
                if npoints * 2 * len(names) > remaining + 1:
                    raise _fail(path, f"the header declares {npoints} points but the file has "
                                      f"only {remaining} bytes of data (truncated?)")
                rec = _pcd_ascii(path, body, dtype, npoints)
            elif data_kind == "binary":
                if npoints * rec_size > remaining:
                    raise _fail(path, f"the header declares {npoints} points "
                                      f"({npoints * rec_size} bytes) but the file has only "
                                      f"{remaining} bytes of data (truncated?)")
                raw = fh.read(npoints * rec_size)
                rec = np.frombuffer(raw, dtype=dtype, count=npoints)
            else:  # binary_compressed
                assert body is not None
                if len(body) < 8:
                    raise _fail(path, "binary_compressed PCD data is truncated (no sizes)")
                csize, usize = struct.unpack("<II", body[:8])
                if usize != npoints * rec_size:
                    raise _fail(path, f"binary_compressed PCD data claims {usize} bytes "
                                      f"uncompressed but {npoints} points need "
                                      f"{npoints * rec_size}")
                if csize > len(body) - 8:
                    raise _fail(path, f"binary_compressed PCD data claims {csize} compressed "
                                      f"bytes but only {len(body) - 8} follow (truncated?)")
                if usize > 0 and csize == 0:
                    raise _fail(path, "binary_compressed PCD data is empty")
                raw = _lzf_decompress(body[8:8 + csize], usize) if usize else b""
                rec = _pcd_columns_to_records(raw, dtype, npoints)
    except CloudReadError:
        raise
    except MemoryError:
        raise _fail(path, "not enough memory to read the file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    except ValueError as exc:
        raise _fail(path, f"malformed PCD data ({exc})") from None
    return _pcd_cloud(path, rec, names, counts)


def _pcd_layout(path: PathLike, header: Mapping[str, List[str]]
                ) -> Tuple[np.dtype, List[str], List[int], int, str]:
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise _fail(path, f"PCD header has no {key} line")
    # PCL pads records with fields named "_" (possibly several): give them unique names
    pads = iter(range(len(header["FIELDS"])))
    names = [f"_pad{next(pads)}" if n == "_" else n for n in header["FIELDS"]]
    nf = len(names)
    try:
        sizes = [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * nf)]
    except ValueError:
        raise _fail(path, "PCD SIZE/COUNT values must be integers") from None
    types = header["TYPE"]
    if not (len(sizes) == len(types) == len(counts) == nf) or nf == 0:
        raise _fail(path, "PCD FIELDS, SIZE, TYPE and COUNT have different lengths")
    if len(set(names)) != nf:
        raise _fail(path, "PCD FIELDS has duplicate names")
    parts = []
    for name, s, t, c in zip(names, sizes, types, counts):
        code = _PCD_TYPES.get((t.upper(), s))
        if code is None:
            raise _fail(path, f"PCD field {name!r} has unsupported TYPE {t} SIZE {s}")
        if c < 1 or c > 1 << 16:
            raise _fail(path, f"PCD field {name!r} has invalid COUNT {c}")
        parts.append((name, "<" + code, (c,)) if c > 1 else (name, "<" + code))
    dtype = np.dtype(parts)
    try:
        width = int(header.get("WIDTH", ["-1"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npoints = int(header["POINTS"][0]) if "POINTS" in header else width * height
    except (ValueError, IndexError):
        raise _fail(path, "PCD WIDTH/HEIGHT/POINTS must be integers") from None
    if npoints < 0 or width < 0 or height < 0:
        raise _fail(path, "PCD WIDTH/HEIGHT/POINTS must be non-negative")
    if width * height != npoints:
        raise _fail(path, f"PCD WIDTH x HEIGHT ({width} x {height}) differs from "
                          f"POINTS ({npoints})")
    kind = (header["DATA"] or [""])[0].lower()
    if kind not in ("ascii", "binary", "binary_compressed"):
        raise _fail(path, f"unsupported PCD DATA type {kind!r}")
    if not all(c in names for c in ("x", "y", "z")):
        raise _fail(path, "PCD file has no x/y/z fields")
    return dtype, names, counts, npoints, kind


def _pcd_ascii(path: PathLike, body: bytes, dtype: np.dtype, npoints: int) -> np.ndarray:
    lines = [ln for ln in body.decode("ascii", errors="replace").splitlines() if ln.strip()]
    if len(lines) != npoints:
        raise _fail(path, f"the header declares {npoints} points but the data has "
                          f"{len(lines)} lines")
    ncols = sum(int(np.prod(dtype[n].shape or (1,))) for n in dtype.names or ())
    rec = np.zeros(npoints, dtype=dtype)
    if npoints == 0:
        return rec
    table = _text_table(lines, ncols)
    if table is None:
        bad = next((i for i, ln in enumerate(lines) if len(ln.split()) != ncols), None)
        where = f" (point {bad} has {len(lines[bad].split())})" if bad is not None else ""
        raise _fail(path, f"PCD ascii data rows must each hold {ncols} numbers{where}")
    col = 0
    for name in dtype.names or ():
        width = int(np.prod(dtype[name].shape or (1,)))
        vals = table[:, col:col + width]
        base = dtype[name].base
        if base.kind in "iu":
            rec[name] = vals.reshape(rec[name].shape).astype(base)
        elif name in ("rgb", "rgba") and base == np.dtype("<f4"):
            rec[name] = _packed_from_text(vals).reshape(rec[name].shape)
        else:
            rec[name] = vals.reshape(rec[name].shape)
        col += width
    return rec


def _packed_from_text(vals: np.ndarray) -> np.ndarray:
    """Packed ``rgb`` in an ascii PCD: PCL >= 1.8 writes the uint32 0x00RRGGBB as an integer,
    older PCL the float32 whose bits hold it. Return the float32 with those bits."""
    if np.all(vals == np.floor(vals)) and np.all((vals >= 0) & (vals < 2.0 ** 32)):
        return vals.astype(np.uint32).view(np.float32)
    return vals.astype(np.float32)


def _pcd_columns_to_records(raw: bytes, dtype: np.dtype, npoints: int) -> np.ndarray:
    """binary_compressed stores each field's values contiguously: re-interleave them."""
    rec = np.zeros(npoints, dtype=dtype)
    offset = 0
    for name in dtype.names or ():
        sub = dtype[name]
        nbytes = npoints * sub.itemsize
        rec[name] = np.frombuffer(raw, dtype=sub.base, count=npoints * max(1, sub.itemsize
                                  // sub.base.itemsize), offset=offset).reshape(rec[name].shape)
        offset += nbytes
    return rec


def _pcd_cloud(path: PathLike, rec: np.ndarray, names: List[str], counts: List[int]
               ) -> PointCloud:
    n = rec.shape[0]
    xyz = np.empty((n, 3), dtype=np.float64)
    for j, c in enumerate(("x", "y", "z")):
        if rec[c].ndim != 1:
            raise _fail(path, f"PCD field {c!r} must have COUNT 1")
        xyz[:, j] = rec[c]
    used = {"x", "y", "z"}
    rgb: Optional[np.ndarray] = None
    packed = next((p for p in ("rgb", "rgba") if p in names), None)
    if packed is not None and rec[packed].ndim == 1 and rec[packed].dtype.itemsize == 4:
        bits = np.ascontiguousarray(rec[packed]).view(np.uint32).astype(np.uint32)
        rgb = np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF],
                       axis=1).astype(np.uint8)
        used.add(packed)
    else:
        rgb = _named_colors(path, names, rec, used)
    fields = {name: np.ascontiguousarray(rec[name]).astype(rec[name].dtype.newbyteorder("="))
              for name in names if name not in used and not name.startswith("_pad")}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields, path=os.fspath(path))


def write_pcd(path: PathLike, xyz: Any, rgb: Any = None, *, data: str = "binary",
              fields: Optional[Mapping[str, Any]] = None) -> None:
    """Write a PCD v0.7 file.

    Args:
        path: destination; written atomically.
        xyz: (N, 3) coordinates, metres; float32 input is stored as F4, anything else as F8.
        rgb: optional (N, 3) colours, stored as PCL's packed float32 ``rgb`` field.
        data: ``"ascii"``, ``"binary"`` (default) or ``"binary_compressed"`` (valid LZF that
            PCL reads, made of literal runs only: a pure-Python LZF matcher costs seconds per MB
            and gains almost nothing on float coordinates, so the file is 3 % larger than
            ``binary``).
        fields: optional extra (N,) numeric fields.
    """
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ValueError(f"data must be 'ascii', 'binary' or 'binary_compressed', got {data!r}")
    pts = _as_xyz(xyz)
    n = pts.shape[0]
    colors = _as_rgb(rgb, n)
    extra = _as_fields(fields, n)
    cdt = "<f4" if pts.dtype == np.float32 else "<f8"
    parts: List[Tuple[str, str]] = [("x", cdt), ("y", cdt), ("z", cdt)]
    if colors is not None:
        parts.append(("rgb", "<f4"))
    for name, arr in extra.items():
        code = arr.dtype.newbyteorder("<").str if arr.dtype.kind != "b" else "|u1"
        parts.append((name, code))
    dtype = np.dtype(parts)
    rec = np.zeros(n, dtype=dtype)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = colors.astype(np.uint32)
        rec["rgb"] = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4").view("<f4")
    for name, arr in extra.items():
        rec[name] = arr
    fnames, sizes, types = [], [], []
    for name in dtype.names or ():
        sub = dtype[name]
        fnames.append(name)
        sizes.append(str(sub.itemsize))
        types.append({"f": "F", "i": "I", "u": "U"}[sub.kind])
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              f"FIELDS {' '.join(fnames)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
              f"COUNT {' '.join('1' for _ in fnames)}\nWIDTH {n}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode("ascii")

    def write(tmp: str) -> None:
        if data == "ascii":
            with open(tmp, "w", encoding="ascii", newline="\n") as text:
                text.write(header.decode("ascii"))
                _write_ascii_rows(text, [rec[name].view("<u4") if name == "rgb" else rec[name]
                                         for name in dtype.names or ()])
            return
        with open(tmp, "wb") as out:
            out.write(header)
            if data == "binary":
                out.write(rec.tobytes())
            else:
                raw = b"".join(np.ascontiguousarray(rec[name]).tobytes()
                               for name in dtype.names or ())
                comp = _lzf_literal(raw)
                out.write(struct.pack("<II", len(comp), len(raw)))
                out.write(comp)

    _atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# LAS / LAZ (laspy)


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
    _atomic_write(path, lambda tmp: las.write(tmp, do_compress=compress))


# --------------------------------------------------------------------------------------------
# NPZ


def read_npz(path: PathLike) -> PointCloud:
    """Read a NumPy ``.npz`` archive with an ``xyz`` (N, 3) array and optionally ``rgb``
    (N, 3); other (N,)-shaped arrays go into ``fields``. Loaded with ``allow_pickle=False``,
    and each member's declared shape is checked against its size in the archive before it is
    loaded.

    Raises:
        CloudReadError: a missing or malformed file, or one without ``xyz``.
    """
    _file_size(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = {i.filename[:-4] if i.filename.endswith(".npy") else i.filename: i
                     for i in zf.infolist()}
            if "xyz" not in infos:
                raise _fail(path, f"NPZ archive has no 'xyz' array (found: "
                                  f"{', '.join(sorted(infos)) or 'nothing'})")
            for key, info in infos.items():
                with zf.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _fortran, dtype = read_header(member)
                    if dtype.hasobject:
                        raise _fail(path, f"NPZ array {key!r} holds Python objects "
                                          "(refused: only numeric arrays are loaded)")
                    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
                    if nbytes > info.file_size:
                        raise _fail(path, f"NPZ array {key!r} declares shape {shape} "
                                          f"({nbytes} bytes) but holds only {info.file_size}")
                    if info.file_size > 1100 * max(info.compress_size, 1) + 4096:
                        raise _fail(path, f"NPZ member {key!r} claims an impossible "
                                          "compression ratio")
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except CloudReadError:
        raise
    except MemoryError:
        raise _fail(path, "not enough memory to read the file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    except Exception as exc:  # BadZipFile, ValueError from numpy's format checks, EOFError
        raise _fail(path, f"malformed NPZ archive ({type(exc).__name__}: {exc})") from None
    xyz = arrays.pop("xyz")
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.dtype.kind not in "fiu":
        raise _fail(path, f"NPZ 'xyz' must be a numeric (N, 3) array, got {xyz.dtype} "
                          f"{xyz.shape}")
    n = xyz.shape[0]
    rgb: Optional[np.ndarray] = None
    if "rgb" in arrays:
        raw = arrays.pop("rgb")
        if raw.shape != (n, 3):
            raise _fail(path, f"NPZ 'rgb' must have shape ({n}, 3), got {raw.shape}")
        try:
            rgb = normalize_colors(raw, "rgb")
        except ValueError as exc:
            raise _fail(path, str(exc)) from None
    fields = {k: v for k, v in arrays.items() if v.ndim >= 1 and v.shape[0] == n}
    return PointCloud(xyz=np.asarray(xyz, dtype=np.float64), rgb=rgb, fields=fields,
                      path=os.fspath(path))


def write_npz(path: PathLike, xyz: Any, rgb: Any = None, *,
              fields: Optional[Mapping[str, Any]] = None, compress: bool = True) -> None:
    """Write ``xyz`` (dtype kept), ``rgb`` (uint8) and extra fields to a ``.npz`` archive."""
    pts = _as_xyz(xyz)
    colors = _as_rgb(rgb, pts.shape[0])
    arrays: Dict[str, Any] = {"xyz": pts}
    if colors is not None:
        arrays["rgb"] = colors
    arrays.update(_as_fields(fields, pts.shape[0]))

    def write(tmp: str) -> None:
        with open(tmp, "wb") as out:
            saver: Any = np.savez_compressed if compress else np.savez
            saver(out, **arrays)

    _atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# XYZRGB text

_XYZ_EXTS = (".xyz", ".xyzrgb", ".txt", ".csv")


def read_xyz(path: PathLike) -> PointCloud:
    """Read a text cloud: one point per line, ``x y z`` or ``x y z r g b`` (more columns go
    into ``fields`` as ``col6``, ``col7``...), separated by spaces, tabs or commas. Lines
    starting with ``#`` or ``//`` are comments; a first line of column names is skipped.
    Colours are integers 0..255 or floats in [0, 1].

    Raises:
        CloudReadError: a missing or malformed file.
    """
    _file_size(path)
    try:
        with open(path, "r", encoding="utf-8", errors="strict") as fh:
            content = fh.read()
    except UnicodeDecodeError:
        raise _fail(path, "not a text file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    data: List[Tuple[int, str]] = []
    header_done = False
    for lineno, line in enumerate(content.splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#") or text.startswith("//"):
            continue
        text = text.replace(",", " ")
        if not data and not header_done:
            header_done = True
            if not _numeric_tokens(text):  # a first line of column names
                continue
        data.append((lineno, text))
    ncols = len(data[0][1].split()) if data else 3
    if ncols not in (3, 6) and ncols < 7:
        raise _fail(path, f"line {data[0][0]}: expected 3 (x y z) or 6 (x y z r g b) columns, "
                          f"found {ncols}")
    table = _text_table([t for _, t in data], ncols)
    if table is None:
        for lineno, text in data:
            if not _numeric_tokens(text):
                raise _fail(path, f"line {lineno}: not a row of numbers: {text[:60]!r}")
            if len(text.split()) != ncols:
                raise _fail(path, f"line {lineno}: expected {ncols} columns, found "
                                  f"{len(text.split())}")
        raise _fail(path, "malformed text data")
    rgb: Optional[np.ndarray] = None
    if table.shape[1] >= 6:
        try:
            rgb = normalize_colors(table[:, 3:6], "colour")
        except ValueError as exc:
            raise _fail(path, str(exc)) from None
    fields = {f"col{j}": table[:, j].copy() for j in range(6, table.shape[1])}
    return PointCloud(xyz=np.ascontiguousarray(table[:, :3]), rgb=rgb, fields=fields,
                      path=os.fspath(path))


def _numeric_tokens(text: str) -> bool:
    """True if every whitespace-separated token of ``text`` is a number."""
    try:
        [float(t) for t in text.split()]
    except ValueError:
        return False
    return True


def write_xyz(path: PathLike, xyz: Any, rgb: Any = None) -> None:
    """Write a text cloud, one ``x y z [r g b]`` line per point (comma separated for
    ``.csv``), with a ``# x y z r g b`` comment header; coordinates are written as their
    shortest round-trip representation, so float64 values read back exactly."""
    pts = np.asarray(_as_xyz(xyz), dtype=np.float64)
    colors = _as_rgb(rgb, pts.shape[0])
    sep = "," if os.fspath(path).lower().endswith(".csv") else " "
    names = ["x", "y", "z"] + (["r", "g", "b"] if colors is not None else [])

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="ascii", newline="\n") as out:
            out.write("# " + " ".join(names) + "\n")
            cols = [pts[:, 0], pts[:, 1], pts[:, 2]]
            if colors is not None:
                cols += [colors[:, 0], colors[:, 1], colors[:, 2]]
            _write_ascii_rows(out, cols, sep)

    _atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# Open3D


def from_open3d(pcd: Any) -> PointCloud:
    """Convert an ``open3d.geometry.PointCloud`` (colours float in [0, 1]) to a
    :class:`PointCloud` (xyz float64, rgb uint8 or None when it has no colours)."""
    xyz = np.asarray(pcd.points, dtype=np.float64).reshape(-1, 3).copy()
    rgb: Optional[np.ndarray] = None
    if pcd.has_colors():
        colors = np.asarray(pcd.colors, dtype=np.float64).reshape(-1, 3)
        rgb = np.rint(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    fields: Dict[str, np.ndarray] = {}
    if pcd.has_normals():
        normals = np.asarray(pcd.normals, dtype=np.float64).reshape(-1, 3)
        fields = {"nx": normals[:, 0].copy(), "ny": normals[:, 1].copy(),
                  "nz": normals[:, 2].copy()}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def to_open3d(xyz: Any, rgb: Any = None) -> Any:
    """Make an ``open3d.geometry.PointCloud`` from (N, 3) coordinates (metres) and optional
    colours (uint8 or float [0, 1]); needs the ``open3d`` extra. A :class:`PointCloud` may be
    passed as ``xyz``."""
    try:
        import open3d as o3d
    except ImportError:
        raise ImportError("to_open3d needs open3d: pip install 'fruitcluster[open3d]'") from None
    if isinstance(xyz, PointCloud):
        xyz, rgb = xyz.xyz, xyz.rgb if rgb is None else rgb
    pts = np.asarray(_as_xyz(xyz), dtype=np.float64)
    colors = _as_rgb(rgb, pts.shape[0])
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(pts))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    return pcd


# --------------------------------------------------------------------------------------------
# dispatch by extension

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

