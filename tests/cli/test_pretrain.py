"""`topmos pretrain` and `export-encoder` (the training itself: training/)."""

from __future__ import annotations

from typer.testing import CliRunner

from tests.helpers.pretrain_data import TINY
from topmos.cli import app
from topmos.mos.checkpoint import load_encoder

runner = CliRunner()


def test_pretrain_and_export_encoder(tiny_dataset, tmp_path):
    root, cache = tiny_dataset
    args = ["pretrain", str(root), "--cache", str(cache), "--out", str(tmp_path / "r")]
    args += ["--profile", "cpu-small", "--accelerator", "cpu"]
    for s in [*TINY, "train.max_steps=1"]:
        args += ["--set", s]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "global batch 2" in r.output and "1 steps" in r.output
    r = runner.invoke(app, ["export-encoder", str(tmp_path / "r" / "ckpt"), str(tmp_path / "e.pt")])
    assert r.exit_code == 0, r.output
    assert load_encoder(tmp_path / "e.pt").config.plan == "tiny"
    r = runner.invoke(app, args)  # same run folder again, without --resume
    assert r.exit_code == 1 and "--resume" in r.output
