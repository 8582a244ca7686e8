"""``fruitcluster detect SCAN --max-memory SIZE [--workers N | --scheduler ADDRESS]``: one scan of
any size, detected in spatial tiles (:func:`fruitcluster.tiling.detect_file`) so that the peak
resident memory of every process stays under SIZE."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, Dict

from ..params import DetectParams
from ._common import (EXIT_INPUT, EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_USAGE, CliError, _dump_json,
                      _emit, _jsonable)


def _size(text: str) -> int:
    from ..tiling import parse_size

    try:
        return parse_size(text)
    except (ValueError, TypeError):
        raise argparse.ArgumentTypeError(f"expected a size such as 512M or 4G (K/M/G = 2^10/2^20/"
                                         f"2^30 bytes), got {text!r}") from None


def add_options(p: argparse.ArgumentParser) -> None:
    """The options of tiled detection on the ``detect`` verb."""
    g = p.add_argument_group("scans larger than memory (one SCAN, detected in spatial tiles)")
    g.add_argument("--max-memory", dest="max_memory", type=_size, default=None, metavar="SIZE",
                   help="keep the peak resident memory of every process (this one and each "
                        "worker) under SIZE, e.g. 512M or 4G (K/M/G = 2^10/2^20/2^30 bytes)")
    w = g.add_mutually_exclusive_group()
    w.add_argument("--workers", type=int, default=None, metavar="N",
                   help="spread the tiles over a local Dask cluster of N worker processes "
                        "(needs the 'batch' extra)")
    w.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="spread the tiles over the Dask cluster at ADDRESS (tcp://host:8786); its "
                        "workers must see SCAN and --tmpdir")
    g.add_argument("--tmpdir", default=None, metavar="DIR",
                   help="where the temporary tile files go (default: the system's temporary "
                        "directory); removed at the end")
    g.add_argument("--margin", type=float, default=None, metavar="M",
                   help="overlap of the tiles on each side in metres (default: the fruit body's "
                        "reach, at least 0.25, plus the clustering reach: 0.31 with the sphere, "
                        "0.32 with the ellipsoid)")


def requested(args: argparse.Namespace) -> bool:
    """Whether the command line asks for tiled detection."""
    return any(getattr(args, name, None) is not None
               for name in ("max_memory", "workers", "scheduler"))


def run(args: argparse.Namespace, params: DetectParams) -> int:
    """Tiled detection of ``args.inputs[0]``; output as the in-memory verb writes it (CSV, or
    JSON with the peak memory per process and the tiles added to the scan)."""
    from ..io import CloudReadError
    from ..tiling import MemoryBudgetError, detect_file

    if args.max_memory is None:
        raise CliError("--workers and --scheduler need --max-memory SIZE", EXIT_USAGE)
    if args.workers is not None and args.workers < 1:
        raise CliError("--workers must be at least 1", EXIT_USAGE)
    if len(args.inputs) != 1 or os.path.isdir(args.inputs[0]):
        raise CliError("--max-memory detects one scan file at a time", EXIT_USAGE)
    if params.method != "subtractive":
        raise CliError("--max-memory runs the subtractive pipeline only (not --method ransac)",
                       EXIT_USAGE)
    path = args.inputs[0]
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    try:
        res = detect_file(path, max_memory=args.max_memory, workers=args.workers,
                          client=args.scheduler, progress=show, margin=args.margin,
                          tmpdir=args.tmpdir, **params.as_dict())
    except MemoryBudgetError as exc:
        raise CliError(f"{path}: {exc}", EXIT_USAGE) from None
    except CloudReadError as exc:
        raise CliError(str(exc)) from None
    except ImportError as exc:
        raise CliError(str(exc), EXIT_MISSING_DEPENDENCY) from None
    except MemoryError:
        raise CliError(f"{path}: not enough memory for the tiles (lower --max-memory to what "
                       f"the machine has free)") from None
    except (ValueError, TypeError) as exc:
        hint = " (on the command line: --drop-invalid)" if "drop_invalid" in str(exc) else ""
        raise CliError(f"{path}: {exc}{hint}") from None
    except OSError as exc:
        raise CliError(f"{path}: {exc.strerror or exc} (temporary tile files in "
                       f"{args.tmpdir or 'the temporary directory'})", EXIT_INPUT) from None
    except RuntimeError as exc:  # a Dask worker died
        raise CliError(f"{path}: {exc}", EXIT_INPUT) from None
    from .. import export

    scan = res.to_scan_result()
    if args.json:
        entry: Dict[str, Any] = scan.as_json()
        entry["peak_rss"] = dict(res.peak_rss)
        entry["tiles"] = res.tiles
        doc: Dict[str, Any] = {"format": "fruitcluster-detections/1", "units": "m",
                               "versions": export.versions(),
                               "params": _jsonable(res.params), "scans": [_jsonable(entry)]}
        text = _dump_json(doc)
    else:
        text = export.detections_csv([scan])  # the schema of the in-memory run
    _emit(text, args.out)
    return EXIT_OK
