"""A/B two builds of the extension's refine in one process: alternating calls, median of per-round
ratios (the same method as benches/ab.py), on the refine inputs detect builds for a scene.

Build each commit (`maturin develop --release`), copy its `python/fruitcluster/_native.*.so` aside,
then:

    python benches/ab_refine.py A.so B.so --scene /tmp/acc_scene1e6.npz [--rounds 12]

The scene is an `.npz` with `xyz` (N, 3) metres and `rgb` (N, 3) uint8. Its front end and clustering
run once with the installed fruitcluster and the defaults; the arguments detect would pass to
`_native.refine` are captured and given to both builds. Checks that the two builds' outputs are the
same bytes (or says how far apart the centres are), prints both medians and the median of B/A over
rounds (< 1: B is faster).
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List, Tuple

import numpy as np

from ab import alternate, load, summary


def refine_call(scene: str) -> Tuple[tuple, Dict[str, Any]]:
    """The positional and keyword arguments of detect's `_native.refine` call on `scene`."""
    import fruitcluster as fc
    from fruitcluster import _native
    from fruitcluster import refine as refine_module

    with np.load(scene) as z:
        xyz, rgb = z["xyz"], z["rgb"]
    captured: Dict[str, Any] = {}
    original = _native.refine

    def spy(*a: Any, **k: Any) -> Any:
        captured["args"], captured["kwargs"] = a, k
        return original(*a, **k)

    refine_module._native.refine = spy  # type: ignore[attr-defined]
    try:
        fc.detect(xyz, rgb)
    finally:
        refine_module._native.refine = original  # type: ignore[attr-defined]
    return captured["args"], captured["kwargs"]


def arrays(out: Any) -> List[np.ndarray]:
    """Every array of a refine result, nested tuples flattened, None left out."""
    flat: List[np.ndarray] = []
    for x in out:
        if isinstance(x, tuple):
            flat += arrays(x)
        elif x is not None:
            flat.append(np.asarray(x))
    return flat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--scene", required=True, help=".npz with xyz (N, 3) metres and rgb (N, 3) uint8")
    ap.add_argument("--rounds", type=int, default=12)
    args = ap.parse_args()
    pos, kw = refine_call(args.scene)
    mods = [load(args.a), load(args.b)]
    first = [arrays(m.refine(*pos, **kw)) for m in mods]   # warm-up, and a check
    same = len(first[0]) == len(first[1]) and all(
        x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes() for x, y in zip(*first))
    if not same:
        ca, cb = first[0][0], first[1][0]
        if ca.shape == cb.shape:
            print(f"note: the results differ; centres by up to {1e3 * float(np.abs(ca - cb).max()):.4f} mm")
        else:
            print(f"note: the results differ ({len(ca)} vs {len(cb)} detections)")
    print(f"bit-identical: {same}, {len(first[0][0])} / {len(first[1][0])} detections")
    print(summary(alternate([lambda m=m: m.refine(*pos, **kw) for m in mods], args.rounds)))

if __name__ == "__main__":
    main()
