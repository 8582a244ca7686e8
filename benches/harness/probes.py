"""The hardware limit of the exact density, from the Rust FMA probe (see benches/README.md)."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any

from .machine import ROOT, machine_info


#: Vector instructions per vector of pairs in a well-vectorised exact-density kernel
#: (512-bit: 16 float32 or 8 float64 pairs per vector): 3 sub + 1 mul + 2 fma for the scaled
#: squared distance, 1 max (clamp), range reduction of exp (1 mul, 1 roundscale, 2 fma),
#: the polynomial (5 fma in float32, 9 in float64), 1 scalef, accumulation (1 add in
#: float64; float32 terms widened to float64: 2 cvt + 2 add). About 18 and 22, matching the
#: issue's 18-22; every one is assumed to issue at the measured FMA rate (2 ports).
INSTR_PER_VECTOR = {"float32": 18, "float64": 22}
LANES = {"float32": 16, "float64": 8}


#: Lanes of a 256-bit vector, for machines without AVX-512 (the limit then comes from the
#: AVX2 probe, with the same instruction budget per vector: an approximation, since AVX2
#: replaces scalef by an integer shift and add, one instruction more).
LANES_256 = {"float32": 8, "float64": 4}


#: The issue's figures for this machine, used only when the FMA probe cannot run.
STATED_PAIRS_PER_S = {"float32": 1.1e10, "float64": 4.5e9}


def fma_probe(out_dir: Path, use_cache: bool) -> dict[str, Any]:
    """Run the Rust FMA probe (rust/core/benches/kernels.rs) and derive the exact-density
    limit: pairs/s = (512-bit FMA instr/s on all threads) x lanes / INSTR_PER_VECTOR, from the
    256-bit (AVX2) probe and its lanes on a CPU without AVX-512.
    The same call times the minimal AVX-512 kernel of that budget (`roofline`), which shows
    how much of the limit such a kernel reaches on this machine."""
    cache = out_dir / "fma_probe.json"
    rates: dict[str, dict[int, float]] = {}
    source = None
    if use_cache and not cache.exists():
        source = "not run (--no-probe, no cached probe)"
    elif use_cache:
        data = json.loads(cache.read_text())
        rates = {k: {int(t): v for t, v in d.items()} for k, d in data["rates"].items()}
        source = f"cached {cache.name} ({data.get('when')})"
    else:
        cmd = ["cargo", "bench", "-q", "-p", "fruitcluster-core", "--bench", "kernels", "--",
               "fma", "roofline"]
        try:
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
            for line in r.stdout.splitlines():
                if line.startswith("BENCH "):
                    d = json.loads(line[6:])
                    if d.get("bench") == "fma_probe":
                        rates.setdefault(d["kind"], {})[int(d["threads"])] = d["fma_instr_per_s"]
                    elif d.get("bench") == "roofline_exact":
                        rates.setdefault("roofline_" + d["precision"], {})[int(d["threads"])] = \
                            d["pairs_per_s"]
            source = "measured: " + " ".join(cmd)
            if rates:
                # The peak cannot be exceeded, only missed under load from other processes:
                # keep the best figure of this and earlier probes on this machine.
                now = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
                this_run = {k: dict(d) for k, d in rates.items()}
                history: list[Any] = []
                if cache.exists():
                    old = json.loads(cache.read_text())
                    history = old.get("history", [])
                    if old.get("cpu_model") == machine_info().get("cpu_model"):
                        for k, d in old["rates"].items():
                            for t, r in d.items():
                                cur = rates.setdefault(k, {}).get(int(t), 0.0)
                                rates[k][int(t)] = max(cur, r)
                history.append({"when": now, "rates": this_run, "loadavg": os.getloadavg()})
                cache.write_text(json.dumps({"when": now, "rates": rates,
                                             "cpu_model": machine_info().get("cpu_model"),
                                             "history": history}, indent=1))
                source += (f" (best of {len(history)} probe runs on this machine; "
                           f"this run: {this_run})")
            else:
                source = f"probe failed (exit {r.returncode}): {r.stderr[-400:]}"
        except (OSError, subprocess.TimeoutExpired) as e:
            source = f"probe failed: {e}"
    limit: dict[str, Any] = {"source": source, "fma_instr_per_s": rates,
                             "instr_per_vector": INSTR_PER_VECTOR, "lanes": dict(LANES)}
    for prec in ("float32", "float64"):
        # The widest vectors the CPU has: 512-bit, else 256-bit (AVX2).
        bits = prec.removeprefix("float")
        kind, lanes = f"avx512_f{bits}", LANES[prec]
        if not rates.get(kind):
            kind, lanes = f"avx2_f{bits}", LANES_256[prec]
        per_threads = rates.get(kind)
        if per_threads:
            limit["lanes"][prec] = lanes
            t_all = max(per_threads)
            limit[prec] = per_threads[t_all] * lanes / INSTR_PER_VECTOR[prec]
            limit[prec + "_one_thread"] = (per_threads.get(1, float("nan")) * lanes
                                           / INSTR_PER_VECTOR[prec])
            limit[prec + "_basis"] = (f"{per_threads[t_all]:.3e} {kind} FMA/s on {t_all} "
                                      f"threads x {lanes} lanes / {INSTR_PER_VECTOR[prec]} instr")
        else:
            limit[prec] = STATED_PAIRS_PER_S[prec]
            limit[prec + "_basis"] = "issue 5's stated figure (probe unavailable)"
        roof = rates.get("roofline_" + prec)
        if roof:   # what a minimal hand-written AVX-512 kernel of that budget reaches here
            limit[prec + "_roofline_kernel_pairs_per_s"] = roof
            limit[prec + "_roofline_fraction"] = roof[max(roof)] / limit[prec]
    limit["note"] = ("pairs/s counts all N^2 ordered pairs (N^2 / time); fruitcluster's kernel "
                     "evaluates each unordered pair once, so its limit in these units is twice "
                     "the figure (float32_unordered / float64_unordered), and its fraction of the "
                     "limit is taken against that; the NumPy peers' against the ordered one")
    for prec in ("float32", "float64"):
        limit[prec + "_unordered"] = 2 * limit[prec]
    return limit


def limit_for(name: str, hl: dict[str, Any], prec: str) -> float:
    """The exact-density limit (N^2 / time units) for implementation `name`: fruitcluster's
    symmetric kernel evaluates each unordered pair once (twice the ordered-pair limit)."""
    return (2.0 if name.startswith("fruitcluster") else 1.0) * hl.get(prec, float("nan"))
