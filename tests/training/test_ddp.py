"""A 2-process CPU DDP run (gloo) through the real command line."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
import torch

from tests.helpers.pretrain_data import TINY


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("topmos") is None, reason="the topmos console script is needed")
def test_two_process_cpu_ddp(tiny_dataset, tmp_path):
    root, cache = tiny_dataset
    out = tmp_path / "ddp"
    cmd = [sys.executable, shutil.which("topmos"), "pretrain", str(root), "--cache", str(cache)]
    cmd += ["--out", str(out), "--profile", "cpu-small", "--devices", "2", "--accelerator", "cpu"]
    for s in [*TINY, "train.epochs=2"]:
        cmd += ["--set", s]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # 6 keyframes over 2 ranks of batch 2: 2 steps per epoch (3 samples per rank, last batch of 1)
    assert "global batch 4" in proc.stdout and "2 optimiser steps per epoch" in proc.stdout
    ck = torch.load(out / "ckpt" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ck["global_step"] == 4 and ck["epoch"] == 1
    assert torch.isfinite(torch.stack([v.float().sum() for v in ck["state_dict"].values()])).all()
