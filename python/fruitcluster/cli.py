"""The ``fruitcluster`` command line.

Exit status: 0 on success, 1 when an input file is missing or malformed (one line on
stderr, no partial output file), 2 for a usage error.
"""

from __future__ import annotations

import argparse
import io as _stdio
import os
import sys
import tempfile
from collections.abc import Sequence
from typing import Optional

import numpy as np


def _centers_csv(centers: np.ndarray) -> str:
    buf = _stdio.StringIO()
    buf.write("x,y,z\n")
    for x, y, z in np.asarray(centers, dtype=np.float64).reshape(-1, 3):
        buf.write(f"{x:.6f},{y:.6f},{z:.6f}\n")
    return buf.getvalue()


def _write_atomic(path: str, text: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".fruitcluster-", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _cmd_detect(args: argparse.Namespace) -> int:
    from .io import CloudReadError, read_cloud
    from .pipeline import detect

    try:
        cloud = read_cloud(args.scene)
        rgb = cloud.require_rgb()
    except CloudReadError as exc:
        print(f"fruitcluster: {exc}", file=sys.stderr)
        return 1
    try:
        result = detect(cloud.xyz, rgb)
    except ValueError as exc:
        print(f"fruitcluster: {args.scene}: {exc}", file=sys.stderr)
        return 1
    text = _centers_csv(result.centers)
    if args.out:
        _write_atomic(args.out, text)
    else:
        sys.stdout.write(text)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .evaluate import evaluate
    from .pipeline import detect
    from .scenes import default_scene

    scene = default_scene()
    result = detect(scene.xyz, scene.rgb)
    score = evaluate(result.centers, scene.gt_centers, scene.gt_radii)
    print(f"scene: {scene.xyz.shape[0]} points, {len(scene.gt_radii)} target fruits (embedded default scene)")
    print(_centers_csv(result.centers), end="")
    print(
        f"detections: {len(result)}  TP {score.tp}  FP {score.fp}  FN {score.fn}  "
        f"TPR {100 * score.tpr:.2f} %  FPR {100 * score.fpr:.2f} %  F1 {score.f1:.3f}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fruitcluster",
        description="Find and count fruit in coloured 3D point clouds (subtractive clustering, Zhao et al. 2020).",
        epilog="Exit status: 0 success, 1 missing or malformed input file, 2 usage error.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("detect", help="detect fruit in a PLY scan and print the centres as x,y,z CSV")
    p.add_argument("scene", help="point cloud file (PLY with x/y/z and red/green/blue)")
    p.add_argument("--out", help="write the CSV here instead of stdout")
    p.set_defaults(handler=_cmd_detect)
    d = sub.add_parser("demo", help="run the whole pipeline on the embedded synthetic scene and score it")
    d.set_defaults(handler=_cmd_demo)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    return int(args.handler(args))


if __name__ == "__main__":
    sys.exit(main())
