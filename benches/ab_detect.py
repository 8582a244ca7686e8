"""A/B two installs of fruitcluster on whole ``detect()``: alternating child processes, median of
per-round ratios (the machine's drift is shared by both sides of a round).

Each side is a Python executable whose environment has one build installed (e.g. the venv of a
worktree at the old commit, and this one). Each round runs both, in alternating order; a child
loads the scene, warms up with one call and reports the best of three timed calls with its stage
timings::

    python benches/ab_detect.py OLD/.venv/bin/python .venv/bin/python --scene scene.npz --rounds 5

The scene is an ``.npz`` with ``xyz`` (N, 3) and ``rgb`` (N, 3) arrays (e.g. one cached by
``python benches/run.py --make-scenes --sizes 1e6``, whose keys are the same). Prints both
medians with their stage medians and the median of B/A over rounds (< 1: B is faster).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
from typing import Dict, List

CHILD = r'''
import json, sys, time
import numpy as np
import fruitcluster as fc
d = np.load(sys.argv[1]); x, c = d["xyz"], d["rgb"]
fc.detect(x, c)
ts = []
for _ in range(3):
    t = time.perf_counter(); r = fc.detect(x, c); ts.append(time.perf_counter() - t)
print(json.dumps({"t": min(ts), "n": len(r.centers), "stages": r.timings}))
'''


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="Python executable of side A")
    ap.add_argument("b", help="Python executable of side B")
    ap.add_argument("--scene", required=True, help=".npz with xyz and rgb")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    res: Dict[str, List[dict]] = {args.a: [], args.b: []}
    for i in range(args.rounds):
        for py in (args.a, args.b) if i % 2 == 0 else (args.b, args.a):
            out = subprocess.run([py, "-c", CHILD, args.scene], capture_output=True, text=True,
                                 check=True).stdout
            res[py].append(json.loads(out.strip().splitlines()[-1]))
    for side, py in (("A", args.a), ("B", args.b)):
        runs = res[py]
        stages = {k: round(statistics.median(r["stages"][k] for r in runs), 4)
                  for k in runs[0]["stages"]}
        print(f"{side} {py}: median {statistics.median(r['t'] for r in runs):.3f} s, "
              f"{runs[0]['n']} detections, stages {stages}")
    ratios = [b["t"] / a["t"] for a, b in zip(res[args.a], res[args.b])]
    print(f"B/A median {statistics.median(ratios):.3f} (rounds: "
          f"{', '.join(f'{v:.3f}' for v in ratios)})")


if __name__ == "__main__":
    main()
