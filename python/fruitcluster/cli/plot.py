"""``fruitcluster plot``: front and top views of a scan with its detections (matplotlib)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, Optional, Tuple

import numpy as np

from ._common import (EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_USAGE, CliError, _add_detect_options, detect_params,
                      _exit_text, _para)


def _cmd_plot(args: argparse.Namespace) -> int:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise CliError("plot needs matplotlib: pip install 'fruitcluster[plot]'",
                       EXIT_MISSING_DEPENDENCY) from None
    from ..io import CloudReadError, read_cloud
    from ..pipeline import run_detect
    from ..plotting import plot_detections

    params = detect_params(args)
    try:
        cloud = read_cloud(args.scene)
        rgb = cloud.require_rgb()
    except CloudReadError as exc:
        raise CliError(str(exc)) from None
    try:
        det = run_detect(cloud.xyz, rgb, params)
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
        from ..evaluate import evaluate

        score = evaluate(det.centers, gt[0], gt[1])
        title += (f" / {len(gt[1])} fruits (TP {score.tp}, FP {score.fp}, FN {score.fn})")
    out = args.out
    from ..io.atomic import atomic_write

    def draw(tmp: str) -> None:
        plot_detections(cloud.xyz, rgb, det.centers, radii=det.radii,
                        refined_centers=det.refined_centers,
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
        from ..scenes import load_scene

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



def add_parser(sub: Any) -> None:
    """Register the ``plot`` verb."""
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
