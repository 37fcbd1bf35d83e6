"""Fine-tuning checkpoints for the tests that predict (no training needed)."""

from __future__ import annotations

from pathlib import Path

import torch

from topmos.config import build
from topmos.training.mos_module import MOSModule


def random_checkpoint(path: Path, *extra: str, scale: float = 0.3) -> Path:
    """An untrained but valid ``topmos finetune`` checkpoint at ``path`` (2 input scans, 12 m
    crop, ``extra`` overrides) whose weights are perturbed by ``scale`` x N(0, 1): mixed,
    input-dependent outputs instead of the zero-initialised layers' constant ones."""
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=[
            "model.voxel_size=0.2",
            "data.window.n_input=2",
            "data.window.crop=[[-12,12],[-12,12],[-3,3]]",
            "train.progress_bar=false",
            *extra,
        ],
    )
    torch.manual_seed(0)
    module = MOSModule(cfg)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in module.net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path
