import json
import math

import numpy as np
import pytest

from topmos.evaluation.metrics import (
    Confusion,
    MOSMetrics,
    point_outcomes,
    size_bin_labels,
)


def _three_objects():
    """10 points: object 0 (4 pts) fully found, object 1 (4 pts) half found, object 2 (2) missed,
    plus 4 static points of which one is a false positive."""
    mos = np.array([1] * 10 + [0] * 4, np.int8)
    pred = np.array([1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0], bool)
    obj = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, -1, -1, -1, -1])
    groups = {0: "vehicle", 1: "human", 2: "human"}
    return pred, mos, obj, groups


def test_found_half_found_missed():
    pred, mos, obj, groups = _three_objects()
    m = MOSMetrics()
    m.update(pred, mos, None, obj, groups)
    r = m.compute()
    assert r.num_objects == 3
    assert r.recall_obj == pytest.approx((1.0 + 0.5 + 0.0) / 3)
    assert r.recall_obj_by_group["vehicle"] == pytest.approx(1.0)
    assert r.recall_obj_by_group["human"] == pytest.approx(0.25)
    assert math.isnan(r.recall_obj_by_group["cycle"])
    assert r.objects_by_group == {"vehicle": 1, "cycle": 0, "human": 2}
    # point level: TP 6, FN 4, FP 1, TN 3
    assert r.confusion_wo == Confusion(tp=6, fp=1, fn=4, tn=3)
    assert r.iou_wo == pytest.approx(6 / 11)
    assert r.iou == r.iou_wo  # no ego points
    assert r.object_tp == 6 and r.object_points == 10
    # pooled point recall (0.6) differs from the object mean (0.5): the metric is per object
    assert r.confusion_wo.recall == pytest.approx(0.6)


def test_ego_points_in_iou_not_in_iou_wo_and_never_objects():
    pred, mos, obj, groups = _three_objects()
    # 6 ego points: moving ego vehicle, all predicted moving; two of them claim object 2
    pred = np.concatenate([pred, np.ones(6, bool)])
    mos = np.concatenate([mos, np.ones(6, np.int8)])
    obj = np.concatenate([obj, [2, 2, -1, -1, -1, -1]])
    ego = np.r_[np.zeros(14, bool), np.ones(6, bool)]
    m = MOSMetrics()
    m.update(pred, mos, ego, obj, groups)
    r = m.compute()
    assert r.confusion_wo == Confusion(tp=6, fp=1, fn=4, tn=3)
    assert r.confusion == Confusion(tp=12, fp=1, fn=4, tn=3)
    assert r.iou == pytest.approx(12 / 17) and r.iou_wo == pytest.approx(6 / 11)
    assert r.iou > r.iou_wo  # ego points inflate the conventional IoU
    # ego points found as moving do not rescue object 2
    assert r.recall_obj == pytest.approx(0.5)
    assert r.ego_points == 6
    # ego points predicted wrong: only IoU changes
    pred2 = pred.copy()
    pred2[14:] = False
    m2 = MOSMetrics()
    m2.update(pred2, mos, ego, obj, groups)
    r2 = m2.compute()
    assert r2.confusion == Confusion(tp=6, fp=1, fn=10, tn=3)
    assert r2.confusion_wo == r.confusion_wo and r2.recall_obj == r.recall_obj


def test_unknown_labels_ignored_everywhere():
    pred, mos, obj, groups = _three_objects()
    m = MOSMetrics()
    m.update(pred, mos, None, obj, groups)
    ref = m.compute()
    # add unknown points, inside object 1 and outside, with arbitrary predictions
    pred_u = np.concatenate([pred, [True, False, True, True]])
    mos_u = np.concatenate([mos, [-1, -1, -1, -1]]).astype(np.int8)
    obj_u = np.concatenate([obj, [1, 1, -1, -1]])
    ego_u = np.r_[np.zeros(14, bool), [False, False, True, False]]
    m2 = MOSMetrics()
    m2.update(pred_u, mos_u, ego_u, obj_u, groups)
    r = m2.compute()
    assert r.confusion == ref.confusion and r.confusion_wo == ref.confusion_wo
    assert r.recall_obj == ref.recall_obj and r.object_points == ref.object_points
    assert r.unknown_points == 4


def test_objects_without_counted_points_are_skipped():
    pred, mos, obj, groups = _three_objects()
    # object 3: points all unknown; object 4: only static-labelled points (ground in a box)
    pred = np.concatenate([pred, [True, False, False]])
    mos = np.concatenate([mos, [-1, -1, 0]]).astype(np.int8)
    obj = np.concatenate([obj, [3, 3, 4]])
    groups = {**groups, 3: "cycle", 4: "cycle"}
    m = MOSMetrics()
    m.update(pred, mos, None, obj, groups)
    r = m.compute()
    assert r.num_objects == 3 and r.skipped_objects == 2
    assert r.recall_obj == pytest.approx(0.5)
    assert r.objects_by_group["cycle"] == 0 and math.isnan(r.recall_obj_by_group["cycle"])


def test_empty_split_is_nan_not_crash():
    m = MOSMetrics()
    m.update(np.zeros(3, bool), np.zeros(3, np.int8), None, np.full(3, -1), {})
    r = m.compute()
    assert r.num_objects == 0 and math.isnan(r.recall_obj) and math.isnan(r.iou_wo)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["recall_obj"] is None and d["confusion_wo"]["tn"] == 3


def test_size_bins():
    sizes = [1, 9, 10, 49, 50, 199, 200, 500]
    recalls_tp = [1, 0, 5, 49, 25, 0, 200, 100]  # TP per object
    obj, pred = [], []
    for k, (n, tp) in enumerate(zip(sizes, recalls_tp, strict=True)):
        obj += [k] * n
        pred += [True] * tp + [False] * (n - tp)
    obj = np.array(obj)
    m = MOSMetrics()
    m.update(np.array(pred), np.ones(len(obj), np.int8), None, obj, None)
    r = m.compute()
    assert list(r.objects_by_size) == ["1-9", "10-49", "50-199", "200+"]
    assert r.objects_by_size == {"1-9": 2, "10-49": 2, "50-199": 2, "200+": 2}
    assert r.recall_obj_by_size["1-9"] == pytest.approx(0.5)
    assert r.recall_obj_by_size["10-49"] == pytest.approx((0.5 + 1.0) / 2)
    assert r.recall_obj_by_size["50-199"] == pytest.approx(0.25)
    assert r.recall_obj_by_size["200+"] == pytest.approx(0.6)
    assert all(n == 0 for n in r.objects_by_group.values())  # no groups given
    m2 = MOSMetrics(size_bins=(1, 20))
    m2.update(np.array(pred), np.ones(len(obj), np.int8), None, obj, None)
    assert m2.compute().objects_by_size == {"1-19": 3, "20+": 5}
    assert size_bin_labels((1, 5)) == ["1-4", "5+"]
    with pytest.raises(ValueError):
        MOSMetrics(size_bins=(10, 5))


def _random_scan(rng, n=400, n_obj=6):
    mos = rng.choice(np.array([-1, 0, 1], np.int8), n, p=[0.1, 0.6, 0.3])
    pred = rng.random(n) < np.where(mos == 1, 0.7, 0.15)
    ego = rng.random(n) < 0.1
    obj = np.where(rng.random(n) < 0.8, rng.integers(0, n_obj, n), -1)
    obj[mos != 1] = np.where(rng.random(int((mos != 1).sum())) < 0.2, 0, -1)  # noise in boxes
    names = ["vehicle", "cycle", "human", None]
    groups = {i: names[int(rng.integers(0, 4))] for i in range(n_obj)}
    return pred, mos, ego, obj, groups


def _reference(scans):
    """Slow per-point reference of the module docstring's formulas."""
    tp = fp = fn = 0
    tpe = fpe = fne = 0
    recalls = []
    for pred, mos, ego, obj, _ in scans:
        per = {}
        for p, y, e, o in zip(pred, mos, ego, obj, strict=True):
            if y == -1:
                continue
            if y == 1 and p:
                tpe += 1
            elif y == 1:
                fne += 1
            elif p:
                fpe += 1
            if e:
                continue
            if y == 1 and p:
                tp += 1
            elif y == 1:
                fn += 1
            elif p:
                fp += 1
            if y == 1 and o >= 0:
                a, b = per.get(o, (0, 0))
                per[o] = (a + int(p), b + 1)
        recalls += [a / b for a, b in per.values()]
    return tp / (tp + fp + fn), tpe / (tpe + fpe + fne), float(np.mean(recalls)), len(recalls)


def test_matches_slow_reference_and_accumulation_equals_one_update():
    rng = np.random.default_rng(3)
    scans = [_random_scan(rng) for _ in range(5)]
    m = MOSMetrics()
    for s in scans:
        m.update(*s)
    r = m.compute()
    iou_wo, iou, rec, n_obj = _reference(scans)
    assert r.iou_wo == pytest.approx(iou_wo)
    assert r.iou == pytest.approx(iou)
    assert r.recall_obj == pytest.approx(rec)
    assert r.num_objects == n_obj

    # one big update with object ids made unique per scan
    big = [np.concatenate([s[k] for s in scans]) for k in range(3)]
    obj = np.concatenate([np.where(s[3] >= 0, s[3] + 100 * i, -1) for i, s in enumerate(scans)])
    groups = {k + 100 * i: g for i, s in enumerate(scans) for k, g in s[4].items()}
    one = MOSMetrics()
    one.update(*big, obj, groups)
    d1, d2 = r.to_dict(), one.compute().to_dict()
    assert d1.pop("num_scans") == 5 and d2.pop("num_scans") == 1
    assert d1 == d2

    # merging two accumulators equals accumulating everything in one
    a, b = MOSMetrics(), MOSMetrics()
    for s in scans[:2]:
        a.update(*s)
    for s in scans[2:]:
        b.update(*s)
    a.merge(b)
    assert a.compute().to_dict() == r.to_dict()
    assert len(a.objects()["points"]) == n_obj


def test_report_outputs():
    pred, mos, obj, groups = _three_objects()
    m = MOSMetrics()
    m.update(pred, mos, None, obj, groups)
    r = m.compute()
    text = str(r)
    assert "Recall_obj" in text and "50.00" in text and "IoU_w/o" in text
    d = json.loads(json.dumps(r.to_dict()))
    assert d["confusion_wo"] == {
        "tp": 6,
        "fp": 1,
        "fn": 4,
        "tn": 3,
        "iou": pytest.approx(6 / 11),
        "precision": pytest.approx(6 / 7),
        "recall": pytest.approx(0.6),
    }
    objs = m.objects()
    assert objs["group"].tolist() == ["vehicle", "human", "human"]
    assert objs["tp"].tolist() == [4, 2, 0] and objs["points"].tolist() == [4, 4, 2]


def test_bad_input_errors():
    m = MOSMetrics()
    with pytest.raises(ValueError, match="scanA: pred_moving has 2 entries"):
        m.update(np.zeros(2, bool), np.zeros(3, np.int8), name="scanA")
    with pytest.raises(ValueError, match="mos may only hold"):
        m.update(np.zeros(3, bool), np.array([0, 2, 1]))
    with pytest.raises(ValueError, match="no entry for object ids"):
        m.update(np.zeros(3, bool), np.ones(3, np.int8), None, np.array([0, 1, -1]), {0: "human"})
    with pytest.raises(ValueError, match="unknown class group"):
        m.update(np.zeros(2, bool), np.ones(2, np.int8), None, np.array([0, 0]), {0: "car"})
    with pytest.raises(ValueError, match="0/1"):
        m.update(np.array([0, 2, 1]), np.ones(3, np.int8))
    with pytest.raises(ValueError, match="-1 or an id"):
        m.update(np.zeros(2, bool), np.ones(2, np.int8), None, np.array([-2, 0]))
    r = m.compute()  # failed updates add nothing
    assert r.num_scans == 0 and r.num_points == 0 and r.confusion.total == 0


def test_point_outcomes_agree_with_confusion():
    rng = np.random.default_rng(5)
    pred, mos, ego, _, _ = _random_scan(rng)
    out = point_outcomes(pred, mos, ego)
    m = MOSMetrics()
    m.update(pred, mos, ego)
    c = m.compute().confusion_wo
    assert [int((out == k).sum()) for k in (3, 1, 2, 0)] == [c.tp, c.fp, c.fn, c.tn]
    assert (out[mos == -1] == -1).all() and (out[ego] == -1).all()
    assert point_outcomes(np.array([1, 0, 1, 0], bool), np.array([1, 1, 0, 0])).tolist() == [
        3,
        2,
        1,
        0,
    ]
