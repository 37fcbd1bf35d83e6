"""Pictures of the baselines' pre-training targets, to check them by eye.

* :func:`plot_query_targets`: query points coloured by label (free / occupied) over the scan, in
  bird's-eye view and in a zoomed window where the free-then-occupied pattern along the beams is
  visible (ALSO, UnO).
* :func:`plot_rendered_depth`: 4DOcc's rendered vs true (clipped) depth of one future sweep, as a
  scatter and as a BEV map of the per-ray error.
* :func:`plot_method_targets`: either of the above for a pre-text task on one ``Sample4D``; for
  4DOcc without a trained model the density is the oracle occupancy of the future sweep itself,
  which shows that rays, origins, grid and renderer agree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import torch

from topmos.geometry.augment import Augmentation
from topmos.io import atomic_write
from topmos.models.render import render_depth

FREE_COLOR, OCC_COLOR = "tab:blue", "tab:red"


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    try:
        atomic_write(path, lambda f: fig.savefig(f, dpi=120, bbox_inches="tight", format=fmt))
    finally:
        plt.close(fig)
    return path


def plot_query_targets(
    points: np.ndarray,
    queries: np.ndarray,
    labels: np.ndarray,
    path: str | Path,
    title: str = "",
    zoom_center: np.ndarray | None = None,
    zoom_half: float = 2.0,
    origin: np.ndarray | None = None,
) -> Path:
    """Scan points (N, 3) in grey, queries (Q, >=3) coloured by labels (Q,) 1 occupied / 0 free.

    Left: whole scene (BEV). Right: a ``2 * zoom_half`` m window around ``zoom_center`` (default:
    an occupied query near the median range). Writes a PNG and returns its path.
    """
    points, queries, labels = np.asarray(points), np.asarray(queries), np.asarray(labels)
    occ = labels > 0.5
    if zoom_center is None:
        cand = queries[occ] if occ.any() else queries
        rng_ = np.linalg.norm(cand[:, :2], axis=1)
        zoom_center = cand[np.argsort(rng_)[len(cand) // 2]] if len(cand) else np.zeros(3)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    for ax, zoom in zip(axes, (False, True), strict=True):
        s_pts, s_q = (2, 3) if not zoom else (10, 14)
        ax.scatter(points[:, 0], points[:, 1], s=s_pts, c="0.6", lw=0, label="scan points")
        ax.scatter(*queries[~occ, :2].T, s=s_q, c=FREE_COLOR, lw=0, label="free queries")
        ax.scatter(*queries[occ, :2].T, s=s_q, c=OCC_COLOR, lw=0, label="occupied queries")
        if origin is not None:
            ax.plot(*np.asarray(origin)[:2], "k^", ms=8, label="sensor")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        if zoom:
            cx, cy = float(zoom_center[0]), float(zoom_center[1])
            ax.set_xlim(cx - zoom_half, cx + zoom_half)
            ax.set_ylim(cy - zoom_half, cy + zoom_half)
            ax.set_title(f"zoom {2 * zoom_half:g} m around ({cx:.1f}, {cy:.1f})")
        else:
            ax.set_title(f"{len(queries)} queries, {occ.mean() * 100:.0f}% occupied")
            leg = ax.legend(loc="upper right", fontsize=8)
            for h in leg.legend_handles:  # readable dots for the tiny scatter markers
                if hasattr(h, "set_sizes"):
                    h.set_sizes([20])
    fig.suptitle(title)
    return _save(fig, path)


def plot_rendered_depth(
    end: np.ndarray,
    depth: np.ndarray,
    target: np.ndarray,
    valid: np.ndarray,
    path: str | Path,
    origin: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Rendered vs true depth (R,) of one sweep's rays ending at ``end`` (R, 3); invalid hidden."""
    end, depth, target = np.asarray(end), np.asarray(depth), np.asarray(target)
    v = np.asarray(valid, bool)
    err = depth[v] - target[v]
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    ax = axes[0]
    ax.scatter(target[v], depth[v], s=4, c="tab:purple", lw=0)
    top = float(max(target[v].max(initial=1.0), depth[v].max(initial=1.0)))
    ax.plot([0, top], [0, top], "k--", lw=1)
    ax.set_xlabel("true depth, clipped at the grid exit (m)")
    ax.set_ylabel("rendered expected depth (m)")
    ax.set_title(f"{int(v.sum())} rays, mean |error| {np.abs(err).mean() if len(err) else 0:.2f} m")
    ax.set_aspect("equal")
    ax = axes[1]
    lim = float(np.percentile(np.abs(err), 95)) if len(err) else 1.0
    sc = ax.scatter(*end[v, :2].T, c=err, s=5, cmap="coolwarm", vmin=-lim, vmax=lim, lw=0)
    if origin is not None:
        ax.plot(*np.asarray(origin)[:2], "k^", ms=8)
    fig.colorbar(sc, ax=ax, label="rendered - true (m)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("ray returns (BEV) coloured by depth error")
    fig.suptitle(title)
    return _save(fig, path)


def plot_method_targets(
    task: Any,
    sample: Any,
    path: str | Path,
    aug: Augmentation | None = None,
    seed: int = 0,
    step: int = 0,
    density: Any | None = None,
) -> Path:
    """The targets of pre-text ``task`` (``also``, ``uno`` or ``occ4d``) on one sample.

    ``step``: which sweep to show (UnO: sweep offset, 0 = current; 4DOcc: future step index).
    ``density``: 4DOcc only, a (T, Z, Y, X) density tensor (e.g. from a trained model) to render;
    default the oracle occupancy of each future sweep (density 50 per cell in occupied cells).
    """
    aug = aug if aug is not None else Augmentation.identity()
    rng = np.random.default_rng(seed)
    t = task.make_targets(sample, aug, rng)
    pts = aug.positions(np.asarray(sample.current.points, np.float64))
    name = getattr(task, "name", type(task).__name__)
    if name == "also":
        return plot_query_targets(
            pts,
            t["query"],
            t["label"],
            path,
            title="ALSO queries (current scan)",
            origin=np.zeros(3),
        )
    if name == "uno":
        m = t["step"] == step
        if not m.any():
            raise ValueError(f"UnO targets: no queries of sweep offset {step}")
        adj = [a for a in sample.adjacent if a.offset == step]
        scan = aug.positions(np.asarray(adj[0].points, np.float64)) if adj else pts
        o = aug.positions(np.asarray(adj[0].origin)[None])[0] if adj else np.zeros(3)
        return plot_query_targets(
            scan,
            t["query"][m],
            t["label"][m],
            path,
            title=f"UnO queries of sweep +{step} (t = {float(t['query'][m][0, 3]):.2f} s)",
            origin=o,
        )
    if name == "occ4d":
        grid = task.grid
        if density is None:
            future = {a.offset - 1: a for a in sample.adjacent if 1 <= a.offset}
            occ = np.zeros((task.config.n_future, *grid.shape_zyx), np.float32)
            for k, a in future.items():
                if k < task.config.n_future:
                    occ[k] = grid.occupancy(aug.positions(np.asarray(a.points, np.float64)))
            density = torch.from_numpy(occ * 50.0)
        m = t["ray_step"] == step
        if not m.any():
            raise ValueError(f"4DOcc targets: no rays of future step {step}")
        r = render_depth(
            torch.as_tensor(density).detach().float(),
            torch.from_numpy(t["ray_origin"][m]),
            torch.from_numpy(t["ray_end"][m]),
            grid,
            volume=torch.full((int(m.sum()),), step, dtype=torch.long),
        )
        return plot_rendered_depth(
            t["ray_end"][m],
            r.depth.numpy(),
            r.target.numpy(),
            r.valid.numpy(),
            path,
            origin=t["ray_origin"][m][0],
            title=f"4DOcc future step {step + 1}: rendered vs true depth",
        )
    raise ValueError(f"plot_method_targets: no target picture for method {name!r}")
