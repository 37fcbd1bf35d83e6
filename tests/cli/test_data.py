"""`topmos info`, `show` and `labels nuscenes` (the statistics and readers are tested in data/)."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.helpers.readers_synth import make_sequence
from topmos.cli import app
from topmos.data.readers import nuscenes_labels as nl
from topmos.data.readers.nuscenes import NuScenesDataset
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.pipelines.labels import build_label_cache

runner = CliRunner()


def test_info_and_show(tmp_path):
    seq = make_sequence(n_scans=3, keyframe_every=1)
    write_kitti_sequence(seq, tmp_path / "k", 8)
    res = runner.invoke(app, ["info", str(tmp_path / "k")], terminal_width=80)
    assert res.exit_code == 0, res.output
    # every line but the one naming the (arbitrarily long) dataset path fits 80 columns
    lines = [line for line in res.output.splitlines() if str(tmp_path) not in line]
    assert "…" not in res.output and max(map(len, lines)) <= 80
    assert f"kitti dataset {tmp_path / 'k'}" in res.output
    n_pts = sum(len(s) for s in seq)
    assert f"{n_pts:,}" in res.output  # total points
    rows = [[c.strip() for c in line.split("│")[1:-1]] for line in res.output.splitlines()]
    row, objects = [r for r in rows if r and r[0] == "08"]
    assert row[1] == "3" and row[2] == f"{n_pts:,}"
    moving = sum(int(((s.mos == 1) & ~s.ego_mask).sum()) for s in seq)  # KITTI: ego unlabeled
    assert row[4] == f"{100 * moving / n_pts:.2f}"
    # moving objects by group: vehicle 1 (the driving car), cycle 0, human 1 (the walker)
    assert objects[1:] == ["1", "0", "1"]
    png = tmp_path / "s.png"
    res = runner.invoke(
        app, ["show", str(tmp_path / "k"), str(png), "--sequence", "08", "--scan", "1"]
    )
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(app, ["show", str(tmp_path / "k"), str(png), "--seq", "99"])  # old name
    assert res.exit_code == 1 and "unknown sequence '99'" in res.output
    res = runner.invoke(app, ["show", str(tmp_path / "k"), str(png), "--scan", "7"])
    assert res.exit_code == 1 and "has scans 0..2" in res.output
    assert "--seq " not in runner.invoke(app, ["show", "--help"], terminal_width=200).output


def test_labels_nuscenes_command_and_reuse(nus, tmp_path, monkeypatch):
    root, driving, _, _ = nus
    cache = tmp_path / "cache"
    res = runner.invoke(app, ["labels", "nuscenes", str(root), "--out", str(cache)])
    assert res.exit_code == 0, res.output  # the version is detected from the one v1.0-* folder
    assert "moving" in res.output and "v1.0-mini" in res.output
    again = runner.invoke(
        app, ["labels", "nuscenes", str(root), "--version", "v1.0-mini", "--cache", str(cache)]
    )
    assert again.exit_code == 0, again.output  # the old --cache spelling of --out
    assert (cache / "scene-0061.npz").is_file() and (cache / "stats.json").is_file()
    stats = build_label_cache(root, "v1.0-mini", cache, progress=False)
    expect_moving = sum(int((driving[i].mos == 1).sum()) for i in (0, 10, 20, 30))
    assert stats["scenes"]["scene-0061"]["moving"] == expect_moving
    assert stats["annotations"]["human"]["unknown"] == 4 + 3  # hesitating pedestrian per keyframe
    # the reader now takes labels from the cache, never recomputing them
    monkeypatch.setattr(
        "topmos.data.readers.nuscenes.keyframe_labels",
        lambda *a, **k: (_ for _ in ()).throw(AssertionError("recomputed")),
    )
    ds = NuScenesDataset(root, version="v1.0-mini", label_cache=cache)
    assert np.array_equal(ds.sequence("scene-0061")[2].mos, driving[20].mos)
    # a cache written with other rule settings is not used
    assert nl.load_scene_labels(cache / "scene-0061.npz", nl.rule_id(0.0, None)) is None
    assert nl.load_scene_labels(cache / "scene-0061.npz", nl.rule_id()) is not None
    bare = NuScenesDataset(root, label_cache=cache, box_margin=0.0, shutter_window=None)
    with pytest.raises(AssertionError, match="recomputed"):
        bare.sequence("scene-0061")[0]
