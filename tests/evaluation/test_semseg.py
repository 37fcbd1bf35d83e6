"""Semantic-segmentation confusion matrix and IoU, against hand-computed cases and the api's rule."""

import json
import math

import numpy as np
import pytest

from topmos.data.label_spaces import KITTI_19, NUSCENES_16
from topmos.evaluation.semseg import KITTI_EPS, SemsegConfusion, kitti_semantic_classes

NAMES = ("ignore", "a", "b", "c")  # c never occurs in the ground truth below

#            1  2  3  4  5  6  7  8
GT = np.array([1, 1, 1, 1, 2, 2, 0, 0])
PRED = np.array([1, 1, 2, 0, 2, 1, 3, 2])
# a: TP 2 (1, 2), FP 1 (6: b predicted a), FN 2 (3 predicted b, 4 not predicted) -> 2/5
# b: TP 1 (5), FP 1 (3), FN 1 (6) -> 1/3
# c: no ground truth; its only prediction (7) falls on an ignored point -> no FP
# points 7 and 8 are ignored whatever was predicted there


def _conf(gt=GT, pred=PRED) -> SemsegConfusion:
    c = SemsegConfusion(NAMES)
    c.update(gt, pred)
    return c


def test_hand_computed_case_devkit_convention():
    r = _conf().compute("nuscenes")
    assert [(c.tp, c.fp, c.fn, c.gt_points) for c in r.classes] == [
        (2, 1, 2, 4),
        (1, 1, 1, 2),
        (0, 0, 0, 0),
    ]
    assert r.iou["a"] == pytest.approx(0.4) and r.iou["b"] == pytest.approx(1 / 3)
    assert math.isnan(r.iou["c"])  # 0 / 0: left out of the devkit's nanmean
    assert r.miou == pytest.approx((0.4 + 1 / 3) / 2)
    assert r.miou_present == pytest.approx(r.miou)
    assert r.present == ["a", "b"] and r.absent == ["c"]
    assert r.ignored_points == 2 and r.unpredicted_points == 1


def test_hand_computed_case_api_convention():
    r = _conf().compute("kitti")
    assert r.iou["a"] == 2 / (5 + KITTI_EPS) and r.iou["b"] == 1 / (3 + KITTI_EPS)
    assert r.iou["c"] == 0.0  # 0 / 1e-15: counted as 0 in the api's mean over all classes
    assert r.miou == pytest.approx((0.4 + 1 / 3 + 0) / 3)
    assert r.miou_present == pytest.approx((0.4 + 1 / 3) / 2)


def test_absent_class_that_is_predicted_counts_in_the_devkit_mean():
    # one more b point, predicted c: c gets a FP, so its IoU is 0 and enters the devkit's mean
    gt, pred = np.append(GT, 2), np.append(PRED, 3)
    r = _conf(gt, pred).compute("nuscenes")
    assert r.iou["c"] == 0.0 and r.iou["b"] == pytest.approx(1 / 4)
    assert r.miou == pytest.approx((0.4 + 0.25 + 0.0) / 3)
    assert r.miou_present == pytest.approx((0.4 + 0.25) / 2)
    assert r.absent == ["c"]
    assert _conf(gt, pred).compute("kitti").miou == pytest.approx((0.4 + 0.25) / 3)


def test_perfect_and_empty_predictions():
    valid = GT != 0
    perfect = np.where(valid, GT, 3)  # anything on ignored points
    for conv, miou in (("nuscenes", 1.0), ("kitti", 2 / 3)):
        r = _conf(GT, perfect).compute(conv)
        assert r.iou["a"] == pytest.approx(1.0) and r.iou["b"] == pytest.approx(1.0)
        assert r.miou == pytest.approx(miou) and r.miou_present == pytest.approx(1.0)
    # nothing predicted: every present class is all misses
    for conv in ("nuscenes", "kitti"):
        r = _conf(GT, np.zeros_like(GT)).compute(conv)
        assert r.iou["a"] == 0.0 and r.iou["b"] == 0.0 and r.miou_present == 0.0
        assert r.unpredicted_points == 6
    assert _conf(GT, np.zeros_like(GT)).compute("nuscenes").miou == 0.0


def test_empty_split_and_only_ignored_points():
    for c in (SemsegConfusion(NAMES), _conf(np.zeros(4, int), np.array([1, 2, 3, 1]))):
        r = c.compute("nuscenes")
        assert math.isnan(r.miou) and math.isnan(r.miou_present) and r.present == []
        k = c.compute("kitti")
        assert k.miou == 0.0 and math.isnan(k.miou_present)


def test_scan_by_scan_equals_one_update_and_merge():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 17, 5000)
    pred = rng.integers(0, 17, 5000)
    one = SemsegConfusion.for_space(NUSCENES_16)
    one.update(gt, pred)
    parts = [SemsegConfusion.for_space(NUSCENES_16) for _ in range(3)]
    for k, (g, p) in enumerate(zip(np.array_split(gt, 7), np.array_split(pred, 7), strict=True)):
        parts[k % 3].update(g, p)
    merged = parts[0].merge(parts[1]).merge(parts[2])
    assert np.array_equal(merged.conf, one.conf) and one.conf.sum() == 5000
    with pytest.raises(ValueError, match="different classes"):
        one.merge(SemsegConfusion.for_space(KITTI_19))


def _api_reference(gt: np.ndarray, pred: np.ndarray, n: int) -> tuple[float, np.ndarray]:
    """The semantic-kitti-api rule written from its description: conf[pred, gt], ignored ground
    truth columns zeroed, union + 1e-15, mean over the non-ignored classes."""
    conf = np.zeros((n, n), np.int64)
    for p, g in zip(pred, gt, strict=True):
        conf[p, g] += 1
    conf[:, 0] = 0
    tp = np.diag(conf)
    iou = tp / (tp + (conf.sum(1) - tp) + (conf.sum(0) - tp) + 1e-15)
    return float(iou[1:].mean()), iou[1:]


def test_api_convention_equals_the_api_rule_on_random_labels():
    rng = np.random.default_rng(1)
    gt = rng.choice([0, 1, 2, 5, 9, 9, 9, 13, 15], 3000)  # most classes absent
    pred = np.where(rng.random(3000) < 0.6, gt, rng.integers(0, 20, 3000))
    c = SemsegConfusion.for_space(KITTI_19)
    c.update(gt, pred)
    r = c.compute("kitti")
    miou, iou = _api_reference(gt, pred, 20)
    assert r.miou == miou and [x.iou for x in r.classes] == iou.tolist()


def test_update_rejects_bad_input():
    c = SemsegConfusion(NAMES)
    with pytest.raises(ValueError, match="scan 3: 2 ground-truth labels but 3 predictions"):
        c.update(np.array([1, 2]), np.array([1, 2, 3]), where="scan 3")
    with pytest.raises(ValueError, match="prediction class 4 is outside 0..3"):
        c.update(np.array([1]), np.array([4]))
    with pytest.raises(ValueError, match="ground truth class -1"):
        c.update(np.array([-1]), np.array([1]))
    with pytest.raises(ValueError, match="integer class indices"):
        c.update(np.array([1.0]), np.array([1]))
    with pytest.raises(ValueError, match="unknown convention"):
        c.compute("scannet")


def test_save_load_round_trip_and_bad_files(tmp_path):
    c = _conf()
    c.label_space = "toy"
    path = c.save(tmp_path / "confusion.json")
    back = SemsegConfusion.load(path)
    assert np.array_equal(back.conf, c.conf) and back.class_names == NAMES
    assert back.label_space == "toy"
    assert back.compute("nuscenes").to_dict() == c.compute("nuscenes").to_dict()
    obj = json.loads(path.read_text())
    assert obj["matrix"][1] == [1, 2, 1, 0]  # row = ground truth a: pred none, a, b, c
    bad = tmp_path / "bad.json"
    for content, msg in (
        ("{", "not a JSON"),
        (json.dumps({"format": "x"}), "not a topmos semantic confusion"),
        (json.dumps({**obj, "matrix": [[1, 2]]}), r"shape \(1, 2\)"),
        (json.dumps({**obj, "matrix": [[0] * 4] * 3 + [[0, 0, -1, 0]]}), "non-negative"),
        (json.dumps({**obj, "matrix": [[0.5] * 4] * 4}), "integer"),
    ):
        bad.write_text(content)
        with pytest.raises(ValueError, match=msg) as e:
            SemsegConfusion.load(bad)
        assert str(bad) in str(e.value)
    with pytest.raises(FileNotFoundError, match="nope.json"):
        SemsegConfusion.load(tmp_path / "nope.json")


def test_report_json_and_table():
    r = _conf().compute("nuscenes")
    d = r.to_dict()
    assert d["classes"][2]["iou"] is None and d["absent_classes"] == ["c"]
    json.dumps(d)  # NaN-free
    from rich.console import Console

    con = Console(record=True, width=120)
    con.print(r.table())
    text = con.export_text()
    assert "c (absent)" in text and "40.00" in text and "36.67" in text


def test_kitti_label_words_map_like_the_api():
    words = np.array([(5 << 16) | 252, 40, 60, 52, 358, 0], np.uint32)
    assert kitti_semantic_classes(words).tolist() == [1, 9, 9, 0, 0, 0]
    with pytest.raises(ValueError, match="f.label: semantic id 359"):
        kitti_semantic_classes(np.array([359]), "f.label")
