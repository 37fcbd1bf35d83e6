"""Bird's-eye views of scans: points coloured by class or by moving state, with box outlines.

:func:`plot_scan_bev` is the one entry point; it accepts per-point colour or label overrides so
that evaluation pictures (predictions, errors) reuse the same layout.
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

from topmos.data.classes import CLASS_NAMES, MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, Cls  # noqa: E402
from topmos.data.scan import Scan  # noqa: E402
from topmos.io import atomic_write  # noqa: E402

#: RGB colour per internal class
CLASS_COLORS: dict[int, tuple[float, float, float]] = {
    Cls.UNLABELED: (0.6, 0.6, 0.6),
    Cls.ROAD: (0.55, 0.55, 0.6),
    Cls.SIDEWALK: (0.75, 0.6, 0.75),
    Cls.TERRAIN: (0.6, 0.75, 0.45),
    Cls.BUILDING: (0.95, 0.7, 0.3),
    Cls.POLE: (0.9, 0.9, 0.2),
    Cls.VEGETATION: (0.2, 0.6, 0.2),
    Cls.TRUNK: (0.45, 0.3, 0.15),
    Cls.FENCE: (0.8, 0.5, 0.5),
    Cls.CAR: (0.2, 0.45, 0.95),
    Cls.TRUCK: (0.4, 0.3, 0.9),
    Cls.CYCLIST: (0.9, 0.3, 0.9),
    Cls.PEDESTRIAN: (1.0, 0.35, 0.35),
    Cls.EGO: (0.1, 0.1, 0.1),
    Cls.CYCLE_PARKED: (0.7, 0.4, 0.7),
    Cls.OTHER_MOVABLE: (1.0, 0.6, 0.0),
}
#: RGB colour per MOS state
MOS_COLORS: dict[int, tuple[float, float, float]] = {
    MOS_STATIC: (0.65, 0.65, 0.65),
    MOS_MOVING: (0.9, 0.05, 0.05),
    MOS_UNKNOWN: (1.0, 0.65, 0.0),
}
MOS_NAMES = {MOS_STATIC: "static", MOS_MOVING: "moving", MOS_UNKNOWN: "unknown"}


def _colors_from_labels(
    labels: np.ndarray, table: Mapping[int, tuple[float, float, float]]
) -> np.ndarray:
    out = np.full((len(labels), 3), 0.5)
    for value, rgb in table.items():
        out[labels == value] = rgb
    return out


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
) -> Path:
    """Draw a BEV scatter of ``scan`` (sensor frame, x right / y up on the page) as a PNG.

    color_by: ``"class"`` (scan.semantic) or ``"mos"`` (scan.mos: static grey, moving red,
    unknown orange). Overrides: ``colors`` (N, 3) RGB per point, or ``labels`` (N,) int per point
    with ``label_colors`` / ``label_names`` (defaults: the class or MOS tables per ``color_by``).
    highlight_moving: with class colours, ring moving points (scan.mos == 1) in red.
    show_boxes: outline ``scan.boxes`` (red: moving, orange: unknown, black: static).
    extent: half width of the view (m) around the sensor; None fits all points.
    Returns the written path (written atomically: temp file + rename).
    """
    out_path = Path(out_path)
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
        rgb = _colors_from_labels(labels, table)
        legend_vals = np.unique(labels)

    fig, ax = plt.subplots(figsize=(8, 8))
    # draw far-to-near so near objects stay visible; moving points on top
    order = np.argsort(-np.hypot(pts[:, 0], pts[:, 1]))
    ax.scatter(pts[order, 0], pts[order, 1], s=point_size, c=rgb[order], linewidths=0)
    handles = [
        Line2D([], [], marker="o", ls="", color=table[int(v)], label=names.get(int(v), str(v)))
        for v in legend_vals
        if int(v) in table
    ]
    if highlight_moving and color_by == "class" and colors is None and scan.mos is not None:
        mv = scan.mos == MOS_MOVING
        if mv.any():
            ax.scatter(
                pts[mv, 0], pts[mv, 1], s=point_size * 6, facecolors="none",
                edgecolors=MOS_COLORS[MOS_MOVING], linewidths=0.4,
            )  # fmt: skip
            handles.append(
                Line2D([], [], marker="o", ls="", mfc="none", color=MOS_COLORS[MOS_MOVING], label="moving")
            )  # fmt: skip
    if show_boxes and scan.boxes is not None and len(scan.boxes):
        corners = scan.boxes.corners_bev()
        for k in range(len(scan.boxes)):
            c = corners[k]
            state = int(scan.boxes.moving[k])
            color = {MOS_MOVING: "red", MOS_UNKNOWN: "orange"}.get(state, "black")
            loop = np.vstack([c, c[:1]])
            ax.plot(loop[:, 0], loop[:, 1], color=color, lw=0.8 if state else 0.5)
            # heading tick: front edge midpoint
            front = (c[0] + c[3]) / 2
            ax.plot([scan.boxes.center[k, 0], front[0]], [scan.boxes.center[k, 1], front[1]],
                    color=color, lw=0.5)  # fmt: skip
    sensor_frame_axes(ax, extent, "x [m] (sensor frame)", ms=6)
    counts = scan.mos_counts()
    sub = f"{n} points"
    if counts:
        sub += f", {counts['moving']} moving, {counts['unknown']} unknown"
    ax.set_title(f"{title}\n{sub}" if title else sub, fontsize=10)
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=7, markerscale=1.5, framealpha=0.8)
    fig.tight_layout()
    try:
        atomic_write(out_path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
    return out_path


def sensor_frame_axes(ax: Any, extent: float | None, xlabel: str = "x [m]", **marker: Any) -> None:
    """The frame of a BEV in the sensor frame: the sensor (a black triangle at the origin, drawn
    with ``marker`` options), a square view of +-``extent`` m (None: automatic), the labels."""
    ax.plot([0], [0], marker="^", color="black", **marker)
    if extent is not None:
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("y [m]")
