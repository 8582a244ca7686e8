"""Reporting: the console lines of a cell, the targets, the PNG and the Markdown tables."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from .probes import fma_probe, limit_for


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
    """The done-means of issues 5 and 14, checked on this run's figures."""
    out: list[dict[str, Any]] = []
    cells = res["cells"]
    lim = res.get("hardware_limit", {})

    def cell(kernel: str, n: int) -> Optional[dict[str, Any]]:
        return cells.get(kernel, {}).get(str(n))

    c = cell("outliers", 1_000_000)
    if c and "open3d.remove_statistical_outlier(16, 0.6)" in c["impls"]:
        r = c["ratio_project_over_peer"]["fruitcluster.remove_outliers"][
            "open3d.remove_statistical_outlier(16, 0.6)"]
        out.append({"target": "outliers 1e6 <= 0.15x Open3D", "value": r, "met": r <= 0.15})
    else:
        out.append({"target": "outliers 1e6 <= 0.15x Open3D", "value": None, "met": None})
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
