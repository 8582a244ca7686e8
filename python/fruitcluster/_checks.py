"""Validation of user input, shared by every public function.

Each check raises ``TypeError`` for a value of the wrong kind (``None``, a string, a dict)
and ``ValueError`` for a value of the right kind that is out of range (wrong shape or dtype,
NaN/inf, negative radius). Every message starts with the argument's name.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any, Optional, Union

import numpy as np
import numpy.typing as npt

Radius = Union[float, Sequence[float], npt.NDArray[np.floating[Any]]]

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def _as_array(value: Any, name: str) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, (list, tuple)) or hasattr(value, "__array__") or hasattr(value, "__array_interface__"):
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name}: expected an (N, 3) numpy array, could not convert {type(value).__name__}: {exc}") from None
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"{name}: expected an (N, 3) numeric array, got elements of dtype {arr.dtype}")
        return arr
    raise TypeError(f"{name}: expected an (N, 3) numpy array, got {type(value).__name__}")


def points(xyz: Any, name: str = "xyz", *, allow_nonfinite: bool = False) -> np.ndarray:
    """Checks an (N, 3) float32/float64 coordinate array (metres) and returns it uncopied.

    Any memory order is accepted; lists of rows are converted to float64.
    """
    arr = _as_array(xyz, name)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if arr.dtype.kind == "f" and arr.dtype.itemsize in (4, 8) and not arr.dtype.isnative:
        # Big-endian floats (binary PLY from some scanners): one copy to native order.
        arr = arr.astype(arr.dtype.newbyteorder("="))
    if arr.dtype not in _FLOATS:
        if isinstance(xyz, (list, tuple)) and arr.dtype.kind in "iu":
            arr = arr.astype(np.float64)
        else:
            raise ValueError(f"{name}: expected dtype float32 or float64, got {arr.dtype} (convert with .astype(np.float64))")
    # The whole-array test first: the per-row one costs ~5x more and only names the rows.
    if not allow_nonfinite and arr.size and not np.isfinite(arr).all():
        finite = np.isfinite(arr).all(axis=1)
        if not finite.all():
            bad = np.flatnonzero(~finite)
            raise ValueError(
                f"{name}: coordinates must be finite; {bad.size} of {arr.shape[0]} rows contain NaN or inf "
                f"(first: row {bad[0]} = {arr[bad[0]].tolist()}); pass drop_invalid=True to detect() to drop them"
            )
    return arr


def colors(rgb: Any, name: str = "rgb", *, n: Optional[int] = None) -> np.ndarray:
    """Checks (N, 3) colours and returns them as float64 on the 0..255 scale.

    uint8 is taken as 0..255; float32/float64 must lie in [0, 1] and are scaled by 255.
    """
    arr = _as_array(rgb, name)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: has {arr.shape[0]} rows but xyz has {n}; the lengths must match")
    if arr.dtype == np.uint8:
        return arr.astype(np.float64)
    if arr.dtype.kind == "f" and arr.dtype.itemsize in (4, 8):
        if arr.size:
            ok = np.isfinite(arr) & (arr >= 0.0) & (arr <= 1.0)
            if not ok.all():
                bad = np.argwhere(~ok)[0]
                raise ValueError(
                    f"{name}: float colours must lie in [0, 1] (they are scaled by 255); "
                    f"row {bad[0]} is {arr[bad[0]].tolist()} (for 0..255 colours pass uint8)"
                )
        return arr.astype(np.float64) * 255.0
    raise ValueError(f"{name}: expected dtype uint8 (0..255) or float32/float64 (0..1), got {arr.dtype}")


def real(value: Any, name: str, *, minimum: Optional[float] = None, positive: bool = False) -> float:
    """Checks a finite real scalar, optionally > 0 or >= ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {v}")
    if positive and v <= 0.0:
        raise ValueError(f"{name}: must be > 0, got {v}")
    if minimum is not None and v < minimum:
        raise ValueError(f"{name}: must be >= {minimum}, got {v}")
    return v


def integer(value: Any, name: str, *, minimum: int = 1) -> int:
    """Checks an integer >= ``minimum`` (bools and floats are refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__}")
    v = int(value)
    if v < minimum:
        raise ValueError(f"{name}: must be >= {minimum}, got {v}")
    return v


def radius3(value: Any, name: str) -> list[float]:
    """Checks a radius in metres: a scalar or a length-3 sequence (per axis), each > 0."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise TypeError(f"{name}: expected a positive number or 3 per-axis numbers, got {type(value).__name__}")
    if isinstance(value, numbers.Real):
        return [real(value, name, positive=True)] * 3
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a positive number or 3 per-axis numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected a scalar or 3 per-axis values, got shape {arr.shape}")
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise ValueError(f"{name}: every radius must be finite and > 0, got {arr.tolist()}")
    return [float(v) for v in arr]


def cutoff_value(value: Any, name: str = "cutoff") -> Optional[float]:
    """Checks a density cutoff: ``None`` (exact) or a finite number > 0."""
    if value is None:
        return None
    return real(value, name, positive=True)


def flag(value: Any, name: str) -> bool:
    """Checks a boolean option."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected True or False, got {type(value).__name__}")
    return bool(value)
