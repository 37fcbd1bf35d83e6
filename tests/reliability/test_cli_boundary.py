"""Issue 10, item 3: one error boundary for every command; messages never wrapped."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.helpers.pretrain_data import tiny_sequence
from topmos.cli import app
from topmos.cli.app import TopmosTyper
from topmos.data.overlap.preprocess import preprocess
from topmos.data.registry import open_dataset
from topmos.data.writers.kitti import write_kitti_sequence

runner = CliRunner()


def _long(tmp_path):
    deep = tmp_path.joinpath(*[f"a_rather_long_folder_name_{i}" for i in range(4)])
    deep.mkdir(parents=True)
    return deep


def test_messages_stay_one_line_on_a_narrow_terminal(tmp_path):
    deep = _long(tmp_path)
    data, cache = deep / "data", deep / "cache"
    write_kitti_sequence(tiny_sequence(n=6), data, 0)
    from topmos.config import PreprocessConfig, SampleWindow

    cfg = PreprocessConfig(
        window=SampleWindow(n_past=1, n_future=1, n_input=1, crop=None, ego_box="auto")
    )
    preprocess(open_dataset(data).sequences(), cache, cfg, progress=False)
    narrow = {"COLUMNS": "40", "LINES": "20"}
    r = runner.invoke(app, ["preprocess", "--verify", str(cache), str(data)], env=narrow)
    assert r.exit_code == 0, r.output
    ok = [ln for ln in r.output.splitlines() if ln.startswith("ok:")]
    assert len(ok) == 1 and ok[0].endswith(f"checked against {data}"), r.output
    # the status line of a run (what a test of before grepped, split by rich at 40 columns)
    args = ["preprocess", str(data), "--out", str(cache), "--n-past", "1", "--n-future", "1"]
    args += ["--max-samples", "none"]  # as the cache above, built without a budget
    r = runner.invoke(app, [*args, "--n-input", "1", "--crop", "none", "--quiet"], env=narrow)
    assert r.exit_code == 0, r.output
    assert r.output.splitlines()[0].startswith("shard 0/1: 4 keyframes: 0 computed (0 because")
    missing = deep / "no_such_dataset"
    r = runner.invoke(app, ["info", str(missing)], env=narrow)
    assert r.exit_code == 1
    assert r.output.strip().splitlines() == [f"error: {missing}: no such folder"]
    r = runner.invoke(
        app, ["preprocess", str(data), "--out", str(cache), "--crop", "1,2"], env=narrow
    )
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output


@pytest.mark.parametrize(
    "args",
    [
        ["preprocess", "{deep}", "--out", "{deep}/cache", "--workers", "0"],
        ["evaluate", "{deep}/model.ckpt", "{deep}", "--threads", "0"],
        ["predict", "{deep}/model.ckpt"],
        ["preprocess", "{deep}", "--no-such-option", "{deep}"],
    ],
)
def test_usage_errors_of_click_are_one_line(tmp_path, args):
    """Click's own errors (an option out of range, a missing argument, an unknown option) are one
    ``error:`` line, not typer's boxed panel that wraps at the terminal width (40 columns here)."""
    deep = _long(tmp_path)
    r = runner.invoke(app, [a.format(deep=deep) for a in args], env={"COLUMNS": "40"})
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert f"(see 'topmos {args[0]} --help')" in lines[0]
    assert ("--workers" in lines[0]) == ("--workers" in args)


def test_no_arguments_still_show_the_help_page():
    r = runner.invoke(app, [])
    assert r.exit_code == 2 and "Usage: topmos" in r.output and "preprocess" in r.output


def test_warnings_are_one_line(tmp_path):
    data = tmp_path / "data"
    write_kitti_sequence(tiny_sequence(n=3), data, 0)
    f = data / "sequences" / "00" / "velodyne" / "000001.bin"
    cloud = np.fromfile(f, "<f4").reshape(-1, 4)
    cloud[:2, 0] = np.nan
    cloud.tofile(f)
    lab = data / "sequences" / "00" / "labels" / "000001.label"
    assert lab.is_file()
    r = runner.invoke(app, ["info", str(data)])
    assert r.exit_code == 0, r.output
    warn = [ln for ln in r.output.splitlines() if "warning:" in ln]
    assert len(warn) == 1 and "000001.bin: dropped 2 of" in warn[0]


def test_a_bug_still_shows_its_traceback(monkeypatch, tmp_path):
    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug, not the user's fault")

    monkeypatch.setattr("topmos.pipelines.dataset.dataset_info", broken)
    r = runner.invoke(app, ["info", str(tmp_path)])
    assert r.exit_code == 1 and isinstance(r.exception, ZeroDivisionError)
    assert "error:" not in r.output


def test_every_command_runs_inside_the_boundary():
    """Every command of the app (sub-apps included) is registered through TopmosTyper."""
    from topmos.cli.data import labels_app

    assert isinstance(app, TopmosTyper) and isinstance(labels_app, TopmosTyper)
    names = [c.name or c.callback.__name__ for c in app.registered_commands]
    assert {"preprocess", "pretrain", "finetune", "evaluate", "predict", "export-encoder"} <= set(
        names
    )
    for group in (app, labels_app):
        for c in group.registered_commands:
            assert getattr(c.callback, "__wrapped__", None) is not None, c.name


@pytest.mark.parametrize("command", ["evaluate", "predict", "export-encoder"])
def test_missing_checkpoint_is_one_line(tmp_path, command):
    args = {
        "evaluate": ["evaluate", str(tmp_path / "x.ckpt"), str(tmp_path)],
        "predict": ["predict", str(tmp_path / "x.ckpt"), str(tmp_path)],
        "export-encoder": ["export-encoder", str(tmp_path / "x.ckpt"), str(tmp_path / "e.pt")],
    }[command]
    if command == "predict":
        from tests.reliability.conftest import write_scan_folder

        args[2] = str(write_scan_folder(tmp_path / "scans"))
    r = runner.invoke(app, args)
    lines = [ln for ln in r.output.strip().splitlines() if not ln.startswith("warning: ")]
    assert r.exit_code == 1 and len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert str(tmp_path / "x.ckpt") in lines[0]
