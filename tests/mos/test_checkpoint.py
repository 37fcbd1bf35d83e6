"""Encoder initialisation from exports and checkpoints (only the encoder, strictly, naming keys)."""

from __future__ import annotations

import re

import pytest
import torch

from tests.helpers.mos_scene import small_config
from topmos.config import EncoderConfig
from topmos.models.encoder import SparseUNet4D
from topmos.mos.checkpoint import InitError, init_encoder
from topmos.training.mos_module import MOSModule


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
