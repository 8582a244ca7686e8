"""Save / load a scene: a PLY and its ``.gt.json`` ground-truth side file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ._model import KIND_NAMES, PART_NAMES, Fruits, Scene

def _gt_path(path: Path) -> Path:
    return path.with_name(path.name + ".gt.json") if path.suffix.lower() != ".ply" else path.with_suffix(".gt.json")


def save_scene(scene: Scene, path: Union[str, Path], *, text: bool = False) -> tuple[Path, Path]:
    """Write ``path`` (PLY: x, y, z as double, red, green, blue uchar, fruit_id int, part uchar)
    and the ground truth beside it (``path`` with suffix ``.gt.json``). Returns both paths."""
    from plyfile import PlyData, PlyElement

    path = Path(path)
    n = len(scene)
    vert = np.empty(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"),
                              ("blue", "u1"), ("fruit_id", "i4"), ("part", "u1")])
    vert["x"], vert["y"], vert["z"] = scene.xyz[:, 0], scene.xyz[:, 1], scene.xyz[:, 2]
    vert["red"], vert["green"], vert["blue"] = scene.rgb[:, 0], scene.rgb[:, 1], scene.rgb[:, 2]
    vert["fruit_id"], vert["part"] = scene.fruit_id, scene.part
    PlyData([PlyElement.describe(vert, "vertex")], text=text,
            comments=[f"fruitcluster synthetic scene, frame={scene.frame}, seed={scene.params.get('seed')}"]).write(str(path))
    gt = {"format": "fruitcluster-scene-gt/1", "frame": scene.frame, "n_points": n,
          "to_map": scene.to_map.tolist(), "cameras": scene.cameras.tolist(), "params": scene.params,
          "fruits": scene.fruits.to_dict(), "part_names": list(PART_NAMES), "kind_names": list(KIND_NAMES)}
    gpath = _gt_path(path)
    gpath.write_text(json.dumps(gt))
    return path, gpath


def load_scene(path: Union[str, Path], gt_path: Optional[Union[str, Path]] = None) -> Scene:
    """Read a scene written by ``save_scene`` (the PLY and its ``.gt.json`` side file)."""
    from plyfile import PlyData

    path = Path(path)
    v = PlyData.read(str(path))["vertex"].data
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    rgb = np.column_stack([v["red"], v["green"], v["blue"]]).astype(np.uint8)
    gt = json.loads(Path(gt_path or _gt_path(path)).read_text())
    if gt.get("n_points") != xyz.shape[0]:
        raise ValueError(f"gt_path does not match {path}: {gt.get('n_points')} != {xyz.shape[0]} points")
    names = v.dtype.names or ()
    fruit_id = np.asarray(v["fruit_id"], np.int64) if "fruit_id" in names else np.full(xyz.shape[0], -1, np.int64)
    part = np.asarray(v["part"], np.int64) if "part" in names else np.zeros(xyz.shape[0], np.int64)
    return Scene(xyz=xyz, rgb=rgb, fruit_id=fruit_id, part=part, fruits=Fruits.from_dict(gt["fruits"]),
                 frame=gt["frame"], to_map=np.asarray(gt["to_map"], np.float64),
                 cameras=np.asarray(gt["cameras"], np.float64).reshape(-1, 4, 4), params=gt["params"])

