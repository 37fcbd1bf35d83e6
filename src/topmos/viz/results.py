"""Figures of a reproduction report (``topmos reproduce``): metric vs labelled fraction with
error bars per init, bar charts of single-fraction tables, the object-size CDF, pre-training loss
curves and the wall time per stage kind. Every function takes plain numbers and writes one PNG.

Values are fractions in [0, 1] and are drawn in percent; error bars are one standard deviation over
seeds; each seed's value is drawn as a small dot so that the spread is visible, not only summarised.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from topmos.io import atomic_write  # noqa: E402

#: one colour per initialisation, stable across figures
COLORS = {
    "scratch": "#555555",
    "top": "#d62728",
    "also": "#1f77b4",
    "occ4d": "#2ca02c",
    "uno": "#9467bd",
    "top_overlap": "#ff7f0e",
}


def _save(fig: plt.Figure, path: str | Path, dpi: int = 110) -> Path:
    fig.tight_layout()
    out = atomic_write(Path(path), lambda f: fig.savefig(f, format="png", dpi=dpi))
    plt.close(fig)
    return out


def _stats(values: Sequence[float]) -> tuple[float, float, np.ndarray]:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return np.nan, np.nan, a
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0, a


def plot_metric_vs_fraction(
    panels: Mapping[str, Mapping[str, Mapping[float, Sequence[float]]]],
    path: str | Path,
    labels: Mapping[str, str] | None = None,
    suptitle: str = "",
) -> Path:
    """One panel per ``panels[title][init][fraction] = per-seed values``: mean +- s.d. over
    seeds against the labelled fraction (log x), one line per init, seeds as dots."""
    labels = labels or {}
    n = len(panels)
    cols = min(n, 2)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 4.2 * rows), squeeze=False)
    for ax, (title, by_init) in zip(axes.ravel(), panels.items(), strict=False):
        inits = list(by_init)
        for j, init in enumerate(inits):
            fr = sorted(by_init[init])
            # a small horizontal offset per init keeps the error bars apart
            x = np.array(fr) * (1.0 + 0.025 * (j - (len(inits) - 1) / 2))
            st = [_stats(by_init[init][f]) for f in fr]
            means = [100 * m for m, _, _ in st]
            stds = [100 * s for _, s, _ in st]
            c = COLORS.get(init)
            ax.errorbar(
                x,
                means,
                yerr=stds,
                marker="o",
                ms=4,
                capsize=3,
                color=c,
                label=labels.get(init, init),
            )
            for xi, (_, _, vals) in zip(x, st, strict=True):
                ax.scatter(np.full(len(vals), xi), 100 * vals, s=8, color=c, alpha=0.35)
        ax.set_xscale("log")
        fr_all = sorted({f for b in by_init.values() for f in b})
        ax.set_xticks(fr_all)
        ax.set_xticklabels([f"{100 * f:g} %" for f in fr_all])
        ax.minorticks_off()
        ax.set_xlabel("labelled fraction")
        ax.set_ylabel("%")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    return _save(fig, path)


def plot_bars(
    groups: Mapping[str, Mapping[str, Sequence[float]]],
    path: str | Path,
    labels: Mapping[str, str] | None = None,
    ylabel: str = "%",
    title: str = "",
) -> Path:
    """Grouped bars: ``groups[metric][init] = per-seed values`` (mean +- s.d., seeds as dots)."""
    labels = labels or {}
    names = list(groups)
    inits = list(dict.fromkeys(i for g in groups.values() for i in g))
    width = 0.8 / max(len(inits), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.4 * len(names) * len(inits) + 2.0), 4.2))
    for j, init in enumerate(inits):
        xs = np.arange(len(names)) + (j - (len(inits) - 1) / 2) * width
        for x, name in zip(xs, names, strict=True):
            m, s, vals = _stats(groups[name].get(init, []))
            c = COLORS.get(init)
            ax.bar(
                x,
                100 * m,
                width * 0.9,
                yerr=100 * s,
                capsize=3,
                color=c,
                label=labels.get(init, init) if name == names[0] else None,
            )
            ax.scatter(np.full(len(vals), x), 100 * vals, s=9, color="k", alpha=0.5, zorder=3)
    ax.set_xticks(np.arange(len(names)))
    ax.set_xticklabels(names)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)


def plot_size_cdf(
    sizes: np.ndarray,
    object_share: np.ndarray,
    point_share: np.ndarray,
    path: str | Path,
    mark_size: int | None = 19,
    title: str = "",
) -> Path:
    """The appendix figure: cumulative share of moving objects and of their points against the
    object size (points per object, log x), with the reading at ``mark_size`` points."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ax.step(sizes, 100 * np.asarray(object_share), where="post", label="moving objects")
    ax.step(sizes, 100 * np.asarray(point_share), where="post", label="their points")
    if mark_size is not None and len(sizes):
        i = int(np.searchsorted(sizes, mark_size, side="right")) - 1
        if i >= 0:
            o, p = 100 * object_share[i], 100 * point_share[i]
            ax.axvline(mark_size, color="k", lw=0.8, ls="--")
            ax.annotate(
                f"<= {mark_size} points: {o:.1f} % of objects, {p:.1f} % of points",
                (mark_size, p),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=8,
            )
    ax.set_xscale("log")
    ax.set_xlabel("object size (points per object)")
    ax.set_ylabel("cumulative share (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)


def plot_loss_curves(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    labels: Mapping[str, str] | None = None,
    title: str = "pre-training loss (each method its own loss)",
) -> Path:
    """One panel per method (losses of different methods are not on one scale): the logged
    per-step training loss against the step."""
    labels = labels or {}
    n = max(len(curves), 1)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.2), squeeze=False)
    for ax, (name, (steps, loss)) in zip(axes[0], curves.items(), strict=False):
        ax.plot(steps, loss, color=COLORS.get(name), lw=1)
        ax.set_title(labels.get(name, name), fontsize=9)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("loss")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_stage_times(
    seconds: Mapping[str, float], path: str | Path, title: str = "wall time per stage kind"
) -> Path:
    """Horizontal bars: summed wall seconds per stage kind (in minutes)."""
    kinds = list(seconds)
    fig, ax = plt.subplots(figsize=(6.0, 0.45 * len(kinds) + 1.2))
    ax.barh(kinds, [seconds[k] / 60.0 for k in kinds], color="#777777")
    ax.invert_yaxis()
    ax.set_xlabel("minutes (summed over the stages of the kind)")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title(title, fontsize=10)
    return _save(fig, path)
