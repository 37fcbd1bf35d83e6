"""Simulate-and-write: one seed rule, every layout, and the summary statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from topmos.data.readers.kitti import parse_kitti_poses
from topmos.data.registry import open_dataset
from topmos.data.simulator import sequence_seed, simulate_sequence
from topmos.data.writers.custom import GROUND_TRUTH_POSES
from topmos.pipelines.simulate import SimulateConfig, simulate_dataset


def test_sequences_follow_the_seed_rule_and_read_back(tmp_path):
    cfg = SimulateConfig(preset="kitti-small", sequences=2, scans=2, seed=3, format="kitti")
    res = simulate_dataset(cfg, tmp_path / "k", progress=False)
    assert res.names == ["sim-00", "sim-01"] and res.stats["scans"] == 4
    seqs = open_dataset(tmp_path / "k").sequences(None)
    for i, seq in enumerate(seqs):
        ref = simulate_sequence("kitti-small", 2, sequence_seed(3, i), keyframes_only=True)
        assert np.allclose(seq[1].points, ref[1].points, atol=1e-5)  # float32 on disk
        assert np.array_equal(seq[1].mos, ref[1].mos)


def test_nuscenes_layout_with_names_and_splits(tmp_path):
    cfg = SimulateConfig(
        sequences=2,
        scans=2,
        format="nuscenes",
        keyframes_only=True,
        names=["scene-9000", "scene-9001"],
        version="v1.0-trainval",
        splits={"train": ["scene-9000"], "val": ["scene-9001"]},
    )
    res = simulate_dataset(cfg, tmp_path / "n", preview=tmp_path / "p.png", progress=False)
    splits = json.loads((tmp_path / "n" / "v1.0-trainval" / "splits.json").read_text())
    assert splits == {"train": ["scene-9000"], "val": ["scene-9001"]}
    assert res.preview is not None and res.preview.read_bytes()[:4] == b"\x89PNG"
    assert res.stats["moving_pct"] > 0 and res.stats["objects"]


def test_custom_layout_follows_the_seed_rule_and_keeps_the_truth_aside(tmp_path):
    cfg = SimulateConfig(preset="kitti-small", sequences=2, scans=3, seed=2, format="custom")
    simulate_dataset(cfg, tmp_path / "c", progress=False)
    seqs = open_dataset(tmp_path / "c").sequences(None)
    assert [s.name for s in seqs] == ["sim-00", "sim-01"]
    for i, seq in enumerate(seqs):
        ref = simulate_sequence("kitti-small", 3, sequence_seed(2, i))
        assert np.allclose(seq[2].points, ref[2].points, atol=1e-5)  # float32 on disk
        assert np.allclose(seq.poses(), ref.poses(), atol=1e-9)
    blind = cfg.model_copy(update={"poses": False, "sequences": 1})
    simulate_dataset(blind, tmp_path / "c", progress=False)  # rewritten without poses.txt
    folder = tmp_path / "c" / "sim-00"
    assert not (folder / "poses.txt").exists()
    assert np.allclose(parse_kitti_poses(folder / GROUND_TRUTH_POSES), seqs[0].poses(), atol=1e-9)
    with pytest.raises(ValueError, match="is for the custom format"):
        SimulateConfig(format="kitti", poses=False)
