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
import os
import sys
import textwrap
import traceback
from typing import Callable, NoReturn, Optional, Sequence

from .. import _cancel
from . import convert, detect, plot, scenes, tune
from ._common import (EXIT_CODES, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_PARTIAL,
                      EXIT_USAGE, CliError, _centers_csv, _exit_text)
from .detect import FOLDER_EXTENSIONS, ScanResult
from .plot import _ground_truth

__all__ = ["EXIT_CODES", "EXIT_INPUT", "EXIT_INTERRUPTED", "EXIT_MISSING_DEPENDENCY", "EXIT_OK", "EXIT_PARTIAL",
           "EXIT_USAGE", "FOLDER_EXTENSIONS", "CliError", "ScanResult", "build_parser", "main"]


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (``fruitcluster VERB: error: ...``), exit 2."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(str(message).split())
        self.exit(EXIT_USAGE, f"{self.prog}: error: {text} (usage: {self.prog} --help)\n")


def _version_text() -> str:
    import numpy as np

    from .._native import __version__

    return f"fruitcluster {__version__} (numpy {np.__version__}, python {sys.version.split()[0]})"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``fruitcluster`` command."""
    parser = _Parser(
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
               "  fruitcluster detect run.bag --topic /camera/points --out fruit.csv --labels fruit.ply\n"
               "  fruitcluster tune my_scans/ --out tuned.json\n"
               "  fruitcluster demo\n\n" + _exit_text(),
    )
    parser.add_argument("--debug", action="store_true",
                        help="show the Python traceback of an unexpected error (otherwise one line)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    parser.add_argument("--version", action="version", version=_version_text(),
                        help="print the versions of fruitcluster and NumPy and exit")
    for module in (detect, plot, convert, scenes, tune):
        module.add_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit status.

    Every failure is one line on stderr (``--debug`` adds the traceback of an unexpected one);
    Ctrl-C cancels the work in every thread (:mod:`fruitcluster._cancel`) and exits 130 without
    writing output.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Optional[Callable[[argparse.Namespace], int]] = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return EXIT_USAGE
    if getattr(args, "jobs", None) is not None and args.jobs < 1:
        parser.error("--jobs must be at least 1")
    try:
        with _cancel.sigint_cancels():
            return int(handler(args))
    except CliError as exc:
        if args.debug:
            traceback.print_exc()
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
    except MemoryError:
        if args.debug:
            raise
        print(f"fruitcluster: {args.command}: not enough memory", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:
        if args.debug:
            raise
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"fruitcluster: {args.command}:{where} {exc.strerror or exc}", file=sys.stderr)
        return EXIT_INPUT
    except (ValueError, TypeError) as exc:
        if args.debug:
            raise
        text = " ".join(str(exc).split())[:300]
        print(f"fruitcluster: {args.command}: {text}", file=sys.stderr)
        return EXIT_INPUT
    except Exception as exc:
        if args.debug:
            raise
        text = " ".join(str(exc).split())[:200]
        print(f"fruitcluster: {args.command}: unexpected {type(exc).__name__}: {text} "
              "(--debug shows the traceback)", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
