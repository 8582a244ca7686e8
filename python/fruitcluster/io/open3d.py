"""Conversion to and from Open3D point clouds (the ``open3d`` extra): the legacy
``open3d.geometry.PointCloud`` and the tensor ``open3d.t.geometry.PointCloud``."""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional

import numpy as np

from ._base import PointCloud, _as_fields, _as_rgb, _as_xyz

__all__ = ["from_open3d", "to_open3d"]


def _o3d() -> Any:
    try:
        import open3d as o3d
    except ImportError:
        raise ImportError("this needs open3d: pip install 'fruitcluster[open3d]'") from None
    return o3d


def _tensor_numpy(value: Any) -> np.ndarray:
    """An ``open3d.core.Tensor`` on the CPU as a NumPy array (shared memory where Open3D allows)."""
    if hasattr(value, "cpu") and hasattr(value, "numpy"):
        return np.asarray(value.cpu().numpy())
    return np.asarray(value)


def _colours(values: np.ndarray) -> np.ndarray:
    """Open3D colours (float in [0, 1], or uint8/uint16 in a tensor cloud) as uint8 0..255."""
    arr = np.asarray(values).reshape(-1, 3)
    if arr.dtype.kind == "f":
        return np.rint(np.clip(arr.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)
    if arr.dtype == np.uint16:
        return np.rint(arr.astype(np.float64) * (255.0 / 65535.0)).astype(np.uint8)
    return np.clip(arr, 0, 255).astype(np.uint8)


def from_open3d(pcd: Any) -> PointCloud:
    """Convert an Open3D point cloud to a :class:`PointCloud`.

    Legacy ``open3d.geometry.PointCloud``: ``points`` -> ``xyz`` (float64), ``colors`` (float in
    [0, 1]) -> ``rgb`` uint8, ``normals`` -> ``fields`` ``nx``/``ny``/``nz``.
    Tensor ``open3d.t.geometry.PointCloud``: ``positions`` -> ``xyz`` (float32 or float64 as
    stored), ``colors`` (float in [0, 1], or uint8) -> ``rgb``, ``normals`` -> ``nx/ny/nz``, and
    every other (N,) or (N, 1) attribute (e.g. ``intensity``, ``fruit``) into ``fields``.
    """
    if hasattr(pcd, "point") and not hasattr(pcd, "points"):  # tensor point cloud
        attrs = pcd.point
        if "positions" not in attrs:
            return PointCloud(xyz=np.zeros((0, 3)))
        xyz = _tensor_numpy(attrs["positions"]).reshape(-1, 3)
        if xyz.dtype not in (np.float32, np.float64):
            xyz = xyz.astype(np.float64)
        xyz = np.ascontiguousarray(xyz).copy()
        trgb = _colours(_tensor_numpy(attrs["colors"])) if "colors" in attrs else None
        tfields: Dict[str, np.ndarray] = {}
        for name in _attribute_names(attrs):
            if name in ("positions", "colors"):
                continue
            arr = _tensor_numpy(attrs[name])
            if name == "normals" and arr.ndim == 2 and arr.shape[1] == 3:
                tfields.update(nx=arr[:, 0].copy(), ny=arr[:, 1].copy(), nz=arr[:, 2].copy())
            elif arr.ndim == 1 or (arr.ndim == 2 and arr.shape[1] == 1):
                tfields[name] = arr.reshape(-1).copy()
        return PointCloud(xyz=xyz, rgb=trgb, fields=tfields)
    xyz = np.asarray(pcd.points, dtype=np.float64).reshape(-1, 3).copy()
    rgb: Optional[np.ndarray] = None
    if pcd.has_colors():
        rgb = _colours(np.asarray(pcd.colors, dtype=np.float64))
    fields: Dict[str, np.ndarray] = {}
    if pcd.has_normals():
        normals = np.asarray(pcd.normals, dtype=np.float64).reshape(-1, 3)
        fields = {"nx": normals[:, 0].copy(), "ny": normals[:, 1].copy(),
                  "nz": normals[:, 2].copy()}
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def _attribute_names(attrs: Any) -> list[str]:
    try:
        return [str(k) for k in attrs]
    except TypeError:  # older Open3D: a TensorMap without iteration
        return [str(k) for k in attrs.keys()]


def to_open3d(xyz: Any, rgb: Any = None, *, tensor: bool = False,
              fields: Optional[Mapping[str, Any]] = None) -> Any:
    """Make an Open3D point cloud from (N, 3) coordinates (metres) and optional colours (uint8
    or float [0, 1]); a :class:`PointCloud` may be passed as ``xyz``. Needs the ``open3d``
    extra.

    ``tensor=False`` (default): a legacy ``open3d.geometry.PointCloud`` (float64 points,
    colours float64 in [0, 1]); ``fields`` are not possible there. ``tensor=True``: an
    ``open3d.t.geometry.PointCloud`` with ``positions`` in the input's float type (float32
    stays float32), ``colors`` float32 in [0, 1], and each of ``fields`` (name -> (N,) array,
    e.g. ``{"fruit": det.labels}``) as an (N, 1) attribute of its own dtype.
    """
    o3d = _o3d()
    if isinstance(xyz, PointCloud):
        fields = fields if fields is not None else xyz.fields
        xyz, rgb = xyz.xyz, xyz.rgb if rgb is None else rgb
    pts = _as_xyz(xyz)
    colors = _as_rgb(rgb, pts.shape[0])
    if not tensor:
        pcd = o3d.geometry.PointCloud()
        pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(pts, dtype=np.float64))
        if colors is not None:
            pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
        return pcd
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    tp = o3d.t.geometry.PointCloud()
    tp.point["positions"] = o3d.core.Tensor(np.ascontiguousarray(pts))
    if colors is not None:
        tp.point["colors"] = o3d.core.Tensor((colors.astype(np.float32) / np.float32(255.0)))
    extra = _as_fields(fields, pts.shape[0])
    for name, values in extra.items():
        arr = np.asarray(values)
        if arr.dtype == np.bool_:
            arr = arr.astype(np.uint8)
        tp.point[name] = o3d.core.Tensor(np.ascontiguousarray(arr.reshape(-1, 1)))
    return tp
