"""KISS-ICP poses of synthetic scan folders against the simulator's ground truth, and the
one-line errors (missing extra, too few scans, diverging odometry, bad times)."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from tests.helpers.extras import needs_kiss_icp
from topmos.data.odometry import (
    OdometryError,
    OdometrySettings,
    detect_max_range,
    estimate_folder_poses,
    write_folder_poses,
)
from topmos.data.readers.custom import CustomDataset
from topmos.data.scan import InMemorySequence
from topmos.data.simulator import simulate_sequence
from topmos.data.writers.custom import write_custom_sequence
from topmos.extras import MissingExtraError
from topmos.geometry.trajectory import (
    absolute_errors,
    fitting_lengths,
    segment_errors,
    trajectory_length,
)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """60 scans (6 s at 10 Hz) of a synthetic street, written without poses."""
    seq = simulate_sequence("kitti-small", 60, seed=2, name="drive")
    root = tmp_path_factory.mktemp("odo")
    return seq, write_custom_sequence(seq, root, poses=False)


@needs_kiss_icp
def test_estimated_trajectory_matches_the_ground_truth(drive):
    seq, folder = drive
    res = estimate_folder_poses(folder, OdometrySettings.from_sensor("kitti-small"))
    gt = seq.poses()
    assert res.poses.shape == (60, 4, 4) and np.allclose(res.poses[0], np.eye(4))
    assert trajectory_length(gt) > 30.0  # the ego really drives
    seg = segment_errors(gt, res.poses, fitting_lengths(gt), step=1)
    assert seg.translation_pct < 2.0 and seg.rotation_deg_per_100m < 5.0
    assert absolute_errors(gt, res.poses).translation_rmse < 0.5
    assert res.length == pytest.approx(trajectory_length(gt), rel=0.03)
    assert res.overlap[1:].min() > 0.8
    # written poses.txt is what the custom reader reads
    path = write_folder_poses(res)
    assert path == folder / "poses.txt"
    assert np.allclose(CustomDataset(folder).sequence("drive").poses(), res.poses, atol=1e-9)
    path.unlink()


@needs_kiss_icp
def test_detected_range_and_plain_kiss_icp_on_flat_synthetic_ground(drive):
    seq, folder = drive
    res = estimate_folder_poses(folder, OdometrySettings(drop_ground=False))
    # the range is detected from the first scans (kitti-small: 120 m sensor, fewer far returns)
    assert 20.0 <= res.settings.max_range <= 120.0 and res.settings.voxel_size > 0
    # with the ground in, the rings on perfectly flat ground pin ICP near zero motion: the
    # reason ground removal is the default (see topmos.geometry.ground)
    assert res.length < 0.2 * trajectory_length(seq.poses())


def test_detect_max_range_rounds_up():
    pts = np.c_[np.linspace(1, 43, 1000), np.zeros(1000), np.zeros(1000)]
    assert detect_max_range([pts]) == 50.0
    assert detect_max_range([pts / 10]) == 20.0


@needs_kiss_icp
def test_too_few_scans(tmp_path):
    one = simulate_sequence("kitti-small", 1, seed=0, name="one")
    folder = write_custom_sequence(one, tmp_path, poses=False)
    with pytest.raises(OdometryError, match=r"needs at least 2 scans.*found 1") as err:
        estimate_folder_poses(folder)
    assert "\n" not in str(err.value) and str(folder) in str(err.value)


@needs_kiss_icp
def test_unrelated_scans_are_reported_as_diverging(tmp_path):
    scans = [
        dataclasses.replace(simulate_sequence("kitti-small", 1, seed=s)[0], timestamp=0.1 * k)
        for k, s in enumerate(range(10, 16))
    ]
    folder = write_custom_sequence(InMemorySequence(scans, "mixed"), tmp_path, poses=False)
    with pytest.raises(OdometryError, match="odometry diverged at scan") as err:
        estimate_folder_poses(folder, OdometrySettings.from_sensor("kitti-small"))
    msg = str(err.value)
    assert "\n" not in msg and "mixed/00000" in msg and "one recording, in order" in msg


@needs_kiss_icp
def test_shuffled_scans_are_reported_as_diverging(drive, tmp_path):
    seq, _ = drive
    order = np.random.default_rng(0).permutation(40)
    scans = [dataclasses.replace(seq[int(i)], timestamp=0.1 * k) for k, i in enumerate(order)]
    folder = write_custom_sequence(InMemorySequence(scans, "shuffled"), tmp_path, poses=False)
    with pytest.raises(OdometryError, match="diverged"):
        estimate_folder_poses(folder, OdometrySettings.from_sensor("kitti-small"))


@needs_kiss_icp
def test_times_must_increase(drive, tmp_path):
    seq, _ = drive
    folder = write_custom_sequence(InMemorySequence([seq[0], seq[1], seq[2]], "t"), tmp_path)
    (folder / "times.txt").write_text("0\n0.1\n0.1\n")
    with pytest.raises(OdometryError, match=r"times.txt: times must increase .*line 3"):
        estimate_folder_poses(folder)


def test_missing_extra_names_the_pip_extra(drive, monkeypatch):
    _, folder = drive
    monkeypatch.setitem(sys.modules, "kiss_icp", None)  # import kiss_icp -> ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'topmos\[odometry\]'") as err:
        estimate_folder_poses(folder)
    assert "\n" not in str(err.value)
