"""What is in a dataset: per-sequence statistics (``topmos info``), the summary of a simulated
set (``topmos simulate``) and a picture of one scan (``topmos show``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import matplotlib
import numpy as np

from topmos.data.classes import CLASS_GROUP, CLASS_NAMES, GROUPS, MOS_MOVING, MOS_UNKNOWN
from topmos.data.registry import open_dataset
from topmos.data.scan import Sequence
from topmos.io import Progress, ProgressArg
from topmos.viz.bev import plot_scan_bev


class DatasetStats:
    """Running statistics over the scans of (simulated) sequences with boxes: points per scan,
    moving / unknown / ego points, objects per class and how many of them ever move."""

    def __init__(self) -> None:
        self.n_pts: list[int] = []
        self.n_mov = self.n_unk = self.n_ego = self.n_mov_obj = 0
        self.objects: Counter[str] = Counter()
        self.moving_objects: Counter[str] = Counter()

    def add(self, seq: Sequence) -> None:
        seen: dict[int, int] = {}
        ever_moving: set[int] = set()
        for scan in seq:
            self.n_pts.append(len(scan))
            if scan.mos is not None:
                self.n_mov += int((scan.mos == MOS_MOVING).sum())
                self.n_unk += int((scan.mos == MOS_UNKNOWN).sum())
            if scan.ego_mask is not None:
                self.n_ego += int(scan.ego_mask.sum())
                if scan.mos is not None:
                    self.n_mov_obj += int(((scan.mos == MOS_MOVING) & ~scan.ego_mask).sum())
            if scan.boxes is not None:
                b = scan.boxes
                for inst, cls, mv in zip(b.instance, b.cls, b.moving, strict=True):
                    seen[int(inst)] = int(cls)
                    if mv == MOS_MOVING:
                        ever_moving.add(int(inst))
        for inst, cls in seen.items():
            self.objects[CLASS_NAMES[cls]] += 1
            if inst in ever_moving:
                self.moving_objects[CLASS_NAMES[cls]] += 1

    def summary(self) -> dict[str, Any]:
        total = max(sum(self.n_pts), 1)
        return {
            "scans": len(self.n_pts),
            "points_per_scan": float(np.mean(self.n_pts)) if self.n_pts else 0.0,
            "points_min": int(min(self.n_pts, default=0)),
            "points_max": int(max(self.n_pts, default=0)),
            "moving_pct": 100.0 * self.n_mov / total,
            "moving_obj_pct": 100.0 * self.n_mov_obj / total,
            "unknown_pct": 100.0 * self.n_unk / total,
            "ego_pct": 100.0 * self.n_ego / total,
            "objects": dict(self.objects),
            "moving_objects": dict(self.moving_objects),
        }


@dataclass
class SequenceInfo:
    """Counts of one sequence (or of all, ``name == "all"``): points, static / moving / unknown /
    ego points, and moving objects (instances with moving points) per class group."""

    name: str
    scans: int
    points: int = 0
    static: int = 0
    moving: int = 0
    unknown: int = 0
    ego: int = 0
    moving_objects: dict[str, int] = field(default_factory=lambda: dict.fromkeys(GROUPS, 0))

    def percent(self, what: str) -> float:
        return 100.0 * getattr(self, what) / max(self.points, 1)


@dataclass
class DatasetInfo:
    """What :func:`dataset_info` found: the dataset kind and root, its splits, one row per
    sequence and the totals."""

    kind: str
    root: Path
    splits: list[str]
    sequences: list[SequenceInfo]
    total: SequenceInfo


def sequence_info(seq: Sequence, max_scans: int = 0) -> SequenceInfo:
    """The counts of ``seq`` (its first ``max_scans`` scans; 0: all)."""
    n = len(seq) if max_scans <= 0 else min(len(seq), max_scans)
    info = SequenceInfo(seq.name, n)
    objs: dict[str, set[int]] = {g: set() for g in GROUPS}
    for i in range(n):
        scan = seq[i]
        info.points += len(scan)
        if scan.mos is not None:
            info.static += int((scan.mos == 0).sum())
            info.moving += int((scan.mos == 1).sum())
            info.unknown += int((scan.mos == -1).sum())
        if scan.ego_mask is not None:
            info.ego += int(scan.ego_mask.sum())
        if scan.mos is not None and scan.instance is not None and scan.semantic is not None:
            mv = (scan.mos == MOS_MOVING) & (scan.instance > 0)
            pairs = zip(scan.instance[mv].tolist(), scan.semantic[mv].tolist(), strict=True)
            for inst, cls in set(pairs):
                g = CLASS_GROUP.get(int(cls))
                if g is not None:
                    objs[g].add(int(inst))
    info.moving_objects = {g: len(objs[g]) for g in GROUPS}
    return info


def dataset_info(
    path: str | Path,
    kind: str | None = None,
    split: str | None = None,
    options: dict[str, Any] | None = None,
    max_scans: int = 0,
    progress: ProgressArg = True,
    console: Any = None,
) -> DatasetInfo:
    """Per-sequence statistics of the dataset at ``path`` (``split``: only its sequences;
    ``max_scans``: at most that many scans per sequence). DatasetError on unreadable data."""
    ds = open_dataset(path, kind, **(options or {}))
    seqs = ds.sequences(split)
    rows = []
    with Progress("reading scans", len(seqs), progress, console, transient=True) as bar:
        for seq in seqs:
            rows.append(sequence_info(seq, max_scans))
            bar.advance()
    total = SequenceInfo("all", sum(r.scans for r in rows))
    for r in rows:
        for what in ("points", "static", "moving", "unknown", "ego"):
            setattr(total, what, getattr(total, what) + getattr(r, what))
        for g in GROUPS:
            total.moving_objects[g] += r.moving_objects[g]
    return DatasetInfo(ds.kind, ds.root, ds.split_names(), rows, total)


def show_scan(
    path: str | Path,
    out: str | Path,
    sequence: str,
    scan: int = 0,
    kind: str | None = None,
    color_by: Literal["mos", "class"] = "mos",
    options: dict[str, Any] | None = None,
) -> Path:
    """A bird's-eye view of scan ``scan`` of ``sequence`` with labels and boxes, written to
    ``out``; unlabelled data (custom scans, the KITTI test split) are coloured by height."""
    if color_by not in ("mos", "class"):
        raise ValueError(f"color_by must be mos or class, got {color_by!r}")
    ds = open_dataset(path, kind, **(options or {}))
    seq = ds.sequence(sequence)
    s = seq[scan]
    colors = None
    if (color_by == "mos" and s.mos is None) or (color_by == "class" and s.semantic is None):
        z = s.points[:, 2]
        zn = (z - np.percentile(z, 2)) / max(float(np.ptp(z)), 1e-6)
        colors = matplotlib.colormaps["viridis"](np.clip(zn, 0, 1))[:, :3]
    title = f"{ds.kind} {seq.name} scan {scan}"
    return plot_scan_bev(s, out, title=title, color_by=color_by, colors=colors)
