"""Trajectory errors against hand-computed cases, a brute-force reference and KISS-ICP's own
C++ implementation of the KITTI metric."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.geometry.trajectory import (
    absolute_errors,
    fitting_lengths,
    path_distances,
    relative_to_first,
    rotation_angle,
    segment_errors,
    trajectory_length,
)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def line(n: int, step: float = 1.0) -> np.ndarray:
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, 0, 3] = np.arange(n) * step
    return p


def random_walk(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.01, n))
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, :3, :3] = np.stack([rot_z(a) for a in yaw])
    p[:, :3, 3] = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw), rng.normal(0, 0.01, n)], 1), 0)
    return p


def brute_force(gt, est, lengths, step):
    """Direct loops: walk the path from every start until the segment length is reached."""
    t, r = [], []
    for i in range(0, len(gt), step):
        for L in lengths:
            d, j = 0.0, i
            while j + 1 < len(gt) and d < L:
                d += np.linalg.norm(gt[j + 1, :3, 3] - gt[j, :3, 3])
                j += 1
            if d < L - 1e-9:
                continue
            e = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ (np.linalg.inv(est[i]) @ est[j])
            t.append(np.linalg.norm(e[:3, 3]) / L)
            r.append(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)) / L)
    return np.mean(t), np.mean(r), len(t)


def test_lengths_and_distances():
    p = line(5, 2.0)
    assert np.allclose(path_distances(p), [0, 2, 4, 6, 8])
    assert trajectory_length(p) == pytest.approx(8.0)
    q = relative_to_first(p)
    assert np.allclose(q[0], np.eye(4)) and np.allclose(q[-1, :3, 3], [8, 0, 0])
    assert rotation_angle(rot_z(0.3)) == pytest.approx(0.3)


def test_scale_error_is_the_translation_error():
    gt = line(101)
    est = line(101, 1.01)  # 1 % too long
    e = segment_errors(gt, est, lengths=(10.0, 50.0), step=1)
    assert e.translation_pct == pytest.approx(1.0, abs=1e-9)
    assert e.rotation == pytest.approx(0.0, abs=1e-12)
    assert e.segments == 91 + 51 and e.lengths == (10.0, 50.0)


def test_yaw_drift_is_the_rotation_error():
    gt = line(60)
    est = gt.copy()
    delta = 1e-3  # rad per metre, orientation only
    est[:, :3, :3] = np.stack([rot_z(delta * i) for i in range(60)])
    e = segment_errors(gt, est, lengths=(20.0,), step=1)
    assert e.rotation == pytest.approx(delta, rel=1e-9)
    assert e.rotation_deg_per_100m == pytest.approx(np.degrees(delta) * 100)
    t_ref, r_ref, n_ref = brute_force(gt, est, (20.0,), 1)
    assert e.translation == pytest.approx(t_ref) and e.segments == n_ref


def test_matches_brute_force_on_a_noisy_curved_drive():
    gt = random_walk(300, 0)
    est = random_walk(300, 0)
    rng = np.random.default_rng(1)
    est[:, :3, 3] += np.cumsum(rng.normal(0, 0.02, (300, 3)), 0)
    lengths = (25.0, 50.0, 100.0)
    e = segment_errors(gt, est, lengths, step=3)
    t_ref, r_ref, n_ref = brute_force(gt, est, lengths, 3)
    assert e.translation == pytest.approx(t_ref, rel=1e-9)
    assert e.rotation == pytest.approx(r_ref, rel=1e-9, abs=1e-15)
    assert e.segments == n_ref


def test_matches_kiss_icp_kitti_metric():
    metrics = pytest.importorskip(
        "kiss_icp.metrics", reason="the odometry extra (kiss-icp) is not installed"
    )
    gt = random_walk(1500, 3)
    est = gt.copy()
    rng = np.random.default_rng(4)
    yaw = np.cumsum(rng.normal(0, 5e-4, 1500))
    est[:, :3, :3] = np.stack([rot_z(a) for a in yaw]) @ gt[:, :3, :3]
    est[:, :3, 3] = gt[:, :3, 3] * 1.01 + np.cumsum(rng.normal(0, 0.01, (1500, 3)), 0)
    e = segment_errors(gt, est)  # KITTI lengths 100..800 m, every 10th start
    t_pct, r_deg_per_m = metrics.sequence_error(gt, est)
    assert e.translation_pct == pytest.approx(t_pct, rel=1e-5)
    assert np.degrees(e.rotation) == pytest.approx(r_deg_per_m, rel=1e-3)


def test_short_path_has_no_kitti_segment_and_fitting_lengths_fit():
    gt = line(31)  # 30 m
    e = segment_errors(gt, gt)
    assert e.segments == 0 and np.isnan(e.translation)
    lengths = fitting_lengths(gt)
    assert lengths and max(lengths) <= 15.0 and all(v % 5 == 0 for v in lengths)
    assert segment_errors(gt, gt, lengths, step=1).translation == pytest.approx(0.0)


def test_absolute_errors_anchor_the_first_pose():
    gt = line(11)
    est = line(11)
    est[:, 1, 3] = 0.5  # a constant lateral offset vanishes once both start at the identity
    assert absolute_errors(gt, est).translation_rmse == pytest.approx(0.0, abs=1e-12)
    est[:, 1, 3] = np.arange(11) * 0.1  # linear lateral drift
    ab = absolute_errors(gt, est)
    assert ab.final_translation == pytest.approx(1.0)
    assert ab.translation_rmse == pytest.approx(np.sqrt(np.mean((np.arange(11) * 0.1) ** 2)))
    with pytest.raises(ValueError, match="same scans"):
        absolute_errors(gt, est[:5])
