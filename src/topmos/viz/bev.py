"""Bird's-eye views of scans: points coloured by class or by moving state, with box outlines.

:func:`plot_scan_bev` is the one entry point (:func:`scan_bev_figure` draws without saving, for
tests); it accepts per-point colour or label overrides so that evaluation pictures (predictions,
errors) reuse the same layout. Colours come from :mod:`topmos.viz.palette`; moving points are
drawn large and above the box outlines, every mark has a legend entry (outside the axes, so it
never hides a box), and the ego is an arrow along its heading when the poses give one.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from topmos.data.classes import CLASS_NAMES, MOS_MOVING, MOS_STATIC  # noqa: E402
from topmos.data.scan import Boxes, Scan  # noqa: E402
from topmos.io import atomic_write  # noqa: E402
from topmos.viz.palette import (  # noqa: E402
    BOX_COLORS,
    BOX_NAMES,
    BOX_STYLE,
    CLASS_COLORS,
    EGO_COLOR,
    MOS_COLORS,
    MOS_NAMES,
    colors_from_labels,
)

__all__ = ["CLASS_COLORS", "MOS_COLORS", "MOS_NAMES", "plot_scan_bev", "scan_bev_figure"]

#: draw order: ground points < boxes < moving points < ego marker
Z_POINTS, Z_BOXES, Z_MOVING, Z_EGO = 1, 2, 3, 6


def heading_from_poses(poses: np.ndarray, index: int, min_step: float = 0.05) -> np.ndarray | None:
    """The ego's direction of travel at scan ``index`` in that scan's sensor frame (unit 2-vector
    x, y), from the sensor -> world ``poses`` (T, 4, 4): the displacement to the next scan (the
    previous one at the end) rotated into the sensor frame; None when the ego barely moves."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) < 2:
        return None
    a, b = (index, index + 1) if index + 1 < len(poses) else (index - 1, index)
    step = poses[a, :3, :3].T @ (poses[b, :3, 3] - poses[a, :3, 3])  # in scan a's frame
    if np.hypot(step[0], step[1]) < min_step:
        return None
    if a != index:  # rotate into the frame of scan `index`
        step = poses[index, :3, :3].T @ poses[a, :3, :3] @ step
    v = step[:2]
    return v / np.linalg.norm(v)


def draw_boxes(ax: Any, boxes: Boxes | None, states: tuple[int, ...] | None = None) -> list[Any]:
    """Outline ``boxes`` (only those whose state is in ``states``; None: all) in the palette's
    box style with a heading tick; returns legend handles of the states drawn."""
    if boxes is None or not len(boxes):
        return []
    corners = boxes.corners_bev()
    drawn: set[int] = set()
    for k in range(len(boxes)):
        state = int(boxes.moving[k])
        if states is not None and state not in states:
            continue
        ls, lw = BOX_STYLE.get(state, BOX_STYLE[MOS_STATIC])
        color = BOX_COLORS.get(state, BOX_COLORS[MOS_STATIC])
        c = np.vstack([corners[k], corners[k][:1]])
        ax.plot(c[:, 0], c[:, 1], color=color, lw=lw, ls=ls, zorder=Z_BOXES)
        front = (corners[k][0] + corners[k][3]) / 2  # heading tick: centre -> front edge
        ax.plot([boxes.center[k, 0], front[0]], [boxes.center[k, 1], front[1]], color=color,
                lw=lw * 0.7, zorder=Z_BOXES)  # fmt: skip
        drawn.add(state)
    return [
        Line2D([], [], color=BOX_COLORS[s], ls=BOX_STYLE[s][0], lw=BOX_STYLE[s][1],
               label=BOX_NAMES[s])
        for s in sorted(drawn, reverse=True)
    ]  # fmt: skip


def sensor_frame_axes(
    ax: Any,
    extent: float | None,
    xlabel: str = "x [m]",
    heading: np.ndarray | None = None,
    **marker: Any,
) -> Line2D:
    """The frame of a BEV in the sensor frame: the ego at the origin (an arrow along ``heading``,
    a unit 2-vector in the sensor frame, when known; else a circle), a square view of
    +-``extent`` m (None: automatic), the labels. Returns the ego's legend handle."""
    zorder = marker.pop("zorder", Z_EGO)
    size = marker.pop("markersize", marker.pop("ms", 7))
    if heading is not None:
        span = (extent or 50.0) * 0.06
        hx, hy = float(heading[0]) * span, float(heading[1]) * span
        ax.annotate("", xy=(hx, hy), xytext=(0, 0), zorder=zorder,
                    arrowprops={"arrowstyle": "-|>", "color": EGO_COLOR, "lw": 1.6})  # fmt: skip
        ax.plot([0], [0], marker="o", color=EGO_COLOR, markersize=size * 0.5, zorder=zorder)
        handle = Line2D([], [], marker=r"$\rightarrow$", ls="", color=EGO_COLOR, markersize=9,
                        label="ego, heading from poses")  # fmt: skip
    else:
        ax.plot([0], [0], marker="o", color=EGO_COLOR, markersize=size, zorder=zorder, mfc="none")
        handle = Line2D([], [], marker="o", ls="", mfc="none", color=EGO_COLOR,
                        label="ego (heading unknown)")  # fmt: skip
    if extent is not None:
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("y [m]")
    return handle


def outside_legend(ax: Any, handles: list[Any], **kw: Any) -> None:
    """A legend to the right of the axes (it can never hide a point or a box)."""
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7,
                  framealpha=0.9, borderaxespad=0.0, **kw)  # fmt: skip


def scan_bev_figure(
    scan: Scan,
    title: str = "",
    color_by: str = "class",
    colors: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    label_colors: Mapping[int, tuple[float, float, float]] | None = None,
    label_names: Mapping[int, str] | None = None,
    extent: float | None = 60.0,
    point_size: float = 0.6,
    show_boxes: bool = True,
    highlight_moving: bool = True,
    heading: np.ndarray | None = None,
) -> tuple[Any, Any]:
    """The figure and axes of :func:`plot_scan_bev` (same arguments), not saved."""
    pts = scan.points
    n = len(pts)
    if color_by not in ("class", "mos"):
        raise ValueError(f"color_by must be 'class' or 'mos', got {color_by!r}")
    table = label_colors or (CLASS_COLORS if color_by == "class" else MOS_COLORS)
    names = label_names or (
        {int(k): CLASS_NAMES[int(k)] for k in CLASS_COLORS} if color_by == "class" else MOS_NAMES
    )
    legend_vals: np.ndarray = np.zeros(0, dtype=np.int64)
    if colors is not None:
        rgb = np.asarray(colors, dtype=np.float64)
        if rgb.shape != (n, 3):
            raise ValueError(f"colors must be ({n}, 3), got {rgb.shape}")
    else:
        if labels is None:
            labels = scan.semantic if color_by == "class" else scan.mos
            if labels is None:
                raise ValueError(f"{scan.name or 'scan'}: has no {color_by} labels to colour by")
        labels = np.asarray(labels)
        if labels.shape != (n,):
            raise ValueError(f"labels must be ({n},), got {labels.shape}")
        rgb = colors_from_labels(labels, table)
        legend_vals = np.unique(labels)

    fig, ax = plt.subplots(figsize=(9.6, 8))
    # far-to-near so near objects stay visible; moving points large and above the boxes
    moving = np.zeros(n, bool)
    if colors is None and labels is not None and color_by == "mos" and label_colors is None:
        moving = labels == MOS_MOVING
    order = np.argsort(-np.hypot(pts[:, 0], pts[:, 1]))
    order = order[~moving[order]]
    ax.scatter(pts[order, 0], pts[order, 1], s=point_size, c=rgb[order], linewidths=0,
               zorder=Z_POINTS)  # fmt: skip
    if moving.any():
        ax.scatter(pts[moving, 0], pts[moving, 1], s=point_size * 8, c=[MOS_COLORS[MOS_MOVING]],
                   linewidths=0, zorder=Z_MOVING)  # fmt: skip
    handles = [
        Line2D([], [], marker="o", ls="", color=table[int(v)], label=names.get(int(v), str(v)))
        for v in legend_vals
        if int(v) in table
    ]
    if highlight_moving and color_by == "class" and colors is None and scan.mos is not None:
        mv = scan.mos == MOS_MOVING
        if mv.any():
            ax.scatter(
                pts[mv, 0], pts[mv, 1], s=point_size * 10, facecolors="none",
                edgecolors=MOS_COLORS[MOS_MOVING], linewidths=0.7, zorder=Z_MOVING,
            )  # fmt: skip
            handles.append(
                Line2D([], [], marker="o", ls="", mfc="none", color=MOS_COLORS[MOS_MOVING],
                       label="moving point (ring)")
            )  # fmt: skip
    if show_boxes:
        handles += draw_boxes(ax, scan.boxes)
    handles.append(sensor_frame_axes(ax, extent, "x [m] (sensor frame)", heading=heading))
    counts = scan.mos_counts()
    sub = f"{n} points"
    if extent is not None:
        inside = int(((np.abs(pts[:, 0]) <= extent) & (np.abs(pts[:, 1]) <= extent)).sum())
        if inside < n:
            sub += f" ({inside} within the +-{extent:g} m view)"
    if counts:
        sub += f", {counts['moving']} moving, {counts['unknown']} unknown"
    ax.set_title(f"{title}\n{sub}" if title else sub, fontsize=10)
    outside_legend(ax, handles, markerscale=1.5)
    fig.tight_layout()
    return fig, ax


def plot_scan_bev(
    scan: Scan,
    out_path: str | Path,
    title: str = "",
    color_by: str = "class",
    colors: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    label_colors: Mapping[int, tuple[float, float, float]] | None = None,
    label_names: Mapping[int, str] | None = None,
    extent: float | None = 60.0,
    point_size: float = 0.6,
    show_boxes: bool = True,
    highlight_moving: bool = True,
    dpi: int = 130,
    heading: np.ndarray | None = None,
) -> Path:
    """Draw a BEV scatter of ``scan`` (sensor frame, x right / y up on the page) as a PNG.

    color_by: ``"class"`` (scan.semantic) or ``"mos"`` (scan.mos: static grey, moving red and
    large, unknown amber). Overrides: ``colors`` (N, 3) RGB per point, or ``labels`` (N,) int per
    point with ``label_colors`` / ``label_names`` (defaults: the palette's class or MOS tables).
    highlight_moving: with class colours, ring moving points (scan.mos == 1) in the moving red.
    show_boxes: outline ``scan.boxes`` (black thick: moving, black dashed: unknown speed, grey:
    static; all in the legend). heading: the ego's direction of travel in the sensor frame
    (:func:`heading_from_poses`); None draws the ego as a circle. extent: half width of the view
    (m) around the sensor; None fits all points. Returns the written path (atomic write).
    """
    fig, _ = scan_bev_figure(
        scan, title, color_by, colors, labels, label_colors, label_names, extent, point_size,
        show_boxes, highlight_moving, heading,
    )  # fmt: skip
    try:
        atomic_write(Path(out_path), lambda f: fig.savefig(f, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
    return Path(out_path)
