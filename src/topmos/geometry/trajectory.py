"""Trajectory geometry: path length and the odometry errors of an estimated trajectory.

Poses are (S, 4, 4) float64 sensor -> world transforms, one per scan. Two trajectories are
compared in the frame of their first pose (``relative_to_first``), so an odometry that starts at
the identity can be scored against ground truth expressed in any world frame.

* :func:`segment_errors` is the KITTI odometry metric (the devkit's ``calcSequenceErrors``): for
  every start scan (every ``step``-th) and every segment length ``L`` (m along the true path), the
  error of the estimated relative motion over the segment, translation as a fraction of ``L``
  (x 100 = "% drift", i.e. m per 100 m) and rotation in rad per m.
* :func:`absolute_errors`: RMSE of positions (m) and of rotation angles (rad) after anchoring both
  trajectories at their first pose (no further alignment: drift counts in full).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: segment lengths of the KITTI odometry benchmark (m)
KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def _check(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (S, 4, 4), got {p.shape}")
    return p


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """(S, 4, 4) the poses in the frame of the first one (the first becomes the identity)."""
    p = _check(poses)
    return np.linalg.inv(p[0])[None] @ p


def path_distances(poses: np.ndarray) -> np.ndarray:
    """(S,) cumulative distance (m) travelled by the sensor origin up to each scan (0 at scan 0)."""
    p = _check(poses)
    steps = np.linalg.norm(np.diff(p[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def trajectory_length(poses: np.ndarray) -> float:
    """Total distance (m) travelled by the sensor origin."""
    return float(path_distances(poses)[-1])


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """(...,) rotation angle (rad, in [0, pi]) of (..., 3, 3) rotation matrices."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


@dataclass(frozen=True)
class SegmentErrors:
    """KITTI-style relative errors, averaged over all (start, length) segments.

    translation: mean ||t_err|| / L (fraction; x 100 = % = m per 100 m).
    rotation: mean angle(R_err) / L (rad / m; x 100 x 180 / pi = deg per 100 m).
    segments: number of (start, length) pairs averaged (0: the path is shorter than every length).
    lengths: the segment lengths that fitted at least once.
    """

    translation: float
    rotation: float
    segments: int
    lengths: tuple[float, ...]

    @property
    def translation_pct(self) -> float:
        """Translation error in % (m per 100 m)."""
        return 100.0 * self.translation

    @property
    def rotation_deg_per_100m(self) -> float:
        return float(np.degrees(self.rotation) * 100.0)


def segment_errors(
    gt: np.ndarray,
    est: np.ndarray,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = 10,
) -> SegmentErrors:
    """KITTI odometry errors of ``est`` against ``gt`` (both (S, 4, 4), same scans).

    For each start ``i`` (every ``step``-th scan) and length ``L``, ``j`` is the first scan whose
    true path distance from ``i`` is at least ``L``; the error is
    ``inv(inv(gt_i) gt_j) @ (inv(est_i) est_j)``. Lengths longer than the path are skipped;
    ``segments == 0`` (NaN errors) when none fits.
    """
    gt, est = _check(gt, "gt"), _check(est, "est")
    if gt.shape != est.shape:
        raise ValueError(f"gt {gt.shape} and est {est.shape} must hold the same scans")
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    dist = path_distances(gt)
    t_errs: list[np.ndarray] = []
    r_errs: list[np.ndarray] = []
    used: list[float] = []
    starts = np.arange(0, len(gt), step)
    for L in lengths:
        ends = np.searchsorted(dist, dist[starts] + L, side="left")
        ok = ends < len(gt)
        if not ok.any():
            continue
        i, j = starts[ok], ends[ok]
        d_gt = np.linalg.inv(gt[i]) @ gt[j]
        d_est = np.linalg.inv(est[i]) @ est[j]
        err = np.linalg.inv(d_gt) @ d_est
        t_errs.append(np.linalg.norm(err[:, :3, 3], axis=1) / L)
        r_errs.append(rotation_angle(err[:, :3, :3]) / L)
        used.append(float(L))
    if not t_errs:
        return SegmentErrors(float("nan"), float("nan"), 0, ())
    t = np.concatenate(t_errs)
    r = np.concatenate(r_errs)
    return SegmentErrors(float(t.mean()), float(r.mean()), len(t), tuple(used))


def fitting_lengths(gt: np.ndarray, count: int = 4, unit: float = 5.0) -> tuple[float, ...]:
    """``count`` segment lengths that fit a short path: multiples of ``unit`` m up to about
    half its length (KITTI's 100..800 m need sequences of a kilometre)."""
    total = trajectory_length(gt)
    top = max(unit, np.floor(total / 2.0 / unit) * unit)
    out = np.unique(np.maximum(unit, np.round(np.linspace(top / count, top, count) / unit) * unit))
    return tuple(float(v) for v in out)


@dataclass(frozen=True)
class AbsoluteErrors:
    """RMSE over scans after anchoring both trajectories at their first pose."""

    translation_rmse: float  # m
    rotation_rmse: float  # rad
    final_translation: float  # m, error of the last position


def absolute_errors(gt: np.ndarray, est: np.ndarray) -> AbsoluteErrors:
    """Position and rotation RMSE of ``est`` against ``gt`` (both (S, 4, 4)), first poses aligned."""
    g, e = relative_to_first(_check(gt, "gt")), relative_to_first(_check(est, "est"))
    if g.shape != e.shape:
        raise ValueError(f"gt {g.shape} and est {e.shape} must hold the same scans")
    dt = np.linalg.norm(g[:, :3, 3] - e[:, :3, 3], axis=1)
    dr = rotation_angle(np.swapaxes(g[:, :3, :3], 1, 2) @ e[:, :3, :3])
    return AbsoluteErrors(
        float(np.sqrt(np.mean(dt**2))), float(np.sqrt(np.mean(dr**2))), float(dt[-1])
    )
