"""A/B two builds of the extension's clustering kernels in one process: alternating calls, median of
per-round ratios (the same method as benches/ab.py, for the density and the whole clustering).

Build each commit (`maturin develop --release`), copy its `python/fruitcluster/_native.*.so` aside,
save detect's inliers of a scene (`np.save`, e.g. `run_front_end(...).points`), then:

    python benches/ab_cluster.py A.so B.so --points inliers.npy [--call density|clustering]
                                 [--rounds 20] [--ra 0.015]

Checks that both builds give bit-identical results (or says how far apart they are), prints both
medians and the median of B/A over rounds (< 1: B is faster).
"""

from __future__ import annotations

import argparse
from typing import Any, Callable

import numpy as np

from ab import alternate, load, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--points", required=True, help=".npy of (P, 3) float64 points, metres")
    ap.add_argument("--call", choices=("density", "clustering"), default="clustering")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--ra", type=float, default=0.015)
    args = ap.parse_args()
    mods = [load(args.a), load(args.b)]
    pts = np.ascontiguousarray(np.load(args.points), dtype=np.float64)
    ra, rb = [args.ra] * 3, [1.5 * args.ra] * 3

    def call(m: Any) -> Callable[[], Any]:
        if args.call == "density":
            return lambda: np.asarray(m.density(pts, ra, 1.0))
        return lambda: m.subtractive_clustering(pts, ra, rb, 0.15, 0.04, 1.0)

    calls = [call(m) for m in mods]
    first = [c() for c in calls]   # warm-up, and a check
    if args.call == "density":
        same = bool(np.array_equal(first[0], first[1]))
        if not same:
            rel = float(np.max(np.abs(first[0] - first[1]) / first[0]))
            print(f"note: the densities differ, by up to {rel:.2e} relative")
    else:
        a, b = first
        same = (list(a.center_indices) == list(b.center_indices) and list(a.potentials) == list(b.potentials)
                and list(a.labels) == list(b.labels))
        if not same:
            print(f"note: the clusterings differ ({len(a.center_indices)} vs {len(b.center_indices)} centres)")
    print(f"bit-identical: {same}")
    print(summary(alternate(calls, args.rounds), f", {args.call}"))

if __name__ == "__main__":
    main()
