"""PCD v0.7 (the Point Cloud Library format): ascii, binary and binary_compressed (LZF)."""

from __future__ import annotations

import os
import struct
from typing import IO, Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from ._base import (_MAX_HEADER, CloudReadError, PathLike, PointCloud, _as_fields, _as_rgb, _as_xyz, _fail,
                    _file_size, _named_colors)
from .atomic import atomic_write
from .text import _text_table, _write_ascii_rows


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")


#: The most one byte of LZF can expand to (a 3-byte back reference copies 264 bytes).
_LZF_MAX_RATIO = 88


def _lzf_decompress(src: bytes, expected: int) -> bytes:
    """Decompress LZF data (the codec of PCD ``binary_compressed``) into exactly ``expected``
    bytes with the native codec (bounded: ``expected`` is checked against what ``src`` can
    expand to before anything is allocated); raise ValueError on corrupt input."""
    from .. import _native

    return _native.lzf_decompress(src, expected)


def _lzf_compress(data: bytes) -> bytes:
    """LZF-compress ``data`` with the native codec (liblzf's format, which PCL reads)."""
    from .. import _native

    return _native.lzf_compress(data)


def _pcd_header(path: PathLike, fh: IO[bytes]) -> Tuple[Dict[str, List[str]], int]:
    """The PCD header lines (keyword -> values) read from ``fh`` up to and including DATA, and
    the header's length in bytes; CloudReadError for a truncated, overlong, non-ASCII or
    unknown-keyword header."""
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
    return header, header_len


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
            header, header_len = _pcd_header(path, fh)
            body = fh.read() if header["DATA"][:1] != ["binary"] else None
            dtype, names, counts, npoints, data_kind = _pcd_layout(path, header)
            rec_size = dtype.itemsize
            remaining = size - header_len
            rec: Any  # records, or a mapping of field -> column (binary_compressed)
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
                if usize > _LZF_MAX_RATIO * csize:
                    raise _fail(path, f"binary_compressed PCD data claims {usize} bytes "
                                      f"uncompressed from {csize} compressed bytes (LZF expands "
                                      f"at most {_LZF_MAX_RATIO}x)")
                raw = _lzf_decompress(body[8:8 + csize], usize) if usize else b""
                del body
                rec = _pcd_columns(raw, dtype, npoints)
    except CloudReadError:
        raise
    except MemoryError:
        raise _fail(path, "not enough memory to read the file") from None
    except OSError as exc:
        raise _fail(path, exc.strerror or str(exc)) from None
    except ValueError as exc:
        raise _fail(path, f"malformed PCD data ({exc})") from None
    return _pcd_cloud(path, rec, rec.shape[0] if isinstance(rec, np.ndarray) else npoints,
                      names, counts)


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


def _pcd_columns(raw: bytes, dtype: np.dtype, npoints: int) -> Dict[str, np.ndarray]:
    """binary_compressed stores each field's values contiguously: each field as a read-only
    view of its part of ``raw`` (no re-interleaved copy of the records)."""
    columns: Dict[str, np.ndarray] = {}
    offset = 0
    for name in dtype.names or ():
        sub = dtype[name]
        count = npoints * max(1, sub.itemsize // sub.base.itemsize)
        col = np.frombuffer(raw, dtype=sub.base, count=count, offset=offset)
        columns[name] = col.reshape((npoints,) + sub.shape)
        offset += npoints * sub.itemsize
    return columns


def _pcd_cloud(path: PathLike, rec: Any, n: int, names: List[str], counts: List[int]
               ) -> PointCloud:
    """The cloud of ``rec``: a structured array of ``n`` records or a mapping of field name to
    an (n, ...) column (binary_compressed)."""
    xyz = np.empty((n, 3), dtype=np.float64)
    for j, c in enumerate(("x", "y", "z")):
        if rec[c].ndim != 1:
            raise _fail(path, f"PCD field {c!r} must have COUNT 1")
        xyz[:, j] = rec[c]
    used = {"x", "y", "z"}
    rgb: Optional[np.ndarray] = None
    packed = next((p for p in ("rgb", "rgba") if p in names), None)
    if packed is not None and rec[packed].ndim == 1 and rec[packed].dtype.itemsize == 4:
        bits = np.ascontiguousarray(rec[packed]).view(np.uint32)
        rgb = np.empty((n, 3), dtype=np.uint8)
        for j, shift in enumerate((16, 8, 0)):  # one (n,) temporary at a time
            rgb[:, j] = (bits >> shift) & 0xFF
        used.add(packed)
    else:
        rgb = _named_colors(path, names, rec, used)
    fields = {name: np.ascontiguousarray(rec[name]).astype(rec[name].dtype.newbyteorder("="))
              for name in names if name not in used and not name.startswith("_pad")}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields, path=os.fspath(path))


def write_pcd(path: PathLike, xyz: Any, rgb: Any = None, *, data: str = "binary",
              fields: Optional[Mapping[str, Any]] = None, dtype: Any = np.float32) -> None:
    """Write a PCD v0.7 file that PCL's point types (``PointXYZRGB``) and Open3D read.

    Args:
        path: destination; written atomically.
        xyz: (N, 3) coordinates, metres.
        dtype: the coordinates' type in the file: float32 (``F 4``, default: what PCL's point
            types hold; float64 input is rounded to the nearest float32, about 0.06 µm at 1 m)
            or float64 (``F 8``, exact, for tools that read any field type).
        rgb: optional (N, 3) colours as PCL packs them, 0x00RRGGBB in a 32-bit ``rgb`` field:
            ``TYPE F`` (the bits of that integer as a float32, what PCL writes) in binary files;
            in ascii files ``TYPE U`` with the integer written out, which PCL (its ``rgb`` field
            matches float32 or uint32) and Open3D (which takes an ascii ``F`` value as a float,
            not as bits) both read as the same colour.
        data: ``"ascii"``, ``"binary"`` (default) or ``"binary_compressed"`` (each field's
            values stored together, then LZF, the codec of liblzf that PCL uses, compressed by
            the Rust core's ``lzf_compress``).
        fields: optional extra (N,) numeric fields.
    """
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ValueError(f"data must be 'ascii', 'binary' or 'binary_compressed', got {data!r}")
    pts = _as_xyz(xyz)
    n = pts.shape[0]
    colors = _as_rgb(rgb, n)
    extra = _as_fields(fields, n)
    ct = np.dtype(dtype)
    if ct not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype: expected float32 or float64, got {ct}")
    cdt = "<f4" if ct == np.float32 else "<f8"
    parts: List[Tuple[str, str]] = [("x", cdt), ("y", cdt), ("z", cdt)]
    if colors is not None:
        parts.append(("rgb", "<u4" if data == "ascii" else "<f4"))
    for name, arr in extra.items():
        code = arr.dtype.newbyteorder("<").str if arr.dtype.kind != "b" else "|u1"
        parts.append((name, code))
    rdt = np.dtype(parts)
    rec = np.zeros(n, dtype=rdt)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = colors.astype(np.uint32)
        packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4")
        rec["rgb"] = packed if data == "ascii" else packed.view("<f4")
    for name, arr in extra.items():
        rec[name] = arr
    fnames, sizes, types = [], [], []
    for name in rdt.names or ():
        sub = rdt[name]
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
                _write_ascii_rows(text, [rec[name] for name in rec.dtype.names or ()])
            return
        with open(tmp, "wb") as out:
            out.write(header)
            if data == "binary":
                out.write(rec.tobytes())
            else:
                raw = b"".join(np.ascontiguousarray(rec[name]).tobytes()
                               for name in rdt.names or ())
                comp = _lzf_compress(raw) if raw else b""
                out.write(struct.pack("<II", len(comp), len(raw)))
                out.write(comp)

    atomic_write(path, write)
