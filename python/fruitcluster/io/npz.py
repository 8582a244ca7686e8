"""NumPy ``.npz`` archives (``xyz`` and optionally ``rgb``), loaded without pickle."""

from __future__ import annotations

import os
import zipfile
from typing import Any, Dict, Mapping, Optional

import numpy as np

from ._base import (CloudReadError, PathLike, PointCloud, _as_fields, _as_rgb, _as_xyz, _fail, _file_size,
                    normalize_colors)
from .atomic import atomic_write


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

    atomic_write(path, write)
