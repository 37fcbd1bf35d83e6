"""The report of a reproduction: ``report.md``, ``results.json``, ``results.csv`` and figures.

Every number comes from the stages' ``done.json`` and the evaluations' per-scan counts; nothing is
typed in. Layout follows the paper: Tables 1, 2 and 4 with a column pair per selection metric
(best Recall_obj, best IoU_w/o), Table 3 (mIoU), the appendix IoU table and the CDF figure, plus
the linear probe. Per cell: mean +- s.d. over seeds; under each table the paired difference to the
reference row (scratch; for Table 4 the L_overlap-only encoder) with a 95 % t-interval over seeds,
a 95 % bootstrap interval over test scans and the sign counts. A mean is bold only when its paired
t-interval against every other row of its column excludes zero
(:func:`~topmos.reproduce.stats.significant_winner`). Beside each Recall_obj-selected result the
share of points predicted moving, flagged when the selection is degenerate
(:func:`~topmos.reproduce.stats.is_degenerate`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import subprocess
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from topmos.io import atomic_write
from topmos.reproduce import paper_numbers as paper
from topmos.reproduce.cdf import (
    PAPER_EGO_SHARE,
    PAPER_OBJECT_SHARE_AT_SIZE,
    PAPER_POINT_SHARE_AT_SIZE,
    PAPER_POINT_SHARE_OF_SMALLEST,
    PAPER_SIZE,
)
from topmos.reproduce.dag import read_json
from topmos.reproduce.stats import (
    ScanRecords,
    bootstrap_difference,
    bootstrap_difference_sd,
    bootstrap_std,
    is_degenerate,
    minimum_detectable_effect,
    paired_difference,
    significant_winner,
    summarize,
)

SELECTIONS = ("recall_obj", "iou_wo", "last")
SEL_LABEL = {"recall_obj": "Recall_obj", "iou_wo": "IoU_w/o", "miou": "mIoU", "last": "last"}
#: how a column names its checkpoint
SEL_PHRASE = {
    "recall_obj": "best Recall_obj",
    "iou_wo": "best IoU_w/o",
    "miou": "best mIoU",
    "last": "last checkpoint",
}
METRIC_LABEL = {
    "recall_obj": "Recall_obj",
    "iou_wo": "IoU_w/o",
    "iou": "IoU",
    "pred_moving_share": "pred. moving",
    "miou": "mIoU",
}
#: (selection, metric) columns of the paper's MOS tables, then the last checkpoint's (no
#: selection: it cannot pick a degenerate epoch)
MOS_COLUMNS = (
    ("recall_obj", "recall_obj"),
    ("recall_obj", "iou_wo"),
    ("iou_wo", "recall_obj"),
    ("iou_wo", "iou_wo"),
    ("last", "recall_obj"),
    ("last", "iou_wo"),
)
TITLES = {
    "table1": "Table 1: few-shot MOS on the nuScenes-like source",
    "table2": "Table 2: transfer, source encoders fine-tuned on the KITTI-like target",
    "table3": "Table 3: few-shot semantic segmentation (mIoU)",
    "table4": "Table 4: ablation of TOP's objectives",
    "iou": "Appendix: the conventional IoU (ego points included)",
    "probe": "Probe (beyond the paper): frozen encoder, linear MOS head",
}
REFERENCE = {
    "table1": "scratch",
    "table2": "scratch",
    "table3": "scratch",
    "probe": "scratch",
    "table4": "top_overlap",
    "iou": "scratch",
}
PAPER_TABLE = {"table1": paper.TABLE1, "table2": paper.TABLE2, "table4": paper.TABLE4}


def pct(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.{digits}f}"


def signed(x: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:+.{digits}f}"


class Results:
    """The cells of a report and their values (module docstring)."""

    def __init__(self, ctx: Any) -> None:
        self.ctx = ctx
        self.p = ctx.params
        self.labels: dict[str, str] = self.p["labels"]
        self.cells: dict[str, list[dict[str, Any]]] = self.p["cells"]
        self._records: dict[tuple[str, str], ScanRecords | None] = {}

    def label(self, init: str) -> str:
        return self.labels.get(init, init)

    def entry(self, cell: dict[str, Any], selection: str) -> dict[str, Any] | None:
        return self.ctx.record(cell["evaluate"])["info"].get(selection)

    def value(self, cell: dict[str, Any], selection: str, metric: str) -> float:
        e = self.entry(cell, selection)
        if e is None:
            return math.nan
        v = e.get(metric) if metric == "pred_moving_share" else e["report"].get(metric)
        return math.nan if v is None else float(v)

    def records(self, cell: dict[str, Any], selection: str) -> ScanRecords | None:
        key = (cell["evaluate"], selection)
        if key not in self._records:
            rec = self.ctx.record(cell["evaluate"])
            out = rec["outputs"].get(selection)
            path = None if not isinstance(out, dict) or "scans" not in out else out["scans"]
            if path is None:
                self._records[key] = None
            else:
                with np.load(self.ctx.inputs[cell["evaluate"]] / path) as z:
                    self._records[key] = ScanRecords.load(z)
        return self._records[key]

    def grid(self, experiment: str) -> dict[float, dict[str, list[dict[str, Any]]]]:
        """fraction -> init -> cells sorted by seed."""
        out: dict[float, dict[str, list[dict[str, Any]]]] = {}
        for c in self.cells.get(experiment, []):
            out.setdefault(c["fraction"], {}).setdefault(c["init"], []).append(c)
        for by_init in out.values():
            for cs in by_init.values():
                cs.sort(key=lambda c: c["seed"])
        return dict(sorted(out.items()))


class Column:
    """The per-seed values of one (selection, metric) column of one fraction, per init."""

    def __init__(
        self,
        res: Results,
        by_init: dict[str, list[dict[str, Any]]],
        selection: str,
        metric: str,
    ) -> None:
        self.res, self.by_init, self.selection, self.metric = res, by_init, selection, metric
        self.values = {
            init: [res.value(c, selection, metric) for c in cs] for init, cs in by_init.items()
        }

    def winner(self) -> str | None:
        return significant_winner(self.values)

    def diff(self, init: str, ref: str, n_boot: int) -> dict[str, Any]:
        d = paired_difference(self.values[init], self.values[ref])
        out = d.to_dict()
        ra = [self.res.records(c, self.selection) for c in self.by_init[init]]
        rb = [self.res.records(c, self.selection) for c in self.by_init[ref]]
        test_sd = math.nan
        if self.metric in ("recall_obj", "iou_wo", "iou") and all(ra) and all(rb) and ra:
            try:
                point, lo, hi = bootstrap_difference(ra, rb, self.metric, n_boot)  # type: ignore[arg-type]
                test_sd = bootstrap_difference_sd(ra, rb, self.metric, n_boot)  # type: ignore[arg-type]
            except ValueError:
                point, lo, hi = math.nan, math.nan, math.nan
            out.update(bootstrap_point=point, bootstrap_low=lo, bootstrap_high=hi)
        out["bootstrap_sd"] = test_sd
        mde, half = minimum_detectable_effect(
            d.std, d.n, test_sd if math.isfinite(test_sd) else 0.0
        )
        out["mde"], out["half_width"] = mde, half
        return out


def _fmt_diff(d: dict[str, Any], with_boot: bool = True) -> str:
    def v(k: str) -> float:
        x = d.get(k)
        return math.nan if x is None else float(x)

    text = signed(v("mean"))
    if d.get("n", 0) >= 2:
        text += f" [{signed(v('low'))}, {signed(v('high'))}]"
    if with_boot and math.isfinite(v("bootstrap_low")):
        text += f" boot [{signed(v('bootstrap_low'))}, {signed(v('bootstrap_high'))}]"
    text += f", {d.get('positive', 0)}/{d.get('n', 0)} +"
    return text


def _fmt_mde(d: dict[str, Any]) -> str:
    mde, half = d.get("mde"), d.get("half_width")
    if mde is None or not math.isfinite(mde):
        return "-"
    return f"{100 * mde:.1f} [±{100 * float(half):.1f}]"


def _fmt_cell(values: Sequence[float], bold: bool) -> str:
    s = summarize(values)
    if s.n == 0:
        return "-"
    text = pct(s.mean) + (f" ± {pct(s.std)}" if s.n > 1 else "")
    return f"**{text}**" if bold else text


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def true_moving_share(rec: ScanRecords | None) -> float:
    """Ground-truth moving share of the labelled non-ego points of the test scans."""
    if rec is None:
        return math.nan
    c = rec.conf_wo.sum(axis=0)
    total = int(c.sum())
    return (c[0] + c[2]) / total if total else math.nan


def mos_section(res: Results, experiment: str, n_boot: int, paper_col: bool) -> tuple[str, dict]:
    """Markdown and JSON of one MOS table (table1, table2, table4, probe)."""
    grid = res.grid(experiment)
    ref = REFERENCE[experiment]
    stats: dict[str, Any] = {}
    header = ["Data", "Pretrain"]
    header += [f"{METRIC_LABEL[m]} ({SEL_PHRASE[s]})" for s, m in MOS_COLUMNS[:2]]
    header += ["pred. moving (best Recall_obj)"]
    header += [f"{METRIC_LABEL[m]} ({SEL_PHRASE[s]})" for s, m in MOS_COLUMNS[2:]]
    ptab = PAPER_TABLE.get(experiment) if paper_col else None
    if ptab is not None:
        header += ["paper (R: Recall_obj, IoU_w/o; I: Recall_obj, IoU_w/o)"]
    rows, diff_rows, mde_rows = [], [], []
    noise: dict[str, list[float]] = {f"{s}/{m}": [] for s, m in MOS_COLUMNS}
    spread: dict[str, list[float]] = {f"{s}/{m}": [] for s, m in MOS_COLUMNS}
    true_share = math.nan
    for f, by_init in grid.items():
        cols = {(s, m): Column(res, by_init, s, m) for s, m in MOS_COLUMNS}
        share = Column(res, by_init, "recall_obj", "pred_moving_share")
        winners = {k: c.winner() for k, c in cols.items()}
        fstats: dict[str, Any] = {}
        for init, cs in by_init.items():
            rec0 = res.records(cs[0], "recall_obj") or res.records(cs[0], "iou_wo")
            if not math.isfinite(true_share):
                true_share = true_moving_share(rec0)
            cells = [_fmt_cell(cols[k].values[init], winners[k] == init) for k in MOS_COLUMNS]
            shares = share.values[init]
            degenerate = sum(is_degenerate(x, true_share) for x in shares)
            share_txt = _fmt_cell(shares, False) + (
                f" ⚠ {degenerate}/{len(shares)}" if degenerate else ""
            )
            row = [f"{100 * f:g} %" if init == next(iter(by_init)) else "", res.label(init)]
            row += cells[:2] + [share_txt] + cells[2:]
            if ptab is not None:
                prow = ptab.get(f, {}).get(init)
                row.append(" / ".join(f"{x:.2f}" for x in prow) if prow else "-")
            rows.append(row)
            entry: dict[str, Any] = {
                "seeds": [c["seed"] for c in cs],
                "pred_moving_share": shares,
                "degenerate_selections": degenerate,
            }
            for (s, m), col in cols.items():
                entry[f"{s}/{m}"] = {
                    "values": col.values[init],
                    **summarize(col.values[init]).to_dict(),
                }
                sd = summarize(col.values[init]).std
                if math.isfinite(sd):
                    spread[f"{s}/{m}"].append(sd)
                for c in cs:
                    r = res.records(c, s)
                    if r is not None and m in ("recall_obj", "iou_wo"):
                        noise[f"{s}/{m}"].append(bootstrap_std(r, m, min(n_boot, 500)))
            if init != ref and ref in by_init:
                diffs = {f"{s}/{m}": col.diff(init, ref, n_boot) for (s, m), col in cols.items()}
                entry["vs_" + ref] = diffs
                diff_rows.append(
                    [f"{100 * f:g} %", res.label(init)]
                    + [_fmt_diff(diffs[f"{s}/{m}"]) for s, m in MOS_COLUMNS]
                )
                mde_rows.append(
                    [f"{100 * f:g} %", res.label(init)]
                    + [_fmt_mde(diffs[f"{s}/{m}"]) for s, m in MOS_COLUMNS]
                )
            fstats[init] = entry
        fstats["winners"] = {f"{s}/{m}": w for (s, m), w in winners.items()}
        stats[f"{f:g}"] = fstats
    text = [f"## {TITLES[experiment]}", ""]
    text.append(_md_table(header, rows))
    text.append("")
    text.append(
        f"Mean ± s.d. over seeds, in %. **Bold**: the column's best mean whose paired 95 % "
        f"t-interval against every other row excludes zero (none bold: no row is ahead with "
        f"confidence). pred. moving: share of the labelled non-ego test points predicted moving "
        f"by the Recall_obj-selected checkpoint (ground truth: {pct(true_share, 1)} %); "
        f"⚠ k/n: k of n seeds selected a degenerate checkpoint (more than 5x the true share, or "
        f"more than half of the points)."
    )
    if diff_rows:
        text += [
            "",
            f"Paired difference to {res.label(ref)} (points, same seeds, same subsets):",
            "",
        ]
        text.append(
            _md_table(
                [
                    "Data",
                    "Pretrain",
                    *[f"Δ {METRIC_LABEL[m]} ({SEL_PHRASE[s]})" for s, m in MOS_COLUMNS],
                ],
                diff_rows,
            )
        )
        text.append("")
        text.append(
            "Mean difference [95 % t-interval over seeds] boot [95 % bootstrap interval over "
            "test scans, models fixed], k/n +: seeds where the difference is positive."
        )
        text += [
            "",
            f"Minimum detectable effect against {res.label(ref)} (points): the smallest true "
            "paired difference this cell detects at 5 % (two-sided) with 80 % power, from its "
            "measured spreads, and in brackets the 95 % half-width (an observed difference "
            "beyond it excludes zero):",
            "",
            _md_table(
                [
                    "Data",
                    "Pretrain",
                    *[f"MDE {METRIC_LABEL[m]} ({SEL_PHRASE[s]})" for s, m in MOS_COLUMNS],
                ],
                mde_rows,
            ),
            "",
            "MDE = (t_0.975 + t_0.80, n - 1 d.f.) x sqrt(s_d^2 / n + s_boot^2): s_d the s.d. "
            "of the per-seed differences, n the seeds, s_boot the bootstrap s.d. of the mean "
            "difference over the test scans (every seed is tested on the same scans, so their "
            "noise does not average out over seeds).",
        ]
    noise_row = []
    for k in noise:
        nb = float(np.median(noise[k])) if noise[k] else math.nan
        ns = float(np.median(spread[k])) if spread[k] else math.nan
        noise_row.append((k, nb, ns))
    text += [
        "",
        "Noise of one number: "
        + "; ".join(
            f"{METRIC_LABEL[k.split('/')[1]]} ({SEL_PHRASE[k.split('/')[0]]}): test-set "
            f"bootstrap s.d. {pct(nb)}, s.d. over seeds {pct(ns)}"
            for k, nb, ns in noise_row
        )
        + " (medians over the cells, points).",
    ]
    stats["noise"] = {k: {"bootstrap_sd": nb, "seed_sd": ns} for k, nb, ns in noise_row}
    stats["true_moving_share"] = true_share
    return "\n".join(text), stats


def semseg_section(res: Results, paper_col: bool) -> tuple[str, dict]:
    grid = res.grid("table3")
    text = [f"## {TITLES['table3']}", ""]
    stats: dict[str, Any] = {}
    rows = []
    for f, by_init in grid.items():
        col = Column(res, by_init, "miou", "miou")
        w = col.winner()
        for init in by_init:
            d = (
                paired_difference(col.values[init], col.values["scratch"])
                if "scratch" in by_init
                else None
            )
            row = [
                f"{100 * f:g} %",
                res.label(init),
                _fmt_cell(col.values[init], w == init),
                "" if init == "scratch" or d is None else _fmt_diff(d.to_dict(), False),
            ]
            if paper_col:
                row.append(f"{paper.TABLE3.get(init, math.nan):.2f}")
            rows.append(row)
            stats.setdefault(f"{f:g}", {})[init] = {
                "values": col.values[init],
                **summarize(col.values[init]).to_dict(),
                **({"vs_scratch": d.to_dict()} if d is not None and init != "scratch" else {}),
            }
        stats[f"{f:g}"]["winner"] = w
    header = ["Data", "Pretrain", "mIoU", "Δ vs No [95 % t], k/n +"] + (
        ["paper"] if paper_col else []
    )
    text.append(_md_table(header, rows))
    text += [
        "",
        "Mean ± s.d. over seeds (mIoU in the label space's official convention, %); "
        "bold as in Table 1. No bootstrap over scans for mIoU (per-scan confusion matrices are "
        "not kept).",
    ]
    return "\n".join(text), stats


def iou_section(res: Results, n_boot: int, paper_col: bool) -> tuple[str, dict]:
    grid = res.grid("iou")
    metrics = ("recall_obj", "iou_wo", "iou")
    header = [
        "Data",
        "Pretrain",
        "Recall_obj",
        "IoU_w/o",
        "IoU",
        "IoU - IoU_w/o",
        "Δ IoU_w/o vs No",
        "Δ IoU vs No",
    ]
    if paper_col:
        header.append("paper (Recall_obj / IoU_w/o / IoU)")
    rows, stats = [], {}
    for f, by_init in grid.items():
        cols = {m: Column(res, by_init, "recall_obj", m) for m in metrics}
        for init in by_init:
            gap = [
                a - b
                for a, b in zip(cols["iou"].values[init], cols["iou_wo"].values[init], strict=True)
            ]
            row = [f"{100 * f:g} %", res.label(init)]
            row += [_fmt_cell(cols[m].values[init], cols[m].winner() == init) for m in metrics]
            row.append(_fmt_cell(gap, False))
            diffs = {}
            for m in ("iou_wo", "iou"):
                if init != "scratch" and "scratch" in by_init:
                    diffs[m] = cols[m].diff(init, "scratch", n_boot)
                    row.append(_fmt_diff(diffs[m]))
                else:
                    row.append("")
            if paper_col:
                prow = paper.IOU.get(f, {}).get(init)
                row.append(" / ".join(f"{x:.2f}" for x in prow) if prow else "-")
            rows.append(row)
            stats.setdefault(f"{f:g}", {})[init] = {
                m: {"values": cols[m].values[init], **summarize(cols[m].values[init]).to_dict()}
                for m in metrics
            } | {"vs_scratch": diffs}
    text = [
        f"## {TITLES['iou']}",
        "",
        _md_table(header, rows),
        "",
        "Selected by validation Recall_obj, as the paper's appendix table. IoU counts the ego "
        "vehicle's points (the synthetic nuScenes-like sensor sees its roof edges); "
        "IoU - IoU_w/o shows how much they inflate it.",
    ]
    return "\n".join(text), stats


def cdf_section(ctx: Any, figdir: Path) -> tuple[str, dict, list[Path]]:
    from topmos.viz.results import plot_size_cdf

    rec = ctx.record("cdf/nus")
    info = rec["info"]
    sizes = np.load(ctx.inputs["cdf/nus"] / rec["outputs"]["sizes"])
    cdf = json.loads((ctx.inputs["cdf/nus"] / rec["outputs"]["cdf"]).read_text())
    pic = plot_size_cdf(
        np.asarray(cdf["sizes"]),
        np.asarray(cdf["object_share"]),
        np.asarray(cdf["point_share"]),
        figdir / "cdf.png",
        mark_size=PAPER_SIZE,
        title=f"moving objects of the test split ({info['objects']} objects, {info['scans']} scans)",
    )
    rows = [
        [
            f"objects with <= {PAPER_SIZE} points: share of objects",
            pct(info["object_share_at_19"]),
            f"{100 * PAPER_OBJECT_SHARE_AT_SIZE:.2f}",
        ],
        [
            f"objects with <= {PAPER_SIZE} points: share of points",
            pct(info["point_share_at_19"]),
            f"{100 * PAPER_POINT_SHARE_AT_SIZE:.2f}",
        ],
        [
            "points held by the smallest 90.06 % of objects",
            pct(info["point_share_of_smallest_90"]),
            f"{100 * PAPER_POINT_SHARE_OF_SMALLEST:.2f}",
        ],
        [
            "ego points among the moving points",
            pct(info["ego_share"]),
            f"{100 * PAPER_EGO_SHARE:.2f}",
        ],
    ]
    text = [
        "## Appendix: cumulative distribution of moving objects and points",
        "",
        _md_table(["", "this run [%]", "paper, nuScenes [%]"], rows),
        "",
        f"{info['objects']} moving objects (one object = one moving object in one scan) in "
        f"{info['scans']} test scans, median size {info['median_size']} points. The paper's "
        "numbers are the real nuScenes train-val split, here the synthetic test split: they "
        "show the same kind of imbalance, not the same values.",
        "",
        "![object-size CDF](figures/cdf.png)",
    ]
    return "\n".join(text), {**info, "sizes_count": int(len(sizes))}, [pic]


def machine() -> dict[str, Any]:
    """CPU model, cores, memory, load and OS of the machine writing the report."""
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 1024 / 1024, 1)
    except OSError:
        pass
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "memory_gb": mem,
        "load_average": load,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "host": platform.node(),
    }


def versions() -> dict[str, str | None]:
    """Installed versions of topmos and what it runs on, and the git commit of the source."""
    out: dict[str, str | None] = {}
    for dist in (
        "topmos",
        "torch",
        "lightning",
        "numpy",
        "scipy",
        "pydantic",
        "matplotlib",
        "spconv",
        "spconv-cu126",
        "nuscenes-devkit",
        "submitit",
    ):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    src = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(
            ["git", "-C", str(src), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(src), "status", "--porcelain", "--", "."],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        if sha:
            out["git"] = sha + (" (uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def stage_times(ctx: Any) -> dict[str, dict[str, float]]:
    """kind -> {stages, wall_s, cpu_s} over every input stage."""
    out: dict[str, dict[str, float]] = {}
    for role in ctx.inputs:
        rec = ctx.record(role)
        k = out.setdefault(rec["kind"], {"stages": 0, "wall_s": 0.0, "cpu_s": 0.0})
        k["stages"] += 1
        k["wall_s"] += float(rec.get("wall_s", 0.0))
        k["cpu_s"] += float(rec.get("cpu_s", 0.0))
    return out


def pretrain_section(res: Results, figdir: Path) -> tuple[str, dict, list[Path]]:
    from topmos.viz.results import plot_loss_curves

    ctx = res.ctx
    curves, rows, stats = {}, [], {}
    for role in sorted(r for r in ctx.inputs if r.startswith("pretrain/")):
        rec = ctx.record(role)
        parts = role.split("/")  # pretrain/nus/<variant>[/p<seed>]
        variant = parts[2] if len(parts) < 4 else f"{parts[2]} {parts[3]}"
        info = rec["info"]
        c = info.get("loss_curve", {})
        if c.get("step"):
            curves[variant] = (c["step"], c["loss"])
        last = c["loss"][-1] if c.get("loss") else math.nan
        first = c["loss"][0] if c.get("loss") else math.nan
        rows.append(
            [
                res.label(variant),
                str(info.get("global_step")),
                f"{first:.4f}",
                f"{last:.4f}",
                f"{rec.get('wall_s', 0) / 60:.1f}",
            ]
        )
        stats[variant] = {
            "global_step": info.get("global_step"),
            "first_loss": first,
            "last_loss": last,
            "wall_s": rec.get("wall_s"),
            "key": rec.get("key"),
        }
    if not rows:
        return "", {}, []
    pics = [plot_loss_curves(curves, figdir / "pretrain_loss.png", res.labels)] if curves else []
    text = [
        "## Pre-training",
        "",
        _md_table(["method", "steps", "first logged loss", "last logged loss", "wall min"], rows),
        "",
        "Each method's loss is its own objective (not comparable across methods).",
    ]
    if pics:
        text += ["", "![pre-training loss](figures/pretrain_loss.png)"]
    return "\n".join(text), stats, pics


def csv_rows(res: Results) -> list[dict[str, Any]]:
    rows = []
    for experiment, cells in res.cells.items():
        for c in cells:
            rec = res.ctx.record(c["evaluate"])
            ft = res.ctx.record(c["finetune"])
            for selection, entry in rec["info"].items():
                if entry is None:
                    continue
                metrics = {k: v for k, v in entry["report"].items() if isinstance(v, int | float)}
                if "pred_moving_share" in entry:
                    metrics["pred_moving_share"] = entry["pred_moving_share"]
                for metric, value in metrics.items():
                    rows.append(
                        {
                            "experiment": experiment,
                            "target": c["target"],
                            "task": c["task"],
                            "init": c["init"],
                            "fraction": c["fraction"],
                            "seed": c["seed"],
                            "selection": selection,
                            "metric": metric,
                            "value": value,
                            "selected_epoch": entry.get("selected", {}).get("epoch"),
                            "test_scans": entry.get("num_scans"),
                            "finetune_key": ft["key"],
                            "evaluate_key": rec["key"],
                        }
                    )
    return rows


def write_report(ctx: Any) -> list[str]:
    """Write the report files into the stage folder; returns their paths relative to it."""
    from topmos.viz.results import plot_bars, plot_metric_vs_fraction, plot_stage_times

    res = Results(ctx)
    p = ctx.params
    folder: Path = ctx.folder
    figdir = folder / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    n_boot = int(p.get("bootstrap", 1000))
    paper_col = p["scale"] == "paper"
    files: list[Path] = []
    parts: list[str] = []
    stats: dict[str, Any] = {}
    parts.append(f"# TOP reproduction: `{p['scale']}` scale")
    parts.append("")
    if p.get("synthetic"):
        parts.append(
            f"Synthetic data (the topmos LiDAR simulator, world seed family {p['world_seed']}): "
            "these numbers are **not comparable** with the paper's, which pre-trains on all of "
            "nuScenes for 50 epochs on GPUs. They show what the protocol finds on this data with "
            "the spread over seeds that the paper does not report."
        )
    else:
        parts.append("Real datasets; the paper's numbers are in their own, labelled column.")
    n_pre = int(p.get("pretrain_seeds", 1) or 1)
    if any(c.get("init") != "scratch" for cs in res.cells.values() for c in cs):
        parts += [
            "",
            "Pre-training: one encoder per method (pre-training seed 0 for every cell), so every "
            "interval below holds for that encoder and says nothing about pre-training's own "
            "randomness."
            if n_pre == 1
            else f"Pre-training: {n_pre} runs per method; the cell seed s fine-tunes the encoder "
            f"pre-trained with seed s mod {n_pre}, so the intervals over seeds include "
            "pre-training's randomness.",
        ]
    if p.get("partial"):
        part = p["partial"]
        parts += [
            "",
            f"**Partial report**: {part['cells']} of the {part['cells_planned']} planned table "
            "entries (an init, fraction and seed of a table) are in it; a seed counts once every "
            "init of its cell has finished, so the differences stay paired. "
            f"{len(part['stages_left'])} stages are not finished: run the same command again to "
            "finish them, and the report is rewritten in full.",
        ]
    if p["scale"] == "smoke":
        parts += [
            "",
            "**Smoke scale: every stage on tiny data to check the pipeline; the numbers "
            "below mean nothing.**",
        ]
    parts.append("")
    for experiment in ("table1", "table2", "table4", "probe"):
        if res.cells.get(experiment):
            text, st = mos_section(res, experiment, n_boot, paper_col)
            stats[experiment] = st
            parts += [text, ""]
            if experiment != "table4" and len(res.grid(experiment)) > 1:
                fig = _fraction_figure(res, experiment, figdir, plot_metric_vs_fraction)
                files.append(fig)
                parts += [f"![{experiment}](figures/{fig.name})", ""]
            else:
                fig = _bar_figure(res, experiment, figdir, plot_bars)
                files.append(fig)
                parts += [f"![{experiment}](figures/{fig.name})", ""]
    if res.cells.get("table3"):
        text, st = semseg_section(res, paper_col)
        stats["table3"] = st
        grid = res.grid("table3")
        groups = {
            f"mIoU {100 * f:g} %": {
                i: [res.value(c, "miou", "miou") for c in cs] for i, cs in by.items()
            }
            for f, by in grid.items()
        }
        fig = plot_bars(groups, figdir / "table3.png", res.labels, "mIoU %", TITLES["table3"])
        files.append(fig)
        parts += [text, "", "![table3](figures/table3.png)", ""]
    if res.cells.get("iou"):
        text, st = iou_section(res, n_boot, paper_col)
        stats["iou"] = st
        parts += [text, ""]
    if "cdf/nus" in ctx.inputs:
        text, st, pics = cdf_section(ctx, figdir)
        stats["cdf"] = st
        files += pics
        parts += [text, ""]
    if "qualitative/nus" in ctx.inputs:
        rec = ctx.record("qualitative/nus")
        src = ctx.inputs["qualitative/nus"] / rec["outputs"]["picture"]
        dst = figdir / "qualitative.png"
        atomic_write(dst, src.read_bytes())
        files.append(dst)
        stats["qualitative"] = rec["info"]
        parts += [
            "## Qualitative: one test scan, every init",
            "",
            f"{rec['info']['sequence']} scan {rec['info']['scan']} (the evaluated scan with "
            "the most moving non-ego points), each init's IoU_w/o-selected checkpoint.",
            "",
            "![qualitative](figures/qualitative.png)",
            "",
        ]
    text, st, pics = pretrain_section(res, figdir)
    if text:
        stats["pretrain"] = st
        files += pics
        parts += [text, ""]
    # --- run facts ---------------------------------------------------------------------------
    times = stage_times(ctx)
    files.append(
        plot_stage_times({k: v["wall_s"] for k, v in times.items()}, figdir / "stage_times.png")
    )
    runs = _runs(ctx)
    mach, vers = machine(), versions()
    total_wall = sum(v["wall_s"] for v in times.values())
    total_cpu = sum(v["cpu_s"] for v in times.values())
    parts += ["## Wall time, machine, versions", ""]
    parts.append(
        _md_table(
            ["stage kind", "stages", "wall min (summed)", "CPU min (summed)"],
            [
                [k, str(int(v["stages"])), f"{v['wall_s'] / 60:.1f}", f"{v['cpu_s'] / 60:.1f}"]
                for k, v in times.items()
            ]
            + [
                [
                    "all",
                    str(sum(int(v["stages"]) for v in times.values())),
                    f"{total_wall / 60:.1f}",
                    f"{total_cpu / 60:.1f}",
                ]
            ],
        )
    )
    parts += ["", "![stage times](figures/stage_times.png)", ""]
    if runs:
        first = min(r["started"] for r in runs)
        parts.append(
            f"Runs of the command: {len(runs)}; from the first start to this report "
            f"{(time.time() - first) / 60:.1f} min of wall time ("
            + "; ".join(
                f"{time.strftime('%Y-%m-%d %H:%M', time.localtime(r['started']))}: jobs "
                f"{r.get('jobs')}, threads {r.get('threads')}, {r.get('launcher')}, "
                + (f"{r['cpu']}, " if r.get("cpu") else "")
                + (f"commit {r['git']}, " if r.get("git") else "")
                + (f"{len(r['ran'])} stages run, " if isinstance(r.get("ran"), list) else "")
                + (f"{r['seconds'] / 60:.1f} min" if r.get("seconds") is not None else "this run")
                for r in runs
            )
            + "). A stage's wall time includes waiting for the CPU when other work shares the "
            "machine; its CPU time does not."
        )
        parts.append("")
    parts.append(
        f"Machine: {mach['cpu']}, {mach['cores']} cores, {mach['memory_gb']} GB, load "
        f"average {mach['load_average']} at the end; {mach['platform']}, Python "
        f"{mach['python']}."
    )
    parts.append("")
    parts.append("Versions: " + ", ".join(f"{k} {v}" for k, v in vers.items()) + ".")
    code_text, code_stats = code_section(ctx, runs)
    parts += ["", code_text]
    if any(p.get("overrides", {}).values()):
        parts += [
            "",
            "Overrides given on the command line: "
            + ", ".join(f"`{s}.{k}={v}`" for s, kv in p["overrides"].items() for k, v in kv)
            + ".",
        ]
    hashes = {role: ctx.record(role)["key"] for role in ctx.inputs}
    per_stage = {
        role: {k: ctx.record(role).get(k) for k in ("kind", "key", "wall_s", "cpu_s", "host")}
        for role in ctx.inputs
    }
    parts += [
        "",
        "<details><summary>Config hashes (stage keys)</summary>",
        "",
        _md_table(["stage", "key"], [[k, f"`{v}`"] for k, v in sorted(hashes.items())]),
        "",
        "</details>",
        "",
    ]
    report = folder / "report.md"
    atomic_write(report, "\n".join(parts))
    results = {
        "scale": p["scale"],
        "experiments": p["experiments"],
        "synthetic": p.get("synthetic"),
        "statistics": stats,
        "cells": res.cells,
        "stage_times": times,
        "stages": per_stage,
        "partial": p.get("partial"),
        "runs": runs,
        "machine": mach,
        "versions": vers,
        "stage_keys": hashes,
        "overrides": p.get("overrides", {}),
        "code_versions": code_stats,
        "pretrain_seeds": p.get("pretrain_seeds", 1),
    }
    atomic_write(folder / "results.json", json.dumps(_clean(results), indent=1, allow_nan=False))
    rows = csv_rows(res)
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    atomic_write(folder / "results.csv", buf.getvalue())
    names = [report, folder / "results.json", folder / "results.csv", *files]
    return [str(Path(f).relative_to(folder)) for f in names]


def code_section(ctx: Any, runs: list[dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """Every code version the report's stages ran with (the fingerprints of
    :mod:`topmos.reproduce.code`, per stage kind), the commits of the runs, and the stages kept
    across a code change (``--accept-code``)."""
    by_kind: dict[str, dict[str, int]] = {}
    for role in ctx.inputs:
        rec = ctx.record(role)
        code = rec.get("code") or "not recorded"
        k = by_kind.setdefault(rec["kind"], {})
        k[code] = k.get(code, 0) + 1
    accepted: dict[str, Any] = {}
    for r in runs:
        accepted.update(r.get("accepted") or {})
    commits = sorted({str(r["git"]) for r in runs if r.get("git")})
    mixed = sorted(k for k, v in by_kind.items() if len(v) > 1)
    rows = [
        [kind, "; ".join(f"`{c}` ({n} stages)" for c, n in sorted(v.items()))]
        for kind, v in sorted(by_kind.items())
    ]
    text = [
        "Code versions (fingerprint of the source each stage kind runs, hashed into its "
        "key): "
        + (
            "one per kind."
            if not mixed
            else f"**more than one for {', '.join(mixed)}** (a deliberate resume across a code "
            "change; the stages kept from the older code are listed below)."
        ),
        "",
        _md_table(["stage kind", "code fingerprints"], rows),
    ]
    if commits:
        text += ["", "Commits of the runs: " + ", ".join(f"`{c}`" for c in commits) + "."]
    if accepted:
        text += [
            "",
            f"Kept across a code change ({len(accepted)} stages): "
            + ", ".join(f"{n} (`{c}`)" for n, c in sorted(accepted.items())),
        ]
    return "\n".join(text), {"by_kind": by_kind, "commits": commits, "accepted": accepted}


def _runs(ctx: Any) -> list[dict[str, Any]]:
    """The invocations recorded in ``OUT/runs.json`` (informational: not an input of the key)."""
    out = ctx.folder.parents[2] / "runs.json"
    data = read_json(out) if out.is_file() else None
    return list((data or {}).get("runs", []))


def _clean(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        return _clean(x.item())
    return x


def _fraction_figure(
    res: Results, experiment: str, figdir: Path, plot: Callable[..., Path]
) -> Path:
    grid = res.grid(experiment)
    panels: dict[str, dict[str, dict[float, list[float]]]] = {}
    for s, m in MOS_COLUMNS:
        title = f"{METRIC_LABEL[m]}, {SEL_PHRASE[s]} checkpoint".replace(
            "checkpoint checkpoint", "checkpoint"
        )
        panels[title] = {}
        for f, by_init in grid.items():
            for init, cs in by_init.items():
                panels[title].setdefault(init, {})[f] = [res.value(c, s, m) for c in cs]
    return plot(panels, figdir / f"{experiment}.png", res.labels, TITLES[experiment])


def _bar_figure(res: Results, experiment: str, figdir: Path, plot: Callable[..., Path]) -> Path:
    grid = res.grid(experiment)
    groups: dict[str, dict[str, list[float]]] = {}
    for f, by_init in grid.items():
        for s, m in MOS_COLUMNS:
            name = f"{METRIC_LABEL[m]}\n({SEL_PHRASE[s]})" + (
                f", {100 * f:g} %" if len(grid) > 1 else ""
            )
            groups[name] = {i: [res.value(c, s, m) for c in cs] for i, cs in by_init.items()}
    return plot(groups, figdir / f"{experiment}.png", res.labels, "%", TITLES[experiment])
