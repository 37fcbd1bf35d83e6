"""The paper's MOS metrics (Sec. 4): Recall_obj, IoU_w/o, and the conventional IoU.

All metrics are accumulated over a whole split with :class:`MOSMetrics` (pooled counts, never a
mean of per-scan IoUs) and reported by :class:`MOSReport`. Label conventions (as everywhere in
topmos): ``mos`` is 0 static, 1 moving, -1 unknown; unknown points are ignored by every metric.

Definitions (sums run over all scans of the split)
--------------------------------------------------
Point sets:

* ``L``   = points with a known label (``mos != -1``),
* ``E``   = ego points (``ego_mask``; empty when a dataset has none, e.g. SemanticKITTI),
* ``G``   = ground-truth moving points (``mos == 1``), ``P`` = points predicted moving.

Point-level counts on a set ``S``: ``TP = |S∩G∩P|``, ``FP = |S∩P \\ G|``, ``FN = |S∩G \\ P|``,
``TN = |S \\ (G∪P)|``; ``IoU = TP / (TP + FP + FN)`` (NaN when the denominator is 0).

* ``IoU_w/o`` uses ``S = L \\ E``: moving IoU without ego points (the paper's main IoU).
* ``IoU``     uses ``S = L``: the conventional moving IoU, ego points included. Without ego points
  (``ego_mask`` None) both are equal; SemanticKITTI labels ego returns unlabeled, so there too.

Object recall (one object = one ground-truth moving object in one scan):

* the counted points of object ``i`` are ``O_i = {p : object_index[p] == i} ∩ G ∩ L \\ E``, i.e.
  its points that are ground-truth moving, labelled, and not ego. Unknown points are ignored (as in
  the IoU) and an ego point is never part of an object. Points of a box that are not moving in the
  ground truth (e.g. ground inside a box) can be neither TP nor FN, so they do not count either.
* ``TP_i = |O_i ∩ P|``, ``FN_i = |O_i \\ P|``; objects with ``|O_i| = 0`` are skipped.
* ``Recall_obj = (1/m) Σ_i TP_i / (TP_i + FN_i)`` over the ``m`` objects with ``|O_i| > 0``.
* ``Recall_obj[g]`` is the same mean over the objects of class group ``g`` (vehicle, cycle, human);
  ``Recall_obj[size bin]`` over objects whose size ``|O_i|`` (points) lies in that bin.

Moving points outside every object still count for both IoUs (reported as
``unassigned_moving_points``). The objects of a scan come from
:func:`topmos.data.objects.object_index_from_scan`; the semantic-kitti-api convention is in
:mod:`topmos.evaluation.kitti_api`.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from rich.console import Console
from rich.table import Table

from topmos.data.classes import GROUPS, MOS_MOVING, MOS_STATIC, MOS_UNKNOWN
from topmos.data.objects import object_index_from_scan
from topmos.data.scan import Scan

#: default lower edges of the object-size bins (points per object): [1,10) [10,50) [50,200) [200,∞)
SIZE_BINS: tuple[int, ...] = (1, 10, 50, 200)


def _ratio(num: int | float, den: int | float) -> float:
    return float(num) / float(den) if den > 0 else math.nan


def _json_float(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


@dataclass(frozen=True)
class Confusion:
    """Pooled point counts of the binary moving-vs-static decision on one point set."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    @property
    def iou(self) -> float:
        """Moving IoU = TP / (TP + FP + FN); NaN when there is no moving GT and no prediction."""
        return _ratio(self.tp, self.tp + self.fp + self.fn)

    @property
    def precision(self) -> float:
        """TP / (TP + FP)."""
        return _ratio(self.tp, self.tp + self.fp)

    @property
    def recall(self) -> float:
        """Point-level recall TP / (TP + FN) (pooled, so large objects dominate it)."""
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def total(self) -> int:
        return self.tp + self.fp + self.fn + self.tn

    def __add__(self, other: Confusion) -> Confusion:
        return Confusion(
            self.tp + other.tp, self.fp + other.fp, self.fn + other.fn, self.tn + other.tn
        )

    @staticmethod
    def from_masks(pred: np.ndarray, gt: np.ndarray) -> Confusion:
        """Counts from (N,) bool predicted-moving and ground-truth-moving masks of one point set."""
        tp = int(np.count_nonzero(pred & gt))
        fp = int(np.count_nonzero(pred)) - tp
        fn = int(np.count_nonzero(gt)) - tp
        return Confusion(tp, fp, fn, int(len(gt)) - tp - fp - fn)

    def to_dict(self) -> dict[str, Any]:
        return {
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "tn": self.tn,
            "iou": _json_float(self.iou),
            "precision": _json_float(self.precision),
            "recall": _json_float(self.recall),
        }


def size_bin_labels(edges: Iterable[int]) -> list[str]:
    """Names of the size bins with lower edges ``edges``: (1, 10, 50) -> ['1-9', '10-49', '50+']."""
    e = list(edges)
    out = [f"{a}-{b - 1}" for a, b in zip(e[:-1], e[1:], strict=True)]
    return out + [f"{e[-1]}+"]


@dataclass
class MOSReport:
    """All numbers of one evaluation (fractions in [0, 1]; NaN where undefined).

    recall_obj: mean per-object recall (see module docstring).
    recall_obj_by_group / objects_by_group: per class group (vehicle, cycle, human).
    recall_obj_by_size / objects_by_size: per object-size bin (points per object, ``size_bins``).
    iou_wo / confusion_wo: moving IoU and counts excluding ego points and unknown labels.
    iou / confusion: conventional moving IoU and counts including ego points (unknown excluded).
    num_objects: objects with at least one counted point; skipped_objects: objects that appeared in
    ``object_index`` but had no counted point (all unknown / ego / not moving in the GT).
    object_tp / object_points: summed TP_i and |O_i| over all objects.
    unassigned_moving_points: GT moving points (not ego) outside every object.
    extras: free-form numbers a caller attaches (e.g. the semantic-kitti-api ``iou_moving``);
    written under ``"extras"`` by :meth:`to_dict` when not empty.
    """

    recall_obj: float
    recall_obj_by_group: dict[str, float]
    objects_by_group: dict[str, int]
    recall_obj_by_size: dict[str, float]
    objects_by_size: dict[str, int]
    size_bins: tuple[int, ...]
    num_objects: int
    skipped_objects: int
    object_tp: int
    object_points: int
    iou_wo: float
    iou: float
    confusion_wo: Confusion
    confusion: Confusion
    num_scans: int
    num_points: int
    unknown_points: int
    ego_points: int
    unassigned_moving_points: int
    extras: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        return {
            "recall_obj": _json_float(self.recall_obj),
            "iou_wo": _json_float(self.iou_wo),
            "iou": _json_float(self.iou),
            "recall_obj_by_group": {k: _json_float(v) for k, v in self.recall_obj_by_group.items()},
            "objects_by_group": dict(self.objects_by_group),
            "recall_obj_by_size": {k: _json_float(v) for k, v in self.recall_obj_by_size.items()},
            "objects_by_size": dict(self.objects_by_size),
            "size_bins": list(self.size_bins),
            "num_objects": self.num_objects,
            "skipped_objects": self.skipped_objects,
            "object_tp": self.object_tp,
            "object_points": self.object_points,
            "confusion_wo": self.confusion_wo.to_dict(),
            "confusion": self.confusion.to_dict(),
            "num_scans": self.num_scans,
            "num_points": self.num_points,
            "unknown_points": self.unknown_points,
            "ego_points": self.ego_points,
            "unassigned_moving_points": self.unassigned_moving_points,
            **({"extras": self.extras} if self.extras else {}),
        }

    def table(self, title: str = "MOS evaluation") -> Any:
        """A :class:`rich.table.Table` (metric, value in %, objects / counts)."""

        def counts(c: Confusion) -> str:
            return f"TP {c.tp}  FP {c.fp}  FN {c.fn}  TN {c.tn}"

        t = Table(title=title)
        t.add_column("metric")
        t.add_column("value [%]", justify="right")
        t.add_column("support", justify="right")
        t.add_row("Recall_obj", format_percent(self.recall_obj), f"{self.num_objects} objects")
        for g, v in self.recall_obj_by_group.items():
            t.add_row(f"  Recall_obj {g}", format_percent(v), f"{self.objects_by_group[g]} objects")
        for b, v in self.recall_obj_by_size.items():
            t.add_row(
                f"  Recall_obj {b} pts", format_percent(v), f"{self.objects_by_size[b]} objects"
            )
        t.add_row("IoU_w/o", format_percent(self.iou_wo), counts(self.confusion_wo))
        t.add_row("IoU (with ego)", format_percent(self.iou), counts(self.confusion))
        return t

    def __str__(self) -> str:
        buf = io.StringIO()
        Console(file=buf, width=110, color_system=None).print(self.table())
        return buf.getvalue()


def format_percent(x: float | None) -> str:
    """``x`` (a fraction) in percent with 2 decimals; ``-`` for None or NaN."""
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * x:.2f}"


def comparison_table(reports: Mapping[str, MOSReport], title: str = "MOS results [%]") -> Any:
    """A rich table with one column per report: Recall_obj (+ per class group), IoU_w/o, IoU."""
    t = Table(title=title)
    t.add_column("metric", no_wrap=True)
    for name in reports:
        t.add_column(name, justify="right")
    first = next(iter(reports.values()))
    rows: list[tuple[str, Any]] = [("Recall_obj", lambda r: r.recall_obj)]
    for g in first.recall_obj_by_group:
        rows.append((f"  Recall_obj {g}", lambda r, g=g: r.recall_obj_by_group[g]))
    rows += [("IoU_w/o", lambda r: r.iou_wo), ("IoU (with ego)", lambda r: r.iou)]
    for label, get in rows:
        t.add_row(label, *(format_percent(get(r)) for r in reports.values()))
    t.add_row("moving objects", *(str(r.num_objects) for r in reports.values()))
    t.add_row("scans", *(str(r.num_scans) for r in reports.values()))
    return t


def _as_1d(name: str, a: np.ndarray | None, n: int | None, where: str) -> np.ndarray | None:
    if a is None:
        return None
    a = np.asarray(a)
    if a.ndim != 1:
        raise ValueError(f"{where}{name} must be 1-D (N,), got shape {a.shape}")
    if n is not None and len(a) != n:
        raise ValueError(f"{where}{name} has {len(a)} entries, expected {n}")
    return a


def _as_bool_mask(name: str, a: np.ndarray, where: str) -> np.ndarray:
    if a.dtype == np.bool_:
        return a
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{where}{name} must be bool (or 0/1 integers), got dtype {a.dtype}")
    if a.size and (a.min() < 0 or a.max() > 1):
        raise ValueError(
            f"{where}{name} must hold only 0/1, found values in [{a.min()}, {a.max()}]"
        )
    return a.astype(bool)


class MOSMetrics:
    """Accumulator of Recall_obj, IoU_w/o and IoU over a split (formulas in the module docstring).

    ``update`` once per scan (or per batch of scans: object ids are per ``update`` call, so two
    scans in one call must not share ids); ``compute`` any time; ``merge`` combines accumulators.
    """

    def __init__(self, size_bins: Iterable[int] = SIZE_BINS) -> None:
        bins = tuple(int(b) for b in size_bins)
        if not bins or bins[0] < 1 or any(b >= c for b, c in zip(bins[:-1], bins[1:], strict=True)):
            raise ValueError(f"size_bins must be increasing lower edges >= 1, got {bins}")
        self.size_bins = bins
        self.reset()

    def reset(self) -> None:
        self._conf_wo = Confusion()
        self._conf = Confusion()
        self._num_scans = 0
        self._num_points = 0
        self._unknown = 0
        self._ego = 0
        self._unassigned = 0
        self._skipped = 0
        # per-object records, one array per update call
        self._obj_points: list[np.ndarray] = []
        self._obj_tp: list[np.ndarray] = []
        self._obj_group: list[np.ndarray] = []
        self._obj_id: list[np.ndarray] = []
        self._obj_scan: list[np.ndarray] = []

    def update(
        self,
        pred_moving: np.ndarray,
        mos: np.ndarray,
        ego_mask: np.ndarray | None = None,
        object_index: np.ndarray | None = None,
        object_groups: Mapping[int, str | None] | None = None,
        name: str = "",
    ) -> None:
        """Add one scan.

        pred_moving: (N,) bool, predicted moving (False also for points never predicted).
        mos: (N,) int, ground truth: 0 static, 1 moving, -1 unknown (ignored).
        ego_mask: (N,) bool, True for ego-vehicle points, or None (no ego points).
        object_index: (N,) int64, -1 outside every moving object, else the id (>= 0) of the
            ground-truth moving object the point belongs to in this scan; None: no objects.
        object_groups: object id -> "vehicle" | "cycle" | "human" | None; must cover every id in
            ``object_index`` when given. None: no per-group breakdown.
        name: scan identifier used in error messages.
        """
        where = f"{name}: " if name else ""
        mos = np.asarray(mos)
        if mos.ndim != 1:
            raise ValueError(f"{where}mos must be 1-D (N,), got shape {mos.shape}")
        n = len(mos)
        pred = _as_bool_mask("pred_moving", _as_1d("pred_moving", pred_moving, n, where), where)
        if not np.issubdtype(mos.dtype, np.integer):
            raise ValueError(f"{where}mos must be integer labels (0/1/-1), got dtype {mos.dtype}")
        bad = (mos != MOS_STATIC) & (mos != MOS_MOVING) & (mos != MOS_UNKNOWN)
        if bad.any():
            raise ValueError(
                f"{where}mos may only hold 0 (static), 1 (moving), -1 (unknown); found "
                f"{np.unique(mos[bad])[:10].tolist()}"
            )
        ego = _as_1d("ego_mask", ego_mask, n, where)
        ego = np.zeros(n, bool) if ego is None else _as_bool_mask("ego_mask", ego, where)
        obj = _as_1d("object_index", object_index, n, where)
        if obj is not None:
            if not np.issubdtype(obj.dtype, np.integer):
                raise ValueError(f"{where}object_index must be integer, got dtype {obj.dtype}")
            if obj.size and obj.min() < -1:
                raise ValueError(f"{where}object_index must be -1 or an id >= 0, found {obj.min()}")

        labelled = mos != MOS_UNKNOWN
        gt = mos == MOS_MOVING
        keep_wo = labelled & ~ego
        counted = gt & ~ego  # implies labelled
        # objects first: every check that can fail runs before the accumulator changes
        skipped = 0
        records = None
        if obj is None:
            unassigned = int(np.count_nonzero(counted))
        else:
            in_obj = obj >= 0
            unassigned = int(np.count_nonzero(counted & ~in_obj))
            sel = counted & in_obj
            ids, inv = np.unique(obj[sel], return_inverse=True)
            npts = np.bincount(inv, minlength=len(ids)).astype(np.int64)
            tp = np.bincount(inv, weights=pred[sel], minlength=len(ids)).astype(np.int64)
            present = np.unique(obj[in_obj])
            skipped = len(present) - len(ids)
            groups = np.full(len(ids), -1, np.int8)
            if object_groups is not None:
                missing = [int(i) for i in present if int(i) not in object_groups]
                if missing:
                    raise ValueError(
                        f"{where}object_groups has no entry for object ids {missing[:10]}"
                    )
                for k, i in enumerate(ids.tolist()):
                    g = object_groups[i]
                    if g is not None:
                        if g not in GROUPS:
                            raise ValueError(
                                f"{where}object {i}: unknown class group {g!r} "
                                f"(expected one of {GROUPS} or None)"
                            )
                        groups[k] = GROUPS.index(g)
            records = (npts, tp, groups, ids.astype(np.int64))

        self._conf = self._conf + Confusion.from_masks(pred[labelled], gt[labelled])
        self._conf_wo = self._conf_wo + Confusion.from_masks(pred[keep_wo], gt[keep_wo])
        self._num_points += n
        self._unknown += int(np.count_nonzero(~labelled))
        self._ego += int(np.count_nonzero(ego))
        self._unassigned += unassigned
        self._skipped += skipped
        if records is not None:
            npts, tp, groups, ids64 = records
            self._obj_points.append(npts)
            self._obj_tp.append(tp)
            self._obj_group.append(groups)
            self._obj_id.append(ids64)
            self._obj_scan.append(np.full(len(ids64), self._num_scans, np.int64))
        self._num_scans += 1

    def update_from_scan(
        self,
        scan: Scan,
        pred_moving: np.ndarray,
        source: Literal["auto", "boxes", "instance"] = "auto",
        margin: float = 0.0,
    ) -> None:
        """Add one scan with ground truth ``scan.mos`` / ``ego_mask`` and objects from
        :func:`object_index_from_scan`. pred_moving: (N,) bool."""
        if scan.mos is None:
            raise ValueError(f"{scan.name or 'scan'}: has no MOS labels to evaluate against")
        index, groups = object_index_from_scan(scan, source=source, margin=margin)
        self.update(pred_moving, scan.mos, scan.ego_mask, index, groups, name=scan.name)

    def merge(self, other: MOSMetrics) -> None:
        """Add the counts of ``other`` (same size bins) to this accumulator."""
        if other.size_bins != self.size_bins:
            raise ValueError(f"size bins differ: {self.size_bins} vs {other.size_bins}")
        self._conf = self._conf + other._conf
        self._conf_wo = self._conf_wo + other._conf_wo
        for a in ("_num_points", "_unknown", "_ego", "_unassigned", "_skipped"):
            setattr(self, a, getattr(self, a) + getattr(other, a))
        self._obj_points += other._obj_points
        self._obj_tp += other._obj_tp
        self._obj_group += other._obj_group
        self._obj_id += other._obj_id
        self._obj_scan += [s + self._num_scans for s in other._obj_scan]
        self._num_scans += other._num_scans

    def objects(self) -> dict[str, np.ndarray]:
        """Per-object records (M,) arrays: scan (update index), id, group ('' none), points, tp."""

        def cat(parts: list[np.ndarray], dtype: Any) -> np.ndarray:
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        g = cat(self._obj_group, np.int8)
        names = np.array([*GROUPS, ""], dtype=object)
        return {
            "scan": cat(self._obj_scan, np.int64),
            "id": cat(self._obj_id, np.int64),
            "group": names[np.where(g < 0, len(GROUPS), g)].astype(str),
            "points": cat(self._obj_points, np.int64),
            "tp": cat(self._obj_tp, np.int64),
        }

    def compute(self) -> MOSReport:
        """The report over everything added so far."""
        o = self.objects()
        npts, tp, grp = o["points"], o["tp"], o["group"]
        rec = tp / np.maximum(npts, 1)

        def mean(mask: np.ndarray) -> float:
            return float(rec[mask].mean()) if mask.any() else math.nan

        labels = size_bin_labels(self.size_bins)
        bin_of = np.digitize(npts, self.size_bins) - 1  # npts >= 1 >= edges[0], so bin >= 0
        return MOSReport(
            recall_obj=mean(np.ones(len(rec), bool)),
            recall_obj_by_group={g: mean(grp == g) for g in GROUPS},
            objects_by_group={g: int(np.count_nonzero(grp == g)) for g in GROUPS},
            recall_obj_by_size={lab: mean(bin_of == k) for k, lab in enumerate(labels)},
            objects_by_size={
                lab: int(np.count_nonzero(bin_of == k)) for k, lab in enumerate(labels)
            },
            size_bins=self.size_bins,
            num_objects=len(rec),
            skipped_objects=self._skipped,
            object_tp=int(tp.sum()),
            object_points=int(npts.sum()),
            iou_wo=self._conf_wo.iou,
            iou=self._conf.iou,
            confusion_wo=self._conf_wo,
            confusion=self._conf,
            num_scans=self._num_scans,
            num_points=self._num_points,
            unknown_points=self._unknown,
            ego_points=self._ego,
            unassigned_moving_points=self._unassigned,
        )


#: per-point outcome codes of :func:`point_outcomes` (for TP / FP / FN / TN pictures)
OUTCOME_IGNORED, OUTCOME_TN, OUTCOME_FP, OUTCOME_FN, OUTCOME_TP = -1, 0, 1, 2, 3


def point_outcomes(
    pred_moving: np.ndarray, mos: np.ndarray, ego_mask: np.ndarray | None = None
) -> np.ndarray:
    """(N,) int8 outcome of each point under IoU_w/o: 3 TP, 2 FN, 1 FP, 0 TN, -1 ignored
    (unknown label or ego point). pred_moving: (N,) bool; mos: (N,) 0/1/-1; ego_mask: (N,) bool."""
    pred = np.asarray(pred_moving, dtype=bool)
    mos = np.asarray(mos)
    if pred.shape != mos.shape or pred.ndim != 1:
        raise ValueError(f"pred_moving {pred.shape} and mos {mos.shape} must be equal (N,) arrays")
    gt = mos == MOS_MOVING
    out = (2 * gt + pred).astype(np.int8)  # 0 TN, 1 FP, 2 FN, 3 TP
    out[mos == MOS_UNKNOWN] = OUTCOME_IGNORED
    if ego_mask is not None:
        out[np.asarray(ego_mask, dtype=bool)] = OUTCOME_IGNORED
    return out
