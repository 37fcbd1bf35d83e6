import numpy as np
import pytest

from topmos.data.scan import Boxes, InMemorySequence, Scan


def _box(yaw=0.0):
    return Boxes(
        center=np.array([[10.0, 0.0, 0.0]]),
        size=np.array([[4.0, 2.0, 1.5]]),
        yaw=np.array([yaw]),
        velocity=np.array([[1.0, 0.0, 0.0]]),
        cls=np.array([9], np.int16),
        instance=np.array([1], np.int32),
        moving=np.array([1], np.int8),
    )


def test_points_inside_rotated_box():
    b = _box(yaw=np.pi / 2)  # length now along y
    pts = np.array([[10.0, 1.9, 0.0], [11.9, 0.0, 0.0], [10.9, 0.0, 0.7], [10.0, 0.0, 0.8]])
    assert b.points_inside(pts).tolist() == [0, -1, 0, -1]


def test_transformed_boxes_keep_points_inside():
    b = _box(yaw=0.3)
    rng = np.random.default_rng(0)
    local = (rng.random((50, 3)) - 0.5) * b.size[0] * 0.99
    c, s = np.cos(0.3), np.sin(0.3)
    pts = local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + b.center[0]
    T = np.eye(4)
    a = 1.1
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [3, -2, 0.5]
    moved = pts @ T[:3, :3].T + T[:3, 3]
    assert (b.transformed(T).points_inside(moved) == 0).all()


def test_scan_validates_lengths_and_selects():
    pts = np.zeros((5, 3))
    with pytest.raises(ValueError, match="mos has 4 entries"):
        Scan(pts, np.zeros(5), 0.0, np.eye(4), mos=np.zeros(4, np.int8), name="s0")
    s = Scan(pts, np.arange(5), 0.0, np.eye(4), mos=np.array([0, 1, -1, 1, 0], np.int8))
    sub = s.select(s.mos == 1)
    assert len(sub) == 2 and sub.intensity.tolist() == [1, 3]
    assert s.mos_counts() == {"static": 2, "moving": 2, "unknown": 1}
    seq = InMemorySequence([s, s], name="q")
    assert len(seq) == 2 and seq[-1] is s
    with pytest.raises(IndexError, match="out of range"):
        seq[2]
