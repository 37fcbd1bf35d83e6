"""The semantic-kitti-api MOS convention (``evaluate_mos.py``), reproduced from raw label words.

:func:`kitti_mos_iou` computes the api's number from raw ``.label`` arrays; :func:`kitti_labels_to_mos`
maps such arrays onto topmos' labels (-1 / 0 / 1), under which
``MOSMetrics(...).compute().iou`` equals the api's ``iou_moving`` (see docs/metrics.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: semantic-kitti-api ``semantic-kitti-mos.yaml`` learning_map: raw id -> 0 unlabeled/1 static/2 moving
KITTI_MOS_LEARNING_MAP: dict[int, int] = {
    0: 0,
    1: 0,
    **{
        k: 1
        for k in (9, 10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52, 60, 70)
        + (71, 72, 80, 81, 99)
    },
    **{k: 2 for k in range(251, 260)},
}
#: the api's LUT has max_key + 100 entries, zero-filled (ids not in the map are unlabeled)
KITTI_MOS_LUT: np.ndarray = np.zeros(max(KITTI_MOS_LEARNING_MAP) + 100, dtype=np.int32)
KITTI_MOS_LUT[list(KITTI_MOS_LEARNING_MAP)] = list(KITTI_MOS_LEARNING_MAP.values())
#: learning_map_inv: what to write in a prediction file for unlabeled / static / moving
KITTI_MOS_INV: tuple[int, int, int] = (0, 9, 251)


def kitti_mos_classes(raw: np.ndarray, where: str = "") -> np.ndarray:
    """(N,) raw SemanticKITTI label words (uint32/int32; instance in the upper 16 bits) -> (N,)
    int32 in {0 unlabeled, 1 static, 2 moving} exactly as ``evaluate_mos.py`` maps them.

    The api would crash (IndexError) on a semantic id >= 359; here that is a clear error.
    """
    sem = np.asarray(raw).astype(np.int64, copy=False).reshape(-1) & 0xFFFF
    if sem.size and sem.max() >= len(KITTI_MOS_LUT):
        raise ValueError(
            f"{where + ': ' if where else ''}semantic id {int(sem.max())} is outside the MOS label "
            f"map (ids < {len(KITTI_MOS_LUT)})"
        )
    return KITTI_MOS_LUT[sem]


def kitti_labels_to_mos(raw: np.ndarray, where: str = "") -> np.ndarray:
    """(N,) raw SemanticKITTI label words -> (N,) int8 topmos MOS labels (-1 / 0 / 1)."""
    return (kitti_mos_classes(raw, where) - 1).astype(np.int8)


@dataclass
class KittiMOSResult:
    """semantic-kitti-api MOS evaluation. conf: (3, 3) int64, ``conf[pred, gt]`` over
    {0 unlabeled, 1 static, 2 moving}; tp/fp/fn: (3,) after zeroing the ignored GT column 0."""

    conf: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    iou: np.ndarray  # (3,) tp / (tp + fp + fn + 1e-15), as the api

    @property
    def iou_moving(self) -> float:
        """The number ``evaluate_mos.py`` prints as ``iou_moving``."""
        return float(self.iou[2])

    @property
    def iou_static(self) -> float:
        return float(self.iou[1])

    def to_dict(self) -> dict[str, Any]:
        return {
            "iou_moving": self.iou_moving,
            "iou_static": self.iou_static,
            "conf_pred_by_gt": self.conf.tolist(),
            "tp": self.tp.tolist(),
            "fp": self.fp.tolist(),
            "fn": self.fn.tolist(),
        }


class KittiMOSEvaluator:
    """Pooled 3x3 confusion matrix over a split, semantic-kitti-api ``evaluate_mos.py`` style."""

    def __init__(self) -> None:
        self.conf = np.zeros((3, 3), dtype=np.int64)

    def add(
        self, label: np.ndarray, pred: np.ndarray, limit: int | None = None, where: str = ""
    ) -> None:
        """label, pred: (N,) raw label words of one scan (``limit``: only the first N points)."""
        gt = kitti_mos_classes(label, where)
        pr = kitti_mos_classes(pred, where)
        if limit is not None:
            gt, pr = gt[:limit], pr[:limit]
        if gt.shape != pr.shape:
            raise ValueError(
                f"{where + ': ' if where else ''}label has {len(gt)} points, prediction {len(pr)}"
            )
        np.add.at(self.conf, (pr, gt), 1)

    def result(self) -> KittiMOSResult:
        conf = self.conf.copy()
        conf[:, 0] = 0  # learning_ignore: GT class 0 (unlabeled/outlier) never counts
        tp = np.diag(conf).copy()
        fp = conf.sum(axis=1) - tp
        fn = conf.sum(axis=0) - tp
        return KittiMOSResult(self.conf.copy(), tp, fp, fn, tp / (tp + fp + fn + 1e-15))


def kitti_mos_iou(
    labels: np.ndarray | Iterable[np.ndarray],
    predictions: np.ndarray | Iterable[np.ndarray],
    limit: int | None = None,
) -> KittiMOSResult:
    """The semantic-kitti-api MOS IoU of raw label / prediction words (one (N,) array each, or
    iterables of per-scan arrays paired in order). ``.iou_moving`` is the benchmark number."""
    ev = KittiMOSEvaluator()
    if isinstance(labels, np.ndarray) and isinstance(predictions, np.ndarray):
        ev.add(labels, predictions, limit)
        return ev.result()
    lab, prd = list(labels), list(predictions)
    if len(lab) != len(prd):
        raise ValueError(f"{len(lab)} label arrays but {len(prd)} prediction arrays")
    for i, (a, b) in enumerate(zip(lab, prd, strict=True)):
        ev.add(a, b, limit, where=f"scan {i}")
    return ev.result()
