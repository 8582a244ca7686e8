"""Ctrl-C inside one long kernel chunk (issue 16): with ``allow_large=True`` a single chunk of
work can last minutes (the truncated density with every point in one cell, a k-NN with k close
to N, a subtractive clustering on such a density). The kernels poll the interrupt inside their
inner loops (every ~65k pair terms or candidates), and the binding's calling thread looks for
SIGINT every 20 ms, so SIGINT stops each of them with KeyboardInterrupt within a fraction of a
second. Each case runs in a child process, whose full run is estimated from a smaller call
(the work grows as N^2) to show that it would not have finished on its own."""

from __future__ import annotations

import json
import sys

import pytest

from reliability_tools import run

CHILD = r"""
import json, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
import numpy as np
import fruitcluster as fc

case = sys.argv[1]
def call(n):
    x = np.random.default_rng(0).random((n, 3)) * 0.3
    if case == "density":        # every point in one cell of the grid
        return fc.density(x, ra=1e3, cutoff=1.0, allow_large=True)
    if case == "subtractive":    # its density, the same one cell
        return fc.subtractive_clustering(x, ra=1e3, allow_large=True)
    if case == "knn":            # k close to N: every point streams every other
        return fc.knn_mean_distance(x, k=n - 2, allow_large=True)
    raise SystemExit(f"unknown case {case}")
small = {"density": 20000, "subtractive": 20000, "knn": 4000}[case]
t = time.perf_counter(); call(small); t_small = time.perf_counter() - t
big = small * 10
print(json.dumps({"estimate_s": t_small * (big / small) ** 2}), flush=True)
t0 = time.perf_counter()
try:
    call(big)
except KeyboardInterrupt:
    print(json.dumps({"interrupted_after_s": time.perf_counter() - t0}), flush=True)
    raise
print("FINISHED", flush=True)
"""


@pytest.mark.timeout(240)
@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a child process is POSIX")
@pytest.mark.parametrize("case", ["density", "subtractive", "knn"])
def test_sigint_stops_a_long_kernel_chunk(case: str) -> None:
    # SIGINT 1.5 s after the estimate line, i.e. into the long call
    r = run([sys.executable, "-c", CHILD, case], timeout=60, signal_after=1.5, wait_for="estimate_s")
    lines = r.out.strip().splitlines()
    assert lines, f"child died before starting: {r.err[-3000:]}"
    info = json.loads(lines[0])
    if r.killed:
        pytest.fail("no reaction to SIGINT within 60 s")
    latency = r.seconds
    print(f"\n{case}: estimated full run {info['estimate_s']:.1f} s; exit {r.status} "
          f"{latency:.2f} s after SIGINT (process exit included); child: {lines[-1:]}")
    assert "FINISHED" not in r.out
    assert info["estimate_s"] > 3 * (latency + 1.5), "the call would have finished anyway"
    assert "KeyboardInterrupt" in r.err, f"no KeyboardInterrupt traceback:\n{r.err[-3000:]}"
    assert r.status != 0
    # Generous: it stops in well under a second; a loaded 2-core machine adds scheduling delays.
    assert latency < 10.0, f"took {latency:.2f} s to stop after SIGINT"
