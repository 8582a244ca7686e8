"""``fruitcluster tune``: search detect()'s parameters on your own labelled scans
(:func:`fruitcluster.tuning.grid_search`), and the labelled-scan side of ``fruitcluster
evaluate``."""

from __future__ import annotations

import argparse
import sys
from typing import Any, Dict, List, Sequence

from ..io import CloudReadError
from ._common import (EXIT_OK, EXIT_USAGE, CliError, _add_detect_options, _detect_params, _dump_json, _emit,
                      _exit_text, _para)


def load_scans(inputs: Sequence[str], args: argparse.Namespace) -> List[Any]:
    """The labelled scans of the command line (one line on stderr and exit 1 when one fails)."""
    from ..tuning import load_labelled_scans

    try:
        return load_labelled_scans(inputs, recursive=getattr(args, "recursive", False),
                                   field=getattr(args, "gt_field", None),
                                   background=getattr(args, "background", None))
    except CloudReadError as exc:
        raise CliError(str(exc)) from None
    except ImportError as exc:
        from ._common import EXIT_MISSING_DEPENDENCY

        raise CliError(str(exc), EXIT_MISSING_DEPENDENCY) from None


def _fixed_params(args: argparse.Namespace) -> Dict[str, Any]:
    from ..params import DetectParams

    params = _detect_params(args)
    try:
        DetectParams.from_kwargs(**params)
    except (ValueError, TypeError) as exc:
        raise CliError(f"bad detection option: {exc}", EXIT_USAGE) from None
    return params


def evaluate_labelled(args: argparse.Namespace) -> int:
    """``fruitcluster evaluate SCANS...`` on scans with ground truth in the minimal format."""
    from ..tuning import evaluate_scans

    from ..report import METHODS

    scans = load_scans(args.scenes, args)
    params = {**METHODS[getattr(args, "method", "refined")], **_legacy_options(args)}
    try:
        total, per = evaluate_scans(scans, params, tolerance=args.tolerance)
    except (ValueError, TypeError) as exc:
        raise CliError(str(exc)) from None
    if args.json:
        doc = {"format": "fruitcluster-evaluate/1", "params": params,
               "total": total.as_dict(),
               "scans": [{"scan": s.name, "ground_truth": s.truth.source, **sc.as_dict()}
                         for s, sc in zip(scans, per)]}
        sys.stdout.write(_dump_json(doc))
        return EXIT_OK
    for s, sc in zip(scans, per):
        print(f"{s.name}: fruits {sc.n_fruits}, TP {sc.tp}, FP {sc.fp}, FN {sc.fn}")
    t = total
    print(f"total: TP {t.tp}, FP {t.fp}, FN {t.fn}; TPR {t.tpr:.4f}, FPR {t.fpr:.4f}, FNR {t.fnr:.4f}; "
          f"precision {t.precision:.4f}, recall {t.recall:.4f}, F1 {t.f1:.4f}")
    return EXIT_OK


def _legacy_options(args: argparse.Namespace) -> Dict[str, Any]:
    """The evaluate verb's own --delta/--ra/... options (None when not given)."""
    return {k: getattr(args, k) for k in ("delta", "t_min", "ra", "voxel_size", "min_redness")
            if getattr(args, k, None) is not None}


def _cmd_tune(args: argparse.Namespace) -> int:
    from ..tuning import grid_search, parse_grid

    try:
        grid = parse_grid(args.grid) if args.grid else None
    except ValueError as exc:
        raise CliError(str(exc), EXIT_USAGE) from None
    scans = load_scans(args.scans, args)
    params = _fixed_params(args)
    bar = None
    if args.progress:
        from tqdm import tqdm

        bar = tqdm(unit="setting", desc="tune", file=sys.stderr, dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(1)

    try:
        result = grid_search(scans, grid, params=params, tolerance=args.tolerance, jobs=args.jobs,
                             progress=progress)
    except ValueError as exc:
        raise CliError(str(exc), EXIT_USAGE if "grid" in str(exc) else 1) from None
    finally:
        if bar is not None:
            bar.close()
    doc = result.to_json()
    if args.json:
        sys.stdout.write(_dump_json(doc))
    else:
        print(f"{len(scans)} scans, {result.score.n_fruits} fruits, {len(result.trials)} settings\n")
        print(result.to_markdown(args.top))
        best = ", ".join(f"{k}={v}" for k, v in result.best.items())
        print(f"\nbest: {best} (F1 {result.score.f1:.4f})")
    if args.out:
        _emit(_dump_json(doc), args.out)
        print(f"wrote {args.out}: use it with fruitcluster detect SCAN --params {args.out}",
              file=sys.stderr)
    return EXIT_OK


def add_ground_truth_options(p: argparse.ArgumentParser) -> None:
    """Options for ground truth given as per-point fruit ids."""
    p.add_argument("--gt-field", dest="gt_field", metavar="NAME",
                   help="per-point fruit id field of labelled clouds (default: the first of "
                        "fruit, fruit_id, label, instance)")
    p.add_argument("--background", type=int, metavar="ID",
                   help="a fruit id that means 'no fruit' besides negative ids (e.g. 0)")
    p.add_argument("--tolerance", type=float, default=0.01, metavar="M",
                   help="the counting rule's extra distance beyond a fruit's radius (default 0.01)")
    p.add_argument("--recursive", action="store_true", help="look into sub-folders too")


def add_parser(sub: Any) -> None:
    """Register the ``tune`` verb."""
    from ..tuning import DEFAULT_GRID

    default = " ".join(f"{k}={','.join(f'{v:g}' for v in vs)}" for k, vs in DEFAULT_GRID.items())
    p = sub.add_parser(
        "tune", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="choose detection parameters on your own labelled scans (grid search)",
        description=_para(
            "Try every combination of the --grid values on scans with ground truth (a "
            "NAME.gt.csv / NAME.gt.json beside each scan, a ground_truth.csv table with a scan "
            "column in its folder, or per-point fruit ids in the scan; see "
            "fruitcluster.groundtruth) and rank the settings by the F1 of the paper's counting "
            "rule summed over the scans (ties: closest to detect()'s defaults). Prints the best "
            "settings; --out writes them for fruitcluster detect --params. Detection options "
            f"fix a parameter for every trial. Default grid: {default}."),
        epilog=_exit_text())
    p.add_argument("scans", nargs="+", metavar="SCAN", help="labelled scans or folders of them")
    p.add_argument("--grid", action="append", metavar="NAME=V1,V2,...",
                   help="values to try for a detect() parameter (repeatable; e.g. delta=30,40,50 "
                        "ra=0.015,0.02; per-axis radii as 0.02:0.02:0.03; none/true/false)")
    p.add_argument("--out", metavar="TUNED.json",
                   help="write the best parameters and every trial as JSON (atomically)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--top", type=int, default=15, metavar="N", help="rows of the table (default 15)")
    p.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                   help="scans detected at once (default 1)")
    p.add_argument("--progress", action="store_true", help="progress bar on stderr")
    add_ground_truth_options(p)
    _add_detect_options(p)
    p.set_defaults(handler=_cmd_tune)
