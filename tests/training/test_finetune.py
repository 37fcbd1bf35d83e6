"""Few-shot MOS fine-tuning: subset selection, config, loss, lr schedule, init, and overfitting."""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from mos_scene import make_sequence  # noqa: E402

from topmos.config import ConfigError  # noqa: E402
from topmos.models.encoder import EncoderConfig, SparseUNet4D  # noqa: E402
from topmos.training.finetune_config import FinetuneConfig  # noqa: E402
from topmos.training.mos_data import (  # noqa: E402
    MOSCollate,
    MOSDataset,
    current_input_mask,
    sample_keyframes,
    select_fewshot,
)
from topmos.training.mos_module import (  # noqa: E402
    InitError,
    MOSModule,
    full_scan_prediction,
    init_encoder,
    load_mos_checkpoint,
)


@pytest.fixture(autouse=True)
def _one_thread():
    # tiny sparse convs: one thread avoids OpenMP spin-waits on a shared 2-core machine
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def small_config(*extra: str) -> FinetuneConfig:
    return FinetuneConfig.build(
        "cpu-small",
        overrides=[
            "model.voxel_size=0.2",
            "data.n_input=3",
            "data.crop=null",
            "train.batch_size=2",
            "train.num_workers=0",
            "train.progress_bar=false",
            "train.cpu_threads=1",
            *extra,
        ],
    )


# --- few-shot split ---------------------------------------------------------------------------


def test_fewshot_split_is_seeded_disjoint_and_sized():
    names = [f"scene-{i:04d}" for i in range(40)]
    a = select_fewshot(names, 0.1, seed=3, val_fraction=0.1)
    b = select_fewshot(names, 0.1, seed=3, val_fraction=0.1)
    c = select_fewshot(names, 0.1, seed=4, val_fraction=0.1)
    assert a == b
    assert a.train != c.train
    assert len(a.val) == 4 and len(a.pool) == 36
    assert len(a.train) == 4  # round(0.1 * 36) = 4
    assert not set(a.train) & set(a.val)
    assert set(a.train) <= set(a.pool) and set(a.pool) | set(a.val) == set(names)
    full = select_fewshot(names, 1.0, seed=3, val_fraction=0.1)
    assert sorted(full.train) == sorted(full.pool) and full.val == a.val
    # larger fractions extend the smaller subsets (same shuffled order)
    half = select_fewshot(names, 0.5, seed=3, val_fraction=0.1)
    assert half.train[: len(a.train)] == a.train
    # at least one sequence each, even for tiny splits
    tiny = select_fewshot(["x", "y"], 0.05, seed=0, val_fraction=0.1)
    assert len(tiny.train) == 1 and len(tiny.val) == 1 and tiny.train != tiny.val


def test_fewshot_split_errors_and_val_split():
    with pytest.raises(ValueError, match="at least 2"):
        select_fewshot(["only"], 0.5, seed=0)
    with pytest.raises(ValueError, match="fraction"):
        select_fewshot(["a", "b"], 0.0, seed=0)
    s = select_fewshot(["a", "b", "c"], 1.0, seed=0, val_names=["v1", "b"])
    assert s.val == ["v1", "b"] and sorted(s.train) == ["a", "c"]


# --- config, loss, schedule --------------------------------------------------------------------


def test_config_profiles_and_errors():
    paper = FinetuneConfig.build("paper")
    assert paper.optim.lr == 1e-4 and paper.optim.lr_decay == 0.99
    assert paper.optim.lr_decay_unit == "epoch"
    assert paper.train.batch_size == 4 and paper.train.epochs == 400
    assert paper.model.plan == "paper" and paper.data.n_input == 6
    assert FinetuneConfig.build("cpu-small").model.plan == "tiny"
    with pytest.raises(ConfigError, match="n_past"):
        FinetuneConfig.build("paper", overrides=["data.n_past=6"])
    with pytest.raises(ConfigError):
        FinetuneConfig.build("paper", overrides=["optim.lr_decay_unit=iteration"])
    with pytest.raises(ConfigError):
        FinetuneConfig.build("paper", overrides=["optim.typo=1"])
    with pytest.raises(ConfigError, match="profile"):
        FinetuneConfig.build("gpu-huge")


@pytest.mark.parametrize("unit", ["epoch", "step"])
def test_lr_decays_by_099_per_unit(unit):
    module = MOSModule(small_config(f"optim.lr_decay_unit={unit}", "optim.lr=0.001"))
    cfg = module.configure_optimizers()
    opt, sched = cfg["optimizer"], cfg["lr_scheduler"]
    assert isinstance(opt, torch.optim.Adam)
    assert sched["interval"] == unit
    lrs = []
    for _ in range(5):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched["scheduler"].step()
    np.testing.assert_allclose(lrs, [1e-3 * 0.99**k for k in range(5)], rtol=1e-12)


def test_bce_ignores_unknown_labels():
    module = MOSModule(small_config("loss.pos_weight=3.0"))
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(50, generator=g, requires_grad=True)
    labels = torch.randint(-1, 2, (50,), generator=g)
    keep = labels >= 0
    expected = F.binary_cross_entropy_with_logits(
        logits[keep], labels[keep].float(), pos_weight=torch.tensor(3.0)
    )
    # hand-written reference: -(w y log s + (1 - y) log(1 - s)) averaged over labelled points
    s = torch.sigmoid(logits[keep].detach())
    y = labels[keep].float()
    ref = -(3.0 * y * torch.log(s) + (1 - y) * torch.log(1 - s)).mean()
    got = module.bce(logits, labels)
    assert torch.allclose(got, expected) and torch.allclose(got.detach(), ref, atol=1e-6)
    # changing the logits of unknown points changes nothing
    logits2 = logits.detach().clone()
    logits2[~keep] += 100.0
    assert torch.allclose(module.bce(logits2, labels), got.detach())
    none = module.bce(logits, torch.full((50,), -1))
    none.backward()
    assert none.item() == 0.0 and torch.all(logits.grad == 0)


# --- data ---------------------------------------------------------------------------------------


def test_dataset_items_labels_and_full_scan_mask():
    cfg = small_config("data.crop=[[-10,10],[-10,10],[-3,3]]", "data.min_range=1.0")
    seq = make_sequence(4, seed=5)
    ds = MOSDataset([seq], cfg.data, evaluation=True)
    item = ds[(2, 0)]
    scan = seq[2]
    mask = current_input_mask(scan, cfg.data)
    n = item["n_current"]
    assert n == mask.sum() and 0 < n < len(scan)
    np.testing.assert_array_equal(item["targets"], scan.mos[mask])
    np.testing.assert_allclose(item["points"][:n], scan.points[mask])
    assert set(np.unique(item["time"]).tolist()) == {0, -1, -2}
    assert np.array_equal(item["eval"]["mask"], mask)
    batch = MOSCollate()([ds[0], item])
    assert batch["targets"].shape == batch["current_index"].shape
    assert len(batch["eval"]) == 2
    # predictions of the masked points land on the right rows of the full scan
    moving = np.arange(n) % 2 == 0
    pred, state = full_scan_prediction(moving, mask, len(scan))
    assert np.array_equal(pred[mask], moving) and not pred[~mask].any()
    assert np.all(state[~mask] == -1) and np.array_equal(state[mask], moving.astype(np.int8))
    with pytest.raises(ValueError, match="predictions"):
        full_scan_prediction(moving[:-1], mask, len(scan))


def test_training_refuses_unlabelled_scans():
    seq = make_sequence(2, seed=0)
    for s in seq.scans:
        s.mos = None
    with pytest.raises(ValueError, match="no MOS labels"):
        MOSDataset([seq], small_config().data)[0]


# --- encoder initialisation ------------------------------------------------------------------


def test_init_from_export_and_pretraining_checkpoint(tmp_path):
    cfg = small_config()
    src = SparseUNet4D(cfg.model)
    with torch.no_grad():
        for p in src.parameters():
            p.add_(torch.randn_like(p))
    export = tmp_path / "encoder.pt"
    torch.save(src.export(), export)
    m = MOSModule(cfg)
    head_before = {k: v.clone() for k, v in m.net.head.state_dict().items()}
    assert init_encoder(m.net.encoder, export) == "encoder export"
    for k, v in src.state_dict().items():
        assert torch.equal(m.net.encoder.state_dict()[k], v)
    for k, v in m.net.head.state_dict().items():
        assert torch.equal(head_before[k], v)  # the head is not touched
    # a pre-training Lightning checkpoint: only encoder.* is taken, the decoder dropped
    ckpt = tmp_path / "pretrain.ckpt"
    sd = {f"encoder.{k}": v for k, v in src.state_dict().items()}
    sd["task.decoder.mlp.net.0.weight"] = torch.zeros(3, 3)
    torch.save({"state_dict": sd, "hyper_parameters": {"config": {"model": {}}}}, ckpt)
    m2 = MOSModule(cfg)
    assert init_encoder(m2.net.encoder, ckpt) == "pre-training checkpoint"
    assert torch.equal(m2.net.encoder.final.weight, src.final.weight)


def test_init_mismatch_lists_keys(tmp_path):
    cfg = small_config()
    other = SparseUNet4D(EncoderConfig(plan="4dmos", engine=cfg.model.engine))
    exp = other.export()
    del exp["state_dict"]["final.bias"]
    exp["state_dict"]["extra.weight"] = torch.zeros(1)
    path = tmp_path / "enc.pt"
    torch.save(exp, path)
    m = MOSModule(cfg)
    with pytest.raises(InitError) as err:
        init_encoder(m.net.encoder, path)
    msg = str(err.value)
    assert str(path) in msg
    assert "missing keys 1 ['final.bias']" in msg
    assert "unexpected keys" in msg and "'extra.weight'" in msg
    assert re.search(r"shape mismatches [1-9]\d* \[", msg)
    assert "model.plan='4dmos'" in msg
    bad = tmp_path / "nothing.ckpt"
    torch.save({"state_dict": {"task.w": torch.zeros(1)}}, bad)
    with pytest.raises(InitError, match="no encoder weights"):
        init_encoder(m.net.encoder, bad)
    with pytest.raises(InitError, match="no such"):
        init_encoder(m.net.encoder, tmp_path / "missing.pt")


# --- the acceptance test: fine-tuning overfits a tiny synthetic set ----------------------------


def test_finetune_overfits_tiny_set_and_selects_checkpoints(tmp_path):
    from topmos.evaluation.evaluate import evaluate_model
    from topmos.training.finetune import fit_mos

    cfg = small_config(
        "train.epochs=10", "optim.lr=0.003", "augment.enabled=false", "fewshot.val_max_scans=3"
    )
    train = [make_sequence(5, seed=1, name="a"), make_sequence(5, seed=2, name="b")]
    val = [make_sequence(4, seed=3, name="v")]
    res = fit_mos(cfg, train, val, tmp_path / "run")
    iou = res.train_iou
    assert len(iou) == 10
    assert iou[0] < 0.2 and max(iou[-3:]) > iou[0] + 0.5, iou
    assert set(res.best) == {"recall_obj", "iou_wo"}
    # it learned the moving cars, not only the (trivial) ego points: IoU_w/o leaves those out
    assert res.selection["iou_wo"]["value"] > 0.5 and res.selection["recall_obj"]["value"] > 0.5
    for metric, path in res.best.items():
        assert path.is_file()
        info = res.selection[metric]
        values = [h[metric] for h in res.history if h[metric] is not None]
        assert info["value"] == pytest.approx(max(values))
        # the stored checkpoint reproduces its validation number
        net, loaded = load_mos_checkpoint(path)
        assert loaded.model.plan == "tiny"
        keys = sample_keyframes(val, 3, cfg.train.seed, salt=1)  # what fit_mos validated
        report, _, n = evaluate_model(net, val, loaded.data, keyframes=keys, progress=False)
        assert n == 3
        assert getattr(report, metric) == pytest.approx(info["value"], abs=1e-9)
    sel = json.loads((tmp_path / "run" / "ckpt" / "selection.json").read_text())
    assert sel["best"]["iou_wo"]["epoch"] == res.selection["iou_wo"]["epoch"]
    fs = json.loads((tmp_path / "run" / "fewshot.json").read_text())
    assert fs["train"] == ["a", "b"] and fs["val"] == ["v"] and fs["val_scans"] == 3
    assert (tmp_path / "run" / "ckpt" / "last.ckpt").is_file()
    with pytest.raises(FileExistsError, match="--resume"):
        fit_mos(cfg, train, val, tmp_path / "run")


class _FakeTrainer:
    """What BestCheckpoints uses of a Lightning trainer."""

    sanity_checking = False
    is_global_zero = True

    def __init__(self):
        self.current_epoch = 0
        self.global_step = 0
        self.saved: list[str] = []

    def save_checkpoint(self, path, weights_only=False):
        Path(path).write_text(f"step {self.global_step}")
        self.saved.append(Path(path).name)


def test_best_checkpoints_per_metric_and_nan(tmp_path):
    from types import SimpleNamespace

    from topmos.training.finetune import BestCheckpoints

    cb = BestCheckpoints(tmp_path)
    tr = _FakeTrainer()
    module = SimpleNamespace(val_report=None)
    # (recall_obj, iou_wo) after each validation; NaN must never be selected
    for step, (r, i) in enumerate([(math.nan, 0.2), (0.5, 0.1), (0.4, 0.3), (0.5, math.nan)]):
        tr.global_step = tr.current_epoch = step
        module.val_report = SimpleNamespace(recall_obj=r, iou_wo=i, iou=i)
        cb.on_validation_end(tr, module)
    assert cb.best["recall_obj"]["step"] == 1 and cb.best["recall_obj"]["value"] == 0.5
    assert cb.best["iou_wo"]["step"] == 2 and cb.best["iou_wo"]["value"] == 0.3
    assert (tmp_path / "best_recall_obj.ckpt").read_text() == "step 1"  # 0.5 again is no gain
    assert (tmp_path / "best_iou_wo.ckpt").read_text() == "step 2"
    assert (tmp_path / "last.ckpt").read_text() == "step 3"
    assert not list(tmp_path.glob(".*tmp"))  # temp files were renamed into place
    assert [h["recall_obj"] for h in cb.history] == [None, 0.5, 0.4, 0.5]
    restored = BestCheckpoints(tmp_path)
    restored.load_state_dict(cb.state_dict())
    assert restored.best == cb.best


def test_resume_continues_steps_and_selection(tmp_path):
    from topmos.training.finetune import fit_mos

    train = [make_sequence(4, seed=1, name="a")]
    val = [make_sequence(3, seed=3, name="v")]
    base = ("augment.enabled=false", "data.max_samples=2", "fewshot.val_max_scans=2")
    first = fit_mos(small_config("train.epochs=1", *base), train, val, tmp_path / "r")
    assert first.global_step == 1 and len(first.history) == 1
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        fit_mos(small_config("train.epochs=2", *base), train, val, tmp_path / "new", resume=True)
    again = fit_mos(small_config("train.epochs=2", *base), train, val, tmp_path / "r", resume=True)
    assert again.global_step == 2
    # the validation history and best values came back from the checkpoint's callback state
    assert [h["step"] for h in again.history] == [1, 2]
    assert again.selection["iou_wo"]["value"] >= first.selection["iou_wo"]["value"]
