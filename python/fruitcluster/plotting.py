"""Pictures of a scan and its detections (needs the ``plot`` extra: matplotlib).

:func:`plot_detections` draws two orthographic views side by side -- a front view (looking along
the scan's depth) and a top view (looking down) -- with every point in its own colour and each
detection marked. It uses matplotlib's object API with the Agg canvas, so it never opens a
window and touches no global pyplot state.

Scans come in any frame, so no axis is assumed to be "up". Give ``up`` (``"z"`` for a map
frame, ``"-y"`` for a camera frame whose y points down, or a vector) and, if known, ``forward``
(the viewing direction of the scanner, ``"z"`` in a camera frame). Whatever is not given comes
from the principal axes of the cloud: the widest direction is horizontal, the second widest
vertical (a row of plants scanned from one side is wide and tall, and thin along the depth), the
thinnest the depth. Principal axes have no sign, so such a picture may be mirrored or upside
down: pass ``up`` for an upright one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Optional, Tuple, Union

import numpy as np

from . import _checks

__all__ = ["ViewBasis", "view_basis", "plot_detections", "AXES"]

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
        "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0)}


@dataclass(frozen=True)
class ViewBasis:
    """Orthonormal directions of the two views (unit (3,) vectors in input coordinates).

    ``forward`` points from the viewer into the scene (the scan's depth), ``vertical`` up and
    ``horizontal`` = forward x vertical to the right. Front view: horizontal right, vertical up,
    looking along forward. Top view: horizontal right, forward up the page, looking down.
    """

    horizontal: np.ndarray
    vertical: np.ndarray
    forward: np.ndarray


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


def _direction(value: Union[str, np.ndarray], name: str) -> np.ndarray:
    if isinstance(value, str):
        if value not in AXES:
            raise ValueError(f"{name}: expected one of {', '.join(AXES)}, got {value!r}")
        return np.array(AXES[value])
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ValueError(f"{name}: expected a non-zero finite (3,) vector, got {value!r}")
    return v / np.linalg.norm(v)


def view_basis(xyz: np.ndarray, up: Optional[Union[str, np.ndarray]] = None,
               forward: Optional[Union[str, np.ndarray]] = None) -> ViewBasis:
    """Choose the view directions for (N, 3) points (metres).

    ``up`` and ``forward`` (axis names such as ``"-y"`` or (3,) vectors) fix the vertical and
    the viewing direction; what is not given comes from the principal axes of the points:
    without ``up`` the second widest direction is vertical; without ``forward`` the thinnest
    direction orthogonal to the vertical is the depth.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    enough = pts.shape[0] >= 3
    if up is not None:
        v = _direction(up, "up")
    elif enough:
        v = _principal(pts)[1]
    else:
        v = np.array([0.0, 0.0, 1.0])
    if forward is not None:
        f = _direction(forward, "forward")
    elif enough:
        flat = pts - np.outer(pts @ v, v)
        f = _principal(flat)[2 if up is None else 1]
    else:
        f = np.array([0.0, 1.0, 0.0])
    f = f - (f @ v) * v
    if np.linalg.norm(f) < 1e-9:  # forward along up: take any direction orthogonal to up
        f = np.cross(v, [1.0, 0, 0] if abs(v[0]) < 0.9 else [0, 1.0, 0])
    f = f / np.linalg.norm(f)
    h = np.cross(f, v)
    return ViewBasis(horizontal=h / np.linalg.norm(h), vertical=v, forward=f)


def plot_detections(xyz: np.ndarray, rgb: Optional[np.ndarray], centers: Optional[np.ndarray]
                    = None, *, radii: Optional[np.ndarray] = None,
                    refined_centers: Optional[np.ndarray] = None,
                    gt_centers: Optional[np.ndarray] = None,
                    up: Optional[Union[str, np.ndarray]] = None,
                    forward: Optional[Union[str, np.ndarray]] = None, title: str = "",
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
        forward: the viewing direction of the front view (see :func:`view_basis`).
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

    pts = np.asarray(_checks.points(xyz, allow_nonfinite=True), dtype=np.float64)
    finite = np.all(np.isfinite(pts), axis=1)
    colours = (_checks.colors(rgb, n=pts.shape[0]) / 255.0 if rgb is not None
               else np.full((pts.shape[0], 3), 0.6))
    pts, colours = pts[finite], colours[finite]
    if pts.shape[0] > max_points:
        keep = np.random.default_rng(seed).choice(pts.shape[0], max_points, replace=False)
        pts, colours = pts[keep], colours[keep]
    basis = view_basis(pts, up, forward)

    views: Tuple[Tuple[str, np.ndarray, np.ndarray, np.ndarray], ...] = (
        ("front view", basis.horizontal, basis.vertical, basis.forward),
        ("top view", basis.horizontal, basis.forward, -basis.vertical),
    )
    limits = [_frame(pts, ax_h, ax_v) for _, ax_h, ax_v, _ in views]
    ratios = [max(0.3, min(3.0, (xl[1] - xl[0]) / (yl[1] - yl[0]))) for xl, yl in limits]
    height = 6.0
    fig = Figure(figsize=(min(18.0, 1.5 + height * sum(ratios)), height), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, 2, width_ratios=ratios)
    marker_size = float(np.clip(4e4 / max(pts.shape[0], 1), 0.3, 6.0))
    for k, (name, ax_h, ax_v, ax_d) in enumerate(views):
        ax = fig.add_subplot(grid[0, k])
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
            ax.scatter(c @ ax_h, c @ ax_v, s=40, c="white", marker="+", linewidths=2.2)
            ax.scatter(c @ ax_h, c @ ax_v, s=30, c="black", marker="+", linewidths=1.0,
                       label=f"detections ({len(c)})")
        if refined_centers is not None and len(refined_centers):
            rc = np.asarray(refined_centers, dtype=np.float64)
            ax.scatter(rc @ ax_h, rc @ ax_v, s=30, facecolors="none", edgecolors="yellow",
                       linewidths=1.2, label="refined centres" + (" and radii" if radii is not None
                                                                  else ""))
            if radii is not None:
                for p, rad in zip(rc, np.asarray(radii, dtype=np.float64)):
                    if np.isfinite(rad) and rad > 0:
                        ax.add_patch(Circle((float(p @ ax_h), float(p @ ax_v)), float(rad),
                                            fill=False, edgecolor="yellow", linewidth=0.8))
        ax.set_xlim(*limits[k][0])
        ax.set_ylim(*limits[k][1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(name)
        ax.set_xlabel(f"horizontal {_axis_label(ax_h)} (m)")
        ax.set_ylabel(f"{'vertical' if k == 0 else 'depth'} {_axis_label(ax_v)} (m)")
        ax.set_facecolor("0.92")
        if k == 0:
            handles, labels = ax.get_legend_handles_labels()
            if handles:
                fig.legend(handles, labels, loc="outside lower center", ncols=len(handles),
                           fontsize=9, frameon=False)
    if title:
        fig.suptitle(title)
    if out is not None:
        fig.savefig(os.fspath(out), dpi=dpi)
    return fig


def _frame(pts: np.ndarray, ax_h: np.ndarray, ax_v: np.ndarray
           ) -> Tuple[Tuple[float, float], Tuple[float, float]]:
    """Axis limits framing the bulk of the points (0.5..99.5 percentiles plus a margin):
    sparse outliers far away would otherwise shrink the scan to a dot."""
    if pts.shape[0] == 0:
        return (-1.0, 1.0), (-1.0, 1.0)
    u, w = pts @ ax_h, pts @ ax_v
    u0, u1 = (float(v) for v in np.percentile(u, [0.5, 99.5]))
    w0, w1 = (float(v) for v in np.percentile(w, [0.5, 99.5]))
    pad = 0.08 * max(u1 - u0, w1 - w0, 1e-3)
    return (u0 - pad, u1 + pad), (w0 - pad, w1 + pad)


def _axis_label(v: np.ndarray) -> str:
    """'+x', '-y', ... for a coordinate axis, or the rounded vector otherwise."""
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) > 0.999:
        return f"({'+' if v[i] > 0 else '-'}{'xyz'[i]})"
    return "(" + ", ".join(f"{c:+.2f}" for c in v) + ")"
