"""Semantic prediction files, scored by the official nuScenes devkit and by the api's rule."""

import json
import math

import numpy as np
import pytest

from topmos.data.label_spaces import KITTI_19, NUSCENES_16, semseg_labels
from topmos.evaluation.semseg import SemsegConfusion
from topmos.evaluation.semseg_predictions import (
    KittiSemanticWriter,
    NuScenesLidarsegWriter,
    evaluate_kitti_semantic_predictions,
    fill_unpredicted,
    nuscenes_lidarseg_prediction_path,
    read_kitti_semantic_prediction,
    read_nuscenes_lidarseg_prediction,
    write_kitti_semantic_prediction,
    write_nuscenes_lidarseg_prediction,
    write_nuscenes_submission_meta,
)

MINI_VAL = ("scene-0103", "scene-0916")


@pytest.fixture(scope="module")
def nus_set(tmp_path_factory):
    """7 short synthetic scenes: the writer's mini names, so both mini_val scenes exist (the
    devkit's evaluator takes its split from the official lists)."""
    pytest.importorskip("nuscenes")
    from topmos.data.readers.nuscenes import NuScenesDataset
    from topmos.data.simulator import simulate_sequence
    from topmos.data.writers.nuscenes import write_nuscenes

    root = tmp_path_factory.mktemp("nus_semseg")
    write_nuscenes(
        [simulate_sequence("nuscenes-small", 11, seed=s) for s in range(7)], root, "v1.0-mini"
    )
    ds = NuScenesDataset(root, version="v1.0-mini")
    assert [s.name for s in ds.sequences("mini_val")] == list(MINI_VAL)
    return root, ds


def _predict(gt: np.ndarray, rng: np.random.Generator, absent_too: bool) -> np.ndarray:
    """70 % right; the rest (and every ignored point) a random class: any of the 16 when
    ``absent_too``, else one of the classes present in this scan."""
    choices = np.arange(1, 17) if absent_too else np.unique(gt[gt > 0])
    wrong = rng.choice(choices, len(gt))
    return np.where((gt > 0) & (rng.random(len(gt)) < 0.7), gt, wrong).astype(np.uint8)


@pytest.mark.parametrize("absent_too", [True, False])
def test_devkit_lidarseg_evaluator_gives_the_topmos_miou(nus_set, tmp_path, absent_too):
    from nuscenes.eval.lidarseg.evaluate import LidarSegEval
    from nuscenes.eval.lidarseg.validate_submission import validate_submission
    from nuscenes.nuscenes import NuScenes

    root, ds = nus_set
    rng = np.random.default_rng(7)
    out = tmp_path / "submission"
    writer = NuScenesLidarsegWriter(out, "mini_val")
    topmos = SemsegConfusion.for_space(NUSCENES_16)
    for seq in ds.sequences("mini_val"):
        for k, sd_token in enumerate(seq.sd_tokens):
            gt = semseg_labels(seq[k], NUSCENES_16)
            pred = _predict(gt, rng, absent_too)
            path = writer.write(sd_token, pred)
            topmos.update(gt, read_nuscenes_lidarseg_prediction(path, len(gt)))
    writer.finish()
    mine = topmos.compute("nuscenes")
    absent = set(mine.absent)
    assert 3 <= len(absent) < 16  # the synthetic street lacks bus, trailer, ...

    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    validate_submission(nusc, str(out), "mini_val")  # raises on any layout problem
    res = LidarSegEval(nusc, str(out), "mini_val").evaluate()

    assert res["miou"] == mine.miou
    for c in mine.classes:
        theirs = res["iou_per_class"][c.name]
        assert (math.isnan(theirs) and math.isnan(c.iou)) or theirs == c.iou, c.name
    if absent_too:
        # predicted but absent classes score 0 and count in the devkit's mean ...
        assert all(mine.iou[n] == 0.0 for n in absent)
        assert mine.miou < mine.miou_present
    else:
        # ... never predicted, they are NaN and left out of it
        assert all(math.isnan(mine.iou[n]) for n in absent)
        assert mine.miou == pytest.approx(mine.miou_present, abs=1e-12)


def test_submission_layout_and_checks(tmp_path):
    p = nuscenes_lidarseg_prediction_path(tmp_path, "val", "abc")
    assert p == tmp_path / "lidarseg" / "val" / "abc_lidarseg.bin"
    write_nuscenes_lidarseg_prediction(p, np.array([1, 16, 4]))
    assert np.fromfile(p, np.uint8).tolist() == [1, 16, 4]
    with pytest.raises(ValueError, match="abc_lidarseg.bin: predictions must be train indices"):
        write_nuscenes_lidarseg_prediction(p, np.array([0, 3]))  # 0 is no class
    with pytest.raises(ValueError, match="has 3 predictions but the scan has 4"):
        read_nuscenes_lidarseg_prediction(p, 4)
    np.array([0, 3], np.uint8).tofile(p)
    with pytest.raises(ValueError, match=r"must lie in 1..16"):
        read_nuscenes_lidarseg_prediction(p)
    with pytest.raises(ValueError, match="_lidarseg.bin"):
        write_nuscenes_lidarseg_prediction(tmp_path / "x.bin", np.array([1]))
    meta = json.loads(write_nuscenes_submission_meta(tmp_path, "val").read_text())["meta"]
    assert meta == {
        "use_camera": False,
        "use_lidar": True,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    with pytest.raises(ValueError, match="bool keys"):
        write_nuscenes_submission_meta(tmp_path, "val", {"use_lidar": True})


def test_kitti_label_predictions_hold_original_ids_and_score_like_the_api(tmp_path):
    from topmos.data.readers.kitti import KittiDataset
    from topmos.data.simulator import simulate_sequence
    from topmos.data.writers.kitti import write_kitti_sequence

    data = tmp_path / "data"
    write_kitti_sequence(simulate_sequence("kitti-small", 3, seed=2), data, 8)
    seq = KittiDataset(data).sequence("08")
    rng = np.random.default_rng(3)
    writer = KittiSemanticWriter(tmp_path / "pred")
    expect = SemsegConfusion.for_space(KITTI_19)
    for i in range(len(seq)):
        gt = semseg_labels(seq[i], KITTI_19)
        pred = np.where(rng.random(len(gt)) < 0.8, np.maximum(gt, 1), rng.integers(1, 20, len(gt)))
        path = writer.write("08", i, pred)
        assert path == tmp_path / "pred" / "sequences" / "08" / "predictions" / f"{i:06d}.label"
        words = np.fromfile(path, "<u4")
        # original ids: car 10, road 40, vegetation 70, ... (learning_map_inv)
        assert np.array_equal(words, np.asarray(KITTI_19.train_to_submission)[pred])
        assert np.array_equal(read_kitti_semantic_prediction(path, len(gt)), pred)
        expect.update(gt, pred)
    conf, report = evaluate_kitti_semantic_predictions(data, tmp_path / "pred", [8])
    assert np.array_equal(conf.conf, expect.conf)
    assert report.convention == "kitti" and report.miou == expect.compute("kitti").miou
    assert 0 < report.miou < report.miou_present < 1
    # a missing prediction file is an error (the api would mis-pair the lists)
    writer.written[-1].unlink()
    with pytest.raises(ValueError, match="missing"):
        evaluate_kitti_semantic_predictions(data, tmp_path / "pred", [8])
    with pytest.raises(ValueError, match="1..19"):
        write_kitti_semantic_prediction(tmp_path / "z.label", np.array([20]))


def test_fill_unpredicted_takes_the_nearest_predicted_class():
    pts = np.array([[0, 0, 0], [10, 0, 0], [1, 0, 0], [9, 0.5, 0], [50, 0, 0]], float)
    pred = np.array([3, 7, 0, 0, 0], np.uint8)
    out = fill_unpredicted(pts, pred)
    assert out.tolist() == [3, 7, 3, 7, 7] and pred.tolist() == [3, 7, 0, 0, 0]
    assert fill_unpredicted(pts, np.ones(5, int)).tolist() == [1] * 5
    with pytest.raises(ValueError, match="no point of the scan was predicted"):
        fill_unpredicted(pts, np.zeros(5, int))
    with pytest.raises(ValueError, match="do not match"):
        fill_unpredicted(pts[:4], pred)
