"""``fruitcluster detect``: one row per detected fruit, for one scan, many, or folders of them."""

from __future__ import annotations

import argparse
import io as _stdio
import os
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..params import DetectParams
from ..scan import ScanError, ScanResult, scan_file
from . import tiled
from ._common import (EXIT_INPUT, EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_PARTIAL, CliError, _add_detect_options,
                      _centers_csv, _dump_json, _emit, _exit_text, _jsonable, _para, detect_params, formats_text)


def _detect_file(path: str, params: DetectParams) -> ScanResult:
    """Read one file and run detect on it (:func:`fruitcluster.scan.scan_file`); raise CliError
    (one line) on any input problem."""
    try:
        return scan_file(path, params)
    except ScanError as exc:
        if exc.missing_dependency:
            raise CliError(str(exc), EXIT_MISSING_DEPENDENCY) from None
        hint = " (on the command line: --drop-invalid)" if "drop_invalid" in str(exc) else ""
        raise CliError(f"{exc}{hint}") from None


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


def _run_many(files: Sequence[str], params: DetectParams, jobs: int, keep_going: bool,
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


def _cmd_detect(args: argparse.Namespace) -> int:
    params = detect_params(args)
    if tiled.requested(args):  # --max-memory: one scan of any size, in tiles
        return tiled.run(args, params)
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
        used = results[0].params if results else params.as_dict()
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



def add_parser(sub: Any) -> None:
    """Register the ``detect`` verb on an argparse subparsers object."""
    formats = formats_text()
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
    tiled.add_options(p)
    _add_detect_options(p)
    p.set_defaults(handler=_cmd_detect)
