"""The semantic-kitti-api MOS convention against a naive reading of it and against MOSMetrics."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.evaluation.kitti_api import (
    KITTI_MOS_LUT,
    kitti_labels_to_mos,
    kitti_mos_classes,
    kitti_mos_iou,
)
from topmos.evaluation.metrics import MOSMetrics

_STATIC_IDS = [9, 10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52, 60, 70]
_STATIC_IDS += [71, 72, 80, 81, 99]


def _random_kitti(rng, n):
    """Raw label words: unlabeled/outlier, static ids, moving ids, unmapped ids, instance bits."""
    pool = np.array([0, 1, 12, 100, 250, *_STATIC_IDS, *range(251, 260)])
    sem = rng.choice(pool, n)
    inst = rng.integers(0, 40, n)
    return (sem | (inst << 16)).astype(np.uint32)


def _naive_moving_iou(labels, preds):
    """Straightforward reading of the convention: GT 0/1 and unmapped ids ignored, moving =
    251..259, static = listed static ids; predictions not moving count as not moving."""
    tp = fp = fn = 0
    for lab, prd in zip(labels, preds, strict=True):
        for lw, pw in zip(lab.tolist(), prd.tolist(), strict=True):
            g, p = lw & 0xFFFF, pw & 0xFFFF
            g_mov, g_sta = 251 <= g <= 259, g in _STATIC_IDS
            p_mov = 251 <= p <= 259
            if not (g_mov or g_sta):
                continue
            tp += g_mov and p_mov
            fp += g_sta and p_mov
            fn += g_mov and not p_mov
    return tp / (tp + fp + fn)


def test_kitti_map_matches_yaml():
    assert len(KITTI_MOS_LUT) == 359
    assert kitti_mos_classes(np.array([0, 1, 9, 10, 99, 251, 259, 12, 300])).tolist() == [
        0,
        0,
        1,
        1,
        1,
        2,
        2,
        0,
        0,
    ]
    # instance bits are ignored, also through int32 words with the sign bit set
    w = np.array([252 | (0x8001 << 16)], np.uint32)
    assert kitti_mos_classes(w).tolist() == [2]
    assert kitti_mos_classes(w.view(np.int32)).tolist() == [2]
    assert kitti_labels_to_mos(np.array([0, 40, 254])).tolist() == [-1, 0, 1]
    with pytest.raises(ValueError, match="f.label: semantic id 400"):
        kitti_mos_classes(np.array([400]), where="f.label")


def test_kitti_mos_iou_equals_naive_and_mosmetrics():
    rng = np.random.default_rng(0)
    labels = [_random_kitti(rng, 300) for _ in range(4)]
    preds = []
    for lab in labels:
        gt_mov = kitti_mos_classes(lab) == 2
        p = np.where(rng.random(len(lab)) < np.where(gt_mov, 0.7, 0.2), 251, 9).astype(np.uint32)
        p[rng.random(len(lab)) < 0.1] = 0  # never predicted
        p[rng.random(len(lab)) < 0.05] = 252  # other moving id: still moving
        preds.append(p)
    res = kitti_mos_iou(labels, preds)
    naive = _naive_moving_iou(labels, preds)
    assert res.iou_moving == pytest.approx(naive, rel=1e-12)
    assert 0.2 < naive < 0.9
    # the 3x3 matrix counts every point; column 0 is dropped only in tp/fp/fn
    assert res.conf.sum() == sum(len(x) for x in labels)

    m = MOSMetrics()
    for lab, p in zip(labels, preds, strict=True):
        m.update(kitti_mos_classes(p) == 2, kitti_labels_to_mos(lab))
    r = m.compute()
    assert r.iou == pytest.approx(res.iou_moving, rel=1e-12)
    assert r.iou_wo == r.iou
    assert (r.confusion.tp, r.confusion.fp, r.confusion.fn) == (res.tp[2], res.fp[2], res.fn[2])
    # single-array form and the static IoU
    one = kitti_mos_iou(np.concatenate(labels), np.concatenate(preds))
    assert one.iou_moving == pytest.approx(res.iou_moving)
    assert 0.0 < one.iou_static < 1.0
    with pytest.raises(ValueError, match="label has 3 points, prediction 2"):
        kitti_mos_iou(np.zeros(3, np.uint32), np.zeros(2, np.uint32))
