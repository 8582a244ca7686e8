"""Pictures of a scan and its detections (needs the ``plot`` extra: matplotlib).

:func:`plot_detections` draws two orthographic views side by side -- a front view (looking along
the scan's depth) and a top view (looking down) -- with every point in its own colour and each
detection marked. It uses matplotlib's object API with the Agg canvas, so it never opens a
window and touches no global pyplot state.

Scans come in any frame, so no axis is assumed to be "up". With ``up=None`` the views come
from the principal axes of the cloud: the widest direction is horizontal, the second widest
vertical (a plant row scanned from one side is wide and tall, and thin along the depth). Give
``up`` (``"z"``, ``"-y"`` for a camera frame whose y points down, ...) to fix the vertical
direction explicitly; the horizontal one is then the widest direction orthogonal to it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Optional, Tuple, Union

import numpy as np

__all__ = ["ViewBasis", "view_basis", "plot_detections", "AXES"]

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
        "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0)}


@dataclass(frozen=True)
class ViewBasis:
    """Orthonormal directions of the two views (unit (3,) vectors in input coordinates).

    Front view: ``horizontal`` right, ``vertical`` up. Top view: ``horizontal`` right,
    ``depth`` up the page (looking down along ``-vertical``).
    """

    horizontal: np.ndarray
    vertical: np.ndarray
    depth: np.ndarray


def _principal(points: np.ndarray) -> np.ndarray:
    """Principal directions (rows, widest first) of (N, 3) points, signs made deterministic
    (largest component positive)."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    out = np.array(vt, dtype=np.float64)
    for i in range(out.shape[0]):
        if out[i, np.argmax(np.abs(out[i]))] < 0:
            out[i] = -out[i]
    return out


def view_basis(xyz: np.ndarray, up: Optional[Union[str, np.ndarray]] = None) -> ViewBasis:
    """Choose the view directions for (N, 3) points (metres); see the module docstring."""
    pts = np.asarray(xyz, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if up is None:
        if pts.shape[0] < 3:
            return ViewBasis(np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]))
        pcs = _principal(pts)
        h, v = pcs[0], pcs[1]
    else:
        if isinstance(up, str):
            if up not in AXES:
                raise ValueError(f"up must be one of {', '.join(AXES)}, got {up!r}")
            v = np.array(AXES[up])
        else:
            v = np.asarray(up, dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
                raise ValueError("up must be a non-zero (3,) vector")
            v = v / np.linalg.norm(v)
        flat = pts - np.outer(pts @ v, v)
        if flat.shape[0] >= 2:
            h = _principal(flat)[0]
        else:
            h = np.array([1.0, 0, 0])
        h = h - (h @ v) * v
        if np.linalg.norm(h) < 1e-9:  # degenerate: pick any direction orthogonal to up
            h = np.cross(v, [1.0, 0, 0] if abs(v[0]) < 0.9 else [0, 1.0, 0])
        h = h / np.linalg.norm(h)
    d = np.cross(h, v)
    return ViewBasis(horizontal=h, vertical=v, depth=d / np.linalg.norm(d))


def plot_detections(xyz: np.ndarray, rgb: Optional[np.ndarray], centers: Optional[np.ndarray]
                    = None, *, radii: Optional[np.ndarray] = None,
                    refined_centers: Optional[np.ndarray] = None,
                    gt_centers: Optional[np.ndarray] = None,
                    up: Optional[Union[str, np.ndarray]] = None, title: str = "",
                    max_points: int = 200_000, out: Optional[Union[str, "os.PathLike[str]"]]
                    = None, dpi: int = 150, seed: int = 0) -> Any:
    """Draw the front and top views of a scan with its detections.

    Args:
        xyz: (N, 3) points, metres.
        rgb: (N, 3) uint8 colours (or None: grey).
        centers: (K, 3) detections (the cluster centres), drawn as white-edged black crosses.
        radii: (K,) fruit radii in metres (drawn as circles around ``refined_centers`` or
            ``centers``), when the detection estimated sizes.
        refined_centers: (K, 3) refined fruit centres, drawn as rings.
        gt_centers: (F, 3) ground-truth fruit centres, drawn as hollow squares.
        up: the vertical direction (see :func:`view_basis`).
        title: figure title.
        max_points: at most this many points are drawn (a seeded random subset).
        out: if given, save the figure there (PNG by extension, via the Agg canvas).
        dpi: resolution of the saved figure.
        seed: seed of the subset.

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle
    except ImportError:
        raise ImportError("plotting needs matplotlib: pip install 'fruitcluster[plot]'") from None

    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {pts.shape}")
    finite = np.all(np.isfinite(pts), axis=1)
    colours = (np.asarray(rgb, dtype=np.float64) / 255.0 if rgb is not None
               else np.full((pts.shape[0], 3), 0.6))
    pts, colours = pts[finite], colours[finite]
    if pts.shape[0] > max_points:
        keep = np.random.default_rng(seed).choice(pts.shape[0], max_points, replace=False)
        pts, colours = pts[keep], colours[keep]
    basis = view_basis(pts, up)

    fig = Figure(figsize=(12, 5.5), layout="constrained")
    FigureCanvasAgg(fig)
    views: Tuple[Tuple[str, np.ndarray, np.ndarray, np.ndarray], ...] = (
        ("front view", basis.horizontal, basis.vertical, basis.depth),
        ("top view", basis.horizontal, basis.depth, -basis.vertical),
    )
    marker_size = float(np.clip(4e4 / max(pts.shape[0], 1), 0.3, 6.0))
    for k, (name, ax_h, ax_v, ax_d) in enumerate(views):
        ax = fig.add_subplot(1, 2, k + 1)
        # far points first so the near ones are drawn on top (a painter's z-buffer)
        order = np.argsort(-(pts @ ax_d)) if pts.shape[0] else np.zeros(0, dtype=np.int64)
        ax.scatter(pts[order] @ ax_h, pts[order] @ ax_v, c=colours[order], s=marker_size,
                   linewidths=0, rasterized=True)
        if gt_centers is not None and len(gt_centers):
            g = np.asarray(gt_centers, dtype=np.float64)
            ax.scatter(g @ ax_h, g @ ax_v, s=70, facecolors="none", edgecolors="tab:blue",
                       marker="s", linewidths=1.2, label="ground truth")
        if centers is not None and len(centers):
            c = np.asarray(centers, dtype=np.float64)
            ax.scatter(c @ ax_h, c @ ax_v, s=90, c="white", marker="+", linewidths=3.0)
            ax.scatter(c @ ax_h, c @ ax_v, s=70, c="black", marker="+", linewidths=1.5,
                       label=f"detections ({len(c)})")
        if refined_centers is not None and len(refined_centers):
            rc = np.asarray(refined_centers, dtype=np.float64)
            ax.scatter(rc @ ax_h, rc @ ax_v, s=30, facecolors="none", edgecolors="yellow",
                       linewidths=1.2, label="refined centres")
            if radii is not None:
                for p, rad in zip(rc, np.asarray(radii, dtype=np.float64)):
                    if np.isfinite(rad) and rad > 0:
                        ax.add_patch(Circle((float(p @ ax_h), float(p @ ax_v)), float(rad),
                                            fill=False, edgecolor="yellow", linewidth=0.8))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel(f"horizontal {_axis_label(ax_h)} (m)")
        ax.set_ylabel(f"{'vertical' if k == 0 else 'depth'} {_axis_label(ax_v)} (m)")
        ax.set_facecolor("0.92")
        if k == 0 and (centers is not None or gt_centers is not None):
            ax.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    if out is not None:
        fig.savefig(os.fspath(out), dpi=dpi)
    return fig


def _axis_label(v: np.ndarray) -> str:
    """'+x', '-y', ... for a coordinate axis, or the rounded vector otherwise."""
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) > 0.999:
        return f"({'+' if v[i] > 0 else '-'}{'xyz'[i]})"
    return "(" + ", ".join(f"{c:+.2f}" for c in v) + ")"
