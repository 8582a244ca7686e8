"""The fruitcluster benchmark harness: every kernel and the whole pipeline against its peers.

    python benches/run.py            # full run: N = 1e4 .. 1e7 (about 20-30 min on 2 cores)
    python benches/run.py --quick    # N = 1e4, 1e5 and the exact density: under 3 minutes
    python benches/run.py --sizes 1e4 1e5 1e6 --only outliers detect

For each kernel and size the project's implementation(s) and the peers (benches/peers.py)
run alternately (A B A B ..., the order reversed every other round, so drifting load from
other processes hits both sides alike); a cell reports the median time of each and the
median over rounds of the per-round ratio project time / peer time. A peer whose library
is not installed, or whose predicted time at that N (from its time at the previous N and
the kernel's complexity) exceeds the per-run cut-off, or whose memory would not fit, is
skipped with a note saying why.

Writes benches/out/results-<mode>.json (every figure, the machine, versions, threads,
the OpenBLAS/NumPy dispatch state) and benches/out/timings-<mode>.png (log-log time
against N per kernel). Peak RSS of detect is measured in a fresh subprocess per size.

OpenBLAS caveat: this workplace sets OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE on some
processors (old OpenBLAS builds misbehave there); they slow a current NumPy's BLAS. The
harness re-executes itself once with both unset (for this process alone; pass
--keep-openblas-env to keep them) and records which OpenBLAS kernel then runs
(threadpoolctl). NumPy's exp does not use BLAS at all: it is NumPy's own SIMD loop, whose
dispatch target is recorded too; only the matmul of the exact-density peer uses BLAS.

This file is the entry point (arguments, the loop over sizes and cases); the pieces live in
benches/harness/: scenes (the clouds), machine (CPU, versions, back ends), probes (the
exact density's hardware limit), cells (alternated timing), cases (what is timed against
what), rss (peak memory in a subprocess), render (console, targets, PNG, Markdown).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Optional

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import peers  # noqa: E402  (benches/peers.py)
from harness.cases import build_cases, defaults  # noqa: E402
from harness.cells import run_cell  # noqa: E402
from harness.machine import OPENBLAS_VARS, machine_info, numeric_backends, versions  # noqa: E402
from harness.probes import fma_probe, limit_for  # noqa: E402
from harness.render import (fmt_t, plot, print_cell, relimit, render_markdown,  # noqa: E402
                            targets)
from harness.rss import measure_rss, rss_child  # noqa: E402
from harness.scenes import estimate_pairs, make_scene  # noqa: E402


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 1e4, 1e5 only; < 3 minutes")
    ap.add_argument("--sizes", nargs="+", type=float, help="sizes for the near-linear kernels")
    ap.add_argument("--exact-sizes", nargs="+", type=float, help="sizes for the exact density")
    ap.add_argument("--only", nargs="+", help="kernels to run (outliers density_truncated "
                    "density_exact subtractive_clustering voxel_downsample fruit_count detect)")
    ap.add_argument("--cutoff-s", type=float, help="skip a run predicted to take longer")
    ap.add_argument("--budget-s", type=float, help="wall time per cell before stopping rounds")
    ap.add_argument("--max-rounds", type=int)
    ap.add_argument("--cell-cap-s", type=float,
                    help="a cell whose rounds are slow runs only as many of its 3 minimum "
                    "rounds as fit in this (120 s; 6 s in --quick), at least 1")
    ap.add_argument("--mem-gb", type=float, default=6.0,
                    help="skip a peer that holds every pair in memory beyond this (GB)")
    ap.add_argument("--unclamped-max-n", type=float,
                    help="largest N for the unclamped exact-density peer (5e3 quick, 2e4 full)")
    ap.add_argument("--no-rss", action="store_true")
    ap.add_argument("--rss-sizes", nargs="+", type=float)
    ap.add_argument("--rss-timeout-s", type=float, default=600.0)
    ap.add_argument("--no-probe", action="store_true",
                    help="use the cached (benches/out/fma_probe.json) or stated FMA peak; "
                    "implied by --quick when a cached probe exists")
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument("--scene", choices=("auto", "scenes", "fallback"), default="auto",
                    help="benchmark clouds: fruitcluster.scenes (auto when importable) or "
                    "the harness's own fallback_scene")
    ap.add_argument("--make-scenes", action="store_true",
                    help="only generate and cache the scenes of the chosen sizes")
    ap.add_argument("--keep-openblas-env", action="store_true")
    ap.add_argument("--render", type=Path, metavar="JSON",
                    help="print a results JSON as the Markdown tables of RESULTS.md")
    ap.add_argument("--relimit", action="store_true",
                    help="with --render: re-state the limit from the best cached probe")
    ap.add_argument("--rss-child", nargs=2, metavar=("NPZ", "WHICH"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    q = a.quick
    a.sizes = [int(s) for s in (a.sizes or ([1e4, 1e5] if q else [1e4, 1e5, 1e6, 1e7]))]
    a.exact_sizes = [int(s) for s in (a.exact_sizes or [2e3, 5e3, 2e4])]
    a.cutoff_s = a.cutoff_s if a.cutoff_s is not None else (8.0 if q else 150.0)
    a.budget_s = a.budget_s if a.budget_s is not None else (1.5 if q else 10.0)
    a.max_rounds = a.max_rounds or (3 if q else 5)
    a.cell_cap_s = a.cell_cap_s if a.cell_cap_s is not None else (6.0 if q else 120.0)
    a.rss_sizes = [int(s) for s in (a.rss_sizes or ([1e5] if q else [1e6, 1e7]))]
    a.unclamped_max_n = int(a.unclamped_max_n if a.unclamped_max_n is not None
                            else (5e3 if q else 2e4))
    return a


def reexec_without_openblas_env(argv: list[str]) -> None:
    found = {v: os.environ[v] for v in OPENBLAS_VARS if v in os.environ}
    if not found:
        return
    env = {k: v for k, v in os.environ.items() if k not in OPENBLAS_VARS}
    env["FC_BENCH_OPENBLAS_FOUND"] = json.dumps(found)
    print(f"re-executing without {sorted(found)} (OpenBLAS caveat, see --help)", flush=True)
    os.execve(sys.executable, [sys.executable, __file__, *argv], env)


def main(argv: Optional[list[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    if args.rss_child:
        rss_child(*args.rss_child)
        return 0
    if args.render:
        res = json.loads(args.render.read_text())
        if args.relimit:
            relimit(res, args.out)
        print(render_markdown(res), end="")
        return 0
    if not args.keep_openblas_env:
        reexec_without_openblas_env(argv)
    import fruitcluster as fc

    args.out.mkdir(parents=True, exist_ok=True)
    if args.make_scenes:
        for n in sorted(set(args.sizes) | set(args.exact_sizes) | set(args.rss_sizes)):
            t0 = time.perf_counter()
            sc = make_scene(n, source=args.scene, cache_dir=args.out)
            print(f"N={n:.0e}: {sc.source} ({time.perf_counter() - t0:.1f} s)", flush=True)
        return 0
    mode = "quick" if args.quick else "full"
    t_run = time.perf_counter()
    avail = peers.available()
    res: dict[str, Any] = {
        "mode": mode, "command": " ".join([Path(sys.executable).name, "benches/run.py", *argv]),
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "machine": machine_info(), "versions": versions(), "backends": numeric_backends(),
        "peers_available": avail, "settings": {k: (str(v) if isinstance(v, Path) else v)
                                               for k, v in vars(args).items()},
        "cells": {}, "skipped": {}, "notes": {},
    }
    cached = (args.out / "fma_probe.json").exists()
    res["hardware_limit"] = fma_probe(args.out, use_cache=args.no_probe or (args.quick and cached))
    hl = res["hardware_limit"]
    print(f"exact-density limit: float32 {hl['float32']:.3e}, float64 {hl['float64']:.3e} "
          f"pairs/s ({hl['source']})", flush=True)
    cases = build_cases(args, fc, avail)
    sizes = sorted({n for c in cases for n in c.sizes})
    json_path = args.out / f"results-{mode}.json"
    last: dict[tuple[str, str], tuple[int, float]] = {}   # (kernel, impl) -> (n, median)
    last2: dict[tuple[str, str], tuple[int, float]] = {}  # the size before that
    for n in sizes:
        t0 = time.perf_counter()
        scene = make_scene(n, source=args.scene, cache_dir=args.out)
        t_make = time.perf_counter() - t0
        if avail["scipy"]:
            p = defaults(fc.density)
            scene.pairs = estimate_pairs(scene.xyz, p.get("ra", 0.02), p.get("cutoff", 1.0))
        res.setdefault("scenes", {})[str(n)] = {
            "seconds_to_make_or_load": t_make, "source": scene.source,
            "fruits": len(scene.gt_radii), "pairs_within_cutoff_est": scene.pairs,
            "neighbours_per_point_est": 2 * scene.pairs / n,
            "extent_m": (scene.xyz.max(0) - scene.xyz.min(0)).tolist()}
        print(f"\n=== N={n:.0e}: {scene.source}; ~{2 * scene.pairs / n:.0f} neighbours per "
              f"point within the cutoff ({t_make:.1f} s to make/load)", flush=True)
        for case in cases:
            if n not in case.sizes:
                continue
            res["notes"][case.kernel] = case.notes
            impls = case.setup(scene, n)
            run, skipped = [], {}
            for im in impls:
                if im.role.startswith("skip:"):
                    skipped[im.name] = im.role[5:]
                    continue
                prev = last.get((case.kernel, im.name))
                if prev:
                    # growth exponent: the case's, or this impl's own measured one between
                    # its last two sizes when larger (at most 3)
                    p = case.exponent
                    prev2 = last2.get((case.kernel, im.name))
                    if prev2 and prev2[1] > 0.05 and prev[0] > prev2[0]:
                        p = min(3.0, max(case.exponent, math.log(prev[1] / prev2[1])
                                         / math.log(prev[0] / prev2[0])))
                    pred = prev[1] * (n / prev[0]) ** p
                    if pred > args.cutoff_s:
                        skipped[im.name] = (f"predicted {pred:.0f} s per run > cut-off "
                                            f"{args.cutoff_s:.0f} s (from {fmt_t(prev[1])} "
                                            f"at N={prev[0]:.0e}, ~N^{p:.2g})")
                        last2[(case.kernel, im.name)] = prev
                        last[(case.kernel, im.name)] = (n, pred)   # stays skipped above
                        continue
                run.append(im)
            if not any(im.role == "project" for im in run):
                res["skipped"].setdefault(case.kernel, {})[str(n)] = skipped
                continue
            try:
                cell = run_cell(run, args.budget_s, args.max_rounds,
                                min_rounds=min(3, args.max_rounds), cap=args.cell_cap_s)
            except MemoryError as e:
                res["skipped"].setdefault(case.kernel, {})[str(n)] = {"all": f"MemoryError {e}"}
                continue
            skipped.update({k: "failed: " + v for k, v in cell.pop("failed").items()})
            cell["skipped"] = skipped
            if not any(d["role"] == "project" for d in cell["impls"].values()):
                res["skipped"].setdefault(case.kernel, {})[str(n)] = skipped
                continue
            cell["loadavg"] = os.getloadavg()
            for name, d in cell["impls"].items():
                if (case.kernel, name) in last:
                    last2[(case.kernel, name)] = last[(case.kernel, name)]
                last[(case.kernel, name)] = (n, d["median_s"])
            if case.kernel == "density_exact":
                for name, d in cell["impls"].items():
                    d["pairs_per_s"] = n * n / d["median_s"]
                    for prec in ("float32", "float64"):
                        if name.endswith(prec):
                            d["fraction_of_limit"] = d["pairs_per_s"] / limit_for(name, hl, prec)
            res["cells"].setdefault(case.kernel, {})[str(n)] = cell
            print_cell(case.kernel, n, cell)
            if case.kernel == "density_exact":
                for name, d in cell["impls"].items():
                    extra = (f", {100 * d['fraction_of_limit']:.0f} % of the limit"
                             if "fraction_of_limit" in d else "")
                    print(f"   {name}: {d['pairs_per_s']:.3e} pairs/s{extra}", flush=True)
            json_path.write_text(json.dumps(res, indent=1, default=str))
        del scene
        gc.collect()
    if not args.no_rss:
        res["rss"] = []
        for n in args.rss_sizes:
            whichs = ["fruitcluster", "fruitcluster(refine=False)"] + (
                ["numpy"] if n <= 1_000_000 else [])
            for which in whichs:
                if which == "numpy" and not avail["scipy"]:
                    continue
                r = measure_rss(args.out, n, which, timeout=args.rss_timeout_s, source=args.scene)
                res["rss"].append(r)
                print(f"\npeak RSS detect[{which}] N={n:.0e}: {r}", flush=True)
    res["targets"] = targets(res)
    res["machine"]["loadavg_end"] = os.getloadavg()
    res["wall_s"] = time.perf_counter() - t_run
    print("\nTargets (issue 5):")
    for t in res["targets"]:
        print(f"   {'MET ' if t['met'] else ('MISS' if t['met'] is False else 'n/a ')} "
              f"{t['target']}: {t['value']}")
    png = args.out / f"timings-{mode}.png"
    err = plot(res, png)
    res["png"] = err or str(png)
    json_path.write_text(json.dumps(res, indent=1, default=str))
    (args.out / f"results-{mode}.md").write_text(render_markdown(res))
    print(f"\nwrote {json_path}, results-{mode}.md and {res['png']} in {res['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
