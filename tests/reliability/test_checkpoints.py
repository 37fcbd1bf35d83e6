"""Issue 10, item 1: checkpoints that cannot run code, content checksums, validated resumes."""

from __future__ import annotations

import csv
import warnings

import pytest
import torch
from typer.testing import CliRunner

from tests.helpers.mos_scene import make_sequence, small_config
from tests.reliability.conftest import crafted_checkpoint, flip_tensor_byte, write_scan_folder
from topmos.cli import app
from topmos.config import build
from topmos.mos.checkpoint import ExportError, InitError, load_mos_checkpoint, read_export
from topmos.mos.torchfile import (
    CHECKSUM_KEY,
    CheckpointError,
    UnverifiedFileWarning,
    content_digest,
    safe_load,
    save,
    verify,
)
from topmos.training.export import export_encoder
from topmos.training.module import PretrainModule

runner = CliRunner()


def _one_error_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, output
    assert "Traceback" not in output, output
    return lines[0]


def test_crafted_pickle_runs_in_no_command(tmp_path):
    marker = tmp_path / "marker"
    evil = crafted_checkpoint(tmp_path / "evil.ckpt", marker)
    # the file is live: an unsafe load runs its command (what all four commands did before)
    torch.load(evil, weights_only=False)
    assert marker.exists()
    marker.unlink()
    scans = write_scan_folder(tmp_path / "scans")
    commands = {
        "predict": ["predict", str(evil), str(scans), "--device", "cpu"],
        "evaluate": ["evaluate", str(evil), str(tmp_path)],
        "finetune --init": ["finetune", str(tmp_path), "--init", str(evil), "--out", str(tmp_path / "ft")],
        "export-encoder": ["export-encoder", str(evil), str(tmp_path / "enc.pt")],
        "pretrain --resume-from": [
            "pretrain", str(tmp_path), "--out", str(tmp_path / "pt"), "--resume-from", str(evil),
            "--method", "also",
        ],
    }  # fmt: skip
    for name, args in commands.items():
        r = runner.invoke(app, args)
        assert r.exit_code == 1, (name, r.output)
        line = _one_error_line(r.output)
        assert str(evil) in line and "refused" in line and "posix.system" in line, (name, line)
        assert not marker.exists(), f"{name} ran the pickle's code"
    assert not (tmp_path / "enc.pt").exists() and not (tmp_path / "scans" / "predictions").exists()


def test_safe_load_names_the_file_for_every_bad_file(tmp_path):
    (tmp_path / "empty.ckpt").write_bytes(b"")
    (tmp_path / "garbage.ckpt").write_bytes(b"\x00garbage" * 30)
    (tmp_path / "folder.ckpt").mkdir()
    good = save({"w": torch.arange(6.0)}, tmp_path / "good.pt")
    (tmp_path / "truncated.ckpt").write_bytes(good.read_bytes()[:200])
    for name, msg in [
        ("empty.ckpt", "empty file"),
        ("garbage.ckpt", "not a readable"),
        ("folder.ckpt", "is a folder"),
        ("truncated.ckpt", "truncated, corrupt or not a torch file"),
        ("missing.ckpt", "no such"),
    ]:
        with pytest.raises(CheckpointError, match=msg) as err:
            safe_load(tmp_path / name)
        assert str(tmp_path / name) in str(err.value) and "\n" not in str(err.value)
    assert torch.equal(safe_load(good)["w"], torch.arange(6.0))


def test_checksum_covers_every_value(tmp_path):
    obj = {"state_dict": {"a": torch.ones(3), "b": torch.zeros(2, dtype=torch.int64)},
           "hyper_parameters": {"config": {"lr": 0.1, "plan": "tiny"}}, "epoch": 3}  # fmt: skip
    digest = content_digest(obj)
    for change in (
        lambda o: o["state_dict"]["a"].__setitem__(1, 1.0000001),
        lambda o: o["hyper_parameters"]["config"].__setitem__("lr", 0.2),
        lambda o: o.__setitem__("epoch", 4),
        lambda o: o["state_dict"].__setitem__("b", torch.zeros(2, dtype=torch.int32)),
        lambda o: o["state_dict"].__setitem__("a", torch.ones(3, 1)),
    ):
        other = {
            "state_dict": {k: v.clone() for k, v in obj["state_dict"].items()},
            "hyper_parameters": {"config": dict(obj["hyper_parameters"]["config"])},
            "epoch": 3,
        }
        change(other)
        assert content_digest(other) != digest
    path = save(obj, tmp_path / "x.pt")
    assert verify(safe_load(path), path)  # the digest survives saving and loading
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.save({"w": torch.ones(1)}, tmp_path / "plain.pt")
        safe_load(tmp_path / "plain.pt")
    assert any(issubclass(w.category, UnverifiedFileWarning) for w in caught)


def test_finetune_checkpoints_carry_a_checksum_a_flipped_byte_is_refused(finetune_run, tmp_path):
    last = finetune_run / "ckpt" / "last.ckpt"
    obj = torch.load(last, weights_only=True)
    assert CHECKSUM_KEY in obj and verify(obj, last)
    net, cfg = load_mos_checkpoint(last)
    assert cfg.model.plan == "tiny"
    bad = flip_tensor_byte(last, tmp_path / "flipped.ckpt")
    with pytest.raises(InitError, match="content checksum mismatch") as err:
        load_mos_checkpoint(bad)
    assert str(bad) in str(err.value)
    scans = write_scan_folder(tmp_path / "scans")
    r = runner.invoke(app, ["predict", str(bad), str(scans), "--device", "cpu"])
    assert r.exit_code == 1 and "checksum mismatch" in _one_error_line(r.output)


def _pretrain_checkpoint(tmp_path):
    """A pre-training checkpoint as Lightning writes it (what export-encoder reads)."""
    cfg = build("pretrain", "cpu-small", overrides=["model.engine=torch", "model.out_dim=16"])
    module = PretrainModule(cfg)
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
            "epoch": 0, "global_step": 1}  # fmt: skip
    module.on_save_checkpoint(ckpt)  # the hook Lightning calls last: the checksum
    path = tmp_path / "pre.ckpt"
    torch.save(ckpt, path)
    return path


def test_exports_carry_a_checksum_a_flipped_byte_is_refused(tmp_path):
    ckpt = _pretrain_checkpoint(tmp_path)
    assert verify(safe_load(ckpt), ckpt)
    out = export_encoder(ckpt, tmp_path / "enc.pt")
    assert verify(read_export(out), out)
    bad = flip_tensor_byte(out, tmp_path / "enc_flipped.pt")
    with pytest.raises(ExportError, match="checksum mismatch"):
        read_export(bad)
    r = runner.invoke(
        app, ["finetune", str(tmp_path), "--init", str(bad), "--out", str(tmp_path / "ft")]
    )
    line = _one_error_line(r.output)
    assert r.exit_code == 1 and str(bad) in line and "checksum mismatch" in line
    # export-encoder OUT must be a file name
    (tmp_path / "dir.pt").mkdir()
    r = runner.invoke(app, ["export-encoder", str(ckpt), str(tmp_path / "dir.pt")])
    assert r.exit_code == 1 and "is a folder" in _one_error_line(r.output)


def test_resume_is_validated_before_lightning(finetune_run, tmp_path):
    import shutil

    from topmos.training.finetune import fit_mos

    cfg = small_config(
        "train.epochs=2", "augment.enabled=false", "data.max_samples=2", "fewshot.val_max_scans=2"
    )
    train, val = [make_sequence(4, seed=1, name="a")], [make_sequence(3, seed=3, name="v")]
    run = tmp_path / "run"
    shutil.copytree(finetune_run, run)
    last = run / "ckpt" / "last.ckpt"
    good = last.read_bytes()
    for content, msg in [(b"", "empty file"), (b"PK\x03\x04 garbage", "not a readable")]:
        last.write_bytes(content)
        with pytest.raises(CheckpointError, match=msg) as err:
            fit_mos(cfg, train, val, run, resume=True)
        assert str(last) in str(err.value)
    last.write_bytes(good)
    enc = export_encoder(_pretrain_checkpoint(tmp_path), tmp_path / "enc.pt")
    with pytest.raises(CheckpointError, match="no training state"):
        fit_mos(cfg, train, val, run, resume=enc)
    with pytest.raises(CheckpointError, match="a pretrain checkpoint"):
        fit_mos(cfg, train, val, run, resume=_resumable_pretrain(tmp_path))
    marker = tmp_path / "marker"
    evil = crafted_checkpoint(tmp_path / "evil.ckpt", marker)
    with pytest.raises(CheckpointError, match="refused"):
        fit_mos(cfg, train, val, run, resume=evil)
    assert not marker.exists()


def _resumable_pretrain(tmp_path):
    p = tmp_path / "pre_full.ckpt"
    obj = torch.load(_pretrain_checkpoint(tmp_path), weights_only=True)
    obj.update(loops={}, optimizer_states=[], lr_schedulers=[], callbacks={})
    save(obj, p)
    return p


def test_finetune_resume_from_a_best_checkpoint_appends_metrics(finetune_run, tmp_path):
    import shutil

    from topmos.training.finetune import fit_mos

    run = tmp_path / "run"
    shutil.copytree(finetune_run, run)
    before = (run / "metrics.csv").read_text().splitlines()
    assert len(before) > 1
    cfg = small_config(
        "train.epochs=2", "augment.enabled=false", "data.max_samples=2", "fewshot.val_max_scans=2"
    )
    train, val = [make_sequence(4, seed=1, name="a")], [make_sequence(3, seed=3, name="v")]
    best = run / "ckpt" / "best_iou_wo.ckpt"
    res = fit_mos(cfg, train, val, run, resume=best)  # any checkpoint of the run, not only last
    assert res.global_step == 2
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    after = (run / "metrics.csv").read_text().splitlines()
    # the first start's rows are all still there (same values), the second start's follow
    old = list(csv.DictReader(before))
    assert [{k: r.get(k, "") for k in old[0]} for r in rows[: len(old)]] == old
    assert len(after) > len(before)
    assert {r["epoch"] for r in rows if r.get("epoch")} >= {"0", "1"}
