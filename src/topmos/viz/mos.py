"""Bird's-eye-view pictures of MOS results: every point coloured by its outcome under IoU_w/o.

Colours: TP green, FP red, FN blue (missed moving points), TN light grey, ignored (unknown label
or ego point) a pale tan. Moving ground-truth boxes are outlined when given. The outcome codes are
those of :func:`topmos.evaluation.metrics.point_outcomes`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from topmos.data.scan import Boxes  # noqa: E402
from topmos.evaluation.metrics import (  # noqa: E402
    OUTCOME_FN,
    OUTCOME_FP,
    OUTCOME_IGNORED,
    OUTCOME_TN,
    OUTCOME_TP,
)
from topmos.io import atomic_write  # noqa: E402
from topmos.viz.bev import sensor_frame_axes  # noqa: E402

#: outcome code -> (label, colour, marker size, draw order)
OUTCOME_STYLE: dict[int, tuple[str, str, float, int]] = {
    OUTCOME_IGNORED: ("ignored", "#e0cfa8", 0.6, 0),
    OUTCOME_TN: ("TN", "#b4b4b4", 0.6, 1),
    OUTCOME_FP: ("FP", "#d62728", 2.0, 3),
    OUTCOME_FN: ("FN", "#1f5fd6", 2.0, 3),
    OUTCOME_TP: ("TP", "#2ca02c", 2.0, 4),
}


def _draw_panel(
    ax: plt.Axes,
    points: np.ndarray,
    outcomes: np.ndarray,
    boxes: Boxes | None,
    extent: float | None,
    title: str,
) -> None:
    handles = []
    for code, (label, colour, size, order) in sorted(
        OUTCOME_STYLE.items(), key=lambda kv: kv[1][3]
    ):
        sel = outcomes == code
        ax.scatter(points[sel, 0], points[sel, 1], s=size, c=colour, linewidths=0, zorder=order)
        handles.append(
            Line2D([], [], marker="o", ls="", color=colour, markersize=6,
                   label=f"{label} ({int(sel.sum())})")
        )  # fmt: skip
    if boxes is not None and len(boxes):
        corners = boxes.corners_bev()
        for k in np.flatnonzero(boxes.moving == 1):
            c = np.vstack([corners[k], corners[k][:1]])
            ax.plot(c[:, 0], c[:, 1], color="black", lw=0.7, zorder=5)
    sensor_frame_axes(ax, extent, "x [m]", markersize=7, zorder=6)
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.9)
    if title:
        ax.set_title(title, fontsize=9)


def _save(fig: plt.Figure, path: str | Path, dpi: int) -> Path:
    fig.tight_layout()
    path = Path(path)
    try:
        atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
    return path


def _check(points: np.ndarray, outcomes: np.ndarray) -> None:
    if points.ndim != 2 or points.shape[1] < 2 or len(points) != len(outcomes):
        raise ValueError(
            f"points {points.shape} and outcomes {outcomes.shape} must be (N, 3) and (N,)"
        )


def plot_mos_bev(
    points: np.ndarray,
    outcomes: np.ndarray,
    path: str | Path,
    title: str = "",
    boxes: Boxes | None = None,
    extent: float | None = 50.0,
    dpi: int = 120,
) -> Path:
    """Draw one scan from above and save it as a PNG (atomically); returns the path.

    points: (N, 3) in the scan's sensor frame (x forward, y left); outcomes: (N,) int8 codes.
    boxes: boxes in the same frame; those with ``moving == 1`` are outlined. extent: half width of
    the square view in metres around the sensor (None: fit all points).
    """
    points, outcomes = np.asarray(points), np.asarray(outcomes)
    _check(points, outcomes)
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    _draw_panel(ax, points, outcomes, boxes, extent, title)
    return _save(fig, path, dpi)


def plot_mos_side_by_side(
    points: np.ndarray,
    outcomes: Sequence[np.ndarray],
    titles: Sequence[str],
    path: str | Path,
    boxes: Boxes | None = None,
    extent: float | None = 50.0,
    suptitle: str = "",
    dpi: int = 110,
) -> Path:
    """One scan under several models: one BEV panel per ``outcomes[i]`` (N,), saved as a PNG."""
    if len(outcomes) != len(titles) or not outcomes:
        raise ValueError("plot_mos_side_by_side: give one title per outcome array (at least one)")
    points = np.asarray(points)
    fig, axes = plt.subplots(1, len(outcomes), figsize=(6.0 * len(outcomes), 6.3), squeeze=False)
    for ax, out, title in zip(axes[0], outcomes, titles, strict=True):
        out = np.asarray(out)
        _check(points, out)
        _draw_panel(ax, points, out, boxes, extent, title)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return _save(fig, path, dpi)
