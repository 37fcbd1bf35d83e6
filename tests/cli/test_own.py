"""`topmos poses`, `predict --poses kiss-icp` and `view` command lines: output and one-line errors
(the odometry, the recording and the agreement of masks: tests/data, tests/viz, tests/pipelines)."""

from __future__ import annotations

import sys

from typer.testing import CliRunner

from tests.helpers.checkpoints import random_checkpoint
from tests.helpers.extras import needs_kiss_icp, needs_rerun
from topmos.cli import app
from topmos.data.readers.kitti import parse_kitti_poses
from topmos.data.simulator import simulate_sequence
from topmos.data.writers.custom import GROUND_TRUTH_POSES, write_custom_sequence

runner = CliRunner()


def one_line_error(res) -> str:
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.output
    return lines[0]


@needs_kiss_icp
def test_poses_command(tmp_path):
    seq = simulate_sequence("kitti-small", 20, seed=4, name="drive")
    folder = write_custom_sequence(seq, tmp_path, poses=False)
    res = runner.invoke(app, ["poses", str(tmp_path), "--preset", "kitti-small", "--ground-truth",
                              str(folder / GROUND_TRUTH_POSES)])  # fmt: skip
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "20 poses, trajectory length" in text and "ms per scan" in text
    assert "translation" in text and "deg per 100 m" in text
    assert len(parse_kitti_poses(folder / "poses.txt")) == 20
    before = (folder / "poses.txt").read_bytes()
    err = one_line_error(runner.invoke(app, ["poses", str(folder)]))
    assert "poses.txt exists; pass --force" in err
    assert (folder / "poses.txt").read_bytes() == before  # nothing lost
    assert "--max-range" in one_line_error(
        runner.invoke(app, ["poses", str(folder), "--force", "--max-range", "-5"])
    )
    assert "unknown" in one_line_error(runner.invoke(app, ["poses", str(folder), "--preset", "x"]))


@needs_kiss_icp
def test_poses_command_one_line_errors(tmp_path, monkeypatch):
    write_custom_sequence(
        simulate_sequence("kitti-small", 1, seed=0, name="one"), tmp_path, poses=False
    )
    assert "needs at least 2 scans" in one_line_error(runner.invoke(app, ["poses", str(tmp_path)]))
    assert "no scan files" in one_line_error(runner.invoke(app, ["poses", str(tmp_path / "none")]))
    monkeypatch.setitem(sys.modules, "kiss_icp", None)  # import kiss_icp -> ImportError
    assert "pip install 'topmos[odometry]'" in one_line_error(
        runner.invoke(app, ["poses", str(tmp_path)])
    )


@needs_kiss_icp
def test_predict_estimates_missing_poses_with_kiss_icp(tmp_path):
    seq = simulate_sequence("kitti-small", 6, seed=5, name="drive")
    folder = write_custom_sequence(seq, tmp_path / "scans", poses=False)
    ckpt = random_checkpoint(tmp_path / "model.ckpt")
    res = runner.invoke(app, ["predict", str(ckpt), str(tmp_path / "scans"), "--device", "cpu"])
    assert "topmos poses" in one_line_error(res)  # without --poses kiss-icp: how to get them
    res = runner.invoke(
        app,
        ["predict", str(ckpt), str(tmp_path / "scans"), "--poses", "kiss-icp", "--device", "cpu"],
    )
    assert res.exit_code == 0, res.output
    assert "trajectory length" in res.output and "wrote 6 masks" in res.output
    assert len(parse_kitti_poses(folder / "poses.txt")) == 6
    assert len(list((folder / "predictions").glob("*.npy"))) == 6


@needs_rerun
def test_view_command_writes_a_recording_headless(tmp_path, monkeypatch):
    from topmos.viz.viewer import read_recording

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    seq = simulate_sequence("kitti-small", 4, seed=1, name="drive")
    write_custom_sequence(seq, tmp_path / "own")
    out = tmp_path / "drive.rrd"
    res = runner.invoke(app, ["view", str(tmp_path / "own"), "--out", str(out), "--every", "2"])
    assert res.exit_code == 0, res.output
    assert (
        "2 frames of drive" in " ".join(res.output.split()) and "viewer started" not in res.output
    )
    assert read_recording(out).frames == [0, 2]
    err = one_line_error(runner.invoke(app, ["view", str(tmp_path / "own"), "--sequence", "x"]))
    assert "unknown sequence 'x'" in err


@needs_rerun
def test_view_spawn_without_a_display_warns_and_keeps_the_file(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    write_custom_sequence(simulate_sequence("kitti-small", 2, seed=1, name="d"), tmp_path / "own")
    out = tmp_path / "d.rrd"
    res = runner.invoke(app, ["view", str(tmp_path / "own"), "--out", str(out), "--spawn"])
    assert res.exit_code == 0, res.output
    assert "warning: could not start the viewer" in res.output and out.is_file()


def test_view_without_the_extra_names_it(tmp_path, monkeypatch):
    write_custom_sequence(simulate_sequence("kitti-small", 2, seed=1, name="d"), tmp_path / "own")
    monkeypatch.setitem(sys.modules, "rerun", None)
    err = one_line_error(runner.invoke(app, ["view", str(tmp_path / "own"), "--no-spawn",
                                             "--out", str(tmp_path / "d.rrd")]))  # fmt: skip
    assert "pip install 'topmos[viewer]'" in err and not (tmp_path / "d.rrd").exists()
