"""The semantic-segmentation module and dataset: targets, full-scan predictions, selection.

(Overfitting through the real fine-tuning path: ``tests/pipelines/test_semseg.py``.)
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers.mos_scene import make_sequence
from topmos.config import FinetuneConfig, build
from topmos.data.classes import Cls
from topmos.data.label_spaces import NUSCENES_16
from topmos.data.sample import current_mask
from topmos.evaluation.semseg import SemsegConfusion
from topmos.mos.dataset import MOSCollate
from topmos.mos.semseg_dataset import SemsegDataset
from topmos.mos.semseg_evaluate import full_scan_semseg, update_semseg
from topmos.training.semseg_module import SemsegModule


def _config(*extra: str) -> FinetuneConfig:
    return build(
        "finetune",
        "cpu-small",
        overrides=[
            "task=semseg",
            "model.voxel_size=0.2",
            "data.window.n_input=2",
            "train.batch_size=2",
            "train.num_workers=0",
            "train.progress_bar=false",
            "augment.enabled=false",
            *extra,
        ],
    )


def _labelled(n_scans: int = 3, seed: int = 0):
    """A tiny in-memory sequence whose scans carry nuscenes16 labels: car points car (4), the
    rest driveable_surface (11), a few ignored (0)."""
    seq = make_sequence(n_scans, seed=seed)
    rng = np.random.default_rng(seed)
    for s in seq.scans:
        lab = np.where(s.semantic == Cls.CAR, 4, 11).astype(np.uint8)
        lab[rng.random(len(s)) < 0.05] = 0
        s.extras["semantic16"] = lab
    return seq


def test_dataset_targets_and_full_scan_labels():
    cfg = _config("data.window.crop=[[-10,10],[-10,10],[-3,3]]")
    seq = _labelled()
    ds = SemsegDataset([seq], cfg.data, NUSCENES_16, evaluation=True)
    item = ds[(1, 0)]
    scan = seq[1]
    mask = current_mask(scan.points, cfg.data.window)
    assert 0 < item["n_current"] == mask.sum() < len(scan)
    np.testing.assert_array_equal(item["targets"], scan.extras["semantic16"][mask])
    assert item["targets"].dtype == np.int64
    assert np.array_equal(item["eval"]["semseg"], scan.extras["semantic16"])
    assert "mos" not in item["eval"]
    # predictions of the masked points land on their rows; the rest is "not predicted" (0)
    pred = (np.arange(item["n_current"]) % 16 + 1).astype(np.uint8)
    full = full_scan_semseg(pred, mask, len(scan))
    assert np.array_equal(full[mask], pred) and (full[~mask] == 0).all()
    with pytest.raises(ValueError, match="predictions for"):
        full_scan_semseg(pred[:-1], mask, len(scan))
    # the batch goes through the MOS collate; update_semseg scores the full scans
    batch = MOSCollate()([ds[0], item])
    logits = torch.zeros(len(batch["targets"]), 16)
    logits[:, 3] = 1.0  # everything "car" (train index 4)
    conf = SemsegConfusion.for_space(NUSCENES_16)
    out = update_semseg(conf, batch, logits)
    assert [len(p) for _, _, p, _ in out] == [len(seq[0]), len(scan)]
    gt = np.concatenate([seq[0].extras["semantic16"], scan.extras["semantic16"]])
    inside = np.concatenate([current_mask(seq[0].points, cfg.data.window), mask])
    r = conf.compute("nuscenes")
    car = r.classes[3]
    assert car.tp == int(((gt == 4) & inside).sum())
    assert car.fn == int(((gt == 4) & ~inside).sum())  # outside the crop: a miss
    assert r.unpredicted_points == int(((gt > 0) & ~inside).sum())


def test_dataset_refuses_scans_without_semantic_labels():
    seq = make_sequence(2, seed=0)
    with pytest.raises(ValueError, match="no nuscenes16 semantic labels"):
        SemsegDataset([seq], _config().data, NUSCENES_16)[0]
    item = SemsegDataset([seq], _config().data, NUSCENES_16, require_labels=False)[0]
    assert (item["targets"] == 0).all()
    with pytest.raises(ValueError, match="no semantic label space"):
        SemsegDataset([seq], _config().data)  # in-memory: the space must be given


def test_module_hparams_and_encoder_keys():
    m = SemsegModule(_config(), "kitti19")
    hp = dict(m.hparams)
    assert hp["task"] == "semseg" and hp["label_space"] == "kitti19"
    assert m.net.num_classes == 19 and m.convention == "kitti"
    assert all(k.startswith(("net.encoder.", "net.head.")) for k in m.state_dict())


def test_best_checkpoints_select_semantic_reports_by_miou(tmp_path):
    """BestCheckpoints with the semseg metrics on real SemsegReports (hand-made matrices)."""
    from tests.training.test_finetune import _FakeTrainer
    from topmos.training.finetune import TASK_LOGGED, BestCheckpoints

    cfg = _config()
    assert cfg.task == "semseg" and cfg.selection_metrics == ("miou",)
    cb = BestCheckpoints(tmp_path, cfg.selection_metrics, TASK_LOGGED["semseg"])
    tr = _FakeTrainer()
    module = type("M", (), {"val_report": None})()
    for step, wrong in enumerate([100, 20, 60]):
        conf = SemsegConfusion.for_space(NUSCENES_16)
        gt = np.repeat([4, 11], 100)
        pred = gt.copy()
        pred[:wrong] = 11  # the first cars predicted driveable_surface
        conf.update(gt, pred)
        tr.global_step = tr.current_epoch = step
        module.val_report = conf.compute("nuscenes")
        cb.on_validation_end(tr, module)
    assert cb.best["miou"]["step"] == 1 and set(cb.best) == {"miou"}
    assert (tmp_path / "best_miou.ckpt").read_text() == "step 1"
    assert set(cb.history[0]) == {"epoch", "step", "miou", "miou_present"}
    # by hand: step 0 predicts every car as driveable_surface: car IoU 0 / 100, road 100 / 200;
    # step 1 gets 80 cars right: car 80 / 100, road 100 / 120; the 14 other classes are NaN
    assert cb.history[0]["miou"] == pytest.approx((0.0 + 0.5) / 2)
    assert cb.history[1]["miou"] == pytest.approx((0.8 + 100 / 120) / 2)
    assert cb.history[1]["miou_present"] == cb.history[1]["miou"]


def test_fit_resolves_the_label_space_from_the_reader_and_refuses_unlabelled_data(tmp_path):
    from topmos.training.finetune import fit_mos, resolve_task

    cfg = _config()
    named = build("finetune", "cpu-small", overrides=["task=semseg", "semseg.label_space=kitti19"])
    assert resolve_task(named, [make_sequence(2)]) is named  # named: nothing to resolve
    mos = build("finetune", "cpu-small")
    assert resolve_task(mos, [make_sequence(2)]) is mos
    with pytest.raises(ValueError, match="no semantic label space"):
        resolve_task(cfg, [_labelled()])  # in-memory sequences have none
    with pytest.raises(ValueError, match="no semantic label space"):
        fit_mos(cfg, [make_sequence(2, seed=1)], [make_sequence(2, seed=2)], tmp_path / "run")
