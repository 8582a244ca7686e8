"""Text clouds (``x y z [r g b]`` per line) and the numeric-table helpers the ASCII PLY and PCD
readers and writers share."""

from __future__ import annotations

import os
from typing import IO, Any, List, Optional, Tuple

import numpy as np

from ._base import CloudReadError, PathLike, PointCloud, _as_rgb, _as_xyz, _fail, _file_size, normalize_colors
from .atomic import atomic_write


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


def _write_ascii_rows(out: IO[str], columns: List[np.ndarray], sep: str = " ") -> None:
    """Write one line per row of the (N,) columns: floats as their shortest round-trip repr
    (float64 and float32 read back exactly), integers as integers; 65536 rows at a time."""
    n = columns[0].shape[0] if columns else 0
    fmt = sep.join("%r" if c.dtype.kind == "f" else "%d" for c in columns) + "\n"
    for start in range(0, n, 65536):
        stop = min(n, start + 65536)
        parts = [c[start:stop].tolist() for c in columns]
        out.write("".join(fmt % row for row in zip(*parts)))



_XYZ_EXTS = (".xyz", ".xyzrgb", ".txt", ".csv")


def read_xyz(path: PathLike) -> PointCloud:
    """Read a text cloud: one point per line, ``x y z`` or ``x y z r g b`` (more columns go
    into ``fields`` as ``col6``, ``col7``...), separated by spaces, tabs or commas. Lines
    starting with ``#`` or ``//`` are comments; a first line of column names is skipped.
    Colours written as integers (``255``) are on the 0..255 scale; colours written with a
    decimal point or an exponent (``1.0``) are floats and must lie in [0, 1].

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
            rgb = normalize_colors(_declared_colours([t for _, t in data], table[:, 3:6]), "colour")
        except ValueError as exc:
            raise _fail(path, str(exc)) from None
    fields = {f"col{j}": table[:, j].copy() for j in range(6, table.shape[1])}
    return PointCloud(xyz=np.ascontiguousarray(table[:, :3]), rgb=rgb, fields=fields,
                      path=os.fspath(path))


def _declared_colours(lines: List[str], values: np.ndarray) -> np.ndarray:
    """The colour columns (4 to 6) of a text cloud in the type their text declares: int64 when
    every one is written as an integer (``255``), else the float64 ``values`` (``1.0``, ``0.5``),
    which must then lie in [0, 1]."""
    if not lines:
        return values.astype(np.uint8)
    try:
        return np.loadtxt(lines, dtype=np.int64, ndmin=2, comments=None, usecols=(3, 4, 5))
    except ValueError:
        return values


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

    atomic_write(path, write)
