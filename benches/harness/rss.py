"""Peak resident memory of detect, measured in a fresh subprocess per size."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import peers  # benches/peers.py

from .cases import detect_params
from .scenes import make_scene


#: The harness's entry point, re-run as the subprocess (``--rss-child``).
RUN_PY = Path(__file__).resolve().parents[1] / "run.py"


def _vm_hwm_kb() -> float:
    """Peak resident set of this process (kB). VmHWM, not getrusage's ru_maxrss: on Linux
    ru_maxrss survives exec, so a child of a large parent would report the parent's size."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    except OSError:
        pass
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def rss_child(path: str, which: str) -> None:
    """Subprocess entry: load a scene, run detect once, print its peak RSS as JSON."""
    d = np.load(path)
    xyz, rgb = d["xyz"], d["rgb"]
    base = _vm_hwm_kb()
    t0 = time.perf_counter()
    if which == "fruitcluster":
        import fruitcluster as fc

        k = len(fc.detect(xyz, rgb).centers)
    elif which == "fruitcluster(refine=False)":
        import fruitcluster as fc

        k = len(fc.detect(xyz, rgb, refine=False).centers)
    else:
        import fruitcluster as fc

        k = len(peers.numpy_detect(xyz, rgb, **detect_params(fc)).centers)
    dt = time.perf_counter() - t0
    peak = _vm_hwm_kb()
    print("RSS " + json.dumps({"which": which, "n": len(xyz), "seconds": dt, "centers": k,
                               "peak_rss_mb": peak / 1024, "after_load_rss_mb": base / 1024,
                               "input_mb": (xyz.nbytes + rgb.nbytes) / 2 ** 20}))


def measure_rss(out_dir: Path, n: int, which: str, timeout: float, source: str
                ) -> dict[str, Any]:
    sc = make_scene(n, source=source, cache_dir=out_dir)
    path = out_dir / f"rss-input-{n}.npz"
    np.savez(path, xyz=sc.xyz, rgb=sc.rgb)
    del sc
    try:
        r = subprocess.run([sys.executable, str(RUN_PY), "--rss-child", str(path), which],
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"which": which, "n": n, "error": f"timed out after {timeout} s"}
    for line in r.stdout.splitlines():
        if line.startswith("RSS "):
            return json.loads(line[4:])
    return {"which": which, "n": n, "error": f"exit {r.returncode}: {r.stderr[-500:]}"}
