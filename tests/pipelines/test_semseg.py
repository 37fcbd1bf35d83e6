"""Semantic segmentation end to end through the command line (issue 13's acceptance):

* ``topmos finetune --task semseg`` on a tiny synthetic nuScenes-layout set overfits (validation
  and test mIoU over the classes present > 0.5) and selects ``best_miou.ckpt``;
* ``topmos evaluate --write-predictions`` on that checkpoint writes a lidarseg submission folder
  that the official devkit (``nuscenes.eval.lidarseg``) validates and scores to exactly topmos's
  mIoU and per-class IoU;
* the same on a SemanticKITTI-layout set: ``.label`` files of original ids scored by the
  semantic-kitti-api rule; ``topmos predict`` writes class ids for custom scans.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.helpers.mos_scene import make_sequence
from topmos.cli import app
from topmos.config import build
from topmos.data.label_spaces import KITTI_19, NUSCENES_16, semseg_labels
from topmos.evaluation.semseg import SemsegConfusion
from topmos.evaluation.semseg_predictions import (
    evaluate_kitti_semantic_predictions,
    read_nuscenes_lidarseg_prediction,
)
from topmos.mos.checkpoint import InitError, encoder_weights, load_finetuned, load_mos_checkpoint
from topmos.mos.semseg_evaluate import evaluate_semseg_model
from topmos.training.semseg_module import SemsegModule

runner = CliRunner()
#: the writer's mini scene names in order: 0061 train, 0103 val, 0553, 0655, 0757, 0796 train,
#: 0916 val (the devkit's evaluator scores every scene of its split, so both mini_val ones exist)
MINI_VAL = ("scene-0103", "scene-0916")


@pytest.fixture(scope="module")
def nus_semseg(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Seven short synthetic scenes in the nuScenes layout. Scenes 0061 and 0103 are the same
    street (same seed), so a run trained on 0061 and validated on 0103 measures overfitting
    through the ordinary few-shot path (``splits.json``: train = both, ft_val = 0103)."""
    pytest.importorskip("nuscenes")
    from topmos.data.simulator import simulate_sequence
    from topmos.data.writers.nuscenes import write_nuscenes

    root = tmp_path_factory.mktemp("nus_semseg_e2e")
    seeds = [4, 4, 1, 2, 3, 5, 6]
    write_nuscenes([simulate_sequence("nuscenes-small", 11, seed=s) for s in seeds], root)
    (root / "v1.0-mini" / "splits.json").write_text(
        json.dumps({"train": ["scene-0061", "scene-0103"], "ft_val": ["scene-0103"]})
    )
    return root


@pytest.fixture(scope="module")
def semseg_run(nus_semseg: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``topmos finetune --task semseg`` for 90 steps (lr 0.02, no crop); returns the run folder."""
    out = tmp_path_factory.mktemp("semseg_run") / "run"
    sets = [
        "model.voxel_size=0.2",
        "data.window.n_input=2",
        "data.window.crop=null",
        "data.window.full_window=false",  # every scan of the short scenes (11 keyframes)
        "augment.enabled=false",
        "optim.lr=0.02",
        "train.epochs=90",
        "train.batch_size=2",
        "train.num_workers=0",
        "train.progress_bar=false",
        "train.cpu_threads=1",
        "val_every_n_epochs=90",
        "fewshot.val_split=ft_val",
        "fewshot.test_split=ft_val",
    ]
    args = ["finetune", str(nus_semseg), "--task", "semseg", "--profile", "cpu-small"]
    args += ["--fraction", "1.0", "--out", str(out), "--accelerator", "cpu"]
    for s in sets:
        args += ["--set", s]
    torch.manual_seed(0)
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "best miou" in res.output and "mIoU (present classes)" in res.output
    return out


def test_finetune_semseg_overfits_and_selects_by_miou(semseg_run):
    summary = json.loads((semseg_run / "summary.json").read_text())
    assert summary["task"] == "semseg"
    assert summary["fewshot"]["train"] == ["scene-0061"] and summary["fewshot"]["val"] == [
        "scene-0103"
    ]
    assert set(summary["selection"]) == {"miou"}
    assert (semseg_run / "ckpt" / "best_miou.ckpt").is_file()
    last = summary["history"][-1]
    assert last["step"] == summary["global_step"] == 90 and last["miou_present"] > 0.5
    test = summary["test"]["miou"]
    assert test["label_space"] == "nuscenes16" and test["convention"] == "nuscenes"
    assert test["miou_present"] > 0.5, test
    assert 0 < len(test["absent_classes"]) < 16  # the synthetic street has no bus, trailer, ...
    assert summary["train_iou"][-1] > summary["train_iou"][0] + 0.3
    assert "label_space: nuscenes16" in (semseg_run / "config.yaml").read_text()
    model = load_finetuned(semseg_run / "ckpt" / "best_miou.ckpt")
    assert model.task == "semseg" and model.label_space is NUSCENES_16
    assert model.config.semseg.label_space == "nuscenes16" and model.net.num_classes == 16
    with pytest.raises(InitError, match="semantic-segmentation checkpoint"):
        load_mos_checkpoint(semseg_run / "ckpt" / "best_miou.ckpt")
    # its encoder initialises other fine-tuning runs like a MOS checkpoint's
    state, _, kind = encoder_weights(semseg_run / "ckpt" / "best_miou.ckpt")
    assert kind == "fine-tuning checkpoint" and set(state) == set(model.net.encoder.state_dict())


def _devkit(root: Path, submission: Path) -> dict:
    from nuscenes.eval.lidarseg.evaluate import LidarSegEval
    from nuscenes.eval.lidarseg.validate_submission import validate_submission
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    validate_submission(nusc, str(submission), "mini_val")  # raises on any layout problem
    return LidarSegEval(nusc, str(submission), "mini_val").evaluate()


def _same_ious(theirs: dict, mine: dict) -> None:
    assert theirs["miou"] == mine["miou"]
    for c in mine["classes"]:
        t, m = theirs["iou_per_class"][c["name"]], c["iou"]
        assert (m is None and math.isnan(t)) or t == m, c["name"]


def test_evaluate_writes_a_submission_the_devkit_scores_to_the_topmos_miou(
    nus_semseg, semseg_run, tmp_path
):
    ckpt = semseg_run / "ckpt" / "best_miou.ckpt"
    out = tmp_path / "eval"
    res = runner.invoke(
        app, ["evaluate", str(ckpt), str(nus_semseg), "--split", "val", "--out", str(out),
              "--write-predictions", "--pictures", "1", "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "mIoU (present classes)" in res.output and "confusion matrix" in res.output
    js = json.loads((out / "metrics.json").read_text())
    assert js["task"] == "semseg" and js["split"] == "val" and js["prediction_split"] == "mini_val"
    assert js["sequences"] == list(MINI_VAL) and js["prediction_layout"] == "nuscenes-lidarseg"
    mine = js["metrics"]
    assert mine["unpredicted_points"] == 0  # no crop: every point was predicted
    assert js["prediction_files_metrics"] == mine  # so the files hold exactly what was scored
    bins = sorted((out / "predictions" / "lidarseg" / "mini_val").glob("*_lidarseg.bin"))
    assert len(bins) == js["num_scans"] == 4
    assert (out / "predictions" / "mini_val" / "submission.json").is_file()
    _same_ious(_devkit(nus_semseg, out / "predictions"), mine)
    # the saved confusion matrix is the one the report came from
    conf = SemsegConfusion.load(js["confusion"])
    assert conf.compute("nuscenes").to_dict() == mine
    assert [p.name for p in (out / "pictures").iterdir()] == ["scene-0103_000000.png"]


def test_cropped_model_fills_its_files_and_the_devkit_scores_the_files(
    nus_semseg, semseg_run, tmp_path
):
    """A model that sees only part of each scan: topmos's report counts the unseen points as
    misses; the submission files need a class everywhere (nearest predicted point), and their
    score, reported beside, is what the devkit computes."""
    obj = torch.load(semseg_run / "ckpt" / "best_miou.ckpt", map_location="cpu", weights_only=False)
    obj["hyper_parameters"]["config"]["data"]["window"]["crop"] = [[-15, 15], [-15, 15], [-3, 3]]
    ckpt = tmp_path / "cropped.ckpt"
    torch.save(obj, ckpt)
    out = tmp_path / "eval"
    res = runner.invoke(
        app, ["evaluate", str(ckpt), str(nus_semseg), "--out", str(out), "--write-predictions"]
    )
    assert res.exit_code == 0, res.output
    js = json.loads((out / "metrics.json").read_text())
    assert js["split"] == "val"  # the default test split of a mini set: its val alias
    mine, files = js["metrics"], js["prediction_files_metrics"]
    assert mine["unpredicted_points"] > 0 and files["unpredicted_points"] == 0
    assert mine["miou"] != files["miou"]
    _same_ious(_devkit(nus_semseg, out / "predictions"), files)
    # every point of every LiDAR file has a class in 1..16
    for seq_name in MINI_VAL:
        from topmos.data.readers.nuscenes import NuScenesDataset

        seq = NuScenesDataset(nus_semseg).sequence(seq_name)
        for k, tok in enumerate(seq.sd_tokens):
            path = out / "predictions" / "lidarseg" / "mini_val" / f"{tok}_lidarseg.bin"
            read_nuscenes_lidarseg_prediction(path, len(seq[k]))


def _kitti_checkpoint(tmp_path: Path, crop: str = "data.window.crop=null") -> tuple[Path, object]:
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=["task=semseg", "model.voxel_size=0.2", "data.window.n_input=2", crop],
    )
    torch.manual_seed(0)
    module = SemsegModule(cfg, "kitti19")
    with torch.no_grad():  # large random logits: several classes predicted, not one
        module.net.head.mlp.net[-1].weight.normal_(0.0, 3.0)
    path = tmp_path / "kitti_semseg.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path, module


def test_evaluate_kitti_layout_writes_original_ids_scored_like_the_api(tmp_path):
    from topmos.data.simulator import simulate_sequence
    from topmos.data.writers.kitti import write_kitti_sequence

    data = tmp_path / "data"
    write_kitti_sequence(simulate_sequence("kitti-small", 2, seed=2), data, 8)
    ckpt, _ = _kitti_checkpoint(tmp_path, "data.window.crop=[[-20,20],[-20,20],[-3,3]]")
    out = tmp_path / "eval"
    res = runner.invoke(app, ["evaluate", str(ckpt), str(data), "--out", str(out),
                              "--write-predictions", "--pictures", "1"])  # fmt: skip
    assert res.exit_code == 0, res.output
    js = json.loads((out / "metrics.json").read_text())
    assert js["split"] == "val" and js["prediction_layout"] == "semantic-kitti"
    assert js["metrics"]["convention"] == "kitti" and js["metrics"]["unpredicted_points"] > 0
    labels = sorted((out / "predictions" / "sequences" / "08" / "predictions").glob("*.label"))
    assert [p.name for p in labels] == ["000000.label", "000001.label"]
    words = np.concatenate([np.fromfile(p, "<u4") for p in labels])
    assert set(np.unique(words)) <= set(KITTI_19.train_to_submission[1:].tolist())
    assert len(np.unique(words)) > 1
    conf, report = evaluate_kitti_semantic_predictions(data, out / "predictions", [8])
    assert report.to_dict() == js["prediction_files_metrics"]
    assert report.unpredicted_points == 0


def test_predict_writes_class_ids_for_custom_scans(tmp_path):
    ckpt, module = _kitti_checkpoint(tmp_path, "data.window.crop=[[-12,12],[-12,12],[-3,3]]")
    seq = make_sequence(3, seed=4, name="drive")
    folder = tmp_path / "scans" / "drive"
    folder.mkdir(parents=True)
    rows = []
    for i, scan in enumerate(seq):
        np.save(folder / f"c{i}.npy", np.c_[scan.points, scan.intensity].astype(np.float32))
        rows.append(" ".join(f"{v:.17g}" for v in scan.pose[:3].ravel()))
    (folder / "poses.txt").write_text("\n".join(rows) + "\n")
    res = runner.invoke(app, ["predict", str(ckpt), str(tmp_path / "scans"), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "wrote 3 class-id files" in res.output
    classes = json.loads((folder / "semseg" / "classes.json").read_text())
    assert classes["label_space"] == "kitti19" and classes["classes"]["1"] == "car"
    cfg = load_finetuned(ckpt).config
    _, kept, _ = evaluate_semseg_model(
        module.net, [seq], cfg.data, KITTI_19, keep={("drive", i) for i in range(3)},
        progress=False,
    )  # fmt: skip
    for i in range(3):
        got = np.load(folder / "semseg" / f"c{i}.npy")
        assert got.dtype == np.uint8 and np.array_equal(got, kept[("drive", i)])
        assert (got == 0).any() and (got > 0).any()  # outside the crop: 0, not predicted


def test_a_checkpoint_of_other_classes_is_refused_in_one_line(nus_semseg, tmp_path):
    ckpt, _ = _kitti_checkpoint(tmp_path)
    bad = runner.invoke(app, ["evaluate", str(ckpt), str(nus_semseg), "--split", "val"])
    assert bad.exit_code == 1
    assert "trained on the kitti19 classes" in bad.output and "nuscenes16" in bad.output
    bad = runner.invoke(app, ["evaluate", str(ckpt), str(nus_semseg)])
    assert bad.exit_code == 1 and "no labelled test split" in bad.output


def test_semseg_labels_agree_between_reader_and_prediction_reader(nus_semseg):
    """Sanity of the fixture: the reader exposes nuscenes16 labels for the mini_val scenes."""
    from topmos.data.readers.nuscenes import NuScenesDataset

    ds = NuScenesDataset(nus_semseg)
    assert ds.devkit_split("val") == "mini_val" and ds.devkit_split("ft_val") is None
    seq = ds.sequence(MINI_VAL[0])
    assert seq.label_space == "nuscenes16"
    assert semseg_labels(seq[0], NUSCENES_16) is not None


def test_a_scan_with_dropped_nan_rows_cannot_make_a_broken_submission(tmp_path):
    from topmos.data.simulator import simulate_sequence
    from topmos.data.writers.kitti import write_kitti_sequence

    data = tmp_path / "data"
    write_kitti_sequence(simulate_sequence("kitti-small", 1, seed=2), data, 8)
    scan = data / "sequences" / "08" / "velodyne" / "000000.bin"
    cloud = np.fromfile(scan, "<f4").reshape(-1, 4)
    cloud[3, 0] = np.nan  # the reader drops this row (and warns)
    cloud.tofile(scan)
    ckpt, _ = _kitti_checkpoint(tmp_path)
    ok = runner.invoke(app, ["evaluate", str(ckpt), str(data)])  # scoring alone is fine
    assert ok.exit_code == 0, ok.output
    bad = runner.invoke(app, ["evaluate", str(ckpt), str(data), "--out", str(tmp_path / "e"),
                              "--write-predictions"])  # fmt: skip
    assert bad.exit_code == 1 and "000000.bin" in bad.output
    assert "points in the file but" in bad.output
