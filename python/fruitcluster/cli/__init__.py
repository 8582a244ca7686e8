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
from typing import Callable, Optional, Sequence

from . import convert, detect, plot, scenes
from ._common import (EXIT_CODES, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_PARTIAL,
                      EXIT_USAGE, CliError, _centers_csv, _exit_text)
from .detect import FOLDER_EXTENSIONS, ScanResult
from .plot import _ground_truth

__all__ = ["EXIT_CODES", "EXIT_INPUT", "EXIT_INTERRUPTED", "EXIT_MISSING_DEPENDENCY", "EXIT_OK", "EXIT_PARTIAL",
           "EXIT_USAGE", "FOLDER_EXTENSIONS", "CliError", "ScanResult", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``fruitcluster`` command."""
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

    for module in (detect, plot, convert, scenes):
        module.add_parser(sub)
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
