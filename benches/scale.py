"""Benchmarks at scale: tiled detection of scans larger than memory (issue 14).

A plant row of N points is written as a binary PLY (float32 x/y/z, uint8 colour: 15 bytes a
point) without ever holding it in memory: two blocks of ``fruitcluster.scenes.make_scene``
(``--block-plants`` plants each, seeds 1 and 2, made once and cached as .npz) are appended again
and again, each copy shifted along the row (x) by the block's length (plant spacing 0.5 m) and
every other pair mirrored (x -> -x inside the block), until N points are written (the last copy
cut short). The row is then detected by the command line, each run in a fresh process:

* ``--contract N`` (default 2e7): ``fruitcluster detect row.ply --out mem.csv`` (in memory),
  ``--max-memory 512M`` and ``--max-memory 512M --workers 2``; the tiled centres are compared
  with the in-memory ones (count within 1 %, >= 99 % within 1 cm both ways) and the peak RSS of
  every process with 512 MiB.
* ``--points N`` (default 1e8): ``--max-memory 2G`` in one process, with ``--workers 1`` and
  with ``--workers 2``: time, points/s, peak RSS per process.
* ``--in-memory N ...`` (default 1e6 1e7): the in-memory run on rows of those sizes.

Peak RSS is measured three ways: the tiled run's own report (``VmHWM`` of the main process and
of each Dask worker, in the ``--json`` output), the largest ``ru_maxrss`` of the process tree
(``RUSAGE_CHILDREN`` of a small wrapper process that runs the command: the largest process
that ran under it, workers included), and psutil polling of the tree every 0.1 s (per
process). Results go to ``benches/out/scale.json`` and, with ``--write``, into the section
"Scans larger than memory" of benches/RESULTS.md. Row files are deleted after their runs.

Usage::

    python benches/scale.py --quick                 # 2e6 points, 256M: a few minutes
    python benches/scale.py --write                 # 2e7 contract check + 1e8 at 2G (~1 h)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"
RESULTS = HERE / "RESULTS.md"
BEGIN, END = "<!-- scale:begin -->", "<!-- scale:end -->"
MIB = 2 ** 20

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])


# ------------------------------------------------------------------ the row


def block(seed: int, plants: int, cache: Path) -> Tuple[np.ndarray, np.ndarray, float]:
    """(xyz float64, rgb uint8, length along x in metres) of one make_scene block, cached."""
    path = cache / f"scale-block-{seed}-{plants}.npz"
    if path.exists():
        d = np.load(path)
        return d["xyz"], d["rgb"], float(d["length"])
    from fruitcluster.scenes import make_scene

    t0 = time.perf_counter()
    s = make_scene(seed=seed, n_plants=plants)
    length = 0.5 * plants  # make_scene's plant_spacing
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, xyz=s.xyz, rgb=s.rgb, length=length)
    tmp.replace(path)
    print(f"block seed {seed}: {len(s)} points, {plants} plants in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    return s.xyz, s.rgb, length


def write_row(path: Path, n: int, blocks: Sequence[Tuple[np.ndarray, np.ndarray, float]]) -> int:
    """Write an n-point binary PLY row by appending shifted copies of the blocks; returns the
    number of copies. Only one block copy is in memory at a time."""
    header = ("ply\nformat binary_little_endian 1.0\n"
              "comment fruitcluster benches/scale.py: make_scene blocks, shifted copies\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    written = 0
    copies = 0
    offset = 0.0
    tmp = path.with_suffix(".tmp.ply")
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        while written < n:
            xyz, rgb, length = blocks[copies % len(blocks)]
            mirrored = (copies // len(blocks)) % 2 == 1
            m = min(len(xyz), n - written)
            rec = np.empty(m, dtype=_VERTEX)
            x = xyz[:m, 0]
            rec["x"] = offset + (length - 0.5 - x if mirrored else x)
            rec["y"], rec["z"] = xyz[:m, 1], xyz[:m, 2]
            rec["red"], rec["green"], rec["blue"] = rgb[:m, 0], rgb[:m, 1], rgb[:m, 2]
            rec.tofile(fh)
            written += m
            copies += 1
            offset += length
    tmp.replace(path)
    return copies


# ------------------------------------------------------------------ running


_WRAPPER = r"""
import json, os, resource, subprocess, sys, threading, time
argv = json.loads(sys.argv[1]); timeout = float(sys.argv[2])
peaks = {}
def poll(pid):
    try:
        import psutil
    except ImportError:
        return
    try:
        root = psutil.Process(pid)
    except psutil.Error:
        return
    while not done:
        try:
            procs = [root] + root.children(recursive=True)
        except psutil.Error:
            break
        for p in procs:
            try:
                rss = p.memory_info().rss
                key = f"{p.pid} {' '.join(p.cmdline()[1:4])[:80]}"
                peaks[key] = max(peaks.get(key, 0), rss)
            except psutil.Error:
                pass
        time.sleep(0.1)
done = False
t0 = time.perf_counter()
proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
th = threading.Thread(target=poll, args=(proc.pid,), daemon=True); th.start()
try:
    out, err = proc.communicate(timeout=timeout)
    rc = proc.returncode
except subprocess.TimeoutExpired:
    proc.kill(); out, err = proc.communicate(); rc = "timeout"
seconds = time.perf_counter() - t0
done = True; th.join(1.0)
print("RUN " + json.dumps({"rc": rc, "seconds": seconds, "stdout": out[-200000:],
      "stderr": err[-4000:], "tree_maxrss": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024,
      "polled": peaks}))
"""


def run(argv: List[str], timeout: float) -> Dict[str, Any]:
    """Run argv under the measuring wrapper (a fresh, small Python process)."""
    r = subprocess.run([sys.executable, "-c", _WRAPPER, json.dumps(argv), str(timeout)],
                       capture_output=True, text=True, timeout=timeout + 60)
    for line in r.stdout.splitlines():
        if line.startswith("RUN "):
            return dict(json.loads(line[4:]))
    raise RuntimeError(f"wrapper failed: {r.stderr[-2000:]}")


def detect_cli(row: Path, out_dir: Path, name: str, extra: List[str], timeout: float
               ) -> Dict[str, Any]:
    """`fruitcluster detect row --json --out <json>` with extra options; the measured run."""
    js = out_dir / f"{name}.json"
    argv = [sys.executable, "-m", "fruitcluster", "detect", str(row), "--json", "--out", str(js),
            "--no-progress"] + extra
    res = run(argv, timeout)
    res["name"], res["argv"] = name, argv[2:]
    if res["rc"] == 0 and js.exists():
        doc = json.loads(js.read_text())
        scan = doc["scans"][0]
        res["centers"] = [d["center"] for d in scan["detections"]]
        res["counts"] = scan.get("counts", {})
        res["timings"] = scan.get("timings", {})
        res["peak_rss"] = scan.get("peak_rss", {})
        js.unlink()
    res.pop("stdout", None)
    polled = res.get("polled", {})
    res["polled_max"] = max(polled.values()) if polled else None
    print(f"{name}: rc {res['rc']} in {res['seconds']:.1f} s, tree max RSS "
          f"{res['tree_maxrss'] / MIB:.0f} MiB, {len(res.get('centers', []))} detections",
          file=sys.stderr)
    return res


def compare(ref: List[List[float]], got: List[List[float]], tol: float = 0.01) -> Dict[str, Any]:
    """Count difference and the share of centres within tol of the other run, both ways."""
    from scipy.spatial import cKDTree

    a = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(got, dtype=np.float64).reshape(-1, 3)
    out: Dict[str, Any] = {"n_ref": len(a), "n_got": len(b),
                           "count_diff_pct": 100.0 * abs(len(b) - len(a)) / max(1, len(a))}
    if len(a) and len(b):
        da = cKDTree(b).query(a)[0]
        db = cKDTree(a).query(b)[0]
        out["ref_within_pct"] = 100.0 * float(np.mean(da <= tol))
        out["got_within_pct"] = 100.0 * float(np.mean(db <= tol))
        out["max_dist_m"] = float(max(da.max(), db.max()))
    else:
        out["ref_within_pct"] = out["got_within_pct"] = 100.0 if len(a) == len(b) else 0.0
        out["max_dist_m"] = 0.0
    out["ok"] = (out["count_diff_pct"] <= 1.0 and out["ref_within_pct"] >= 99.0
                 and out["got_within_pct"] >= 99.0)
    return out


def process_peaks(res: Dict[str, Any]) -> Dict[str, float]:
    """Peak RSS (MiB) per process: the run's own VmHWM report where there is one."""
    own = res.get("peak_rss") or {}
    return {k: v / MIB for k, v in own.items()}


# ------------------------------------------------------------------ report


def fmt_s(s: float) -> str:
    return f"{s:.1f} s" if s < 600 else f"{s / 60:.1f} min"


def render(res: Dict[str, Any]) -> str:
    lines = [BEGIN, "## Scans larger than memory (benches/scale.py)", ""]
    m = res["machine"]
    lines.append(f"Run of {res['date']} on {m['cpu']} ({m['cores']} cores, {m['mem_gb']:.0f} GB, "
                 f"shared with other work), commit {res['commit']}. Rows of binary PLY (15 B a "
                 f"point) written block by block: {res['row']}. Each figure is one run of the "
                 "command line in a fresh process; peak RSS is the process's own VmHWM "
                 "(main process and each Dask worker, from the run's --json report) and, "
                 "as a check, the largest ru_maxrss of the process tree.")
    lines.append("")
    lines.append("| run | points | max-memory | workers | time | points/s | detections | "
                 "peak RSS per process (MiB) | tree max (MiB) |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in res["runs"]:
        if r.get("rc") != 0:
            lines.append(f"| {r['name']} | {r['n']:.0e} | {r.get('max_memory', '-')} | "
                         f"{r.get('workers', '-')} | failed: {str(r.get('rc'))} | | | | |")
            continue
        peaks = process_peaks(r) or {"main": r["tree_maxrss"] / MIB}
        per = ", ".join(f"{k.split(' ')[0]} {v:.0f}" for k, v in sorted(peaks.items()))
        lines.append(f"| {r['name']} | {r['n']:.0e} | {r.get('max_memory', 'in memory')} | "
                     f"{r.get('workers', '-')} | {fmt_s(r['seconds'])} | "
                     f"{r['n'] / r['seconds']:.3g} | {len(r.get('centers', []))} | {per} | "
                     f"{r['tree_maxrss'] / MIB:.0f} |")
    lines.append("")
    if res.get("contract"):
        lines.append("Contract check (issue 14): tiled against in-memory centres on the same row.")
        lines.append("")
        lines.append("| run | exit | count in memory / tiled | count diff | in-memory within 1 cm "
                     "of a tiled | tiled within 1 cm of an in-memory | max distance | peak RSS "
                     "<= budget |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for c in res["contract"]:
            lines.append(f"| {c['name']} | {c['rc']} | {c['n_ref']} / {c['n_got']} | "
                         f"{c['count_diff_pct']:.2f} % | {c['ref_within_pct']:.2f} % | "
                         f"{c['got_within_pct']:.2f} % | {c['max_dist_m'] * 1000:.3f} mm | "
                         f"{'yes' if c['rss_ok'] else 'NO'} ({c['rss_max_mib']:.0f} MiB) |")
        lines.append("")
    lines.append("Reproduce: `" + res["command"] + "`")
    lines.append(END)
    return "\n".join(lines) + "\n"


def write_results(text: str) -> None:
    old = RESULTS.read_text() if RESULTS.exists() else ""
    if BEGIN in old and END in old:
        a, b = old.index(BEGIN), old.index(END) + len(END)
        new = old[:a] + text.rstrip("\n") + old[b:]
    else:
        new = old.rstrip("\n") + "\n\n" + text
    RESULTS.write_text(new)


def machine() -> Dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = 0.0
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = float(line.split()[1]) / 2 ** 20
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "mem_gb": mem, "python": platform.python_version()}


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=float, default=1e8, help="size of the scale row (0: skip)")
    ap.add_argument("--max-memory", default="2G", help="budget of the scale runs")
    ap.add_argument("--workers", type=int, nargs="*", default=[0, 2],
                    help="worker counts of the scale runs (0: in this process, no Dask)")
    ap.add_argument("--contract", type=float, default=2e7, help="size of the contract row (0: skip)")
    ap.add_argument("--contract-memory", default="512M")
    ap.add_argument("--in-memory", type=float, nargs="*", default=[1e6],
                    help="rows detected in memory as well (the contract row always is)")
    ap.add_argument("--block-plants", type=int, default=10)
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per run")
    ap.add_argument("--deadline", default=None, metavar="HH:MM",
                    help="UTC time by which every run must end (runs get the time left)")
    ap.add_argument("--tmp", default=None, help="directory for the rows (default: benches/out)")
    ap.add_argument("--quick", action="store_true", help="2e6-point rows, 256M, 2 workers")
    ap.add_argument("--write", action="store_true", help="write the section into RESULTS.md")
    args = ap.parse_args(argv)
    if args.quick:
        args.points, args.contract, args.in_memory = 2e6, 2e6, []
        args.max_memory, args.contract_memory, args.block_plants = "256M", "256M", 4
    OUT.mkdir(exist_ok=True)
    work = Path(args.tmp) if args.tmp else OUT
    work.mkdir(parents=True, exist_ok=True)
    need = 16 * max(args.points, args.contract, *(args.in_memory or [0])) * 1.6
    free = shutil.disk_usage(work).free
    if need > free:
        print(f"not enough disk in {work}: {need / 2 ** 30:.1f} GB needed, "
              f"{free / 2 ** 30:.1f} GB free", file=sys.stderr)
        return 1
    blocks = [block(s, args.block_plants, OUT) for s in (1, 2)]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, text=True,
                                capture_output=True).stdout.strip()
    except OSError:
        commit = "?"
    res: Dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                           "machine": machine(), "commit": commit, "runs": [], "contract": [],
                           "command": "python benches/scale.py " + " ".join(argv or sys.argv[1:]),
                           "row": (f"fruitcluster.scenes.make_scene blocks of {args.block_plants} "
                                   f"plants (seeds 1, 2: {len(blocks[0][0])} and "
                                   f"{len(blocks[1][0])} points), copies shifted by "
                                   f"{blocks[0][2]:g} m along x, every other pair mirrored")}

    def row(n: int) -> Path:
        p = work / f"scale-row-{n}.ply"
        t0 = time.perf_counter()
        copies = write_row(p, n, blocks)
        print(f"row {n}: {copies} block copies, {p.stat().st_size / 2 ** 30:.2f} GB in "
              f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
        return p

    deadline = None
    if args.deadline:
        hh, mm = (int(v) for v in args.deadline.split(":"))
        now = time.gmtime()
        deadline = time.time() + ((hh - now.tm_hour) * 60 + (mm - now.tm_min)) * 60 - now.tm_sec

    def budget() -> float:
        left = args.timeout if deadline is None else min(args.timeout, deadline - time.time())
        return max(1.0, left)

    def save() -> None:
        slim = json.loads(json.dumps(res))
        for r in slim["runs"]:
            r.pop("centers", None)
        (OUT / "scale.json").write_text(json.dumps(slim, indent=1))
        if args.write:
            write_results(render(res))

    if args.contract:
        n = int(args.contract)
        p = row(n)
        try:
            ref = detect_cli(p, work, f"in memory {n:.0e}", [], budget())
            ref["n"] = n
            res["runs"].append(ref)
            size = args.contract_memory
            from fruitcluster.tiling import parse_size

            for w in (0, 2):
                extra = ["--max-memory", size] + (["--workers", str(w)] if w else [])
                r = detect_cli(p, work, f"tiled {size}" + (f", {w} workers" if w else ""), extra,
                               budget())
                r.update(n=n, max_memory=size, workers=w or "-")
                res["runs"].append(r)
                c = compare(ref.get("centers", []), r.get("centers", [])) if r["rc"] == 0 and \
                    ref["rc"] == 0 else {"n_ref": 0, "n_got": 0, "count_diff_pct": math.nan,
                                         "ref_within_pct": 0.0, "got_within_pct": 0.0,
                                         "max_dist_m": math.nan, "ok": False}
                peaks = list(process_peaks(r).values()) + [r["tree_maxrss"] / MIB]
                c.update(name=r["name"], rc=r["rc"], rss_max_mib=max(peaks),
                         rss_ok=max(peaks) <= parse_size(size) / MIB)
                res["contract"].append(c)
                print(f"  contract: {c}", file=sys.stderr)
                save()
        finally:
            p.unlink()
    for n in sorted(set(int(v) for v in args.in_memory)):
        p = row(n)
        r = detect_cli(p, work, f"in memory {n:.0e}", [], budget())
        r["n"] = n
        res["runs"].append(r)
        p.unlink()
        save()
    if args.points:
        n = int(args.points)
        p = row(n)
        try:
            for w in args.workers:
                extra = ["--max-memory", args.max_memory] + (["--workers", str(w)] if w else [])
                name = f"tiled {args.max_memory}" + (f", {w} workers" if w else ", one process")
                r = detect_cli(p, work, name, extra, budget())
                r.update(n=n, max_memory=args.max_memory, workers=w or "-")
                res["runs"].append(r)
                save()
        finally:
            p.unlink()
    save()
    print(render(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
