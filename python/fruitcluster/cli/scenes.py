"""The verbs on synthetic scenes: ``demo`` (the embedded scene end to end), ``evaluate`` and
``report`` (the paper's Tables 1-2, see :mod:`fruitcluster.report`), ``scene`` (write a seeded
synthetic scan with its ground truth)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ..evaluate import evaluate
from ..params import DetectParams
from ..pipeline import detect
from ..report import METHODS, run_report, write_figure
from ..scenes import VALIDATION_SEEDS, Scene, default_scene, load_scene, make_scene, save_scene
from ._common import EXIT_MISSING_DEPENDENCY, EXIT_OK, EXIT_USAGE, CliError, _centers_csv, float_in, int_in


def _cmd_demo(args: argparse.Namespace) -> int:
    scene = default_scene()
    result = detect(scene.xyz, scene.rgb)
    score = evaluate(result.centers, scene.gt_centers, scene.gt_radii)
    print(f"scene: {scene.xyz.shape[0]} points, {len(scene.gt_radii)} target fruits "
          "(embedded default scene)")
    print(_centers_csv(result.centers), end="")
    print(
        f"detections: {len(result)}  TP {score.tp}  FP {score.fp}  FN {score.fn}  "
        f"TPR {100 * score.tpr:.2f} %  FPR {100 * score.fpr:.2f} %  F1 {score.f1:.3f}"
    )
    return EXIT_OK


def _scenes_from_args(args: argparse.Namespace) -> tuple[list[Scene], list[str]]:
    if args.scenes:
        out, names = [], []
        for p in args.scenes:
            try:
                out.append(load_scene(p))
            except (OSError, ValueError, KeyError) as exc:
                raise CliError(f"cannot read scene {p}: {exc}") from None
            names.append(Path(p).name)
        return out, names
    try:
        seeds = [int(x) for x in str(args.seeds).split(",") if x.strip()]
    except ValueError:
        raise CliError(f"--seeds: expected comma-separated integers, got {args.seeds!r}", EXIT_USAGE) from None
    if not seeds:
        raise CliError("--seeds: expected at least one seed", EXIT_USAGE)
    return [make_scene(seed=s, frame=args.frame) for s in seeds], [f"seed {s}" for s in seeds]


def _detect_params(args: argparse.Namespace) -> DetectParams:
    """detect()'s parameters with the options given on the command line (a bad value raises
    ValueError naming it, before any scene is made)."""
    kw: dict[str, Any] = {}
    for name in ("delta", "t_min", "ra", "voxel_size", "min_redness"):
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    return DetectParams.from_kwargs(**kw)


def _is_saved_scene(path: str) -> bool:
    """A scan saved by save_scene: a file whose ground truth is a scene .gt.json."""
    from ..groundtruth import find_ground_truth

    gt = find_ground_truth(path) if Path(path).is_file() else None
    if gt is None or gt.suffix.lower() != ".json":
        return False
    try:
        head = gt.read_text(encoding="utf-8")[:200]
    except (OSError, UnicodeDecodeError):
        return False
    return "fruitcluster-scene-gt" in head


def _cmd_evaluate(args: argparse.Namespace) -> int:
    if args.scenes and not all(_is_saved_scene(p) for p in args.scenes):
        # scans with ground truth in the minimal format (fruitcluster.groundtruth)
        from .tune import evaluate_labelled

        return evaluate_labelled(args)
    params = _detect_params(args)
    scenes, names = _scenes_from_args(args)
    rep = run_report(scenes, params, methods=[args.method], names=names)
    res = rep.results[args.method]
    if args.json:
        print(json.dumps(rep.to_json(), indent=2, default=float))
        return 0
    for r in res.rows:
        print(f"{r.name}: fruits {r.fruits}, TP {r.tp}, FP {r.fp}, FN {r.fn}")
    t = res.total
    print(f"total: TP {t.tp}, FP {t.fp}, FN {t.fn}; TPR {t.tpr:.4f}, FPR {t.fpr:.4f}, FNR {t.fnr:.4f}; "
          f"precision {t.precision:.4f}, recall {t.recall:.4f}, F1 {t.f1:.4f}; "
          f"median centre error {1000 * res.median_error:.1f} mm")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    params = _detect_params(args)
    scenes, names = _scenes_from_args(args)
    methods = [m for m in ("refined", "paper", "ransac") if m not in (args.skip or [])]
    rep = run_report(scenes, params, methods=methods, names=names)
    print(json.dumps(rep.to_json(), indent=2, default=float) if args.json else rep.to_markdown())
    if args.figure:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CliError("--figure needs matplotlib: pip install 'fruitcluster[plot]'",
                           EXIT_MISSING_DEPENDENCY) from None
        write_figure(scenes[0], args.figure, params)
        print(f"wrote {args.figure}", file=sys.stderr)
    return 0


def _cmd_scene(args: argparse.Namespace) -> int:
    sc = make_scene(seed=args.seed, n_plants=args.plants, frame=args.frame, resolution=args.resolution,
                    voxel_size=args.voxel_size, progress=args.progress)
    try:
        ply, gt = save_scene(sc, args.out)
    except OSError as exc:
        raise CliError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    print(f"wrote {ply} ({len(sc)} points, {len(sc.fruits)} fruits, {len(sc.gt_centers)} targets) and {gt}",
          file=sys.stderr)
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenes", nargs="*", help="saved scenes (PLY with a .gt.json side file); "
                                             "default: generate the plants of --seeds")
    p.add_argument("--seeds", default=",".join(str(s) for s in VALIDATION_SEEDS),
                   help="comma-separated scene seeds to generate (default: the 5 validation plants)")
    p.add_argument("--frame", choices=("map", "camera"), default="map", help="frame of generated scenes")
    p.add_argument("--delta", type=float, help="colour threshold R - G (0..255)")
    p.add_argument("--t-min", dest="t_min", type=float, help="subtractive clustering ratio threshold")
    p.add_argument("--ra", type=float, help="density radius, metres")
    p.add_argument("--voxel-size", dest="voxel_size", type=float, help="voxel size, metres")
    p.add_argument("--min-redness", dest="min_redness", type=float, help="mean R - G a fruit needs (refined)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def add_parser(subparsers: Any) -> None:
    """Register ``demo``, ``evaluate``, ``report`` and ``scene`` on an argparse subparsers object."""
    sub = subparsers
    d = sub.add_parser("demo", help="run the pipeline on the embedded synthetic scene and "
                                    "score it",
                       description="Generate the embedded synthetic sweet-pepper scene, detect "
                                   "the fruit and score the detections with the paper's rule.")
    d.set_defaults(handler=_cmd_demo)

    p = subparsers.add_parser("evaluate", help="detect on scans with ground truth and print the score",
                              description="Run detect() on scans with ground truth and count with the "
                                          "paper's rule (TP, FP, FN, rates over the fruits, precision/recall/F1). "
                                          "SCANS may be saved synthetic scenes, or any scans (or folders of them) "
                                          "with ground truth in the minimal format of fruitcluster.groundtruth: "
                                          "NAME.gt.csv (x,y,z,radius) or NAME.gt.json beside the scan, a "
                                          "ground_truth.csv with a scan column, or per-point fruit ids.")
    _common(p)
    from .tune import add_ground_truth_options

    add_ground_truth_options(p)
    p.add_argument("--method", choices=tuple(METHODS), default="refined",
                   help="refined (default), paper (as published) or ransac")
    p.set_defaults(handler=_cmd_evaluate)

    p = subparsers.add_parser("report", help="the paper's Tables 1 and 2 on scenes",
                              description="Table 1 (refined pipeline and the paper's method as published) and "
                                          "Table 2 (RANSAC) on the same scenes, optionally a PNG figure.")
    _common(p)
    p.add_argument("--skip", action="append", choices=tuple(METHODS), help="leave a method out (repeatable)")
    p.add_argument("--figure", metavar="PNG", help="write front and top views of the first scene with detections")
    p.set_defaults(handler=_cmd_report)

    p = subparsers.add_parser("scene", help="generate a synthetic scan and save it (PLY + .gt.json)",
                              description="Generate a seeded synthetic sweet-pepper scan with ground truth.")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plants", type=int_in(1, 1000), default=1, help="plants in the row")
    p.add_argument("--frame", choices=("map", "camera"), default="map")
    p.add_argument("--resolution", type=float_in(0.05, 8.0), default=1.0,
                   help="image size factor (1 = 640 x 480), 0.05..8")
    p.add_argument("--voxel-size", dest="voxel_size", type=float, default=0.004)
    p.add_argument("--progress", action="store_true")
    p.add_argument("--out", required=True, help="output PLY path")
    p.set_defaults(handler=_cmd_scene)
