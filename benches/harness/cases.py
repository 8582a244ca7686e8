"""The benchmarked kernels: for each, the project's implementations and the peers at one size."""

from __future__ import annotations

import argparse
import inspect
import os
from typing import Any, Callable

import numpy as np

import peers  # benches/peers.py (benches/ is on sys.path: see benches/run.py)

from .cells import Case, Impl
from .scenes import Scene, pair_bytes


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
    return {name: p.default for name, p in inspect.signature(fn).parameters.items()
            if p.default is not inspect.Parameter.empty}


def detect_params(fc: Any) -> dict[str, Any]:
    """fruitcluster.detect's keyword defaults (so the peer pipeline gets the same)."""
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
