"""Validation of user input, the one layer every public function uses (clustering, pipeline,
params, refine, evaluate, estimator, io).

Each check raises ``TypeError`` for a value of the wrong kind (``None``, a string, a dict)
and ``ValueError`` for a value of the right kind that is out of range (wrong shape or dtype,
NaN/inf, negative radius). Every message is one line in one style:
``"<argument>: expected <what was expected>, got <what was got>"`` (sometimes with a hint).

The colour rule
---------------
*Arrays passed in* (``detect``, ``color_filter``, the writers of :mod:`fruitcluster.io`):
uint8 is 0..255; float32/float64 must lie in [0, 1] and is scaled by 255. Nothing else is
accepted and nothing is guessed from the values (:func:`colors`, :func:`colors_uint8`).

*Colour fields read from a file* are converted by the type the file declares for them
(:func:`file_colors`): 8-bit unsigned is kept; 16-bit unsigned is scaled by 255/65535; other
integer types must hold 0..255; float types must hold [0, 1] (scaled by 255); booleans give 0
or 255. A text file declares its colours by how they are written: integers (``255``) are
0..255, numbers with a decimal point or exponent (``1.0``) are floats in [0, 1]. LAS stores
16-bit colour, but many writers store 8-bit values unscaled: a LAS file whose colours are all at
most 255 is read as 8-bit (the one exception, documented in :func:`fruitcluster.io.read_las`).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any, Optional, Union

import numpy as np
import numpy.typing as npt

from . import _native

Radius = Union[float, Sequence[float], npt.NDArray[np.floating[Any]]]

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def _has_buffer(value: Any) -> bool:
    """True for objects that expose their memory (the buffer protocol: e.g. Open3D's
    Vector3dVector, array.array), which NumPy can view without a copy."""
    if isinstance(value, (str, bytes, bytearray)):
        return False
    try:
        memoryview(value)
    except TypeError:
        return False
    return True


def _as_array(value: Any, name: str) -> np.ndarray:
    """Anything array-like as an ndarray, viewing its memory where it allows (NumPy arrays,
    ``__array__`` / ``__array_interface__`` objects, the buffer protocol such as Open3D's
    ``Vector3dVector``, DLPack tensors); lists and tuples of rows are converted."""
    if isinstance(value, np.ndarray):
        return value
    arr: Optional[np.ndarray] = None
    try:
        if isinstance(value, (list, tuple)) or hasattr(value, "__array__") \
                or hasattr(value, "__array_interface__") or _has_buffer(value):
            arr = np.asarray(value)
        elif hasattr(value, "__dlpack__"):
            arr = np.from_dlpack(value)
    except (TypeError, ValueError, RuntimeError, BufferError) as exc:
        raise TypeError(f"{name}: expected an (N, 3) numpy array, could not convert {type(value).__name__}: {exc}") from None
    if arr is None:
        raise TypeError(f"{name}: expected an (N, 3) numpy array, got {type(value).__name__}")
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{name}: expected an (N, 3) numeric array, got elements of dtype {arr.dtype}")
    return arr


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
    if allow_nonfinite or not arr.size:
        return arr
    # One native pass: the NaN/inf rows and the bounding box (NumPy's per-axis max/min over
    # (N, 3) rows cost ~30 ms each at 1e6 points, the pass ~2 ms).
    nonfinite, lo, hi = _native.extent(arr)
    if nonfinite:
        finite = np.isfinite(arr).all(axis=1)
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"{name}: expected finite coordinates, got NaN or inf in {bad.size} of {arr.shape[0]} rows "
            f"(first: row {bad[0]} = {arr[bad[0]].tolist()}); pass drop_invalid=True to detect() to drop them"
        )
    _check_spread(arr.shape[0], lo, hi, name)
    return arr


def finite_rows(pts: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows of checked (N, 3) float coordinates without NaN/inf (one native
    pass when every row is finite, the usual case)."""
    if pts.size and _native.extent(pts)[0] == 0:
        return np.ones(pts.shape[0], dtype=bool)
    return np.asarray(np.isfinite(pts).all(axis=1))


def colors(rgb: Any, name: str = "rgb", *, n: Optional[int] = None) -> np.ndarray:
    """Checks (N, 3) colours and returns them as float64 on the 0..255 scale.

    uint8 is taken as 0..255; float32/float64 must lie in [0, 1] and are scaled by 255.
    """
    arr = _as_array(rgb, name)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows (one per point of xyz), got {arr.shape[0]}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float64)
    if arr.dtype.kind == "f" and arr.dtype.itemsize in (4, 8):
        if arr.size:
            ok = np.isfinite(arr) & (arr >= 0.0) & (arr <= 1.0)
            if not ok.all():
                bad = np.argwhere(~ok)[0]
                raise ValueError(
                    f"{name}: expected float colours in [0, 1] (they are scaled by 255), "
                    f"got row {bad[0]} = {arr[bad[0]].tolist()} (for 0..255 colours pass uint8)"
                )
        return arr.astype(np.float64) * 255.0
    raise ValueError(f"{name}: expected dtype uint8 (0..255) or float32/float64 (0..1), got {arr.dtype}")


def colors_uint8(rgb: Any, name: str = "rgb", *, n: Optional[int] = None) -> np.ndarray:
    """:func:`colors` as uint8 (N, 3) on the 0..255 scale: uint8 is returned as it is, float
    colours in [0, 1] are scaled by 255 and rounded to nearest."""
    arr = _as_array(rgb, name)
    if arr.dtype == np.uint8 and arr.ndim == 2 and arr.shape[1] == 3 and (n is None or arr.shape[0] == n):
        return np.ascontiguousarray(arr)
    return np.rint(colors(arr, name, n=n)).astype(np.uint8)


def file_colors(values: Any, name: str = "colour") -> np.ndarray:
    """Colour fields read from a file, (N, 3) of the file's declared type, as uint8 0..255.

    By the declared type (see the module docstring): uint8 kept; uint16 scaled by 255/65535;
    other integers must lie in 0..255; floats must lie in [0, 1] and are scaled by 255; bool
    gives 0 / 255. Values are rounded to nearest.
    """
    arr = np.asarray(values)
    kind = arr.dtype.kind
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if kind not in "biuf":
        raise ValueError(f"{name}: expected an integer or float colour type, got {arr.dtype}")
    if arr.size == 0:
        return np.zeros(arr.shape, dtype=np.uint8)
    if arr.dtype == np.uint16:
        return np.rint(arr.astype(np.float64) * (255.0 / 65535.0)).astype(np.uint8)
    if kind == "b":
        return arr.astype(np.uint8) * np.uint8(255)
    if kind in "iu":
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"{name}: expected integer values in [0, 255] ({arr.dtype} colour fields), "
                             f"got {lo}..{hi}")
        return arr.astype(np.uint8)
    f = arr.astype(np.float64)
    if not np.all(np.isfinite(f)):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    flo, fhi = float(f.min()), float(f.max())
    if flo < 0.0 or fhi > 1.0:
        raise ValueError(f"{name}: expected float values in [0, 1] ({arr.dtype} colour fields are scaled "
                         f"by 255), got {flo:g}..{fhi:g}")
    return np.rint(f * 255.0).astype(np.uint8)


def real(value: Any, name: str, *, minimum: Optional[float] = None, positive: bool = False) -> float:
    """Checks a finite real scalar, optionally > 0 or >= ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:
        size = f"an integer of {value.bit_length()} bits" if isinstance(value, int) else "a value"
        raise ValueError(f"{name}: expected a finite number, got {size} (it overflows a float)") from None
    if not np.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if positive and v <= 0.0:
        raise ValueError(f"{name}: expected a number > 0, got {v}")
    if minimum is not None and v < minimum:
        raise ValueError(f"{name}: expected a number >= {minimum}, got {v}")
    return v


#: The largest integer argument (the kernels take 64-bit integers).
MAX_INTEGER = 2**63 - 1


def integer(value: Any, name: str, *, minimum: int = 1) -> int:
    """Checks an integer in [``minimum``, 2**63 - 1] (bools and floats are refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__}")
    v = int(value)
    if v < minimum:
        shown = v if v.bit_length() <= 64 else f"an integer of {v.bit_length()} bits"
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {shown}")
    if v > MAX_INTEGER:
        raise ValueError(f"{name}: expected an integer <= 2**63 - 1, got one of {v.bit_length()} bits")
    return v


def radius3(value: Any, name: str) -> list[float]:
    """Checks a radius in metres: a scalar or a length-3 sequence (per axis), each > 0."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise TypeError(f"{name}: expected a positive number or 3 per-axis numbers, got {type(value).__name__}")
    if isinstance(value, numbers.Real):
        radii = [real(value, name, positive=True)] * 3
    else:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except OverflowError:
            raise ValueError(f"{name}: expected finite radii, got an integer that overflows a float") from None
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected a positive number or 3 per-axis numbers, got {value!r}"[:180]) from None
        if arr.shape != (3,):
            raise ValueError(f"{name}: expected a scalar or 3 per-axis values, got shape {arr.shape}")
        if not (np.isfinite(arr).all() and (arr > 0).all()):
            raise ValueError(f"{name}: expected finite radii > 0, got {arr.tolist()}")
        radii = [float(v) for v in arr]
    for v in radii:
        if not MIN_RADIUS <= v <= 1.0 / MIN_RADIUS:
            raise ValueError(f"{name}: {v:.3g} m is outside [{MIN_RADIUS:.0e}, {1 / MIN_RADIUS:.0e}] m "
                             "(its square under- or overflows)")
    return radii


#: Radii (and voxel sizes) below this underflow when squared; above its inverse they overflow.
MIN_RADIUS = 1e-150
#: Coordinates spanning more than this overflow when their differences are squared.
MAX_SPREAD = 1e150


def spread(pts: np.ndarray, name: str = "xyz") -> float:
    """The largest extent (max - min over an axis) of finite (N, 3) coordinates, refused with a
    ValueError naming ``name`` when their differences overflow (above MAX_SPREAD)."""
    if pts.shape[0] < 2:
        return 0.0
    ext = axis_extent(pts)
    return _widest_ok(float(np.max(ext)) if ext.size else 0.0, name)


def axis_extent(pts: np.ndarray) -> np.ndarray:
    """(3,) float64 max - min per axis of (N, 3) float coordinates (N >= 1; NaN/inf rows are
    passed over), from one native pass: NumPy's per-axis reductions over rows of 3 cost ~15 ms
    per 1e5 points."""
    if pts.dtype in _FLOATS and pts.ndim == 2 and pts.shape[1] == 3:
        _, lo, hi = _native.extent(pts)
        with np.errstate(over="ignore", invalid="ignore"):
            return np.subtract(hi, lo, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(pts.max(axis=0).astype(np.float64) - pts.min(axis=0))


def _check_spread(n: int, lo: Sequence[float], hi: Sequence[float], name: str) -> float:
    """:func:`spread` from the per-axis minimum and maximum of ``n`` finite points."""
    if n < 2:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        widest = float(np.max(np.subtract(hi, lo, dtype=np.float64)))
    return _widest_ok(widest, name)


def _widest_ok(widest: float, name: str) -> float:
    """``widest`` (metres), refused when it exceeds MAX_SPREAD (or is NaN)."""
    if not (widest <= MAX_SPREAD):
        raise ValueError(f"{name}: coordinates span {widest:.3g} (at most {MAX_SPREAD:.0e}): their "
                         "squared differences overflow; use metres")
    return widest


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


def _real_dtype(value: Any, name: str) -> None:
    """Refuse arrays whose values are not real numbers (bool, complex, strings, dates)."""
    if isinstance(value, (list, tuple)):
        try:
            value = np.asarray(value)
        except ValueError:
            return  # ragged: refused by the conversion that follows
    if isinstance(value, np.ndarray) and value.dtype.kind in "bcUSVMm":
        raise ValueError(f"{name}: expected real numbers, got dtype {value.dtype}")


def coordinates(value: Any, name: str) -> np.ndarray:
    """Lenient (K, 3) coordinates (metres) as float64: real numbers of any dtype are converted,
    values must be finite; an empty input gives (0, 3). For positions that are compared, not
    computed on (detections, ground truth)."""
    if isinstance(value, (str, bytes)) or value is None:
        raise TypeError(f"{name}: expected an array of shape (K, 3), got {type(value).__name__}")
    _real_dtype(value, name)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric array of shape (K, 3), got {type(value).__name__} ({exc})") from None
    if arr.size == 0:
        if arr.ndim == 2 and arr.shape[1] not in (0, 3):
            raise ValueError(f"{name}: expected shape (K, 3), got {arr.shape}")
        return np.zeros((0, 3), np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (K, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, got NaN or inf")
    return arr


def positive_values(value: Any, name: str, n: int, what: str) -> np.ndarray:
    """(n,) finite values > 0 as float64 (e.g. radii, metres); ``what`` says what fixes n."""
    if isinstance(value, (str, bytes)) or value is None:
        raise TypeError(f"{name}: expected an array of shape ({n},), got {type(value).__name__}")
    _real_dtype(value, name)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric array of shape ({n},), got {type(value).__name__} ({exc})") from None
    if arr.ndim == 0:
        raise ValueError(f"{name}: expected shape ({n},), got a scalar")
    if arr.size == 0:
        arr = arr.reshape(0)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValueError(f"{name}: expected shape ({n},) to match {what}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if np.any(arr <= 0):
        raise ValueError(f"{name}: expected values > 0, got a minimum of {float(arr.min())}")
    return arr


def per_feature(value: Any, name: str, d: int) -> np.ndarray:
    """A radius for d-dimensional data: a positive finite scalar or one value per feature, as a
    (d,) float64 array."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise TypeError(f"{name}: expected a positive number or {d} per-feature numbers, got {type(value).__name__}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a positive number or {d} per-feature numbers, got {value!r}") from None
    if arr.ndim == 0:
        arr = np.full(d, float(arr))
    if arr.shape != (d,):
        raise ValueError(f"{name}: expected a scalar or one value per feature ({d}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name}: expected finite values > 0, got {value!r}")
    return arr
