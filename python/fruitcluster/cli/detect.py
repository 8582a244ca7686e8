"""``fruitcluster detect``: one row per detected fruit, for one scan, many, folders of them, or
the PointCloud2 messages of ROS bags."""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from .. import _cancel
from ..export import DETECTION_COLUMNS, SCAN_COLUMNS
from ..params import DetectParams
from ..scan import ScanError, ScanResult, scan_file
from . import tiled
from ._common import (EXIT_INPUT, EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_PARTIAL, EXIT_USAGE, CliError,
                      _add_detect_options, _detect_params, _dump_json, _emit, _exit_text, _para, check_out,
                      detect_params, formats_text)


def _cli_error(exc: ScanError) -> CliError:
    if exc.missing_dependency:
        return CliError(str(exc), EXIT_MISSING_DEPENDENCY)
    text = str(exc).replace("pass allow_large=True", "pass --allow-large")
    hint = " (on the command line: --drop-invalid)" if "drop_invalid" in text else ""
    return CliError(f"{text}{hint}")


def _detect_file(path: str, params: DetectParams, keep_labels: bool = False) -> ScanResult:
    """Read one file and run detect on it (:func:`fruitcluster.scan.scan_file`); raise CliError
    (one line) on any input problem."""
    try:
        return scan_file(path, params, keep_labels=keep_labels)
    except ScanError as exc:
        raise _cli_error(exc) from None


def _detect_bag(path: str, params: DetectParams, topics: Optional[Sequence[str]],
                keep_labels: bool, on_result: Callable[[ScanResult], None]) -> List[ScanResult]:
    """Every PointCloud2 message of a bag, detected in turn (:func:`fruitcluster.scan.scan_bag`)."""
    from ..scan import scan_bag

    out: List[ScanResult] = []
    try:
        for res in scan_bag(path, params, topics, keep_labels=keep_labels):
            on_result(res)
            out.append(res)
    except ScanError as exc:
        raise _cli_error(exc) from None
    return out


#: Extensions picked up from folders. ``.csv`` and ``.txt`` are readable when named
#: explicitly, but a folder of scans often holds result tables with those extensions.
FOLDER_EXTENSIONS = (".las", ".laz", ".npz", ".pcd", ".ply", ".xyz", ".xyzrgb")


def _expand_inputs(inputs: Sequence[str], recursive: bool) -> List[str]:
    """Files as given (ROS bags, a ROS 2 bag folder included), folders replaced by the
    point-cloud files inside them (sorted)."""
    from ..ros import is_bag

    files: List[str] = []
    for item in inputs:
        if is_bag(item):
            files.append(item)
        elif os.path.isdir(item):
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


def _run_many(files: Sequence[str], params: DetectParams, jobs: int, keep_going: bool,
              show_progress: bool, *, topics: Optional[Sequence[str]] = None,
              on_result: Optional[Callable[[ScanResult], None]] = None
              ) -> Tuple[List[ScanResult], List[str]]:
    """Detect in every input (in parallel threads: the Rust kernels release the GIL); a bag
    gives one result per PointCloud2 message, in time order.

    Returns (results in input order, with a :meth:`ScanResult.failed` record for each input
    that failed when ``keep_going``; one error line per failed input). Without keep_going the
    first failure (in input order) raises CliError. ``on_result(result)`` is called for each
    result as it is made (in a worker thread); with it the results keep their points and
    labels (``keep_labels``) for it to use.
    """
    from ..ros import is_bag

    keep = on_result is not None

    def hook(res: ScanResult) -> None:
        if on_result is not None:
            on_result(res)

    def one(path: str) -> List[ScanResult]:
        if is_bag(path):
            return _detect_bag(path, params, topics, keep, hook)
        res = _detect_file(path, params, keep_labels=keep)
        hook(res)
        return [res]

    results: List[Optional[List[ScanResult]]] = [None] * len(files)
    errors: Dict[int, CliError] = {}
    bar = _progress(len(files), show_progress)
    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    try:
        futures = {pool.submit(one, f): i for i, f in enumerate(files)}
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
        # Ctrl-C (or a failure): the kernels in the worker threads stop at their next check
        # (fruitcluster._cancel), so waiting for the threads is short
        _cancel.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    pool.shutdown(wait=True)
    if errors and not keep_going:
        raise errors[min(errors)]
    flat: List[ScanResult] = []
    for i, res in enumerate(results):
        if res is not None:
            flat.extend(res)
        elif i in errors:
            flat.append(ScanResult.failed(files[i], str(errors[i])))
    return flat, [str(errors[i]) for i in sorted(errors)]


def _labels_path(template: str, index: int, total: int) -> str:
    """Where the labelled cloud of scan ``index`` goes: ``template`` itself for one scan;
    ``STEM-0000.EXT``, ``STEM-0001.EXT`` ... (in output order) for several."""
    if total <= 1:
        return template
    p = Path(template)
    return str(p.with_name(f"{p.stem}-{index:04d}{p.suffix}"))


def load_params_file(path: str) -> Dict[str, Any]:
    """detect() keywords from a JSON file: the ``params`` of ``fruitcluster tune --out`` or of
    ``fruitcluster detect --json`` output, or a flat object of them."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CliError(f"--params {path}: no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CliError(f"--params {path}: not a JSON file ({' '.join(str(exc).split())})") from None
    params = doc.get("params", doc) if isinstance(doc, dict) else None
    if not isinstance(params, dict):
        raise CliError(f"--params {path}: expected a JSON object of detect() parameters")
    from ..tuning import detect_defaults

    unknown = sorted(set(params) - set(detect_defaults()))
    if unknown:
        raise CliError(f"--params {path}: unknown detect() parameter {', '.join(unknown)}",
                       EXIT_USAGE)
    return {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}


def _params_of(args: argparse.Namespace) -> DetectParams:
    """--params FILE, then the options given on the command line (which win), checked."""
    if not getattr(args, "params", None):
        return detect_params(args)
    merged = {**load_params_file(args.params), **_detect_params(args)}
    try:
        return DetectParams.from_kwargs(**merged)
    except (ValueError, TypeError) as exc:
        raise CliError(f"bad detection option: {exc}", EXIT_USAGE) from None


_LABEL_EXTENSIONS = (".ply", ".pcd", ".las", ".laz", ".npz")


def _ros_doc(results: Sequence[ScanResult]) -> Dict[str, Any]:
    """Per scan, PoseArray- and MarkerArray-shaped objects (:mod:`fruitcluster.ros`)."""
    from ..ros import marker_array, pose_array

    msgs = []
    for res in results:
        frame, stamp = res.frame_id, res.stamp or 0
        msgs.append({"scan": res.scan,
                     "pose_array": pose_array(res.centers, frame_id=frame, stamp=stamp),
                     "marker_array": marker_array(res.centers, res.radii, frame_id=frame,
                                                  stamp=stamp)})
    return {"format": "fruitcluster-ros/1", "messages": msgs}


def _cmd_detect(args: argparse.Namespace) -> int:
    from .. import export

    params = _params_of(args)
    if tiled.requested(args):  # --max-memory: one scan of any size, in tiles
        return tiled.run(args, params)
    if args.labels and Path(args.labels).suffix.lower() not in _LABEL_EXTENSIONS:
        raise CliError(f"--labels {args.labels}: the labelled cloud must be "
                       f"{' / '.join(_LABEL_EXTENSIONS)}", EXIT_USAGE)
    files = _expand_inputs(args.inputs, args.recursive)
    check_out(args.out, files)
    jobs = args.jobs if args.jobs is not None else min(4, os.cpu_count() or 1, len(files))
    show = args.progress if args.progress is not None else (len(files) > 1 and sys.stderr.isatty())
    results, errors = _run_many(files, params, jobs, args.keep_going, show,
                                topics=args.topic or None,
                                on_result=(lambda res: None) if args.labels else None)
    for line in errors:
        print(f"fruitcluster: {line}", file=sys.stderr)
    ok = [r for r in results if not r.error]
    if not ok:
        return EXIT_INPUT  # everything failed: nothing is written
    if args.json:
        text = _dump_json(export.detections_json(results, params.as_dict(), errors))
    else:
        text = export.detections_csv(results)
    if args.labels:
        # every input has been read when the first file is written: an input error leaves
        # no output at all (each file is written atomically)
        for i, res in enumerate(ok):
            target = _labels_path(args.labels, i, len(ok))
            assert res.cloud is not None and res.labels is not None
            try:
                export.write_labelled_cloud(target, res.cloud.xyz, res.cloud.rgb, res.labels)
            except ImportError as exc:
                raise CliError(f"cannot write {target}: {exc}", EXIT_MISSING_DEPENDENCY) from None
            except (OSError, ValueError, TypeError) as exc:
                raise CliError(f"cannot write {target}: "
                               f"{getattr(exc, 'strerror', None) or exc}") from None
            res.cloud, res.labels = None, None
    if args.scans:
        _emit(export.scans_csv(results), args.scans)
    if args.ros:
        _emit(_dump_json(_ros_doc(ok)), args.ros)
    _emit(text, args.out)
    return EXIT_PARTIAL if errors else EXIT_OK


def add_parser(sub: Any) -> None:
    """Register the ``detect`` verb on an argparse subparsers object."""
    formats = formats_text()
    p = sub.add_parser(
        "detect", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="detect fruit in one or more scans and print the centres",
        description=_para("Detect fruit in point-cloud files and print one row per fruit. The "
                    "CSV has the same columns for one scan or many: "
                    f"{','.join(DETECTION_COLUMNS)} (x,y,z the fruit centre, metres; a cell is "
                    "empty where the value is not known). Several inputs are detected in "
                    "parallel. --json gives, per scan, the centres and the whole fruit model, "
                    "point counts and timings, with the versions and every resolved parameter. "
                    f"Formats: {formats} (LAS/LAZ need the 'las' extra) and ROS bags (.bag, "
                    ".db3, .mcap, a ROS 2 bag folder; the 'ros' extra), one scan per "
                    "PointCloud2 message. Every scan needs colour."),
        epilog=_exit_text())
    p.add_argument("inputs", nargs="+", metavar="SCAN",
                   help="point-cloud file(s), folder(s) of them (from folders: "
                        f"{' '.join(FOLDER_EXTENSIONS)}) or ROS bags")
    p.add_argument("--out", metavar="PATH", help="write here instead of stdout (atomically; '-' is "
                                                 "stdout; an input is refused)")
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
    p.add_argument("--params", metavar="PARAMS.json",
                   help="detection parameters from a JSON file (the output of fruitcluster tune "
                        "--out, or of detect --json); options given on the command line win")
    o = p.add_argument_group("more outputs")
    o.add_argument("--scans", metavar="SCANS.csv",
                   help="also write one row per scan (" + ",".join(SCAN_COLUMNS) + "); scans "
                        "without fruit and failed ones (--keep-going) have their row too")
    o.add_argument("--labels", metavar="OUT.ply",
                   help="also write each scan's points with a per-point fruit id, -1 for none "
                        "(PLY int property / PCD field 'fruit'; LAS/LAZ extra dimension 'fruit' "
                        "and classification 64 on fruit points; NPZ array 'fruit'); several scans "
                        "go to OUT-0000.ply, OUT-0001.ply, ... in output order")
    o.add_argument("--ros", metavar="ROS.json",
                   help="also write, per scan, the detections as geometry_msgs/PoseArray- and "
                        "visualization_msgs/MarkerArray-shaped JSON (with the message's frame id "
                        "and stamp)")
    r = p.add_argument_group("ROS bags (the 'ros' extra: rosbags, no ROS installation)")
    r.add_argument("--topic", action="append", metavar="TOPIC",
                   help="the sensor_msgs/PointCloud2 topic to read from bags (repeatable; "
                        "default: every PointCloud2 topic); each message is one scan")
    tiled.add_options(p)
    _add_detect_options(p)
    p.set_defaults(handler=_cmd_detect)
