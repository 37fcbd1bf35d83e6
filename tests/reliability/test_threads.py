"""Issue 10, item 6: ``predict`` and ``evaluate`` run the network on ``--threads`` CPU threads
(default: the checkpoint's ``train.cpu_threads``, else 1) and give the caller's setting back."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from tests.helpers.pretrain_data import tiny_sequence
from tests.reliability.conftest import write_scan_folder
from topmos.cli import app
from topmos.config import build
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.models.mos_head import MOSNet
from topmos.mos.evaluate import DEFAULT_INFERENCE_THREADS
from topmos.mos.torchfile import save
from topmos.training.mos_module import MOSModule

runner = CliRunner()


def _checkpoint(path, *overrides):
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=["model.voxel_size=0.2", "data.window.n_input=2", *overrides],
    )
    module = MOSModule(cfg)
    save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


@pytest.fixture
def seen(monkeypatch):
    """The torch thread count inside every forward pass of the MOS network."""
    counts: list[int] = []
    forward = MOSNet.forward

    def spy(self, *args, **kwargs):
        counts.append(torch.get_num_threads())
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(MOSNet, "forward", spy)
    return counts


@pytest.mark.parametrize(
    ("option", "configured", "expected"),
    [
        (["--threads", "2"], None, 2),  # the option wins
        (["--threads", "2"], 1, 2),  # also over the checkpoint's setting
        ([], 2, 2),  # the checkpoint's train.cpu_threads
        ([], None, DEFAULT_INFERENCE_THREADS),  # else the robust default (1)
    ],
)
def test_predict_runs_the_network_on_the_chosen_threads(
    tmp_path, seen, option, configured, expected
):
    setting = "null" if configured is None else configured  # null: not the profile's value
    ckpt = _checkpoint(tmp_path / "m.ckpt", f"train.cpu_threads={setting}")
    scans = write_scan_folder(tmp_path / "scans", n=2)
    before = torch.get_num_threads()
    torch.set_num_threads(3)  # the caller's setting, given back afterwards
    try:
        r = runner.invoke(app, ["predict", str(ckpt), str(scans), "--device", "cpu", *option])
        assert r.exit_code == 0, r.output
        assert seen and set(seen) == {expected}, seen
        assert f"({expected} CPU threads)" in r.output
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_evaluate_runs_the_network_on_the_chosen_threads(tmp_path, seen):
    data = tmp_path / "data"
    write_kitti_sequence(tiny_sequence(n=4), data, 0)
    ckpt = _checkpoint(tmp_path / "m.ckpt", "train.cpu_threads=1")
    args = ["evaluate", str(ckpt), str(data), "--split", "train", "--device", "cpu"]
    r = runner.invoke(app, [*args, "--threads", "2", "--max-scans", "2"])
    assert r.exit_code == 0, r.output
    assert seen and set(seen) == {2}, seen
