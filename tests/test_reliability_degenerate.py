"""Issue 6, degenerate clouds stay fast: 200k identical points (PCL's outlier filter is
reported to take 24 minutes on those, PCL issue 1146), 200k points on one line and
200k on one plane (at ~1 mm spacing, see MAKE), through remove_outliers, density and subtractive_clustering.

Each call runs in its own interpreter under a 60 s hang guard; the times are printed
(run pytest with -s to see them). There is no timing assertion beyond the guard."""

from __future__ import annotations

import json

import pytest

from conftest import run_python

N = 200_000
GUARD_S = 60.0

# Line and plane at a depth camera's ~1 mm point spacing (200 m of line, a 0.45 m
# square), so the test is about degenerate geometry (zero extent across the line or the
# plane, which degrades naive kd-tree splits), not about how many pairs lie within the
# cutoff: a line of 200k points squeezed into 0.3 m has ~27k neighbours per point within
# ra = 2 cm, i.e. 5e9 Gaussian terms, which is a throughput test, not a degeneracy test.
SPACING = 0.001
MAKE = {
    "identical": "np.tile([[0.12, 0.05, 0.61]], (N, 1))",
    "line": f"np.array([0.05, 0.1, 0.2]) + (np.arange(N) * {SPACING})[:, None] * "
            "(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0))",
    "plane": "(lambda uv: np.array([0.05, 0.05, 0.3]) + uv[:, :1] * np.array([1.0, 0.0, 0.5]) / np.sqrt(1.25)"
             f" + uv[:, 1:] * np.array([0.0, 1.0, 0.0]))(np.random.default_rng(0).random((N, 2)) * "
             f"({SPACING} * np.sqrt(N)))",
}

CALLS = {
    "remove_outliers": "fc.remove_outliers(xyz)",
    "density": "fc.density(xyz)",
    "subtractive_clustering": "fc.subtractive_clustering(xyz)",
}

CHECK = r"""
import json, time
import numpy as np
import fruitcluster as fc
N = {n}
xyz = {make}
t = time.perf_counter()
res = {call}
dt = time.perf_counter() - t
info = {{"seconds": dt}}
if isinstance(res, np.ndarray):
    info["shape"] = list(res.shape); info["dtype"] = str(res.dtype)
    if res.dtype == np.bool_:
        info["kept"] = int(res.sum())
    else:
        info["min"] = float(res.min()); info["max"] = float(res.max())
else:
    info["centres"] = int(len(res.center_indices)); info["labels_shape"] = list(res.labels.shape)
    info["unlabelled"] = int((res.labels < 0).sum())
print(json.dumps(info))
"""

TIMES: dict[tuple[str, str], float] = {}


@pytest.mark.timeout(GUARD_S + 30)
@pytest.mark.parametrize("call", list(CALLS))
@pytest.mark.parametrize("cloud", list(MAKE))
def test_degenerate_cloud_is_fast(cloud, call):
    code = CHECK.format(n=N, make=MAKE[cloud], call=CALLS[call])
    try:
        proc = run_python(code, timeout=GUARD_S)
    except Exception as e:  # subprocess.TimeoutExpired
        pytest.fail(f"{call} on {N} {cloud} points did not finish within {GUARD_S} s ({type(e).__name__})")
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    TIMES[(cloud, call)] = info["seconds"]
    print(f"\n{call} on {N} {cloud} points: {info['seconds']:.3f} s  {info}")
    if call == "density":
        assert info["shape"] == [N] and info["dtype"] == "float64" and info["min"] >= 1.0
        if cloud == "identical":
            assert info["min"] == pytest.approx(N, rel=1e-9) and info["max"] == pytest.approx(N, rel=1e-9)
    elif call == "remove_outliers":
        assert info["shape"] == [N] and info["dtype"] == "bool"
        if cloud == "identical":
            # every d is 0, sigma is 0: the contract's open interval (mu, mu) keeps nothing
            assert info["kept"] == 0
    else:
        assert info["labels_shape"] == [N] and info["centres"] >= 1
        if cloud == "identical":
            assert info["centres"] == 1 and info["unlabelled"] == 0
