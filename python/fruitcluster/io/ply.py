"""PLY (ASCII, binary little- or big-endian): an own header check, then plyfile."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Dict, IO, List, Mapping, Optional, Tuple

import numpy as np

from ._base import (_MAX_HEADER, CloudReadError, PathLike, PointCloud, _as_fields, _as_rgb, _as_xyz, _fail,
                    _file_size, _named_colors)
from .atomic import atomic_write
from .text import _text_table, _write_ascii_rows


_PLY_TYPES: Dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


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
        atomic_write(path, lambda tmp: ply.write(tmp))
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

    atomic_write(path, write)
