"""Bird's-eye view of one keyframe's temporal overlapping samples, coloured by occupancy label.

Free samples should lie in empty space between the sensors and the surfaces, occupied ones on the
surfaces (just behind the adjacent scan's hits) and unknown ones behind them; moving objects show
up as occupied/free samples where the current and adjacent scans disagree.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from topmos.io import atomic_write  # noqa: E402

LABEL_COLORS = {0: (0.2, 0.55, 0.95), 1: (0.9, 0.1, 0.1), 2: (1.0, 0.65, 0.0)}
LABEL_NAMES = {0: "free", 1: "occupied", 2: "unknown"}


def stratified_sample(label: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``max_points`` samples, stratified by class.

    label: (K,) 0 free / 1 occupied / 2 unknown. Every class present gets an equal share of
    ``max_points`` (a class with fewer samples keeps them all and leaves its share to the others),
    each share a seeded uniform subset of its class, so a class that is rare in the entry is still
    drawn and a dominant one cannot fill the picture alone.
    """
    label = np.asarray(label)
    if max_points < 0:
        raise ValueError(f"stratified_sample: max_points must be >= 0, got {max_points}")
    rng = np.random.default_rng(seed)
    members = [np.flatnonzero(label == k) for k in LABEL_NAMES]
    quota = dict.fromkeys(range(len(members)), 0)
    left, open_ = max_points, [k for k, m in enumerate(members) if len(m)]
    while left > 0 and open_:  # water-filling: equal shares, capped by what a class has
        share = max(left // len(open_), 1)
        for k in list(open_):
            take = min(share, len(members[k]) - quota[k], left)
            quota[k] += take
            left -= take
            if quota[k] == len(members[k]):
                open_.remove(k)
            if left == 0:
                break
    keep = [
        m if quota[k] == len(m) else rng.choice(m, quota[k], replace=False)
        for k, m in enumerate(members)
    ]
    return np.sort(np.concatenate(keep)).astype(np.int64)


def _legend(name: str, drawn: int, stored: int) -> str:
    return f"{name} ({drawn:,})" if drawn == stored else f"{name} ({drawn:,} of {stored:,})"


def plot_overlap_bev(
    current_points: np.ndarray,
    positions: np.ndarray,
    label: np.ndarray,
    out: Path | str,
    origins: np.ndarray | None = None,
    extent: float = 50.0,
    max_points: int = 300_000,
    title: str = "",
    seed: int = 0,
) -> tuple[Path, dict[str, int]]:
    """Draw and save (atomically) the BEV picture; returns (path written, samples drawn per
    class name).

    current_points: (N, 3) current scan, current sensor frame (drawn grey).
    positions: (K, 3) sample positions in the same frame; label: (K,) 0 free/1 occupied/2 unknown.
    origins: (S, 3) adjacent sensor positions (drawn as black crosses), optional.
    extent: half width of the square view (m) around the current sensor.
    max_points: at most this many samples are drawn, stratified by class
        (:func:`stratified_sample`, seeded): every class of the entry is visible.
    """
    current_points = np.asarray(current_points)
    positions = np.asarray(positions)
    label = np.asarray(label)
    if positions.shape != (len(label), 3):
        raise ValueError(f"positions must be (K, 3) with K = len(label), got {positions.shape}")
    stored = {LABEL_NAMES[k]: int((label == k).sum()) for k in LABEL_NAMES}
    if len(label) > max_points:
        keep = stratified_sample(label, max_points, seed)
        positions, label = positions[keep], label[keep]
    fig, ax = plt.subplots(figsize=(9, 9), dpi=120)
    ax.scatter(
        current_points[:, 0], current_points[:, 1], s=0.3, c="0.25", linewidths=0, zorder=2.5
    )
    # draw free first, then unknown, then occupied on top (the rare class must stay visible)
    grow = float(np.clip(np.sqrt(100_000 / max(len(label), 1)), 1.0, 6.0))  # few samples: bigger
    for order, (k, size) in enumerate(((0, 0.4), (2, 0.8), (1, 1.5))):
        size *= grow
        m = label == k
        if m.any():
            ax.scatter(
                positions[m, 0],
                positions[m, 1],
                s=size,
                c=[LABEL_COLORS[k]],
                linewidths=0,
                zorder=2 + order,  # occupied on top
            )
    ax.plot([0], [0], marker="^", c="k", ms=8, zorder=10)
    if origins is not None and len(origins):
        o = np.asarray(origins)
        ax.plot(o[:, 0], o[:, 1], "x", c="k", ms=6, zorder=10)
    counts = {LABEL_NAMES[k]: int((label == k).sum()) for k in LABEL_NAMES}  # as drawn
    handles = [
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            c=LABEL_COLORS[k],
            label=_legend(LABEL_NAMES[k], counts[LABEL_NAMES[k]], stored[LABEL_NAMES[k]]),
        )
        for k in LABEL_COLORS
    ]
    handles.append(Line2D([], [], ls="", marker="o", c="0.25", label="current scan"))
    handles.append(Line2D([], [], ls="", marker="x", c="k", label="adjacent sensors"))
    ax.legend(handles=handles, loc="upper right", markerscale=2, fontsize=8)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, current sensor frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "temporal overlapping samples")
    out = Path(out)
    fmt = out.suffix.lstrip(".") or "png"
    try:
        atomic_write(out, lambda f: fig.savefig(f, bbox_inches="tight", format=fmt))
    finally:
        plt.close(fig)
    return out, counts
