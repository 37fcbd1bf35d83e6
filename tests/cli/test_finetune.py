"""`topmos finetune` / `evaluate` / `predict` command lines (the heavy lifting is tested elsewhere)."""

from __future__ import annotations

import numpy as np
import torch
import yaml
from typer.testing import CliRunner

from tests.helpers.mos_scene import make_sequence
from topmos.cli import app
from topmos.config import build
from topmos.training.mos_module import MOSModule

runner = CliRunner()


def test_finetune_print_config_applies_fraction_and_seed(tmp_path):
    res = runner.invoke(
        app,
        [
            "finetune", str(tmp_path), "--out", str(tmp_path / "run"), "--profile", "cpu-small",
            "--fraction", "0.05", "--seed", "7", "--set", "optim.lr_decay_unit=step",
            "--print-config",
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    cfg = yaml.safe_load(res.output)
    assert cfg["fewshot"]["fraction"] == 0.05 and cfg["fewshot"]["seed"] == 7
    assert cfg["train"]["seed"] == 7 and cfg["optim"]["lr_decay_unit"] == "step"
    bad = runner.invoke(app, ["finetune", str(tmp_path), "--out", "x", "--fraction", "1.5"])
    assert bad.exit_code != 0 and "fraction" in bad.output
    kitti = runner.invoke(
        app, ["finetune", str(tmp_path), "--out", "x", "--profile", "kitti", "--print-config"]
    )
    assert kitti.exit_code == 0, kitti.output
    k = yaml.safe_load(kitti.output)
    assert k["data"]["window"]["stride"] == 5 and k["fewshot"]["unit"] == "scan"
    assert (k["train"]["epochs"], k["train"]["batch_size"]) == (300, 2)


def test_evaluate_and_predict_commands(tmp_path):
    missing = runner.invoke(app, ["evaluate", str(tmp_path / "nope.ckpt"), str(tmp_path)])
    assert missing.exit_code == 1 and "no such" in missing.output
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=["model.voxel_size=0.2", "data.window.n_input=2", "train.progress_bar=false"],
    )
    module = MOSModule(cfg)
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    folder = tmp_path / "scans"
    folder.mkdir()
    seq = make_sequence(3, seed=4)
    rows = []
    for i, scan in enumerate(seq):
        np.save(folder / f"{i:03d}.npy", scan.points)
        rows.append(" ".join(f"{v:.17g}" for v in scan.pose[:3].ravel()))
    (folder / "poses.txt").write_text("\n".join(rows) + "\n")
    res = runner.invoke(app, ["predict", str(ckpt), str(folder), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "scans/s" in res.output and "wrote 3 masks" in res.output
    assert sorted(p.name for p in (folder / "predictions").iterdir()) == [
        "000.npy",
        "001.npy",
        "002.npy",
    ]
    no_poses = tmp_path / "np"
    no_poses.mkdir()
    np.save(no_poses / "0.npy", seq[0].points)
    res = runner.invoke(app, ["predict", str(ckpt), str(no_poses)])
    assert res.exit_code == 1 and "poses" in res.output


def test_finetune_task_option_picks_the_task_and_its_profile_section(tmp_path):
    res = runner.invoke(
        app, ["finetune", str(tmp_path), "--out", str(tmp_path / "r"), "--task", "semseg",
              "--print-config"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    cfg = yaml.safe_load(res.output)
    assert cfg["task"] == "semseg" and cfg["train"]["epochs"] == 300  # appendix D
    assert cfg["semseg"] == {"head": {"on": "features", "hidden": [64], "norm": None, "dropout": 0.0},
                             "label_space": None}  # fmt: skip
    mos = yaml.safe_load(
        runner.invoke(app, ["finetune", str(tmp_path), "--out", "r", "--print-config"]).output
    )
    assert mos["task"] == "mos" and mos["train"]["epochs"] == 400
    bad = runner.invoke(app, ["finetune", str(tmp_path), "--out", "r", "--task", "seg"])
    assert bad.exit_code != 0 and "unknown fine-tuning task 'seg'" in bad.output
