"""Shared fixtures and helpers for the contract and reliability tests.

Clouds look like the real use: metres, a 0.3 m box, a few hundred to a few thousand
points, fruit-sized blobs (radius ~3-4 cm, points on and just under the surface as a
depth camera sees them) plus sparse background clutter.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(HERE) not in sys.path:  # `import reference` from any test module
    sys.path.insert(0, str(HERE))

# Relative tolerances promised by the contract.
RTOL = {np.dtype(np.float64): 1e-9, np.dtype(np.float32): 1e-4}
DTYPES = [np.float64, np.float32]
LAYOUTS = ["C", "F", "rows2", "cols", "neg"]


def blob_cloud(seed: int, n: int = 800, n_blobs: int = 4, box: float = 0.3,
               radius: tuple[float, float] = (0.03, 0.04), clutter: float = 0.1,
               min_sep: float = 0.1) -> np.ndarray:
    """(n, 3) float64 cloud in [0, box]^3: n_blobs fruit-like spherical shells
    (thickness 5 mm, the camera-facing half) with centres at least min_sep apart,
    plus a fraction `clutter` of uniform background points."""
    rng = np.random.default_rng(seed)
    centres: list[np.ndarray] = []
    while len(centres) < n_blobs:
        c = rng.uniform(0.05, box - 0.05, 3)
        if all(np.linalg.norm(c - o) >= min_sep for o in centres):
            centres.append(c)
    n_clutter = int(round(clutter * n))
    per = np.full(n_blobs, (n - n_clutter) // n_blobs)
    per[: (n - n_clutter) - per.sum()] += 1
    parts = []
    for c, m in zip(centres, per):
        rad = rng.uniform(*radius)
        v = rng.normal(size=(m, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v[:, 2] = -np.abs(v[:, 2])  # the half facing a camera looking along +z
        parts.append(c + v * (rad - rng.uniform(0, 0.005, (m, 1))))
    parts.append(rng.uniform(0, box, (n_clutter, 3)))
    pts = np.concatenate(parts)
    return pts[rng.permutation(len(pts))]


def as_layout(a: np.ndarray, layout: str, dtype=np.float64) -> np.ndarray:
    """The same values as `a` (N, 3) in the given dtype and memory layout:
    C, F (Fortran), rows2 (a[::2] of a twice-as-long array), cols (columns 2:5 of an
    (N, 7) array), neg (negative row stride)."""
    a = np.asarray(a, dtype=dtype)
    n = len(a)
    if layout == "C":
        out = np.ascontiguousarray(a)
    elif layout == "F":
        out = np.asfortranarray(a)
        assert out.flags.f_contiguous and (n < 2 or not out.flags.c_contiguous)
    elif layout == "rows2":
        big = np.zeros((2 * n, 3), dtype=dtype)
        big[::2] = a
        out = big[::2]
    elif layout == "cols":
        big = np.zeros((n, 7), dtype=dtype)
        big[:, 2:5] = a
        out = big[:, 2:5]
    elif layout == "neg":
        out = np.ascontiguousarray(a[::-1])[::-1]
    else:
        raise ValueError(layout)
    assert out.shape == a.shape and np.array_equal(out, a)
    if layout in ("rows2", "cols", "neg") and n > 1:
        assert not out.flags.c_contiguous and not out.flags.f_contiguous
    return out


def assert_rel(actual, expected, rtol: float, what: str = "") -> None:
    """Element-wise |actual - expected| <= rtol * max(|expected|, floor); the floor
    (rtol * max|expected|) only matters for values near 0 (e.g. zero distances)."""
    actual = np.asarray(actual)
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    if expected.size == 0:
        return
    scale = np.maximum(np.abs(expected), np.max(np.abs(expected)) * 1e-3 + 1e-300)
    err = np.abs(actual.astype(np.float64) - expected) / scale
    worst = int(np.argmax(err))
    assert err.flat[worst] <= rtol, (
        f"{what}: relative error {err.flat[worst]:.3g} > {rtol:g} at {worst}: "
        f"got {actual.flat[worst]!r}, reference {expected.flat[worst]!r}")


def python_cmd() -> list[str]:
    return [sys.executable]


def run_python(code: str, env: dict[str, str] | None = None, timeout: float = 120,
               **kw) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter (tests/ on sys.path), return the result."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    e.update(env or {})
    return subprocess.run(python_cmd() + ["-c", code], env=e, capture_output=True, text=True,
                          timeout=timeout, **kw)


def cli_cmd() -> list[str]:
    """The `fruitcluster` console script (next to this interpreter, or on PATH), else
    its entry point through the interpreter."""
    cand = Path(sys.executable).with_name("fruitcluster")
    if cand.exists():
        return [str(cand)]
    found = shutil.which("fruitcluster")
    if found:
        return [found]
    return [sys.executable, "-c", "import sys; from fruitcluster.cli import main; sys.exit(main())"]


def find_kwarg(func: Callable, names: tuple[str, ...]) -> str | None:
    """The first of `names` that `func` accepts as a keyword, else None."""
    import inspect

    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return None
    for n in names:
        if n in params:
            return n
    return None


# Keyword names the lead may choose for "run the exact O(N^2) density anyway".
EXPERT_KWARGS = ("allow_large_exact", "allow_slow", "force", "allow_exact", "max_pairs")


@pytest.fixture(params=DTYPES, ids=["f64", "f32"])
def dtype(request):
    return request.param


@pytest.fixture(params=LAYOUTS)
def layout(request):
    return request.param
