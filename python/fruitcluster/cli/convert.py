"""``fruitcluster convert``: a point cloud from one file format to another."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ._common import EXIT_MISSING_DEPENDENCY, EXIT_OK, CliError, _exit_text, _para, formats_text



def _cmd_convert(args: argparse.Namespace) -> int:
    from ..io import CloudReadError, read_cloud, write_cloud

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



def add_parser(sub: Any) -> None:
    """Register the ``convert`` verb."""
    formats = formats_text()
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
