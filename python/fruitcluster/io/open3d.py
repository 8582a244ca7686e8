"""Conversion to and from ``open3d.geometry.PointCloud`` (the ``open3d`` extra)."""

from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np

from ._base import PointCloud, _as_rgb, _as_xyz


def from_open3d(pcd: Any) -> PointCloud:
    """Convert an ``open3d.geometry.PointCloud`` (colours float in [0, 1]) to a
    :class:`PointCloud` (xyz float64, rgb uint8 or None when it has no colours)."""
    xyz = np.asarray(pcd.points, dtype=np.float64).reshape(-1, 3).copy()
    rgb: Optional[np.ndarray] = None
    if pcd.has_colors():
        colors = np.asarray(pcd.colors, dtype=np.float64).reshape(-1, 3)
        rgb = np.rint(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    fields: Dict[str, np.ndarray] = {}
    if pcd.has_normals():
        normals = np.asarray(pcd.normals, dtype=np.float64).reshape(-1, 3)
        fields = {"nx": normals[:, 0].copy(), "ny": normals[:, 1].copy(),
                  "nz": normals[:, 2].copy()}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def to_open3d(xyz: Any, rgb: Any = None) -> Any:
    """Make an ``open3d.geometry.PointCloud`` from (N, 3) coordinates (metres) and optional
    colours (uint8 or float [0, 1]); needs the ``open3d`` extra. A :class:`PointCloud` may be
    passed as ``xyz``."""
    try:
        import open3d as o3d
    except ImportError:
        raise ImportError("to_open3d needs open3d: pip install 'fruitcluster[open3d]'") from None
    if isinstance(xyz, PointCloud):
        xyz, rgb = xyz.xyz, xyz.rgb if rgb is None else rgb
    pts = np.asarray(_as_xyz(xyz), dtype=np.float64)
    colors = _as_rgb(rgb, pts.shape[0])
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(pts))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    return pcd
