"""What every verb of the command line shares: exit codes, the one-line error, output,
the detection options and their parsing."""

from __future__ import annotations

import argparse
import io as _stdio
import json
import math
import re
import sys
import textwrap
from typing import Any, Dict, Optional

import numpy as np

from ..params import DetectParams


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
    from ..io.atomic import atomic_write_text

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


def detect_params(args: argparse.Namespace) -> DetectParams:
    """The detection parameters of the command line, checked; a bad value is a usage error."""
    try:
        return DetectParams.from_kwargs(**_detect_params(args))
    except (ValueError, TypeError) as exc:
        raise CliError(f"bad detection option: {exc}", EXIT_USAGE) from None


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
    from ..clustering import DEFAULT_T_MIN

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


def formats_text() -> str:
    """The known point-cloud file extensions, for help texts."""
    from ..io import FORMATS

    return ", ".join(sorted(FORMATS))
