"""`topmos finetune` / `evaluate` / `predict` command lines (the heavy lifting is tested elsewhere)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from tests.helpers.mos_scene import make_sequence
from topmos.cli import app
from topmos.config import build
from topmos.training.mos_module import MOSModule

runner = CliRunner()


def test_training_commands_share_the_vocabulary(tmp_path):
    """-o reader options and --devices/--num-nodes on both training commands; --help hides the
    old spellings of the inference commands."""
    for cmd in ("pretrain", "finetune"):
        res = runner.invoke(
            app,
            [cmd, str(tmp_path), "--out", "x", "-o", "version=v1.0-trainval", "--print-config"],
        )
        assert res.exit_code == 0, res.output
        assert yaml.safe_load(res.output)["data"]["options"] == {"version": "v1.0-trainval"}
        text = runner.invoke(app, [cmd, "--help"], terminal_width=200).output
        assert "--num-nodes" in text and "--devices" in text and "--option" in text
    for cmd in ("evaluate", "predict"):
        text = runner.invoke(app, [cmd, "--help"], terminal_width=200).output
        assert "--accelerator" in text and "--option" in text and "--device " not in text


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
    res = runner.invoke(app, ["predict", str(ckpt), str(folder), "--accelerator", "cpu"])
    assert res.exit_code == 0, res.output
    assert "scans/s" in res.output and "wrote 3 masks" in res.output
    # the checkpoint's stride and crop are applied, and said
    assert "the checkpoint's window: " in res.output and "at stride " in res.output
    names = ["000.npy", "001.npy", "002.npy"]
    assert sorted(p.name for p in (folder / "predictions").iterdir()) == names
    # --out leaves the scan folder alone; the old --device spelling still works (hidden)
    out = tmp_path / "out"
    res = runner.invoke(
        app, ["predict", str(ckpt), str(folder), "--device", "cpu", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (out / "scans" / "predictions").iterdir()) == names
    for n in names:
        assert np.array_equal(
            np.load(out / "scans" / "predictions" / n), np.load(folder / "predictions" / n)
        )
    bad = runner.invoke(app, ["predict", str(ckpt), str(folder), "--accelerator", "tpu"])
    assert bad.exit_code == 2 and "tpu" in bad.output
    both = runner.invoke(
        app, ["predict", str(ckpt), str(folder), "--accelerator", "cpu", "--device", "gpu"]
    )
    assert both.exit_code == 2 and "disagree" in both.output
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


def test_finetune_without_a_test_split_fails_before_training(tmp_path, monkeypatch):
    """No labelled test/val split: the error comes before any training and names options that
    `finetune` has (--no-test, fewshot.test_split), not evaluate's --split."""
    from tests.helpers.readers_synth import make_sequence as synth
    from topmos.data.writers.kitti import write_kitti_sequence

    for i in range(3):
        # 6 scans: one window of cpu-small's 6 inputs, so the split is what fails
        write_kitti_sequence(synth(n_scans=6, keyframe_every=1, seed=i), tmp_path / "k", i)
    monkeypatch.setattr(
        "topmos.pipelines.finetune.fit_mos",
        lambda *a, **k: (_ for _ in ()).throw(AssertionError("training started")),
    )
    args = ["finetune", str(tmp_path / "k"), "--out", str(tmp_path / "run")]
    args += ["--profile", "cpu-small", "--fraction", "0.5"]
    res = runner.invoke(app, args)
    assert res.exit_code == 1, res.output
    assert "no labelled test split" in res.output and "--no-test" in res.output
    assert "--split" not in res.output
    assert not (tmp_path / "run").exists()
    with pytest.raises(AssertionError, match="training started"):
        runner.invoke(app, [*args, "--no-test"], catch_exceptions=False)
