"""The ``fruitcluster`` command line.

``fruitcluster detect SCENE.ply [--out centers.csv]`` prints one ``x,y,z`` row per detected fruit
(header ``x,y,z``); with several files or a folder it detects in parallel and prints
``file,x,y,z`` rows; ``--json`` gives centres, refined centres and sizes when the pipeline
estimates them, per-stage counts and timings. ``fruitcluster plot SCENE --out fig.png`` draws the
scan and its detections, ``fruitcluster demo`` runs everything on the embedded synthetic scene.

Exit status (also in ``fruitcluster --help``): see :data:`EXIT_CODES`.
"""

from __future__ import annotations

import argparse
import importlib.util
import io as _stdio
import json
import math
import os
import re
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

EXIT_OK = 0
EXIT_INPUT = 1
EXIT_USAGE = 2
EXIT_PARTIAL = 3
EXIT_MISSING_DEPENDENCY = 4
EXIT_INTERRUPTED = 130

EXIT_CODES: Dict[int, str] = {
    EXIT_OK: "success",
    EXIT_INPUT: "an input file is missing, unreadable or malformed, or holds invalid data "
                "(one line on stderr; no output file is written)",
    EXIT_USAGE: "usage error (unknown option, bad option value)",
    EXIT_PARTIAL: "with --keep-going: some inputs failed (one line each on stderr), the others "
                  "were written",
    EXIT_MISSING_DEPENDENCY: "an optional dependency is missing (e.g. matplotlib for plot)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}


class CliError(Exception):
    """An error reported as one line on stderr with an exit status."""

    def __init__(self, message: str, status: int = EXIT_INPUT) -> None:
        super().__init__(" ".join(str(message).split()))
        self.status = status


# ---------------------------------------------------------------------------------- output


def _centers_csv(centers: np.ndarray) -> str:
    """The contract's CSV: header ``x,y,z``, one row per detection, 6 decimals (micrometres)."""
    buf = _stdio.StringIO()
    buf.write("x,y,z\n")
    for x, y, z in np.asarray(centers, dtype=np.float64).reshape(-1, 3):
        buf.write(f"{x:.6f},{y:.6f},{z:.6f}\n")
    return buf.getvalue()


def _write_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file: never a partial file."""
    from .io.atomic import atomic_write_text

    try:
        atomic_write_text(path, text)
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None


def _emit(text: str, out: Optional[str]) -> None:
    if out:
        _write_atomic(out, text)
    else:
        sys.stdout.write(text)
        sys.stdout.flush()


# ---------------------------------------------------------------------------------- detect


@dataclass
class ScanResult:
    """What ``detect`` found in one input file."""

    source: str
    centers: np.ndarray                      # (K, 3) metres
    potentials: np.ndarray                   # (K,)
    refined_centers: Optional[np.ndarray]    # (K, 3) metres or None
    radii: Optional[np.ndarray]              # (K,) metres or None
    paper_centers: Optional[np.ndarray] = None  # (K, 3) the paper's cluster centres, or None
    counts: Dict[str, int] = field(default_factory=dict)
    timings: Dict[str, float] = field(default_factory=dict)
    params: Dict[str, Any] = field(default_factory=dict)
    error: str = ""

    def as_json(self) -> Dict[str, Any]:
        """The scan as plain JSON data (lengths in metres; NaN/inf become null)."""
        def num(v: Any) -> Optional[float]:
            f = float(v)
            return f if math.isfinite(f) else None

        dets = []
        for i in range(self.centers.shape[0]):
            d: Dict[str, Any] = {"center": [num(v) for v in self.centers[i]],
                                 "potential": num(self.potentials[i])}
            if self.refined_centers is not None:
                d["refined_center"] = [num(v) for v in self.refined_centers[i]]
            if self.radii is not None:
                d["radius"] = num(self.radii[i])
            if self.paper_centers is not None:
                d["paper_center"] = [num(v) for v in self.paper_centers[i]]
            dets.append(d)
        out: Dict[str, Any] = {"source": self.source, "n_detections": len(dets),
                               "detections": dets, "counts": self.counts,
                               "timings": {k: round(v, 6) for k, v in self.timings.items()}}
        if self.error:
            out["error"] = self.error
        return out


def _detect_file(path: str, params: Dict[str, Any]) -> ScanResult:
    """Read one file and run detect on it; raise CliError (one line) on any input problem."""
    from . import detect
    from .io import CloudReadError, read_cloud

    t0 = time.perf_counter()
    try:
        cloud = read_cloud(path)
        rgb = cloud.require_rgb()
    except CloudReadError as exc:
        raise CliError(str(exc)) from None
    except ImportError as exc:
        raise CliError(f"cannot read {path}: {exc}", EXIT_MISSING_DEPENDENCY) from None
    t_read = time.perf_counter() - t0
    try:
        det = detect(cloud.xyz, rgb, **params)
    except (ValueError, TypeError) as exc:
        hint = " (on the command line: --drop-invalid)" if "drop_invalid" in str(exc) else ""
        raise CliError(f"{path}: {exc}{hint}") from None
    except MemoryError:
        raise CliError(f"{path}: not enough memory to detect in {len(cloud)} points") from None
    refined = getattr(det, "refined_centers", None)
    radii = getattr(det, "radii", None)
    paper = getattr(det, "paper_centers", None)
    timings = {"read": t_read, **{k: float(v) for k, v in det.timings.items()}}
    counts = {k: int(v) for k, v in getattr(det, "counts", {}).items()}
    return ScanResult(source=path, centers=np.asarray(det.centers, dtype=np.float64),
                      potentials=np.asarray(det.potentials, dtype=np.float64),
                      refined_centers=None if refined is None else np.asarray(refined, np.float64),
                      radii=None if radii is None else np.asarray(radii, np.float64),
                      paper_centers=None if paper is None else np.asarray(paper, np.float64),
                      counts=counts, timings=timings, params=dict(det.params))


#: Extensions picked up from folders. ``.csv`` and ``.txt`` are readable when named
#: explicitly, but a folder of scans often holds result tables with those extensions.
FOLDER_EXTENSIONS = (".las", ".laz", ".npz", ".pcd", ".ply", ".xyz", ".xyzrgb")


def _expand_inputs(inputs: Sequence[str], recursive: bool) -> List[str]:
    """Files as given, folders replaced by the point-cloud files inside them (sorted)."""
    files: List[str] = []
    for item in inputs:
        if os.path.isdir(item):
            pattern = "**/*" if recursive else "*"
            found = sorted(str(p) for p in Path(item).glob(pattern)
                           if p.is_file() and p.suffix.lower() in FOLDER_EXTENSIONS
                           and not p.name.startswith("."))
            if not found:
                raise CliError(f"{item}: no point-cloud files in this folder "
                               f"(looked for {', '.join(FOLDER_EXTENSIONS)})")
            files.extend(found)
        else:
            files.append(item)
    return files


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="scan", desc="detect", file=sys.stderr, dynamic_ncols=True)


def _run_many(files: Sequence[str], params: Dict[str, Any], jobs: int, keep_going: bool,
              show_progress: bool) -> Tuple[List[ScanResult], List[str]]:
    """Detect in every file (in parallel threads: the Rust kernels release the GIL).

    Returns (results in input order, one error line per failed file). Without keep_going the
    first failure (in input order) raises CliError.
    """
    results: List[Optional[ScanResult]] = [None] * len(files)
    errors: Dict[int, CliError] = {}
    bar = _progress(len(files), show_progress)
    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    try:
        futures = {pool.submit(_detect_file, f, params): i for i, f in enumerate(files)}
        for fut in as_completed(futures):
            i = futures[fut]
            if fut.cancelled():
                continue
            try:
                results[i] = fut.result()
            except CliError as exc:
                errors[i] = exc
                if not keep_going:
                    for other in futures:
                        other.cancel()
            if bar is not None:
                bar.update(1)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    pool.shutdown(wait=True)
    if errors and not keep_going:
        raise errors[min(errors)]
    return [r for r in results if r is not None], [str(errors[i]) for i in sorted(errors)]


def _parse_radius(text: str) -> Any:
    """``0.02`` or ``0.02,0.02,0.03`` (per axis, metres)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or three comma-separated numbers, "
                                         f"got {text!r}") from None
    if len(values) == 1:
        return values[0]
    if len(values) == 3:
        return tuple(values)
    raise argparse.ArgumentTypeError(f"expected 1 or 3 values, got {len(values)}")


def _parse_optional_float(text: str) -> Optional[float]:
    if text.lower() in ("none", "off"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None


def _detect_params(args: argparse.Namespace) -> Dict[str, Any]:
    """The detect() keyword arguments given on the command line (the others keep defaults)."""
    params: Dict[str, Any] = {}
    for name in ("delta", "voxel_size", "k", "alpha", "ra", "rb", "t_min", "r", "cutoff",
                 "min_redness", "r_min", "r_max", "method", "seed"):
        value = getattr(args, name, argparse.SUPPRESS)
        if value is not argparse.SUPPRESS:
            params[name] = value
    if getattr(args, "one_sided", False):
        params["two_sided"] = False
    if getattr(args, "drop_invalid", False):
        params["drop_invalid"] = True
    if getattr(args, "no_refine", False):
        params["refine"] = False
    return params


def _cmd_detect(args: argparse.Namespace) -> int:
    params = _detect_params(args)
    files = _expand_inputs(args.inputs, args.recursive)
    single = len(args.inputs) == 1 and len(files) == 1 and not os.path.isdir(args.inputs[0])
    jobs = args.jobs if args.jobs is not None else min(4, os.cpu_count() or 1, len(files))
    show = args.progress if args.progress is not None else (len(files) > 1 and sys.stderr.isatty())
    results, errors = _run_many(files, params, jobs, args.keep_going, show)
    for line in errors:
        print(f"fruitcluster: {line}", file=sys.stderr)
    if not results:
        return EXIT_INPUT  # everything failed: nothing is written
    if args.json:
        used = results[0].params if results else params
        doc: Dict[str, Any] = {"format": "fruitcluster-detections/1", "units": "m",
                               "params": _jsonable(used), "scans": [r.as_json() for r in results]}
        if errors:
            doc["errors"] = errors
        text = _dump_json(doc)
    elif single:
        text = _centers_csv(results[0].centers)
    else:
        buf = _stdio.StringIO()
        buf.write("file,x,y,z\n")
        for res in results:
            name = res.source.replace('"', '""')
            name = f'"{name}"' if any(c in name for c in ',"\n') else name
            for x, y, z in res.centers:
                buf.write(f"{name},{x:.6f},{y:.6f},{z:.6f}\n")
        text = buf.getvalue()
    _emit(text, args.out)
    return EXIT_PARTIAL if errors else EXIT_OK


_NUMBER_LIST = re.compile(r"\[\s*(-?[0-9][-+0-9.eE]*(?:,\s*-?[0-9][-+0-9.eE]*)*)\s*\]")


def _dump_json(doc: Dict[str, Any]) -> str:
    """Indented JSON with short lists of numbers (coordinates) kept on one line."""
    text = json.dumps(doc, indent=2, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(","))
                            + "]", text) + "\n"


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


# ---------------------------------------------------------------------------------- plot


def _cmd_plot(args: argparse.Namespace) -> int:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise CliError("plot needs matplotlib: pip install 'fruitcluster[plot]'",
                       EXIT_MISSING_DEPENDENCY) from None
    from . import detect
    from .io import CloudReadError, read_cloud
    from .plotting import plot_detections

    try:
        cloud = read_cloud(args.scene)
        rgb = cloud.require_rgb()
    except CloudReadError as exc:
        raise CliError(str(exc)) from None
    try:
        det = detect(cloud.xyz, rgb, **_detect_params(args))
    except (ValueError, TypeError) as exc:
        raise CliError(f"{args.scene}: {exc}") from None
    gt, up, forward = _ground_truth(args.scene, args.gt)
    if args.up is not None:
        up = args.up
    if args.forward is not None:
        forward = args.forward
    if up is None:
        print("fruitcluster: no up direction known for this scan: the views follow its "
              "principal axes (pass --up for an upright picture)", file=sys.stderr)
    title = f"{os.path.basename(args.scene)}: {len(det.centers)} detections"
    if gt is not None:
        from .evaluate import evaluate

        score = evaluate(det.centers, gt[0], gt[1])
        title += (f" / {len(gt[1])} fruits (TP {score.tp}, FP {score.fp}, FN {score.fn})")
    out = args.out
    from .io.atomic import atomic_write

    def draw(tmp: str) -> None:
        plot_detections(cloud.xyz, rgb, det.centers, radii=getattr(det, "radii", None),
                        refined_centers=getattr(det, "refined_centers", None),
                        gt_centers=None if gt is None else gt[0], up=up, forward=forward,
                        title=title, out=tmp, dpi=args.dpi, max_points=args.max_points)

    try:
        atomic_write(out, draw)
    except OSError as exc:
        raise CliError(f"cannot write {out}: {exc.strerror or exc}") from None
    except ValueError as exc:  # e.g. an image format matplotlib does not know
        raise CliError(f"cannot write {out}: {exc}", EXIT_USAGE) from None
    print(f"wrote {out} ({len(det.centers)} detections)", file=sys.stderr)
    return EXIT_OK


def _ground_truth(scene: str, mode: str
                  ) -> Tuple[Optional[Tuple[np.ndarray, np.ndarray]], Any, Any]:
    """Ground truth (centres, radii), the up vector and the mean viewing direction of the
    cameras, from a scene's ``.gt.json`` side file (written by
    ``fruitcluster.scenes.save_scene``), if there is one and ``mode`` allows."""
    if mode == "none":
        return None, None, None
    p = Path(scene)
    side = (p.with_suffix(".gt.json") if p.suffix.lower() == ".ply"
            else p.with_name(p.name + ".gt.json"))
    if not side.is_file():
        if mode == "require":
            raise CliError(f"{scene}: no ground-truth file {side}")
        return None, None, None
    try:
        from .scenes import load_scene

        sc = load_scene(p, side)
    except Exception as exc:  # a broken side file must not stop the picture
        if mode == "require":
            raise CliError(f"{side}: {exc}") from None
        print(f"fruitcluster: ignoring {side}: {' '.join(str(exc).split())}", file=sys.stderr)
        return None, None, None
    forward = None
    cams = np.asarray(sc.cameras, dtype=np.float64).reshape(-1, 4, 4)
    if cams.shape[0]:
        # camera poses in the scene's own frame (scenes.to_frame moves them along), z forward
        forward = cams[:, :3, 2].mean(axis=0)
    return (np.asarray(sc.gt_centers), np.asarray(sc.gt_radii)), np.asarray(sc.up), forward


# ---------------------------------------------------------------------------------- demo


def _cmd_convert(args: argparse.Namespace) -> int:
    from .io import CloudReadError, read_cloud, write_cloud

    try:
        cloud = read_cloud(args.source)
    except CloudReadError as exc:
        raise CliError(str(exc)) from None
    except ImportError as exc:
        raise CliError(f"cannot read {args.source}: {exc}", EXIT_MISSING_DEPENDENCY) from None
    try:
        write_cloud(args.target, cloud.xyz, cloud.rgb, binary=not args.ascii)
    except ImportError as exc:
        raise CliError(f"cannot write {args.target}: {exc}", EXIT_MISSING_DEPENDENCY) from None
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        raise CliError(msg if msg.startswith("cannot write") else
                       f"cannot write {args.target}: {msg}") from None
    except OSError as exc:
        raise CliError(f"cannot write {args.target}: {exc.strerror or exc}") from None
    colour = "with colour" if cloud.rgb is not None else "without colour"
    print(f"wrote {args.target} ({len(cloud)} points, {colour})", file=sys.stderr)
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from .evaluate import evaluate
    from .pipeline import detect
    from .scenes import default_scene

    scene = default_scene()
    result = detect(scene.xyz, scene.rgb)
    score = evaluate(result.centers, scene.gt_centers, scene.gt_radii)
    print(f"scene: {scene.xyz.shape[0]} points, {len(scene.gt_radii)} target fruits "
          "(embedded default scene)")
    print(_centers_csv(result.centers), end="")
    print(
        f"detections: {len(result)}  TP {score.tp}  FP {score.fp}  FN {score.fn}  "
        f"TPR {100 * score.tpr:.2f} %  FPR {100 * score.fpr:.2f} %  F1 {score.f1:.3f}"
    )
    return EXIT_OK


# ---------------------------------------------------------------------------------- parser


def _para(text: str) -> str:
    return textwrap.fill(text, width=78)


def _exit_text() -> str:
    lines = ["exit status:"]
    for code, text in EXIT_CODES.items():
        wrapped = textwrap.wrap(text, width=70)
        lines.append(f"  {code:<4} {wrapped[0]}")
        lines.extend(f"       {more}" for more in wrapped[1:])
    return "\n".join(lines)


def _add_detect_options(p: argparse.ArgumentParser) -> None:
    from .clustering import DEFAULT_T_MIN

    g = p.add_argument_group("detection parameters (lengths in metres; defaults as in "
                             "fruitcluster.detect)")
    s = argparse.SUPPRESS
    g.add_argument("--delta", type=float, default=s,
                   help="colour filter: keep points with R - G > DELTA, 0..255 scale (default 30)")
    g.add_argument("--voxel-size", dest="voxel_size", type=_parse_optional_float, default=s,
                   metavar="M", help="voxel down-sampling of the fruit points, 'none' to skip "
                                     "(default 0.004)")
    g.add_argument("--k", type=int, default=s, help="neighbours for outlier removal (default 16)")
    g.add_argument("--alpha", type=_parse_optional_float, default=s,
                   help="outlier band mu +- ALPHA sigma, 'none' to skip (default 0.6)")
    g.add_argument("--one-sided", action="store_true",
                   help="drop only far outliers (the PCL / Open3D rule) instead of both tails")
    g.add_argument("--ra", type=_parse_radius, default=s, metavar="M[,M,M]",
                   help="density radius, about the fruit radius (default 0.02)")
    g.add_argument("--rb", type=_parse_radius, default=s, metavar="M[,M,M]",
                   help="subtraction radius (default 1.5 ra)")
    g.add_argument("--t-min", dest="t_min", type=float, default=s,
                   help="stop when a candidate's density over the last centre's is <= T_MIN "
                        f"(default {DEFAULT_T_MIN:g})")
    g.add_argument("--r", type=float, default=s, metavar="M",
                   help="minimum distance between two fruit centres (default 0.04)")
    g.add_argument("--cutoff", type=_parse_optional_float, default=s,
                   help="density truncation in units of ra, 'none' for exact (default 1.0)")
    g.add_argument("--drop-invalid", action="store_true",
                   help="drop points with NaN/inf coordinates instead of failing")
    g.add_argument("--no-refine", dest="no_refine", action="store_true",
                   help="report the paper's cluster centres as published, without merging "
                        "centres per fruit and fitting a sphere to each")
    g.add_argument("--min-redness", dest="min_redness", type=float, default=s,
                   help="refinement: drop fruit whose mean R - G is below this (default 60)")
    g.add_argument("--r-min", dest="r_min", type=float, default=s, metavar="M",
                   help="refinement: smallest fitted fruit radius kept (default 0.015)")
    g.add_argument("--r-max", dest="r_max", type=float, default=s, metavar="M",
                   help="refinement: largest fitted fruit radius kept (default 0.075)")
    g.add_argument("--method", choices=["subtractive", "ransac"], default=s,
                   help="subtractive clustering (the paper's method, default) or the RANSAC "
                        "sphere-fitting baseline")
    g.add_argument("--seed", type=int, default=s, help="seed of the RANSAC baseline")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``fruitcluster`` command."""
    from .io import FORMATS

    formats = ", ".join(sorted(FORMATS))
    parser = argparse.ArgumentParser(
        prog="fruitcluster",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            "Find and count fruit (sweet peppers) in coloured 3D point clouds: colour filter, "
            "outlier removal and subtractive clustering (Zhao et al., IJABE 2020). "
            "Coordinates are metres. 'fruitcluster COMMAND --help' describes each command.",
            width=78),
        epilog="examples:\n"
               "  fruitcluster detect scan.ply                 # x,y,z rows on stdout\n"
               "  fruitcluster detect scan.ply --out centers.csv\n"
               "  fruitcluster detect scans/ --json --out all.json --progress\n"
               "  fruitcluster plot scan.ply --out fig.png\n"
               "  fruitcluster convert scan.pcd scan.ply\n"
               "  fruitcluster demo\n\n" + _exit_text(),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "detect", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="detect fruit in one or more scans and print the centres",
        description=_para("Detect fruit in point-cloud files and print one row per fruit centre. "
                    "With one file: CSV with header x,y,z. With several files or a folder: CSV "
                    "with header file,x,y,z, the files detected in parallel. --json gives, per "
                    "scan, the centres (plus refined centres and radii when the pipeline "
                    f"estimates them), per-stage point counts and timings. Formats: {formats} "
                    "(LAS/LAZ need the 'las' extra). Every file needs colour (red/green/blue)."),
        epilog=_exit_text())
    p.add_argument("inputs", nargs="+", metavar="SCAN",
                   help="point-cloud file(s) or folder(s) of them (from folders: "
                        f"{' '.join(FOLDER_EXTENSIONS)})")
    p.add_argument("--out", metavar="PATH", help="write here instead of stdout (atomically)")
    p.add_argument("--json", action="store_true", help="JSON output instead of CSV")
    p.add_argument("--recursive", action="store_true", help="look into sub-folders too")
    p.add_argument("--jobs", "-j", type=int, default=None, metavar="N",
                   help="files detected at once (default: min(4, CPUs))")
    p.add_argument("--keep-going", action="store_true",
                   help="skip files that fail (reported on stderr, exit status 3)")
    prog = p.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="show a progress bar on stderr (default: for several files on a "
                           "terminal)")
    prog.add_argument("--no-progress", dest="progress", action="store_false",
                      help="never show a progress bar")
    _add_detect_options(p)
    p.set_defaults(handler=_cmd_detect)

    q = sub.add_parser(
        "plot", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="draw front and top views of a scan with its detections (needs matplotlib)",
        description=_para("Detect fruit in SCAN and draw two views (front and top) with every point "
                    "in its colour and the detections as crosses. A scene saved by "
                    "fruitcluster.scenes.save_scene has a .gt.json side file: its fruits are "
                    "drawn as squares, the score goes into the title and its up direction is "
                    "used. Other scans have no known up: the views follow the principal axes "
                    "unless --up is given."),
        epilog=_exit_text())
    q.add_argument("scene", metavar="SCAN", help="point-cloud file")
    q.add_argument("--out", required=True, metavar="FIG.png", help="image to write")
    q.add_argument("--up", choices=["x", "y", "z", "-x", "-y", "-z"], default=None,
                   help="the vertical axis of the scan (camera frames: -y)")
    q.add_argument("--forward", choices=["x", "y", "z", "-x", "-y", "-z"], default=None,
                   help="the viewing direction of the scanner (camera frames: z)")
    q.add_argument("--gt", choices=["auto", "none", "require"], default="auto",
                   help="use the scene's .gt.json ground truth if present / never / must")
    q.add_argument("--dpi", type=int, default=150, help="resolution of the image")
    q.add_argument("--max-points", type=int, default=200_000, metavar="N",
                   help="draw at most N points (a fixed random subset)")
    _add_detect_options(q)
    q.set_defaults(handler=_cmd_plot)

    c = sub.add_parser(
        "convert", help="convert a point cloud between formats (by extension)",
        description=_para("Read SOURCE and write its points and colours to TARGET, the formats "
                          f"chosen by the extensions ({formats}). Other per-point properties "
                          "are not carried over."),
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_exit_text())
    c.add_argument("source", metavar="SOURCE", help="point-cloud file to read")
    c.add_argument("target", metavar="TARGET", help="point-cloud file to write (atomically)")
    c.add_argument("--ascii", action="store_true", help="ASCII PLY / PCD instead of binary")
    c.set_defaults(handler=_cmd_convert)

    d = sub.add_parser("demo", help="run the pipeline on the embedded synthetic scene and "
                                    "score it",
                       description="Generate the embedded synthetic sweet-pepper scene, detect "
                                   "the fruit and score the detections with the paper's rule.")
    d.set_defaults(handler=_cmd_demo)

    if importlib.util.find_spec(f"{__package__}.report") is not None:
        # the evaluate / report verbs live in fruitcluster.report
        importlib.import_module(f"{__package__}.report").add_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Optional[Callable[[argparse.Namespace], int]] = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return EXIT_USAGE
    if getattr(args, "jobs", None) is not None and args.jobs < 1:
        parser.error("--jobs must be at least 1")
    try:
        return int(handler(args))
    except CliError as exc:
        print(f"fruitcluster: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print("fruitcluster: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader of stdout went away (e.g. `| head`): not an error of ours
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115
        except OSError:
            pass
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
