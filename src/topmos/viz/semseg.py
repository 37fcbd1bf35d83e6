"""Bird's-eye-view pictures of semantic segmentation: ground truth beside the prediction.

Three panels of one scan: every point coloured by its ground-truth class (ignored points pale
grey), by its predicted class, and the errors: correct points grey, a wrong class red, a point
that received no prediction (outside the network's crop, inside ``min_range``) black. One colour
per class of the label space (the ``tab20`` colour cycle in class order), the same in the first
two panels.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from topmos.io import atomic_write  # noqa: E402
from topmos.viz.bev import sensor_frame_axes  # noqa: E402

IGNORED_COLOR = (0.85, 0.85, 0.85)
CORRECT_COLOR = (0.62, 0.62, 0.62)
ERROR_COLOR = (0.84, 0.15, 0.16)
MISSING_COLOR = (0.0, 0.0, 0.0)


def class_colors(num_classes: int) -> np.ndarray:
    """(num_classes, 3) RGB per train index; index 0 (ignored / not predicted) pale grey."""
    cycle = plt.get_cmap("tab20").colors
    out = np.array([cycle[(k - 1) % len(cycle)] for k in range(num_classes)], float)
    out[0] = IGNORED_COLOR
    return out


def plot_semseg_bev(
    points: np.ndarray,
    gt: np.ndarray,
    pred: np.ndarray,
    class_names: Sequence[str],
    path: str | Path,
    title: str = "",
    extent: float | None = 50.0,
    dpi: int = 110,
) -> Path:
    """Ground truth | prediction | errors of one scan from above, saved as a PNG (atomically).

    points: (N, 3) in the scan's sensor frame; gt, pred: (N,) train indices of the label space
    whose names are ``class_names`` (index 0: ignored ground truth / no prediction). The errors
    panel's title gives the point accuracy over the non-ignored points.
    """
    points, gt, pred = np.asarray(points), np.asarray(gt), np.asarray(pred)
    c = len(class_names)
    if points.ndim != 2 or points.shape[1] < 2 or not (len(points) == len(gt) == len(pred)):
        raise ValueError(
            f"plot_semseg_bev: points {points.shape}, gt {gt.shape} and pred {pred.shape} must be "
            "(N, 3), (N,) and (N,)"
        )
    for name, a in (("gt", gt), ("pred", pred)):
        if a.size and (a.min() < 0 or a.max() >= c):
            raise ValueError(f"plot_semseg_bev: {name} holds classes outside 0..{c - 1}")
    colors = class_colors(c)
    scored = gt > 0
    wrong = scored & (pred != gt) & (pred > 0)
    missing = scored & (pred == 0)
    right = scored & (pred == gt)
    fig, axes = plt.subplots(1, 3, figsize=(18.0, 6.8))
    panels = ((axes[0], colors[gt], "ground truth"), (axes[1], colors[pred], "prediction"))
    for ax, rgb, name in panels:
        ax.scatter(points[:, 0], points[:, 1], s=1.5, c=rgb, linewidths=0, zorder=1)
        ax.set_title(name, fontsize=9)
    ax = axes[2]
    n = int(scored.sum())
    for sel, colour, size, label in (
        (~scored, IGNORED_COLOR, 1.0, "ignored ground truth"),
        (right, CORRECT_COLOR, 1.5, "correct"),
        (wrong, ERROR_COLOR, 3.0, "wrong class"),
        (missing, MISSING_COLOR, 3.0, "not predicted"),
    ):
        ax.scatter(points[sel, 0], points[sel, 1], s=size, c=[colour], linewidths=0,
                   label=f"{label} ({int(sel.sum())})", zorder=2)  # fmt: skip
    acc = f"{100 * right.sum() / n:.1f} %" if n else "-"
    ax.set_title(f"errors: point accuracy {acc} of {n} labelled points", fontsize=9)
    ax.legend(loc="upper right", fontsize=7, markerscale=3, framealpha=0.9)
    for ax in axes:
        sensor_frame_axes(ax, extent, "x [m]", markersize=7, zorder=6)
    shown = sorted((set(np.unique(gt).tolist()) | set(np.unique(pred).tolist())) - {0})
    handles = [
        Line2D([], [], marker="o", ls="", color=colors[k], markersize=6, label=class_names[k])
        for k in shown
    ]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    path = Path(path)
    try:
        atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
    return path
