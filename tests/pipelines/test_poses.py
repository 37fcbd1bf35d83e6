"""KISS-ICP poses for scan folders (`estimate_scan_poses`, `estimate_missing_poses`), their score
against the truth, and predict's masks from estimated vs true poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers.checkpoints import random_checkpoint
from tests.helpers.extras import needs_kiss_icp
from topmos.data.odometry import OdometrySettings, estimate_folder_poses, write_folder_poses
from topmos.data.readers import DatasetError
from topmos.data.readers.kitti import parse_kitti_poses
from topmos.data.simulator import simulate_sequence
from topmos.data.writers.custom import GROUND_TRUTH_POSES, write_custom_sequence, write_poses_file
from topmos.evaluation.predictions import prediction_agreement, read_npy_prediction
from topmos.geometry.trajectory import absolute_errors, trajectory_length
from topmos.pipelines.evaluate import predict_folder
from topmos.pipelines.poses import estimate_missing_poses, estimate_scan_poses, score_trajectory

KITTI_SMALL = OdometrySettings.from_sensor("kitti-small")


@needs_kiss_icp
def test_every_folder_gets_poses_and_missing_ones_only_are_estimated(tmp_path):
    a = write_custom_sequence(simulate_sequence("kitti-small", 8, seed=7, name="a"), tmp_path)
    b = write_custom_sequence(
        simulate_sequence("kitti-small", 6, seed=8, name="b"), tmp_path, poses=False
    )
    before = (a / "poses.txt").read_bytes()
    missing = estimate_missing_poses(tmp_path, KITTI_SMALL, progress=False)
    assert missing.paths == [b / "poses.txt"] and len(missing.results[0].poses) == 6
    assert (a / "poses.txt").read_bytes() == before  # a folder with poses is left alone
    with pytest.raises(FileExistsError, match="exists; pass --force"):
        estimate_scan_poses(tmp_path, KITTI_SMALL, progress=False)
    res = estimate_scan_poses(tmp_path, KITTI_SMALL, force=True, progress=False)
    assert res.paths == [a / "poses.txt", b / "poses.txt"] and res.score is None
    assert [len(parse_kitti_poses(p)) for p in res.paths] == [8, 6]
    with pytest.raises(DatasetError, match="need a single scan folder, found 2"):
        estimate_scan_poses(tmp_path, out=tmp_path / "x.txt", progress=False)
    with pytest.raises(DatasetError, match="no scan files"):
        estimate_scan_poses(tmp_path / "a" / "nothing", progress=False)


@needs_kiss_icp
def test_score_against_the_ground_truth_file(tmp_path):
    seq = simulate_sequence("kitti-small", 20, seed=4, name="drive")
    folder = write_custom_sequence(seq, tmp_path, poses=False)
    res = estimate_scan_poses(
        folder,
        KITTI_SMALL,
        out=tmp_path / "est.txt",
        ground_truth=folder / GROUND_TRUTH_POSES,
        progress=False,
    )
    assert res.paths == [tmp_path / "est.txt"] and not (folder / "poses.txt").exists()
    est = parse_kitti_poses(tmp_path / "est.txt")
    assert np.allclose(est, res.results[0].poses, atol=1e-9)
    score = res.score
    assert score is not None and score.segments.segments > 0
    gt = parse_kitti_poses(folder / GROUND_TRUTH_POSES)
    assert score.absolute == absolute_errors(gt, res.results[0].poses)
    assert trajectory_length(seq.poses()) > 5 and score.segments.translation_pct < 5.0
    # a perfect estimate scores zero; a wrong scan count is a one-line error
    zero = score_trajectory(folder / GROUND_TRUTH_POSES, seq.poses())
    assert zero.absolute.translation_rmse == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(DatasetError, match="20 poses but 3 scans"):
        score_trajectory(folder / GROUND_TRUTH_POSES, seq.poses()[:3])


@needs_kiss_icp
def test_masks_from_estimated_poses_agree_with_masks_from_true_poses(tmp_path):
    """The estimated poses change predict's masks less than poses 0.5 m off. The network is
    random (hypersensitive to voxel occupancy: 5 cm shifts flip ~10 % of its outputs), so only
    the order is asserted here; benchmarks/odometry.py measures a trained one."""
    seq = simulate_sequence("kitti-small", 12, seed=6, name="drive")
    folder = write_custom_sequence(seq, tmp_path / "scans", poses=False)
    ckpt = random_checkpoint(tmp_path / "model.ckpt")
    est = estimate_folder_poses(folder, KITTI_SMALL)
    write_folder_poses(est, tmp_path / "est.txt")
    wrong = est.poses.copy()
    wrong[1::2, 1, 3] += 0.5  # every other scan 0.5 m to the side
    write_poses_file(tmp_path / "wrong.txt", wrong)

    def masks(poses: Path) -> list[np.ndarray]:
        res = predict_folder(ckpt, tmp_path / "scans", progress=False, device="cpu", poses=poses)
        return [read_npy_prediction(p) for p in res.paths]

    truth = masks(folder / GROUND_TRUTH_POSES)
    same = prediction_agreement(truth, masks(folder / GROUND_TRUTH_POSES))
    assert same.share == 1.0 and same.points > 0
    good = prediction_agreement(truth, masks(tmp_path / "est.txt"))
    bad = prediction_agreement(truth, masks(tmp_path / "wrong.txt"))
    assert 0 < good.moving_a < good.points  # mixed predictions
    assert good.share > 0.8
    assert bad.share < good.share - 0.02
    # predict_folder(estimate_poses=True) writes the same poses.txt first, then predicts
    res = predict_folder(
        ckpt, tmp_path / "scans", progress=False, device="cpu", estimate_poses=True,
        odometry=KITTI_SMALL,
    )  # fmt: skip
    assert res.odometry is not None and res.odometry.paths == [folder / "poses.txt"]
    assert np.allclose(parse_kitti_poses(folder / "poses.txt"), est.poses, atol=1e-9)
    assert prediction_agreement(masks(tmp_path / "est.txt"), [
        read_npy_prediction(p) for p in res.paths
    ]).share == 1.0  # fmt: skip
