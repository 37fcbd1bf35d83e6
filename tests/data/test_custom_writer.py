"""`write_custom_sequence` -> the custom reader returns the simulator's scans and poses."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.data.readers import DatasetError
from topmos.data.readers.custom import CustomDataset
from topmos.data.readers.kitti import parse_kitti_poses
from topmos.data.simulator import simulate_sequence
from topmos.data.writers.custom import GROUND_TRUTH_POSES, kitti_pose_lines, write_custom_sequence


@pytest.fixture(scope="module")
def seq():
    return simulate_sequence("kitti-small", 4, seed=3, name="drive")


def test_round_trip_through_the_custom_reader(tmp_path, seq):
    folder = write_custom_sequence(seq, tmp_path)
    assert folder == tmp_path / "drive"
    got = CustomDataset(tmp_path).sequence("drive")
    assert len(got) == len(seq)
    assert np.allclose(got.poses(), seq.poses(), atol=1e-9)
    assert np.allclose(got.timestamps(), seq.timestamps() - seq.timestamps()[0], atol=1e-9)
    for i in range(len(seq)):
        assert np.array_equal(got[i].points, seq[i].points)
        assert np.array_equal(got[i].intensity, seq[i].intensity)


def test_without_poses_the_truth_is_kept_aside(tmp_path, seq):
    write_custom_sequence(seq, tmp_path)  # first with poses.txt, then rewritten without
    folder = write_custom_sequence(seq, tmp_path, poses=False)
    assert not (folder / "poses.txt").exists()
    assert np.allclose(parse_kitti_poses(folder / GROUND_TRUTH_POSES), seq.poses(), atol=1e-9)
    with pytest.raises(DatasetError, match="no poses for its 4 scans"):
        CustomDataset(tmp_path)


def test_rewrite_with_fewer_scans_drops_the_old_ones(tmp_path, seq):
    write_custom_sequence(seq, tmp_path)
    short = simulate_sequence("kitti-small", 2, seed=3, name="drive")
    folder = write_custom_sequence(short, tmp_path)
    assert sorted(p.name for p in folder.glob("*.bin")) == ["000000.bin", "000001.bin"]
    assert len(CustomDataset(tmp_path).sequence("drive")) == 2


def test_pose_lines_are_row_major_3x4():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    vals = [float(v) for v in kitti_pose_lines(T[None]).split()]
    assert vals == [1, 0, 0, 1, 0, 1, 0, 2, 0, 0, 1, 3]
    with pytest.raises(ValueError, match=r"\(S, 4, 4\)"):
        kitti_pose_lines(np.eye(4))
