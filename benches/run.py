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
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

import peers  # noqa: E402  (benches/peers.py)

OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")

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


# ================================================================== scenes
@dataclass
class Scene:
    """A coloured cloud: xyz (N, 3) float64 metres, rgb (N, 3) uint8, fruit ground truth."""

    xyz: np.ndarray
    rgb: np.ndarray
    gt_centers: np.ndarray
    gt_radii: np.ndarray
    source: str
    pairs: float = float("nan")    # unordered pairs within the density cutoff (estimate)


def estimate_pairs(xyz: np.ndarray, ra: Any, cutoff: float, sample: int = 2000,
                   seed: int = 0) -> float:
    """Unordered pairs within the ra-normalised cutoff, from a random sample of points."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n < 2:
        return 0.0
    q = xyz / np.broadcast_to(np.asarray(ra, dtype=np.float64), (3,))
    idx = np.random.default_rng(seed).choice(n, size=min(sample, n), replace=False)
    cnt = cKDTree(q).query_ball_point(q[idx], cutoff, return_length=True, workers=-1)
    return n * (float(np.mean(cnt)) - 1.0) / 2.0


def pair_bytes(sc: Scene) -> float:
    """Memory of a (pairs, 2) int64 pair list for this scene (inf when unknown)."""
    return 16.0 * sc.pairs if math.isfinite(sc.pairs) else float("inf")


#: Points per plant in the fallback scene: keeps the surface density (~3e5 points/m^2,
#: ~1.8 mm spacing, a few hundred neighbours within ra = 2 cm) the same at every N, so the
#: scene grows in extent with N as a greenhouse row does.
POINTS_PER_PLANT = 120_000


def _rotations(rng: np.random.Generator, m: int) -> np.ndarray:
    """m random rotation matrices (m, 3, 3) from normalised quaternions."""
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def fallback_scene(n: int, seed: int = 0) -> Scene:
    """A plant row seen by a camera at z = 0 looking along +z (z depth, y down, x along the
    row): per plant 4 sweet peppers (visible hemispheres, r 3.5-5 cm) and 30 elliptic
    leaves, 1 mm noise, 1 % uniform outliers; points in scanner order (frames of 0.5 m
    along x, raster rows of 2 mm in y inside a frame)."""
    rng = np.random.default_rng(seed)
    plants = max(1, round(n / POINTS_PER_PLANT))
    nf, nl = 4 * plants, 30 * plants
    px = 0.45 * np.repeat(np.arange(plants), 4)
    fc = np.column_stack([px + rng.uniform(-0.12, 0.12, nf), rng.uniform(0.2, 1.0, nf),
                          rng.uniform(0.9, 1.1, nf)])
    fr = rng.uniform(0.035, 0.05, nf)
    lx = 0.45 * np.repeat(np.arange(plants), 30)
    lc = np.column_stack([lx + rng.uniform(-0.2, 0.2, nl), rng.uniform(0.0, 1.2, nl),
                          rng.uniform(0.85, 1.25, nl)])
    la, lb = rng.uniform(0.03, 0.06, nl), rng.uniform(0.06, 0.1, nl)
    rot = _rotations(rng, nl)
    area = np.concatenate([2 * np.pi * fr ** 2, np.pi * la * lb])
    n_out = n // 100
    counts = rng.multinomial(n - n_out, area / area.sum())
    cf, cl = counts[:nf], counts[nf:]
    # fruit: directions on the hemisphere facing the camera
    fi = np.repeat(np.arange(nf), cf)
    d = rng.normal(size=(len(fi), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = -np.abs(d[:, 2])
    fruit = fc[fi] + d * (fr[fi] + rng.normal(0, 0.001, len(fi)))[:, None]
    # leaves: uniform in an ellipse, rotated, noisy along the normal
    li = np.repeat(np.arange(nl), cl)
    rad, ang = np.sqrt(rng.random(len(li))), rng.uniform(0, 2 * np.pi, len(li))
    loc = np.column_stack([la[li] * rad * np.cos(ang), lb[li] * rad * np.sin(ang),
                           rng.normal(0, 0.001, len(li))])
    leaf = lc[li] + np.einsum("nij,nj->ni", rot[li], loc)
    lo = np.minimum(fruit.min(0), leaf.min(0))
    hi = np.maximum(fruit.max(0), leaf.max(0))
    outl = lo + rng.random((n_out, 3)) * (hi - lo)
    xyz = np.concatenate([fruit, leaf, outl])

    def colours(m: int, mean: tuple, sd: tuple) -> np.ndarray:
        return np.clip(rng.normal(mean, sd, (m, 3)), 0, 255).astype(np.uint8)

    rgb = np.concatenate([colours(len(fruit), (190, 35, 30), (20, 12, 10)),
                          colours(len(leaf), (60, 130, 50), (15, 20, 15)),
                          rng.integers(0, 256, (n_out, 3)).astype(np.uint8)])
    order = np.lexsort((xyz[:, 0], np.floor(xyz[:, 1] / 0.002), np.floor(xyz[:, 0] / 0.5)))
    return Scene(np.ascontiguousarray(xyz[order]), np.ascontiguousarray(rgb[order]), fc, fr,
                 "benches/run.py fallback_scene")


#: Points per plant of fruitcluster.scenes.make_scene at its defaults (measured: ~9.5e4).
SCENES_POINTS_PER_PLANT = 90_000


def raster_order(xyz: np.ndarray, up: int, frame_len: float = 0.5, row: float = 0.002
                 ) -> np.ndarray:
    """Scanner-like order: frames of frame_len m along x, rows of `row` m along the up
    axis inside a frame, x within a row (as a camera sweeping the row delivers points)."""
    x = xyz[:, 0]
    return np.lexsort((x, np.floor(xyz[:, up] / row), np.floor(x / frame_len)))


def scenes_scene(n: int, seed: int = 0) -> Scene:
    """n points of a plant row from fruitcluster.scenes.make_scene (map frame, defaults):
    ceil(n / SCENES_POINTS_PER_PLANT) plants (a plant is ~1-4 s to make), a random subset
    of exactly n points (so the surface density stays within 2x of the generator's above
    one plant's worth), put in raster_order."""
    from fruitcluster import scenes

    plants = max(1, math.ceil(n / SCENES_POINTS_PER_PLANT))
    while True:
        s = scenes.make_scene(seed=seed, n_plants=plants)
        if len(s) >= n:
            break
        plants = math.ceil(plants * 1.1 * n / len(s))
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(len(s), size=n, replace=False)) if len(s) > n else \
        np.arange(n)
    xyz, rgb = s.xyz[keep], s.rgb[keep]
    order = raster_order(xyz, up=2)
    return Scene(np.ascontiguousarray(xyz[order]), np.ascontiguousarray(rgb[order]),
                 s.gt_centers, s.gt_radii,
                 f"fruitcluster.scenes.make_scene(seed={seed}, n_plants={plants}): "
                 f"{len(s)} points, {n} kept at random, raster order")


def make_scene(n: int, seed: int = 0, source: str = "auto",
               cache_dir: Optional[Path] = None) -> Scene:
    """The benchmark cloud of exactly n points, cached as cache_dir/scene-<source>-<n>.npz.

    source "scenes" = scenes_scene, "fallback" = fallback_scene, "auto" = scenes if the
    module imports, else fallback."""
    if source == "auto":
        try:
            import fruitcluster.scenes  # noqa: F401

            source = "scenes"
        except ImportError:
            source = "fallback"
    path = cache_dir / f"scene-{source}-{seed}-{n}.npz" if cache_dir else None
    if path is not None and path.exists():
        d = np.load(path, allow_pickle=False)
        return Scene(d["xyz"], d["rgb"], d["gt_centers"], d["gt_radii"], str(d["source"]))
    sc = scenes_scene(n, seed) if source == "scenes" else fallback_scene(n, seed)
    if path is not None:
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, xyz=sc.xyz, rgb=sc.rgb, gt_centers=sc.gt_centers,
                 gt_radii=sc.gt_radii, source=np.array(sc.source))
        tmp.replace(path)
    return sc


# ================================================================== machine / versions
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


# ================================================================== hardware limit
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


# ================================================================== timing
@dataclass
class Impl:
    """One timed implementation in a cell: a closure that does the whole call."""

    name: str
    role: str                      # "project" or "peer"
    fn: Callable[[], Any]
    check: Optional[Callable[[Any], Any]] = None   # summary of the result, recorded once


@dataclass
class Case:
    """A kernel benchmarked at several sizes."""

    kernel: str
    sizes: list[int]
    setup: Callable[[Scene, int], list[Impl]]
    exponent: float = 1.0          # time ~ N^exponent, for predicting whether a peer fits
    reference: Optional[str] = None  # the peer the target is stated against
    notes: list[str] = field(default_factory=list)


def _timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    gc.collect()
    gc.disable()
    try:
        t0 = time.perf_counter()
        res = fn()
        return time.perf_counter() - t0, res
    finally:
        gc.enable()


def run_cell(impls: list[Impl], budget: float, max_rounds: int, min_rounds: int,
             cap: float = float("inf")) -> dict[str, Any]:
    """Alternate the implementations (order reversed every other round) until the budget
    (seconds of wall time) is spent and min_rounds are done, or max_rounds are done.
    When one round takes long, min_rounds drops so that the cell stays within about
    `cap` seconds (never below 1 round)."""
    times: dict[str, list[float]] = {im.name: [] for im in impls}
    checks: dict[str, Any] = {}
    failed: dict[str, str] = {}
    t_warm = time.perf_counter()
    for im in impls:                              # one untimed warm-up when cheap
        try:
            dt, res = _timed(im.fn)
        except Exception as e:  # noqa: BLE001 - a failing peer is reported, not fatal
            failed[im.name] = f"{type(e).__name__}: {e}"[:300]
            continue
        if im.check is not None:
            checks[im.name] = im.check(res)
        del res
        if dt > 2.0:                              # too slow to waste: keep it as round 0
            times[im.name].append(dt)
    impls = [im for im in impls if im.name not in failed]
    w = time.perf_counter() - t_warm
    if w > budget:                                # one round already exceeds the budget
        min_rounds = max(1, min(min_rounds, int(cap // w)))
    # the budget counts the warm-up when warm-ups stand in for the first round
    t_start = t_warm if any(times.values()) else time.perf_counter()
    rounds = 0
    while rounds < max_rounds:
        order = impls if rounds % 2 == 0 else impls[::-1]
        for im in order:
            if len(times[im.name]) > rounds:      # kept warm-up stands in for this round
                continue
            dt, res = _timed(im.fn)
            del res
            times[im.name].append(dt)
        rounds += 1
        if rounds >= min_rounds and time.perf_counter() - t_start > budget:
            break
    cell: dict[str, Any] = {"rounds": rounds, "impls": {}, "failed": failed}
    projects = [im for im in impls if im.role == "project"]
    for im in impls:
        ts = times[im.name]
        cell["impls"][im.name] = {"role": im.role, "times_s": ts,
                                  "median_s": statistics.median(ts), "min_s": min(ts),
                                  "check": checks.get(im.name)}
    # per-round ratios project / peer for every (project variant, peer) pair
    ratios: dict[str, dict[str, float]] = {}
    for pj in projects:
        for pe in impls:
            if pe.role != "peer":
                continue
            a, b = times[pj.name], times[pe.name]
            m = min(len(a), len(b))
            rr = [a[i] / b[i] for i in range(m)]
            ratios.setdefault(pj.name, {})[pe.name] = statistics.median(rr)
    cell["ratio_project_over_peer"] = ratios
    return cell


# ================================================================== the cases
def _summ_mask(m: Any) -> dict[str, Any]:
    m = np.asarray(m)
    return {"kept": int(m.sum()), "n": int(m.size)}


def build_cases(args: argparse.Namespace, fc: Any, avail: dict[str, bool]) -> list[Case]:
    big = [n for n in args.sizes]
    exact_sizes = args.exact_sizes
    cases: list[Case] = []
    params = detect_params(fc)
    vsize = params.get("voxel_size") or 0.004
    # the kernels run with their own defaults (the contract's), detect with detect's
    dens_def = defaults(fc.density)
    ra, cutoff = dens_def.get("ra", 0.02), dens_def.get("cutoff", 1.0)
    sc_kernel = {k: v for k, v in defaults(fc.subtractive_clustering).items()
                 if k in ("ra", "rb", "t_min", "r", "cutoff")}
    sc_params = {k: params[k] for k in ("ra", "rb", "t_min", "r", "cutoff") if k in params}

    def skipped(name: str, why: str) -> Impl:
        return Impl(name, "skip:" + why, lambda: None)

    # -- outlier removal (k-NN statistics inside)
    def s_out(sc: Scene, n: int) -> list[Impl]:
        x = sc.xyz
        ims = [Impl("fruitcluster.remove_outliers", "project",
                    lambda: fc.remove_outliers(x, k=16, alpha=0.6), _summ_mask),
               Impl("fruitcluster.knn_mean_distance", "project",
                    lambda: fc.knn_mean_distance(x, k=16))]
        ims.append(Impl("open3d.remove_statistical_outlier(16, 0.6)", "peer",
                        lambda: peers.open3d_outliers(x, 16, 0.6), _summ_mask)
                   if avail["open3d"] else skipped("open3d", "open3d not installed"))
        ims.append(Impl("scipy cKDTree.query(k=17, workers=-1) + rule", "peer",
                        lambda: peers.scipy_outliers(x, 16, 0.6), _summ_mask)
                   if avail["scipy"] else skipped("scipy", "scipy not installed"))
        return ims
    cases.append(Case("outliers", big, s_out, 1.0,
                      "open3d.remove_statistical_outlier(16, 0.6)",
                      ["fruitcluster two-sided (contract default); Open3D one-sided, "
                       "same k-NN work"]))

    # -- truncated density
    def s_den(sc: Scene, n: int) -> list[Impl]:
        x = sc.xyz
        ims = [Impl("fruitcluster.density(cutoff=1)", "project",
                    lambda: fc.density(x, ra=ra, cutoff=cutoff), _summ_den)]
        if not avail["scipy"]:
            ims.append(skipped("scipy", "scipy not installed"))
        elif pair_bytes(sc) > args.mem_gb * 2 ** 30:
            ims.append(skipped("scipy query_pairs + bincount",
                               f"its pair list (16 B x {sc.pairs:.2e} pairs = "
                               f"{pair_bytes(sc) / 2 ** 30:.1f} GB) > --mem-gb {args.mem_gb:g}"))
        else:
            ims.append(Impl("scipy query_pairs + bincount", "peer",
                            lambda: peers.scipy_density(x, ra, cutoff), _summ_den))
        return ims
    cases.append(Case("density_truncated", big, s_den, 1.0, "scipy query_pairs + bincount",
                      [f"ra = {ra} m, cutoff = {cutoff} (density's defaults)"]))

    # -- exact density
    def s_exact(sc: Scene, n: int) -> list[Impl]:
        x64 = sc.xyz
        x32 = x64.astype(np.float32)
        thr = max(1, len(os.sched_getaffinity(0)))
        ims = [Impl("fruitcluster.density(cutoff=None) float64", "project",
                    lambda: fc.density(x64, ra=ra, cutoff=None), _summ_den),
               Impl("fruitcluster.density(cutoff=None) float32", "project",
                    lambda: fc.density(x32, ra=ra, cutoff=None), _summ_den),
               Impl("numpy chunked f64 clamped, 1 thread", "peer",
                    lambda: peers.numpy_exact_density(x64, ra, clamp=True), _summ_den)]
        if thr > 1:
            ims.append(Impl(f"numpy chunked f64 clamped, {thr} threads", "peer",
                            lambda: peers.numpy_exact_density(x64, ra, clamp=True,
                                                              threads=thr), _summ_den))
        if n <= args.unclamped_max_n:
            ims.append(Impl("numpy chunked f64 unclamped, 1 thread", "peer",
                            lambda: peers.numpy_exact_density(x64, ra, clamp=False),
                            _summ_den))
        else:
            ims.append(skipped("numpy unclamped", f"N > {args.unclamped_max_n:.0e} "
                               "(3-5x slower than clamped; measured at the smaller N)"))
        return ims
    cases.append(Case("density_exact", exact_sizes, s_exact, 2.0, "best numpy clamped",
                      [f"ra = {ra} m, cutoff=None; pairs/s = N^2 / median time"]))

    # -- subtractive clustering (density + loop) on the whole cloud
    def s_sub(sc: Scene, n: int) -> list[Impl]:
        x = sc.xyz
        ims = [Impl("fruitcluster.subtractive_clustering", "project",
                    lambda: fc.subtractive_clustering(x, **sc_kernel), _summ_clusters)]
        if not avail["scipy"]:
            ims.append(skipped("scipy", "scipy not installed"))
        elif pair_bytes(sc) > args.mem_gb * 2 ** 30:
            ims.append(skipped("numpy/scipy subtractive",
                               f"its query_pairs density needs {pair_bytes(sc) / 2 ** 30:.1f}"
                               f" GB > --mem-gb {args.mem_gb:g}"))
        else:
            ims.append(Impl("numpy/scipy subtractive", "peer",
                            lambda: peers.scipy_subtractive_clustering(x, **sc_kernel),
                            _summ_clusters))
        return ims
    cases.append(Case("subtractive_clustering", big, s_sub, 1.2, "numpy/scipy subtractive",
                      [f"on the whole cloud (leaves too), the function's defaults {sc_kernel}"]))

    # -- voxel grid
    def s_vox(sc: Scene, n: int) -> list[Impl]:
        x = sc.xyz
        ims = [Impl("fruitcluster.voxel_downsample", "project",
                    lambda: fc.voxel_downsample(x, vsize), _summ_vox),
               Impl("numpy unique + bincount", "peer",
                    lambda: peers.numpy_voxel_downsample(x, vsize), _summ_vox)]
        if avail["open3d"]:
            ims.append(Impl("open3d.voxel_down_sample", "peer",
                            lambda: _o3d_voxel(x, vsize), lambda r: {"voxels": int(r)}))
        return ims
    cases.append(Case("voxel_downsample", big, s_vox, 1.0, "numpy unique + bincount",
                      [f"voxel_size = {vsize} m; Open3D returns centroids only (no inverse)"]))

    # -- counting fruit: subtractive clustering vs MeanShift / DBSCAN on detect's input
    def s_count(sc: Scene, n: int) -> list[Impl]:
        pts = fruit_inlier_voxels(fc, sc, params)
        ims = [Impl("fruitcluster.subtractive_clustering", "project",
                    lambda: fc.subtractive_clustering(pts, **sc_params),
                    lambda c: {"clusters": len(c.center_indices), "points": len(pts),
                               "fruits": len(sc.gt_radii)})]
        if avail["sklearn"]:
            ims.append(Impl("sklearn MeanShift(bandwidth=0.04, bin_seeding)", "peer",
                            lambda: peers.sklearn_meanshift(pts, 0.04),
                            lambda k: {"clusters": k}) if not args.quick else
                       skipped("sklearn MeanShift(bandwidth=0.04, bin_seeding)",
                               "quick mode (~5-10 s already at 1e4): full run only"))
            ims.append(Impl("sklearn DBSCAN(eps=0.012, min_samples=10)", "peer",
                            lambda: peers.sklearn_dbscan(pts, 0.012, 10),
                            lambda k: {"clusters": k}))
        else:
            ims.append(skipped("sklearn", "scikit-learn not installed"))
        if avail["open3d"]:
            ims.append(Impl("open3d cluster_dbscan(eps=0.012, min_points=10)", "peer",
                            lambda: peers.open3d_dbscan(pts, 0.012, 10),
                            lambda k: {"clusters": k}))
        return ims
    cases.append(Case("fruit_count", big, s_count, 1.3, None,
                      ["input: the inlier fruit voxels detect clusters; 'check' gives the "
                       "number of clusters found vs fruits in the scene"]))

    # -- the whole pipeline
    def s_det(sc: Scene, n: int) -> list[Impl]:
        x, c = sc.xyz, sc.rgb
        ims = [Impl("fruitcluster.detect", "project", lambda: fc.detect(x, c),
                    lambda d: {"centers": len(d.centers), "fruits": len(sc.gt_radii),
                               "timings": dict(getattr(d, "timings", {}))})]
        if has_refine:   # equal work: the paper's pipeline without the refinement stage
            ims.append(Impl("fruitcluster.detect(refine=False)", "project",
                            lambda: fc.detect(x, c, refine=False),
                            lambda d: {"centers": len(d.centers),
                                       "timings": dict(getattr(d, "timings", {}))}))
        ims.append(Impl("numpy/scipy pipeline", "peer",
                        lambda: peers.numpy_detect(x, c, **params),
                        lambda d: {"centers": len(d.centers), "timings": d.timings})
                   if avail["scipy"] else skipped("scipy", "scipy not installed"))
        return ims
    import inspect

    has_refine = "refine" in inspect.signature(fc.detect).parameters
    # 1.2: the peer's stages are near-linear (tree queries, one subtraction per accepted
    # centre); a little margin for the trees' n log n
    cases.append(Case("detect", big, s_det, 1.2, "numpy/scipy pipeline",
                      [f"defaults of fruitcluster.detect: {params}",
                       "the NumPy/SciPy pipeline (the strongest found, benches/README.md) is "
                       "the paper's (no refinement stage): "
                       "detect(refine=False) is the equal-work comparison, default detect "
                       "(what a user calls, more work) the one the target is checked on"]))
    if args.only:
        cases = [c for c in cases if c.kernel in args.only]
    return cases


def _summ_den(d: Any) -> dict[str, Any]:
    d = np.asarray(d)
    return {"sum": float(d.sum()), "min": float(d.min()) if d.size else None,
            "sample": d[:: max(1, d.size // 64)][:64].tolist()}


def _summ_clusters(c: Any) -> dict[str, Any]:
    return {"clusters": len(c.center_indices),
            "first_indices": [int(i) for i in np.asarray(c.center_indices)[:8]]}


def _summ_vox(v: Any) -> dict[str, Any]:
    return {"voxels": int(len(v.counts))}


def _o3d_voxel(x: np.ndarray, size: float) -> int:
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(x)
    return len(pc.voxel_down_sample(size).points)


def defaults(fn: Callable[..., Any]) -> dict[str, Any]:
    """Keyword defaults of a function."""
    import inspect

    return {name: p.default for name, p in inspect.signature(fn).parameters.items()
            if p.default is not inspect.Parameter.empty}


def detect_params(fc: Any) -> dict[str, Any]:
    """fruitcluster.detect's keyword defaults (so the peer pipeline gets the same)."""
    import inspect

    out = {}
    for name, p in inspect.signature(fc.detect).parameters.items():
        if p.default is not inspect.Parameter.empty and name in (
                "delta", "voxel_size", "k", "alpha", "two_sided", "ra", "rb", "t_min", "r",
                "cutoff"):
            out[name] = p.default
    return out


def fruit_inlier_voxels(fc: Any, sc: Scene, params: dict[str, Any]) -> np.ndarray:
    """The points detect hands to subtractive clustering: fruit-coloured, voxelled, inliers."""
    fruit = fc.color_filter(sc.rgb, delta=params.get("delta", 30.0))
    pts = sc.xyz[fruit]
    if params.get("voxel_size"):
        pts = fc.voxel_downsample(pts, params["voxel_size"]).xyz
    keep = fc.remove_outliers(pts, k=params.get("k", 16), alpha=params.get("alpha", 0.6),
                              two_sided=params.get("two_sided", True))
    return np.ascontiguousarray(pts[keep])


# ================================================================== peak RSS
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
        r = subprocess.run([sys.executable, __file__, "--rss-child", str(path), which],
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"which": which, "n": n, "error": f"timed out after {timeout} s"}
    for line in r.stdout.splitlines():
        if line.startswith("RSS "):
            return json.loads(line[4:])
    return {"which": which, "n": n, "error": f"exit {r.returncode}: {r.stderr[-500:]}"}


# ================================================================== report
def fmt_t(s: Optional[float]) -> str:
    if s is None:
        return "-"
    return f"{s * 1e3:.1f} ms" if s < 1 else f"{s:.2f} s"


def best_peer_ratio(cell: dict[str, Any], project: str, prefix: str) -> tuple[str, float]:
    """The peer (name starting with prefix) the project is slowest against."""
    rs = {pe: r for pe, r in cell["ratio_project_over_peer"].get(project, {}).items()
          if pe.startswith(prefix)}
    pe = max(rs, key=rs.get)
    return pe, rs[pe]


def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The done-means of issue 5, checked on this run's figures."""
    out: list[dict[str, Any]] = []
    cells = res["cells"]
    lim = res.get("hardware_limit", {})

    def cell(kernel: str, n: int) -> Optional[dict[str, Any]]:
        return cells.get(kernel, {}).get(str(n))

    c = cell("outliers", 1_000_000)
    if c and "open3d.remove_statistical_outlier(16, 0.6)" in c["impls"]:
        r = c["ratio_project_over_peer"]["fruitcluster.remove_outliers"][
            "open3d.remove_statistical_outlier(16, 0.6)"]
        out.append({"target": "outliers 1e6 <= 0.25x Open3D", "value": r, "met": r <= 0.25})
    else:
        out.append({"target": "outliers 1e6 <= 0.25x Open3D", "value": None, "met": None})
    c = cell("density_exact", 20_000)
    for prec, need in (("float32", 20.0), ("float64", 8.0)):
        name = f"fruitcluster.density(cutoff=None) {prec}"
        t = f"exact density 2e4 {prec} >= {need:g}x best clamped numpy, >= 30 % of limit"
        if not c or name not in c["impls"]:
            out.append({"target": t, "value": None, "met": None})
            continue
        pe, r = best_peer_ratio(c, name, "numpy chunked f64 clamped")
        pairs_s = 20_000 ** 2 / c["impls"][name]["median_s"]
        frac = pairs_s / limit_for(name, lim, prec)
        out.append({"target": t, "value": {"speedup": 1 / r, "vs": pe, "pairs_per_s": pairs_s,
                                           "fraction_of_limit": frac},
                    "met": (1 / r >= need) and frac >= 0.30})
    c = cell("detect", 1_000_000)
    rss = {(d.get("which"), d.get("n")): d for d in res.get("rss", [])}
    r1 = rss.get(("fruitcluster", 1_000_000), {})
    r1f = rss.get(("fruitcluster(refine=False)", 1_000_000), {})
    if c and "numpy/scipy pipeline" in c["impls"]:
        rat = c["ratio_project_over_peer"]
        r = rat.get("fruitcluster.detect", {}).get("numpy/scipy pipeline")
        rf = rat.get("fruitcluster.detect(refine=False)", {}).get("numpy/scipy pipeline")
        peak = r1.get("peak_rss_mb")
        val = {"speedup": 1 / r if r else None, "peak_rss_mb": peak,
               "speedup_refine_false": 1 / rf if rf else None,
               "peak_rss_mb_refine_false": r1f.get("peak_rss_mb")}
        out.append({"target": "detect 1e6 >= 10x numpy/scipy pipeline, peak RSS < 2 GB",
                    "value": val,
                    "met": bool(r and 1 / r >= 10 and peak is not None and peak < 2048)})
    else:
        out.append({"target": "detect 1e6 >= 10x numpy/scipy pipeline, peak RSS < 2 GB",
                    "value": None, "met": None})
    r7 = rss.get(("fruitcluster", 10_000_000), {})
    r7f = rss.get(("fruitcluster(refine=False)", 10_000_000), {})
    c7 = (cell("detect", 10_000_000) or {}).get("impls", {})
    t7 = c7.get("fruitcluster.detect", {}).get("median_s", r7.get("seconds"))
    t7f = c7.get("fruitcluster.detect(refine=False)", {}).get("median_s", r7f.get("seconds"))
    out.append({"target": "detect 1e7 completes (time, peak RSS)",
                "value": {"seconds": t7, "peak_rss_mb": r7.get("peak_rss_mb"),
                          "seconds_refine_false": t7f,
                          "peak_rss_mb_refine_false": r7f.get("peak_rss_mb"),
                          "error": r7.get("error")},
                "met": (t7 is not None) if (c7 or r7) else None})
    return out


def print_cell(kernel: str, n: int, cell: dict[str, Any]) -> None:
    print(f"\n{kernel}  N={n:.0e}  ({cell['rounds']} rounds)", flush=True)
    for name, d in cell["impls"].items():
        print(f"   {d['role']:<8} {name:<52} median {fmt_t(d['median_s']):>10}", flush=True)
    for pj, rs in cell["ratio_project_over_peer"].items():
        for pe, r in rs.items():
            print(f"   ratio {pj} / {pe}: {r:.3f}  (speed-up {1 / r:.1f}x)", flush=True)
    for name, why in cell.get("skipped", {}).items():
        print(f"   skipped  {name}: {why}", flush=True)


def plot(res: dict[str, Any], path: Path) -> Optional[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib not installed: no PNG"
    kernels = list(res["cells"])
    if not kernels:
        return "no timed cells: no PNG"
    cols = 3
    rows = -(-len(kernels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4 * rows), squeeze=False)
    for ax, k in zip(axes.flat, kernels):
        series: dict[str, list[tuple[int, float]]] = {}
        for n, cell in res["cells"][k].items():
            for name, d in cell["impls"].items():
                series.setdefault(name, []).append((int(n), d["median_s"]))
        for name, pts in series.items():
            pts.sort()
            style = "-o" if pts and res["cells"][k][str(pts[0][0])]["impls"][name]["role"] \
                == "project" else "--s"
            ax.loglog([p[0] for p in pts], [p[1] for p in pts], style, label=name, ms=4)
        ax.set_title(k)
        ax.set_xlabel("N points")
        ax.set_ylabel("median time [s]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(kernels):]:
        ax.axis("off")
    fig.suptitle(f"fruitcluster vs peers ({res['mode']} run, {res['machine'].get('cpu_model')},"
                 f" {res['backends'].get('threads_used')} threads)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return None


def relimit(res: dict[str, Any], out_dir: Path) -> None:
    """Re-state a run's hardware limit from the best probe cached on this machine (the
    probe during a run can be disturbed by other processes; the peak can only be missed,
    not exceeded) and recompute the fractions of it and the targets."""
    hl = fma_probe(out_dir, use_cache=True)
    hl["source"] = f"{hl['source']}; re-stated after the run (--relimit)"
    res["hardware_limit_during_run"] = res.get("hardware_limit")
    res["hardware_limit"] = hl
    for n, cell in res.get("cells", {}).get("density_exact", {}).items():
        for name, d in cell["impls"].items():
            for prec in ("float32", "float64"):
                if name.endswith(prec) and "pairs_per_s" in d:
                    d["fraction_of_limit"] = d["pairs_per_s"] / limit_for(name, hl, prec)
    res["targets"] = targets(res)


def render_markdown(res: dict[str, Any]) -> str:
    """The run as Markdown tables (what benches/RESULTS.md quotes)."""
    m, v, b, hl = res["machine"], res["versions"], res["backends"], res["hardware_limit"]
    out = [f"Command: `{res['command']}`  ",
           f"Started {res['started_utc']} UTC, wall time {res.get('wall_s', 0):.0f} s, load "
           f"average at start {tuple(round(x, 2) for x in m['loadavg_start'])}, at end "
           f"{tuple(round(x, 2) for x in m.get('loadavg_end', ()))}  ",
           f"Machine: {m.get('cpu_model')}, {m.get('logical_cpus')} logical CPUs "
           f"({m.get('physical_cores_seen')} cores seen), flags "
           + ", ".join(f for f, on in m.get("flags", {}).items() if on)
           + f", {m.get('mem_total_kb', 0) / 2 ** 20:.0f} GB  ",
           f"Versions: fruitcluster {v.get('fruitcluster')} (commit "
           f"{str(v.get('git_commit'))[:10]}), numpy {v.get('numpy')}, scipy {v.get('scipy')}, "
           f"open3d {v.get('open3d')}, scikit-learn {v.get('sklearn')}  ",
           f"Threads: {b.get('threads_used')} (rayon default pool; SciPy workers=-1; "
           f"OpenBLAS {[t.get('architecture') for t in b.get('threadpools', []) if isinstance(t, dict)]});"
           f" OpenBLAS env found {b.get('openblas_env_found') or 'none'}, unset for the run",
           "",
           f"Exact-density limit: float32 {hl['float32']:.3g} pairs/s "
           f"({hl.get('float32_basis')}), float64 {hl['float64']:.3g} pairs/s "
           f"({hl.get('float64_basis')}); {hl.get('source')}. These count ordered pairs; "
           f"fruitcluster's symmetric kernel evaluates each unordered pair once, so its limit "
           f"in N^2 / time units is twice that ({2 * hl['float32']:.3g} / {2 * hl['float64']:.3g}) "
           f"and its % of limit is against that."]
    roofs = [f"{p} {hl[p + '_roofline_kernel_pairs_per_s']}" for p in ("float32", "float64")
             if p + "_roofline_kernel_pairs_per_s" in hl]
    if roofs:   # (the reference kernel is AVX-512 only)
        out.append("Minimal hand-written AVX-512 exact-density kernel (kernels.rs `roofline`, "
                   "best of 5): " + ", ".join(roofs) + " pairs/s by thread count.")
    out.append("")
    for kernel, cells in res["cells"].items():
        out += [f"### {kernel}", ""]
        for note in res["notes"].get(kernel, []):
            out.append(f"- {note}")
        out += ["", "| N | implementation | median | project / peer (median of rounds) | rounds |",
                "|---|---|---|---|---|"]
        for n, cell in cells.items():
            rat = cell["ratio_project_over_peer"]
            for name, d in cell["impls"].items():
                if d["role"] == "project":
                    rr = "project"
                else:
                    rr = "; ".join(f"{pj.replace('fruitcluster.', '')}: {rs[name]:.3g} "
                                   f"({1 / rs[name]:.1f}x)" for pj, rs in rat.items()
                                   if name in rs)
                extra = ""
                if "pairs_per_s" in d:
                    extra = f", {d['pairs_per_s']:.2e} pairs/s"
                    if "fraction_of_limit" in d:
                        extra += f" = {100 * d['fraction_of_limit']:.0f} % of limit"
                chk = d.get("check") or {}
                if isinstance(chk, dict) and ("clusters" in chk or "centers" in chk):
                    extra += f", {chk.get('clusters', chk.get('centers'))} found"
                    if "fruits" in chk:
                        extra += f" ({chk['fruits']} fruits)"
                out.append(f"| {int(n):.0e} | {name} | {fmt_t(d['median_s'])}{extra} | {rr} "
                           f"| {cell['rounds']} |")
            for name, why in cell.get("skipped", {}).items():
                out.append(f"| {int(n):.0e} | {name} | skipped: {why} | | |")
        for n, sk in res.get("skipped", {}).get(kernel, {}).items():
            for name, why in sk.items():
                out.append(f"| {int(n):.0e} | {name} | skipped: {why} | | |")
        out.append("")
    if res.get("rss"):
        out += ["### peak RSS of detect (fresh subprocess, VmHWM)", "",
                "| N | pipeline | time | centres | peak RSS | input arrays |", "|---|---|---|---|---|---|"]
        for r in res["rss"]:
            if "error" in r:
                out.append(f"| {r['n']:.0e} | {r['which']} | error: {r['error'][:80]} | | | |")
            else:
                out.append(f"| {r['n']:.0e} | {r['which']} | {fmt_t(r['seconds'])} | "
                           f"{r['centers']} | {r['peak_rss_mb']:.0f} MB | {r['input_mb']:.0f} MB |")
        out.append("")
    out += ["### targets (issue 5)", "", "| target | value | met |", "|---|---|---|"]
    for t in res.get("targets", []):
        val = t["value"]
        if isinstance(val, dict):
            val = ", ".join(f"{k} {x:.3g}" if isinstance(x, float) else f"{k} {x}"
                            for k, x in val.items())
        elif isinstance(val, float):
            val = f"{val:.3g}"
        met = {True: "yes", False: "**no**", None: "not measured"}[t["met"]]
        out.append(f"| {t['target']} | {val} | {met} |")
    return "\n".join(out) + "\n"


# ================================================================== main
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
