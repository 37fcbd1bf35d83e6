"""`topmos simulate` (the simulator itself: data/test_simulator.py)."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from topmos.cli import app
from topmos.data.readers.kitti import parse_kitti_poses
from topmos.data.writers.custom import GROUND_TRUTH_POSES

runner = CliRunner()


def test_simulate_writes_kitti_and_preview_and_refuses_non_empty(tmp_path):
    out, png = tmp_path / "sim", tmp_path / "sim.png"
    args = [
        "simulate",
        "--preset",
        "nuscenes-small",
        "--sequences",
        "2",
        "--scans",
        "2",
        "--seed",
        "4",
    ]
    args += ["--format", "kitti", str(out), "--preview", str(png), "--keyframes-only"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "moving points" in res.output and "ego points" in res.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    for sid in ("00", "01"):
        bins = sorted((out / "sequences" / sid / "velodyne").glob("*.bin"))
        assert len(bins) == 2
        pts = np.fromfile(bins[0], dtype=np.float32).reshape(-1, 4)
        assert len(pts) > 3000
    again = runner.invoke(app, args)
    assert again.exit_code != 0 and "not empty" in again.output and "--force" in again.output
    assert runner.invoke(app, [*args, "--force"]).exit_code == 0
    bad = runner.invoke(app, ["simulate", "--preset", "lidar", str(tmp_path / "x")])
    assert bad.exit_code != 0 and "nuscenes-small" in bad.output


def test_simulate_custom_without_poses(tmp_path):
    out = tmp_path / "own"
    args = ["simulate", str(out), "--preset", "kitti-small", "--scans", "3", "--format", "custom"]
    res = runner.invoke(app, [*args, "--no-poses"])
    assert res.exit_code == 0, res.output
    folder = out / "sim-00"
    assert sorted(p.name for p in folder.glob("*.bin")) == [f"{i:06d}.bin" for i in range(3)]
    assert not (folder / "poses.txt").exists()
    assert len(parse_kitti_poses(folder / GROUND_TRUTH_POSES)) == 3
    res = runner.invoke(app, ["simulate", str(tmp_path / "k"), "--no-poses"])
    assert res.exit_code != 0 and "--no-poses is for --format custom" in res.output
