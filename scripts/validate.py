#!/usr/bin/env python
"""Per-family accuracy of detect() on the scene families (issue 13); see fruitcluster.validation.

    python scripts/validate.py                                  # validation split, 3 methods
    python scripts/validate.py --split tuning --methods defaults --params '{"r_max": 0.1}'
    python scripts/validate.py --split heldout --json heldout.json
    python scripts/validate.py --split none --families bell/rgbd-multi --seeds 1,2,3
    python scripts/validate.py --describe                       # what the validation scenes hold

Prints a Markdown table per method (one row per family) with a summary line; ``--json``
writes the rates and raw tallies. Scenes are cached (``--cache``, default
$FRUITCLUSTER_SCENE_CACHE or /tmp/fruitcluster-scenes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Sequence

from fruitcluster.validation import METHODS, describe, markdown, run, select, to_json


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="validation", choices=("tuning", "validation", "heldout", "none"),
                    help="which (family, seed) pairs; 'none': every --families x every --seeds")
    ap.add_argument("--families", default="", help="comma-separated family names (default: all of the split)")
    ap.add_argument("--seeds", default="", help="comma-separated seeds (default: all of the split)")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma-separated labels among {', '.join(METHODS)} (default: all)")
    ap.add_argument("--params", default="", help="JSON dict of detect() keyword arguments added to every method")
    ap.add_argument("--cache", default=None, help="scene cache directory ('' disables the cache)")
    ap.add_argument("--json", default=None, help="write the results as JSON to this file")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ap.add_argument("--describe", action="store_true",
                    help="print what the scenes hold (fruits, occlusion, groups, sizes, tilt) instead of scoring")
    a = ap.parse_args(argv)
    extra: dict[str, Any] = json.loads(a.params) if a.params else {}
    labels = [m for m in a.methods.split(",") if m]
    unknown = [m for m in labels if m not in METHODS]
    if unknown:
        ap.error(f"unknown method(s) {unknown}; known: {list(METHODS)}")
    methods = {m: {**METHODS[m], **extra} for m in labels}
    families = [f for f in a.families.split(",") if f] or None
    seeds = [int(s) for s in a.seeds.split(",") if s] or None
    split = None if a.split == "none" else a.split
    if a.describe:
        print(describe(select(split, families, seeds), a.cache))
        return 0
    t0 = time.perf_counter()
    res = run(split=split, families=families, seeds=seeds, methods=methods,
              cache_dir=a.cache, progress=None if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    head = (f"Split {a.split}; methods {labels}" + (f"; extra params {extra}" if extra else "")
            + f"; {time.perf_counter() - t0:.0f} s\n")
    print(head)
    print(markdown(res))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(to_json(res, split=a.split, methods_params=methods), fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
