"""A/B two builds of the extension's k-NN in one process: alternating calls, median of per-round ratios.

The machine's speed drifts by +-20 % over minutes, more than most kernel changes are worth; two
builds timed alternately in the same process see the same drift, so their ratio is what can be
trusted. Build each commit (`maturin develop --release`), copy its
`python/fruitcluster/_native.*.so` aside, then:

    python benches/ab.py A.so B.so [--rounds 30] [--scene benches/out/scene-scenes-0-1000000.npz]
                                   [--k 16]

Prints both medians and the median of B/A over rounds (< 1: B is faster). The scene is one the
harness cached (`python benches/run.py --make-scenes --sizes 1e6`).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from types import ModuleType
from typing import Any, Callable, List, Sequence

import numpy as np


def load(path: str) -> ModuleType:
    """The extension module at `path`, loaded under its own name but not registered."""
    spec = importlib.util.spec_from_file_location("fruitcluster._native", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def alternate(calls: Sequence[Callable[[], Any]], rounds: int) -> List[List[float]]:
    """Seconds of each of the two calls per round, the one that goes first alternating."""
    times: List[List[float]] = [[], []]
    for r in range(rounds):
        for i in ((0, 1) if r % 2 == 0 else (1, 0)):
            t = time.perf_counter()
            calls[i]()
            times[i].append(time.perf_counter() - t)
    return times


def summary(times: List[List[float]], what: str = "") -> str:
    """Both medians and the median, min and max of the per-round ratio B/A."""
    ratios = [b / a for a, b in zip(*times)]
    return (f"A {statistics.median(times[0]) * 1e3:.1f} ms  B {statistics.median(times[1]) * 1e3:.1f} ms  "
            f"B/A median {statistics.median(ratios):.3f} (min {min(ratios):.3f}, max {max(ratios):.3f}, "
            f"{len(ratios)} rounds{what})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--scene", default="benches/out/scene-scenes-0-1000000.npz")
    ap.add_argument("--k", type=int, default=16)
    args = ap.parse_args()
    mods = [load(args.a), load(args.b)]
    xyz = np.ascontiguousarray(np.load(args.scene)["xyz"], dtype=np.float64)
    calls = [lambda m=m: m.knn_mean_distance(xyz, args.k) for m in mods]
    first = [np.asarray(c()) for c in calls]   # warm-up, and a check
    if not np.allclose(first[0], first[1], rtol=1e-12, atol=0.0):
        print("note: the two builds' results differ beyond 1e-12 relative")
    print(summary(alternate(calls, args.rounds)))

if __name__ == "__main__":
    main()
