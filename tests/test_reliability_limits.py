"""Issue 6, limits: cutoff=None on a very large N does not silently run for hours. It
warns or refuses with a message that states the pair count and the expected time; an
explicit expert option (a keyword, see conftest.EXPERT_KWARGS) lets it proceed.

The refusal is checked in a fresh interpreter with warnings turned into errors, so
either a warning or an exception passes, but a silent start of the hours-long call
fails (and is killed by us after 20 s)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import fruitcluster as fc
from conftest import EXPERT_KWARGS, HERE, blob_cloud, find_kwarg

REFUSE = r"""
import sys, time, numpy as np, fruitcluster as fc
xyz = np.random.default_rng(0).random((1_000_000, 3)) * 0.3
t = time.perf_counter()
try:
    fc.{func}(xyz, cutoff=None)
except BaseException as e:
    print(type(e).__name__, "|", str(e).replace("\n", " "), "|", f"{{time.perf_counter() - t:.3f}}")
    sys.exit(0)
print("NO-REFUSAL")
"""


def _run(code: str, kill_after: float) -> tuple[str, float]:
    env = dict(os.environ, PYTHONPATH=str(HERE))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-W", "error", "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        out, err = proc.communicate(timeout=kill_after)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        return f"STILL-RUNNING after {kill_after} s", time.perf_counter() - t0
    return out.strip() + ("\n" + err[-2000:] if proc.returncode else ""), time.perf_counter() - t0


@pytest.mark.timeout(120)
@pytest.mark.parametrize("func", ["density", "subtractive_clustering"])
def test_exact_mode_on_huge_n_warns_or_refuses(func):
    out, elapsed = _run(REFUSE.format(func=func), kill_after=20)
    print(f"\n{func}(N=1e6, cutoff=None): {out} ({elapsed:.1f} s)")
    assert not out.startswith("STILL-RUNNING"), "cutoff=None on 1e6 points started silently"
    assert "NO-REFUSAL" not in out
    kind, msg, t = [s.strip() for s in out.splitlines()[0].split("|")]
    assert kind in ("ValueError",) or kind.endswith("Warning"), f"raised {kind}: {msg}"
    assert float(t) < 5.0, "the refusal must come before the work, not after"
    assert "cutoff" in msg, f"message should name the argument: {msg}"
    assert re.search(r"pair", msg, re.I), f"message should state the pair count: {msg}"
    assert re.search(r"\d", msg), msg
    assert re.search(r"\b(s|sec|seconds?|min|minutes?|h|hours?)\b", msg), f"no expected time: {msg}"
    hint = [n for n in EXPERT_KWARGS if n in msg]
    assert hint, f"message should say how to proceed anyway (one of {EXPERT_KWARGS}): {msg}"


def test_expert_option_exists():
    for f in (fc.density, fc.subtractive_clustering):
        assert find_kwarg(f, EXPERT_KWARGS), f"{f.__name__} has no expert keyword among {EXPERT_KWARGS}"


PROCEED = r"""
import numpy as np, fruitcluster as fc
from conftest import EXPERT_KWARGS, find_kwarg
name = find_kwarg(fc.density, EXPERT_KWARGS)
xyz = np.random.default_rng(0).random((1_000_000, 3)) * 0.3
print("CALLING", flush=True)
fc.density(xyz, cutoff=None, **{name: (10**14 if name == "max_pairs" else True)})
print("RETURNED")
"""


@pytest.mark.timeout(60)
def test_expert_option_lets_the_exact_mode_proceed():
    if not find_kwarg(fc.density, EXPERT_KWARGS):
        pytest.fail(f"density has no expert keyword among {EXPERT_KWARGS}")
    out, elapsed = _run(PROCEED, kill_after=6)
    assert out.startswith("STILL-RUNNING"), f"the expert call did not proceed: {out}"


def test_small_exact_runs_without_warning():
    xyz = blob_cloud(1, 2000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = fc.density(xyz, cutoff=None)
        c = fc.subtractive_clustering(xyz, cutoff=None)
    assert d.shape == (2000,) and len(c.center_indices) >= 1
