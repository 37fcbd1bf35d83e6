"""`evaluate_model` / `evaluate_checkpoint` / `predict_folder` against independent references."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from tests.helpers.mos_scene import make_sequence
from topmos.config import FinetuneConfig, build
from topmos.data.sample import current_mask
from topmos.evaluation.metrics import MOSMetrics
from topmos.evaluation.predictions import (
    evaluate_kitti_predictions,
    read_kitti_prediction,
    read_npy_prediction,
)
from topmos.mos.checkpoint import InitError, load_mos_checkpoint
from topmos.mos.evaluate import evaluate_model
from topmos.pipelines.evaluate import (
    evaluate_checkpoint,
    picture_keys,
    predict_folder,
    resolve_test_split,
)
from topmos.training.mos_module import MOSModule

CROP = "data.window.crop=[[-12,12],[-12,12],[-3,3]]"


def config(*extra: str) -> FinetuneConfig:
    return build(
        "finetune",
        "cpu-small",
        overrides=[
            "model.voxel_size=0.2",
            "data.window.n_input=2",
            "train.progress_bar=false",
            *extra,
        ],
    )


def oracle_rule(points: np.ndarray) -> np.ndarray:
    """(N,) bool: a fixed, asymmetric rule (cars of the +x half), independent of the network."""
    return (
        (np.abs(points[:, 1]) > 3.0)
        & (np.abs(points[:, 1]) < 5.0)
        & (points[:, 2] > -1.79)
        & (points[:, 0] > 0.0)
    )


class Oracle(nn.Module):
    """Stands in for MOSNet: +-10 logits from :func:`oracle_rule` on the current points."""

    def forward(self, points, time_index, batch_index, current_index):
        p = points.index_select(0, current_index).numpy()
        return torch.from_numpy(np.where(oracle_rule(p), 10.0, -10.0)).float()


def reference_report(seqs, data, keys=None):
    """The metrics computed directly on full scans, without the data pipeline."""
    m = MOSMetrics()
    for s, seq in enumerate(seqs):
        for k in range(len(seq)):
            if keys is not None and (s, k) not in keys:
                continue
            scan = seq[k]
            m.update_from_scan(
                scan, oracle_rule(scan.points) & current_mask(scan.points, data.window)
            )
    return m.compute()


def test_evaluate_model_matches_direct_metrics():
    cfg = config(CROP, "data.window.min_range=1.0")
    seqs = [make_sequence(5, seed=1, name="a", n_cars=3), make_sequence(4, seed=2, name="b")]
    keep = {("a", 3), ("b", 0)}
    report, kept, n = evaluate_model(
        Oracle(), seqs, cfg.data, batch_size=3, keep=keep, progress=False
    )
    ref = reference_report(seqs, cfg.data)
    assert n == 9
    assert report.to_dict() == ref.to_dict()
    assert 0.0 < report.recall_obj < 1.0 and 0.0 < report.iou_wo < 1.0  # a non-trivial case
    assert report.iou < report.iou_wo  # ego points (moving, inside min_range) are all missed
    assert set(kept) == keep
    scan = seqs[0][3]
    mask = current_mask(scan.points, cfg.data.window)
    state = kept[("a", 3)]
    assert np.all(state[~mask] == -1)
    assert np.array_equal(state[mask] == 1, oracle_rule(scan.points)[mask])
    # a subset of scans
    keys = [(0, 1), (1, 2)]
    sub, _, n2 = evaluate_model(Oracle(), seqs, cfg.data, keyframes=keys, progress=False)
    assert n2 == 2 and sub.to_dict() == reference_report(seqs, cfg.data, set(keys)).to_dict()


def test_picture_keys_spread():
    keys = [("s", i) for i in range(10)]
    assert picture_keys(keys, 3) == [("s", 0), ("s", 4), ("s", 9)]  # linspace rounded (half-even)
    assert picture_keys(keys, 0) == [] and picture_keys(keys, 20) == keys


def _write_kitti(root: Path) -> list:
    from topmos.data.writers.kitti import write_kitti_sequence

    seqs = [make_sequence(4, seed=1, name="00"), make_sequence(5, seed=7, name="08", n_cars=3)]
    write_kitti_sequence(seqs[0], root, 0)
    write_kitti_sequence(seqs[1], root, 8)
    return seqs


def test_evaluate_checkpoint_kitti_layout_matches_semantic_kitti_api(tmp_path):
    from topmos.data.registry import open_dataset

    root = tmp_path / "kitti"
    _write_kitti(root)
    ds = open_dataset(root)
    assert resolve_test_split(ds) == "val"  # KITTI "test" (11-21) is absent / unlabelled
    with pytest.raises(ValueError, match="unknown split"):
        resolve_test_split(ds, "nope")
    cfg = config(CROP)
    out = tmp_path / "eval"
    res = evaluate_checkpoint(
        tmp_path / "oracle.ckpt",
        root,
        out_dir=out,
        write_predictions=True,
        pictures=2,
        batch_size=2,
        progress=False,
        net=Oracle(),
        config=cfg,
    )
    # n_input 2 with full_window: scan 0 has no past scan and is left out (and counted)
    assert res.split == "val" and res.sequences == ["08"] and res.num_scans == 4
    assert res.excluded_scans == 1 and "fewer than 2 input scans" in res.excluded_reason
    assert len(res.predictions) == 4 and len(res.pictures) == 2
    assert not (out / "predictions" / "sequences" / "08" / "predictions" / "000000.label").exists()
    for p in res.pictures:
        assert p.stat().st_size > 5000
    # the API needs a file per labelled scan: a full-window evaluation has none for scan 0
    with pytest.raises(ValueError, match="missing"):
        evaluate_kitti_predictions(root, out / "predictions", ["08"])
    assert res.report.iou == res.report.iou_wo  # KITTI: ego returns are unlabeled
    assert 0.2 < res.report.iou < 1.0
    # the files hold the predictions (not predicted outside the crop -> 0 -> reads as -1)
    kseq = ds.sequence("08")
    scan = kseq[2]
    state = read_kitti_prediction(
        out / "predictions" / "sequences" / "08" / "predictions" / "000002.label", len(scan)
    )
    mask = current_mask(scan.points, cfg.data.window)
    assert np.all(state[~mask] == -1)
    assert np.array_equal(state[mask] == 1, oracle_rule(scan.points)[mask])
    js = json.loads((out / "metrics.json").read_text())
    assert js["split"] == "val" and js["prediction_layout"] == "kitti"
    assert js["metrics"]["iou"] == pytest.approx(res.report.iou)
    assert js["config"]["data"]["window"]["crop"] == [[-12.0, 12.0], [-12.0, 12.0], [-3.0, 3.0]]
    assert js["metrics"]["confusion"]["tp"] == res.report.confusion.tp
    assert js["excluded_scans"] == 1 and js["all_scans"] is False
    # --all-scans: every labelled scan, the first with the history it has
    every = evaluate_checkpoint(
        tmp_path / "oracle.ckpt",
        root,
        out_dir=tmp_path / "eval_all",
        write_predictions=True,
        progress=False,
        net=Oracle(),
        config=cfg,
        all_scans=True,
    )
    assert every.num_scans == 5 and every.excluded_scans == 0
    assert every.report.confusion.tp > res.report.confusion.tp
    # the written .label files, scored like semantic-kitti-api, give the report's moving IoU
    api = evaluate_kitti_predictions(root, tmp_path / "eval_all" / "predictions", ["08"])
    assert api.iou_moving == pytest.approx(every.report.iou, abs=1e-12)


def _checkpoint(tmp_path: Path, cfg: FinetuneConfig) -> tuple[Path, MOSModule]:
    torch.manual_seed(0)
    module = MOSModule(cfg)
    with torch.no_grad():
        module.net.head.mlp.net[-1].bias.fill_(0.2)  # some moving, some static predictions
    path = tmp_path / "model.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path, module


def test_checkpoint_roundtrip_and_predict_folder(tmp_path):
    cfg = config(CROP)
    ckpt, module = _checkpoint(tmp_path, cfg)
    net, loaded = load_mos_checkpoint(ckpt)
    assert loaded == cfg
    seq = make_sequence(4, seed=3, name="drive")
    folder = tmp_path / "scans" / "drive"
    folder.mkdir(parents=True)
    rows = []
    for i, scan in enumerate(seq):
        np.save(folder / f"cloud_{i}.npy", np.c_[scan.points, scan.intensity].astype(np.float32))
        rows.append(" ".join(f"{v:.17g}" for v in scan.pose[:3].ravel()))
    (folder / "poses.txt").write_text("\n".join(rows) + "\n")
    res = predict_folder(ckpt, tmp_path / "scans", progress=False, device="cpu")
    assert res.num_scans == 4 and res.scans_per_s > 0
    assert [p.name for p in res.paths] == [f"cloud_{i}.npy" for i in range(4)]
    assert all(p.parent == folder / "predictions" for p in res.paths)
    # same states as the module's own network on the in-memory sequence
    _, kept, _ = evaluate_model(
        module.net, [seq], cfg.data, keep={("drive", i) for i in range(4)}, progress=False
    )
    for i, p in enumerate(res.paths):
        got = read_npy_prediction(p, len(seq[i]))
        assert np.array_equal(got, kept[("drive", i)])
        mask = current_mask(seq[i].points, cfg.data.window)
        assert np.all(got[~mask] == -1) and set(np.unique(got[mask])) <= {0, 1}
    assert any((read_npy_prediction(p) == 1).any() for p in res.paths)


def test_not_a_finetune_checkpoint(tmp_path):
    bad = tmp_path / "x.ckpt"
    torch.save({"state_dict": {}}, bad)
    with pytest.raises(InitError, match="not a `topmos finetune` checkpoint"):
        load_mos_checkpoint(bad)
