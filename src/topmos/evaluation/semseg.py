"""Semantic-segmentation metrics: per-class IoU and mIoU from one confusion matrix over a split.

:class:`SemsegConfusion` accumulates ``conf[gt, pred]`` (rows: ground truth, columns: prediction)
over every point of every scan of a split, in a label space's train indices
(:mod:`topmos.data.label_spaces`): ``gt == 0`` is the ignored class, ``pred == 0`` a point that
received no prediction. :meth:`SemsegConfusion.compute` scores it in one of two conventions.

For every class ``c >= 1``, over the points whose ground truth is not ignored (both conventions
drop ground-truth row 0, so ignored points never count, whatever was predicted there)::

    TP_c = conf[c, c]    FP_c = sum_{g>=1} conf[g, c] - TP_c    FN_c = sum_p conf[c, p] - TP_c

A point predicted 0 is a false negative of its true class (the semantic-kitti-api treats it so;
the devkit refuses such predictions, see below), so unpredicted points can never raise a score.

``nuscenes`` (``nuscenes.eval.lidarseg``, devkit 1.2.0 ``ConfusionMatrix``):
    ``IoU_c = TP_c / float32(TP_c + FP_c + FN_c)``, NaN when that union is 0; ``mIoU`` is the
    ``nanmean`` over the classes. So a class absent from the ground truth and never predicted is
    left out of the mean, but a class absent from the ground truth that *was* predicted counts with
    IoU 0. The devkit also zeroes column 0, and asserts that every prediction is in 1..16, so a
    valid submission has no column 0 and the rule above gives its number exactly (the union is cast
    to float32 as the devkit does).
``kitti`` (semantic-kitti-api ``evaluate_semantics.py`` with ``auxiliary/np_ioueval.py``):
    ``IoU_c = TP_c / (TP_c + FP_c + FN_c + 1e-15)`` and ``mIoU`` is the plain mean over **all**
    non-ignored classes: a class absent from the ground truth scores 0 and pulls the mean down.
    The api stores the matrix as ``conf[pred, gt]`` and zeroes the ignored ground-truth columns,
    which is the row drop above.

Both report ``miou_present``: the mean IoU over the classes present in the split's ground truth
(at least one non-ignored point), so classes absent from a split are excluded from it. The classes
absent from the split are listed in :attr:`SemsegReport.absent`. On a split where every class is
present (nuScenes val, SemanticKITTI 08) ``miou == miou_present`` in the devkit convention and
within 1e-15 relative in the api convention.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from topmos.data.label_spaces import IGNORE_INDEX, KITTI_19, KITTI_API_LUT_SIZE, LabelSpace
from topmos.io import atomic_write

Convention = Literal["nuscenes", "kitti"]
CONVENTIONS: tuple[str, ...] = ("nuscenes", "kitti")
CONFUSION_FORMAT = "topmos-semseg-confusion-v1"
#: the semantic-kitti-api's epsilon in the IoU denominator
KITTI_EPS = 1e-15
#: the official convention of each label space's benchmark
CONVENTION_OF_SPACE: dict[str, str] = {"nuscenes16": "nuscenes", "kitti19": "kitti"}


def _json_float(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


@dataclass(frozen=True)
class ClassIoU:
    """One class of a report: its IoU (NaN: undefined in the devkit convention) and counts."""

    index: int
    name: str
    iou: float
    tp: int
    fp: int
    fn: int
    gt_points: int  # ground-truth points of the class in the split

    @property
    def present(self) -> bool:
        return self.gt_points > 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "name": self.name,
            "iou": _json_float(self.iou),
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "gt_points": self.gt_points,
            "present": self.present,
        }


@dataclass(frozen=True)
class SemsegReport:
    """Per-class IoU and mIoU of a split in one convention (fractions in [0, 1]).

    miou: the convention's official mean (module docstring). miou_present: mean over the classes
    present in the ground truth. ignored_points: points with an ignored ground truth.
    unpredicted_points: non-ignored points that received no prediction (counted as misses).
    """

    convention: str
    label_space: str | None
    classes: tuple[ClassIoU, ...]
    miou: float
    miou_present: float
    ignored_points: int
    unpredicted_points: int

    @property
    def iou(self) -> dict[str, float]:
        """Class name -> IoU."""
        return {c.name: c.iou for c in self.classes}

    @property
    def present(self) -> list[str]:
        return [c.name for c in self.classes if c.present]

    @property
    def absent(self) -> list[str]:
        """Classes with no ground-truth point in the split (excluded from ``miou_present``)."""
        return [c.name for c in self.classes if not c.present]

    def to_dict(self) -> dict[str, Any]:
        return {
            "convention": self.convention,
            "label_space": self.label_space,
            "miou": _json_float(self.miou),
            "miou_present": _json_float(self.miou_present),
            "present_classes": self.present,
            "absent_classes": self.absent,
            "ignored_points": self.ignored_points,
            "unpredicted_points": self.unpredicted_points,
            "classes": [c.to_dict() for c in self.classes],
        }

    def table(self, title: str = "semantic segmentation") -> Any:
        """A rich Table: one row per class, then the means."""
        from rich.table import Table

        caption = "absent: no ground-truth point in the split, excluded from mIoU (present)"
        if self.convention == "kitti":
            caption += "; the official KITTI mIoU counts absent classes as 0"
        else:
            caption += "; the official nuScenes mIoU counts an absent class only if predicted (0)"
        t = Table(title=f"{title} ({self.convention} convention)", caption=caption)
        t.add_column("class")
        t.add_column("IoU %", justify="right")
        t.add_column("GT points", justify="right")
        t.add_column("TP / FP / FN", justify="right")
        for c in self.classes:
            iou = "-" if math.isnan(c.iou) else f"{100 * c.iou:.2f}"
            note = "" if c.present else " (absent)"
            t.add_row(c.name + note, iou, str(c.gt_points), f"{c.tp} / {c.fp} / {c.fn}")
        for label, v in (("mIoU", self.miou), ("mIoU (present classes)", self.miou_present)):
            t.add_row(f"[bold]{label}[/bold]", "-" if math.isnan(v) else f"{100 * v:.2f}", "", "")
        return t

    def __str__(self) -> str:
        lines = [
            f"{self.convention}: mIoU {self.miou:.4f}, present classes {self.miou_present:.4f}"
        ]
        lines += [
            f"  {c.name}: {c.iou:.4f}" + ("" if c.present else " (absent)") for c in self.classes
        ]
        return "\n".join(lines)


class SemsegConfusion:
    """Pooled ``(C, C)`` int64 confusion matrix ``conf[gt, pred]`` over a split.

    class_names: (C,) names of the train indices; index 0 is the ignored class (ground truth) and
    "not predicted" (prediction). label_space: the space's name, recorded when saved.
    """

    def __init__(self, class_names: Sequence[str], label_space: str | None = None) -> None:
        self.class_names = tuple(str(n) for n in class_names)
        if len(self.class_names) < 2:
            raise ValueError("a confusion matrix needs the ignored class and at least one class")
        self.label_space = label_space
        c = len(self.class_names)
        self.conf = np.zeros((c, c), dtype=np.int64)

    @classmethod
    def for_space(cls, space: LabelSpace) -> SemsegConfusion:
        return cls(space.class_names, space.name)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def update(self, gt: np.ndarray, pred: np.ndarray, where: str = "") -> None:
        """Add one scan. gt, pred: (N,) integer train indices in ``0..C-1``."""
        c = self.num_classes
        g = np.asarray(gt).reshape(-1)
        p = np.asarray(pred).reshape(-1)
        at = f"{where}: " if where else ""
        if g.shape != p.shape:
            raise ValueError(f"{at}{len(g)} ground-truth labels but {len(p)} predictions")
        for name, a in (("ground truth", g), ("prediction", p)):
            if not np.issubdtype(a.dtype, np.integer):
                raise ValueError(f"{at}{name} must be integer class indices, got {a.dtype}")
            if a.size and (a.min() < 0 or a.max() >= c):
                raise ValueError(
                    f"{at}{name} class {int(a.max()) if a.max() >= c else int(a.min())} is "
                    f"outside 0..{c - 1}"
                )
        idx = g.astype(np.int64) * c + p.astype(np.int64)
        self.conf += np.bincount(idx, minlength=c * c).reshape(c, c)

    def merge(self, other: SemsegConfusion) -> SemsegConfusion:
        """Add another accumulator of the same classes (e.g. from another rank); returns self."""
        if other.class_names != self.class_names:
            raise ValueError("cannot merge confusion matrices of different classes")
        self.conf += other.conf
        return self

    def compute(self, convention: Convention = "nuscenes") -> SemsegReport:
        """Per-class IoU and mIoU in ``convention`` (``nuscenes`` or ``kitti``)."""
        if convention not in CONVENTIONS:
            raise ValueError(f"unknown convention {convention!r}; use one of {CONVENTIONS}")
        conf = self.conf
        valid = conf[IGNORE_INDEX + 1 :]  # ground-truth rows that count
        tp = np.diagonal(conf)[1:].copy()
        gt_points = valid.sum(axis=1)
        fn = gt_points - tp  # includes the points predicted 0 (not predicted)
        fp = valid.sum(axis=0)[1:] - tp
        union = tp + fp + fn
        if convention == "nuscenes":
            # the devkit divides by the union cast to float32 (ConfusionMatrix.get_per_class_iou)
            with np.errstate(divide="ignore", invalid="ignore"):
                iou = tp / union.astype(np.float32)
            # the devkit's nanmean runs over all C entries, the ignored one NaN: the same values,
            # but the summation order (numpy's pairwise sum) must match for a bit-equal mean
            full = np.concatenate([[np.nan], iou])
            miou = float(np.nanmean(full)) if np.isfinite(iou).any() else math.nan
        else:
            iou = tp / (union + KITTI_EPS)
            miou = float(iou.mean())
        present = gt_points > 0
        miou_present = float(iou[present].mean()) if present.any() else math.nan
        classes = tuple(
            ClassIoU(
                index=k + 1,
                name=self.class_names[k + 1],
                iou=float(iou[k]),
                tp=int(tp[k]),
                fp=int(fp[k]),
                fn=int(fn[k]),
                gt_points=int(gt_points[k]),
            )
            for k in range(len(tp))
        )
        return SemsegReport(
            convention=convention,
            label_space=self.label_space,
            classes=classes,
            miou=miou,
            miou_present=miou_present,
            ignored_points=int(conf[IGNORE_INDEX].sum()),
            unpredicted_points=int(valid[:, 0].sum()),
        )

    # -- saving --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CONFUSION_FORMAT,
            "label_space": self.label_space,
            "class_names": list(self.class_names),
            "ignore_index": IGNORE_INDEX,
            "layout": "conf[gt][pred]: rows ground truth, columns prediction (column 0: none)",
            "matrix": self.conf.tolist(),
        }

    def save(self, path: str | Path) -> Path:
        """Write the matrix and its classes as JSON (atomically)."""
        path = Path(path)
        atomic_write(path, json.dumps(self.to_dict(), indent=1).encode())
        return path

    @classmethod
    def load(cls, path: str | Path) -> SemsegConfusion:
        """Read a matrix written by :meth:`save`; errors name the file and the problem."""
        path = Path(path)
        try:
            obj = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such confusion-matrix file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not a JSON confusion-matrix file ({exc})") from exc
        if not isinstance(obj, dict) or obj.get("format") != CONFUSION_FORMAT:
            raise ValueError(f"{path}: not a topmos semantic confusion matrix ({CONFUSION_FORMAT})")
        names = obj.get("class_names")
        if not isinstance(names, list) or len(names) < 2:
            raise ValueError(f"{path}: class_names must list the ignored class and the classes")
        c = len(names)
        try:
            m = np.asarray(obj.get("matrix"))
        except ValueError:  # ragged rows
            m = np.zeros(0)
        if m.shape != (c, c):
            raise ValueError(f"{path}: matrix has shape {m.shape}, expected ({c}, {c})")
        if not np.issubdtype(m.dtype, np.integer) or (m < 0).any():
            raise ValueError(f"{path}: matrix entries must be non-negative integer counts")
        out = cls(names, obj.get("label_space"))
        out.conf = m.astype(np.int64)
        return out


# --- the semantic-kitti-api label words ---------------------------------------------------------


def kitti_semantic_classes(raw: np.ndarray, where: str = "") -> np.ndarray:
    """(N,) raw SemanticKITTI label words (labels or predictions, instance in the upper 16 bits)
    -> (N,) uint8 19-class train indices, exactly as ``evaluate_semantics.py`` maps them.

    The api's lookup table has 359 entries (ids not in the learning map -> 0 = ignored); it would
    crash on an id >= 359, which is a clear error here.
    """
    sem = np.asarray(raw).astype(np.int64, copy=False).reshape(-1) & 0xFFFF
    if sem.size and sem.max() >= KITTI_API_LUT_SIZE:
        raise ValueError(
            f"{where + ': ' if where else ''}semantic id {int(sem.max())} is outside the "
            f"semantic-kitti-api label map (ids < {KITTI_API_LUT_SIZE})"
        )
    return KITTI_19.raw_to_train[sem]
