"""Issue 6, interruption: a long exact-density call (2e5 points, ~4e10 pairs) stops with
KeyboardInterrupt within ~2 s of Ctrl-C (SIGINT), long before it could have finished."""

from __future__ import annotations

import json
import sys

import pytest

from reliability_tools import run

CHILD = r"""
import json, signal, sys, time
# Ctrl-C raises KeyboardInterrupt even when this test runs under a shell that started it in the
# background (such shells hand their children SIGINT ignored, and Python keeps it ignored)
signal.signal(signal.SIGINT, signal.default_int_handler)
import numpy as np
import fruitcluster as fc
from conftest import EXPERT_KWARGS, find_kwarg

name = find_kwarg(fc.density, EXPERT_KWARGS)
kw = {} if name is None else {name: (10**14 if name == "max_pairs" else True)}
small = np.random.default_rng(1).random((20000, 3)) * 0.3
t = time.perf_counter(); fc.density(small, cutoff=None, **kw); t_small = time.perf_counter() - t
xyz = np.random.default_rng(0).random((200000, 3)) * 0.3
print(json.dumps({"expert_kwarg": name, "estimate_s": t_small * 100}), flush=True)
fc.density(xyz, cutoff=None, **kw)
print("FINISHED", flush=True)
"""


@pytest.mark.timeout(180)
@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a child process is POSIX")
def test_sigint_stops_exact_density_quickly():
    # SIGINT 1 s after the estimate line: the long call is under way
    r = run([sys.executable, "-c", CHILD], timeout=30, signal_after=1.0, wait_for="estimate_s")
    lines = r.out.strip().splitlines()
    assert lines, f"child died before starting: {r.err[-3000:]}"
    info = json.loads(lines[0])
    if r.killed:
        pytest.fail("no reaction to SIGINT within 30 s")
    latency = r.seconds
    print(f"\nexpert kwarg: {info['expert_kwarg']}; estimated full run {info['estimate_s']:.1f} s; "
          f"exit {r.status} {latency:.2f} s after SIGINT")
    assert "FINISHED" not in r.out
    assert info["estimate_s"] > 5 * (latency + 1.0), "the call would have finished anyway"
    assert "KeyboardInterrupt" in r.err, f"no KeyboardInterrupt traceback:\n{r.err[-3000:]}"
    assert r.status != 0
    assert latency < 2.5, f"took {latency:.2f} s to stop after SIGINT"
