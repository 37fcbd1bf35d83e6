"""End-to-end pre-training on the tiny synthetic set: learning, checkpoints, resume, export."""

from __future__ import annotations

import csv

import pytest
import torch

from tests.helpers.pretrain_data import TINY, tiny_top
from topmos.config import EGO_BOXES, build
from topmos.mos.checkpoint import ExportError, load_encoder, read_export
from topmos.pipelines.pretrain import run_pretrain
from topmos.training.datamodule import PretrainCollate
from topmos.training.export import export_encoder
from topmos.training.module import PretrainModule


def test_top_pretraining_learns(tiny_dataset):
    """A few dozen steps: the loss falls clearly and occupied predictions beat the class prior."""
    torch.manual_seed(0)
    module, dm = tiny_top(*tiny_dataset)
    ds = dm.dataset
    batch = PretrainCollate(module.task)([ds[(0, 0)], ds[(3, 0)]])
    opt = torch.optim.AdamW(module.parameters(), lr=3e-3, weight_decay=1e-4)
    history = []
    for _ in range(30):
        loss, logs = module(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append({k: float(v) for k, v in logs.items()})
    first, last = history[0], history[-1]
    assert last["loss"] < 0.7 * first["loss"]
    assert last["loss_overlap"] < first["loss_overlap"] and last["loss_recon"] < first["loss_recon"]
    # occupied recall above the class prior (what a prior-proportional guesser gets) ...
    for key in ("overlap", "recon"):
        prior = last[f"{key}/frac_occupied"]
        assert last[f"{key}/acc_occupied"] > prior + 0.2, (key, last)
    # ... with an IoU a constant "occupied" predictor (IoU = prior) cannot reach
    assert last["overlap/iou_occupied"] > last["overlap/frac_occupied"] + 0.1


@pytest.fixture(scope="module")
def one_epoch_run(tiny_dataset, tmp_path_factory):
    root, cache = tiny_dataset
    out = tmp_path_factory.mktemp("run")
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.epochs=1"])
    res = run_pretrain(cfg, root, cache, out, accelerator="cpu")
    return cfg, res, out


def test_run_writes_checkpoints_logs_and_config(one_epoch_run):
    cfg, res, out = one_epoch_run
    assert res.global_step == 3 and res.epochs_done == 1  # 6 keyframes, batch 2
    assert (out / "ckpt" / "last.ckpt").is_file() and len(list((out / "ckpt").glob("epoch*"))) == 1
    saved = build("pretrain", "cpu-small", out / "config.yaml")
    # the saved config is the run's, with ego_box "auto" resolved to the dataset's (KITTI layout)
    assert cfg.data.window.ego_box == "auto" and saved.data.window.ego_box == EGO_BOXES["kitti"]
    assert saved == cfg.model_copy(
        update={"data": cfg.data.model_copy(update={"window": saved.data.window})}
    )
    rows = list(csv.DictReader((out / "csv" / "version_0" / "metrics.csv").open()))
    assert any(r.get("train/loss_step") for r in rows) and any(r.get("samples_per_s") for r in rows)
    assert any(r.get("train/overlap/acc_occupied_epoch") for r in rows)
    assert list((out / "tensorboard").glob("events.*"))


def test_resume_continues_the_step_count(one_epoch_run, tiny_dataset, tmp_path):
    cfg, res, out = one_epoch_run
    root, cache = tiny_dataset
    import shutil

    run = tmp_path / "run"
    shutil.copytree(out, run)
    with pytest.raises(FileExistsError, match="--resume"):
        run_pretrain(cfg, root, cache, run, accelerator="cpu")
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        run_pretrain(cfg, root, cache, tmp_path / "empty", resume=True, accelerator="cpu")
    uno = build("pretrain", "cpu-small", overrides=["method=uno", "model.engine=torch"])
    with pytest.raises(ValueError, match="cannot resume"):
        run_pretrain(uno, root, None, run, resume=True, accelerator="cpu")
    more = cfg.model_copy(update={"train": cfg.train.model_copy(update={"epochs": 2})})
    res2 = run_pretrain(more, root, cache, run, resume=True, accelerator="cpu")
    assert res2.global_step == 2 * res.global_step and res2.epochs_done == 2
    ck = torch.load(run / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ck["global_step"] == 6 and ck["epoch"] == 1
    # the scheduler went on from where it stopped (step 6 of 6: cosine end = lr_min)
    sched = ck["lr_schedulers"][0]
    assert sched["last_epoch"] == 6


def test_export_round_trips_the_encoder(one_epoch_run, tmp_path):
    _, _, out = one_epoch_run
    path = export_encoder(out / "ckpt", tmp_path / "encoder.pt")
    obj = read_export(path)
    assert obj["format"] == "topmos.encoder" and obj["version"] == 1
    assert obj["config"]["plan"] == "tiny" and obj["source"]["method"] == "top"
    assert not any(k.startswith("task.") or k.startswith("decoder") for k in obj["state_dict"])
    enc = load_encoder(path)
    ck = torch.load(out / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)
    module = PretrainModule(ck["hyper_parameters"]["config"])
    module.load_state_dict(ck["state_dict"])
    ref = module.encoder.state_dict()
    got = enc.state_dict()
    assert set(ref) == set(got) and all(torch.equal(ref[k], got[k]) for k in ref)
    # same outputs on a random 4D input
    enc.eval()
    module.encoder.eval()
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(300, 3, generator=g) * 8
    t = -torch.randint(0, 2, (300,), generator=g)
    b = torch.zeros(300, dtype=torch.long)
    with torch.no_grad():
        torch.testing.assert_close(enc(pts, t, b), module.encoder(pts, t, b))


def test_export_errors_name_the_file(tmp_path):
    with pytest.raises(ExportError, match="no such"):
        export_encoder(tmp_path / "missing.ckpt", tmp_path / "e.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ExportError, match="bad.pt"):
        load_encoder(bad)
    torch.save({"state_dict": {}}, tmp_path / "lightning.pt")
    with pytest.raises(ExportError, match="export-encoder"):
        load_encoder(tmp_path / "lightning.pt")
    torch.save({"format": "topmos.encoder", "version": 99, "config": {}, "state_dict": {}}, bad)
    with pytest.raises(ExportError, match="newer"):
        load_encoder(bad)


def test_gradient_accumulation_counts_optimiser_steps(tiny_dataset, tmp_path, capsys):
    root, cache = tiny_dataset
    over = [*TINY, "train.epochs=1", "train.accumulate_grad_batches=2"]
    cfg = build("pretrain", "cpu-small", overrides=over)
    res = run_pretrain(cfg, root, cache, tmp_path / "acc", accelerator="cpu")
    assert res.global_step == 2  # 3 batches of 2, one optimiser step per 2 batches (last: 1)
    out = capsys.readouterr().out
    assert "global batch 4" in out and "2 optimiser steps per epoch" in out


def test_same_seed_same_weights(tiny_dataset, tmp_path):
    root, cache = tiny_dataset
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.max_steps=2"])
    states = []
    for name in ("a", "b"):
        run_pretrain(cfg, root, cache, tmp_path / name, accelerator="cpu")
        ck = torch.load(
            tmp_path / name / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True
        )
        states.append(ck["state_dict"])
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    other = build("pretrain", "cpu-small", overrides=[*TINY, "train.max_steps=2", "train.seed=1"])
    run_pretrain(other, root, cache, tmp_path / "c", accelerator="cpu")
    ck = torch.load(tmp_path / "c" / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)
    assert not all(torch.equal(states[0][k], ck["state_dict"][k]) for k in states[0])


def test_bf16_mixed_on_cpu_is_the_float32_step_within_bf16_rounding(tiny_dataset):
    """Under CPU bf16 autocast (Lightning's ``bf16-mixed``) the sparse convs stay float32, the
    dense layers run in bf16: the loss and the encoder's gradients stay close to 32-true's."""
    torch.manual_seed(0)
    module, dm = tiny_top(*tiny_dataset)
    ds = dm.dataset
    batch = PretrainCollate(module.task)([ds[(0, 0)], ds[(3, 0)]])
    conv = module.encoder.up_blocks[-1].conv1  # a sparse conv
    seen = []
    conv.register_forward_hook(lambda m, args, out: seen.append(out.features.dtype))
    grads, losses = [], []
    for mixed in (False, True):
        module.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mixed):
            loss, _ = module(batch)
        loss.backward()
        losses.append(float(loss.detach()))
        assert conv.weight.grad is not None and conv.weight.grad.dtype == torch.float32
        grads.append(torch.cat([p.grad.flatten() for p in module.encoder.parameters()]))
    assert seen == [torch.float32, torch.float32]
    assert losses[1] != losses[0]  # the dense layers did run in bf16
    assert abs(losses[1] - losses[0]) < 0.02 * abs(losses[0])
    cos = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    assert cos > 0.98, float(cos)


def test_bf16_mixed_run_on_cpu(tiny_dataset, tmp_path, capsys):
    root, cache = tiny_dataset
    over = [*TINY, "train.max_steps=2", "train.precision=bf16-mixed"]
    res = run_pretrain(
        build("pretrain", "cpu-small", overrides=over), root, cache, tmp_path, accelerator="cpu"
    )
    assert res.global_step == 2
    assert "precision bf16-mixed" in capsys.readouterr().out  # the trainer got the setting
    ck = torch.load(tmp_path / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)
    weights = [v for v in ck["state_dict"].values() if v.is_floating_point()]
    assert weights and all(v.dtype == torch.float32 and v.isfinite().all() for v in weights)
