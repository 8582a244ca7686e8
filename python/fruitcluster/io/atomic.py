"""Atomic file writes: a file is written to a temporary name next to the target and renamed,
so an interrupted or failed write never leaves a partial file."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Callable, Union

__all__ = ["atomic_write", "atomic_write_text"]

PathLike = Union[str, "os.PathLike[str]"]


def _temp_name(target: str) -> str:
    """A fresh name next to ``target`` for a temporary file (created later by the writer, so
    it gets the usual permissions)."""
    directory = os.path.dirname(os.path.abspath(target))
    base = os.path.basename(target)
    return os.path.join(directory, f".{base}.{secrets.token_hex(6)}.tmp{Path(target).suffix}")


def atomic_write(path: PathLike, writer: Callable[[str], None]) -> None:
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


def atomic_write_text(path: PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically (see :func:`atomic_write`)."""

    def write(tmp: str) -> None:
        with open(tmp, "x", encoding="utf-8", newline="\n") as fh:
            fh.write(text)

    atomic_write(path, write)
