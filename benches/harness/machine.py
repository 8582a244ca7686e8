"""What the run ran on: CPU, memory, versions, threads and the numeric back ends' dispatch."""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np


#: The repository root (for the commit the run measured).
ROOT = Path(__file__).resolve().parents[2]

OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


def machine_info() -> dict[str, Any]:
    info: dict[str, Any] = {"platform": platform.platform(), "python": sys.version.split()[0]}
    try:
        txt = Path("/proc/cpuinfo").read_text()
        model = re.search(r"^model name\s*:\s*(.*)$", txt, re.M)
        flags = re.search(r"^flags\s*:\s*(.*)$", txt, re.M)
        mhz = re.findall(r"^cpu MHz\s*:\s*([\d.]+)", txt, re.M)
        fl = set(flags.group(1).split()) if flags else set()
        cores = {(m.group(1), m.group(2)) for m in re.finditer(
            r"physical id\s*:\s*(\d+).*?core id\s*:\s*(\d+)", txt, re.S)}
        info.update(cpu_model=model.group(1) if model else None,
                    logical_cpus=os.cpu_count(),
                    affinity=len(os.sched_getaffinity(0)),
                    physical_cores_seen=len(cores) or None,
                    cpu_mhz=[float(v) for v in mhz],
                    flags={f: f in fl for f in ("avx2", "fma", "avx512f", "avx512dq",
                                                "avx512vl", "avx512_fp16")},
                    smt_flag_ht="ht" in fl, hypervisor="hypervisor" in fl)
    except OSError:
        pass
    try:
        mem = Path("/proc/meminfo").read_text().split("\n")[0]
        info["mem_total_kb"] = int(mem.split()[1])
    except (OSError, IndexError, ValueError):
        pass
    info["loadavg_start"] = os.getloadavg()
    return info


def versions() -> dict[str, Any]:
    out: dict[str, Any] = {"numpy": np.__version__}
    for mod in ("scipy", "open3d", "sklearn", "matplotlib", "psutil", "threadpoolctl",
                "fruitcluster"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception as e:  # noqa: BLE001 - an absent or broken peer is a fact to record
            out[mod] = f"unavailable ({type(e).__name__}: {e})"
    try:
        out["git_commit"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
                                           capture_output=True, text=True).stdout.strip()
        out["git_dirty_files"] = len(subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True).stdout.splitlines())
    except OSError:
        pass
    return out


def numeric_backends() -> dict[str, Any]:
    """Threads and dispatch: rayon, OpenBLAS (threadpoolctl) and NumPy's SIMD targets."""
    out: dict[str, Any] = {
        "RAYON_NUM_THREADS": os.environ.get("RAYON_NUM_THREADS"),
        "openblas_env_found": json.loads(os.environ.get("FC_BENCH_OPENBLAS_FOUND", "{}")),
        "openblas_env_now": {v: os.environ.get(v) for v in OPENBLAS_VARS},
    }
    try:
        from threadpoolctl import threadpool_info

        out["threadpools"] = [{k: d.get(k) for k in ("internal_api", "version", "num_threads",
                                                     "architecture", "threading_layer")}
                              for d in threadpool_info()]
    except ImportError:
        out["threadpools"] = "threadpoolctl not installed"
    try:
        from numpy._core import _multiarray_umath as mu  # numpy >= 2

        out["numpy_simd_baseline"] = list(mu.__cpu_baseline__)
        out["numpy_simd_dispatch"] = list(mu.__cpu_dispatch__)
        feats = mu.__cpu_features__
        out["numpy_simd_found"] = [k for k, v in feats.items() if v]
    except (ImportError, AttributeError):
        pass
    try:
        import fruitcluster._native as nat  # type: ignore

        for name in ("threads", "num_threads", "current_threads", "exact_kernel", "kernel"):
            f = getattr(nat, name, None)
            if callable(f):
                try:
                    out[f"fruitcluster_{name}"] = str(f())
                except TypeError:
                    pass
    except ImportError:
        pass
    out["threads_used"] = int(os.environ.get("RAYON_NUM_THREADS") or os.cpu_count() or 1)
    return out
