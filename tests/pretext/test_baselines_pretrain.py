"""The baselines through the common pre-training path (encoder + task on simulated samples), then
the encoder export into the MOS network."""

import numpy as np
import pytest
import torch

from topmos.config import build
from topmos.data.scan import InMemorySequence
from topmos.data.simulator import simulate_keyframes
from topmos.models.mos_head import MOSNet
from topmos.mos.checkpoint import init_encoder, read_export
from topmos.training.datamodule import PretrainCollate, PretrainDataset
from topmos.training.export import export_encoder
from topmos.training.module import PretrainModule

TINY = [
    "data.window.n_input=2",
    "data.window.n_future=2",
    "data.window.crop=[[-25, 25], [-25, 25], [-4.5, 4.5]]",
    "model.engine=torch",
    "model.out_dim=16",
    "train.num_workers=0",
    "train.progress_bar=false",
    "train.cpu_threads=1",
]
SMALL = {
    "also": ["pretext.n_queries=256"],
    "occ4d": [
        "pretext.area=[[-25, 25], [-25, 25], [-4.5, 4.5]]",
        "pretext.rays_per_sweep=100",
        "pretext.head_channels=16",
        "pretext.head_layers=3",
    ],
    "uno": [
        "pretext.area=[[-25, 25], [-25, 25], [-4.5, 4.5]]",
        "pretext.bev_cell=1.0",
        "pretext.rays_per_sweep=100",
        "pretext.bev_channels=16",
        "pretext.neck_layers=3",
    ],
}


@pytest.fixture(scope="module")
def sequence():
    seq = simulate_keyframes("nuscenes-small", 6, seed=0)
    scans = [s.select(np.arange(len(s)) % 3 == 0) for s in seq.scans]
    return InMemorySequence(scans, name=seq.name)


@pytest.mark.parametrize("method", ["also", "occ4d", "uno"])
def test_profiles_and_training_steps_lower_the_loss(method, sequence, tmp_path):
    cfg = build("pretrain", "cpu-small", overrides=[*TINY + SMALL[method], ("method", method)])
    assert cfg.data.window.n_past == 0  # no baseline needs the past adjacent scans as targets
    assert cfg.optim.lr_start == 1e-4  # cpu-small's lr; the paper profile keeps the schedule
    paper = build("pretrain", "paper", overrides=[("method", method)])
    assert paper.train.epochs == {"also": 200, "occ4d": 50, "uno": 50}[method]
    torch.manual_seed(0)
    module = PretrainModule(cfg)
    ds = PretrainDataset([sequence], module.task, cfg.data, cfg.augment.build(), seed=0)
    batch = PretrainCollate(module.task)([ds[(i, 0)] for i in range(2)])
    opt = torch.optim.Adam(module.parameters(), lr=2e-3)
    losses = []
    for _ in range(8):
        loss, logs = module(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert "loss" in logs and all(np.isfinite(losses))
    assert np.mean(losses[-2:]) < losses[0]
    # the encoder receives gradient from the method's loss (not only the decoder learns)
    assert module.encoder.final.weight.grad.abs().sum() > 0

    # export: only the encoder leaves (the BEV neck / decoder is dropped), and it initialises the
    # MOS network, which then trains
    ckpt = tmp_path / "last.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "global_step": 8,
            "epoch": 0,
        },
        ckpt,
    )
    exp = read_export(export_encoder(ckpt, tmp_path / "enc.pt"))
    assert exp["source"]["method"] == method
    assert set(exp["state_dict"]) == set(module.encoder.state_dict())
    net = MOSNet(cfg.model)
    assert init_encoder(net.encoder, tmp_path / "enc.pt") == "encoder export"
    for k, v in module.encoder.state_dict().items():
        torch.testing.assert_close(net.encoder.state_dict()[k], v)
    logits = net(batch["points"], batch["time_index"], batch["batch_index"], batch["current_index"])
    assert logits.shape == (int(batch["n_current"].sum()),) and torch.isfinite(logits).all()
    logits.sum().backward()
    assert net.encoder.final.weight.grad.abs().sum() > 0
