import numpy as np
import pytest

from tests.helpers.readers_synth import make_sequence
from topmos.data.sample import SampleBuilder, crop_mask


@pytest.fixture(scope="module")
def seq():
    return make_sequence(n_scans=15, dt=0.1, keyframe_every=1)


def _world(points, pose):
    return points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def test_current_rows_first_and_time_index(seq):
    b = SampleBuilder(seq, n_input=4, n_past=3, n_future=2, crop=None)
    s = b[8]
    cur = seq[8]
    assert s.sequence == seq.name and s.index == 8
    assert np.array_equal(s.input_points[: len(cur)], cur.points)
    assert np.array_equal(s.current.points, cur.points)
    assert np.array_equal(s.current.mos, cur.mos) and s.current.boxes is cur.boxes
    sizes = [len(seq[8 - t]) for t in range(4)]
    expect_t = np.concatenate([np.full(n, -t) for t, n in enumerate(sizes)])
    assert s.input_time.dtype == np.int16 and np.array_equal(s.input_time, expect_t)
    assert s.input_points.dtype == np.float32 and s.input_points.shape == (sum(sizes), 3)
    assert [a.offset for a in s.adjacent] == [-3, -2, -1, 1, 2]
    np.testing.assert_allclose([a.time for a in s.adjacent], [-0.3, -0.2, -0.1, 0.1, 0.2])


def test_points_and_origins_in_the_current_frame(seq):
    b = SampleBuilder(seq, n_input=3, n_past=2, n_future=2, stride=2, crop=None)
    s = b[6]
    pose_k = seq[6].pose
    for a in s.adjacent:
        j = 6 + 2 * a.offset
        # independent check: back to the world, the adjacent points are that scan's world points
        np.testing.assert_allclose(_world(a.points, pose_k), seq[j].points_world(), atol=1e-3)
        np.testing.assert_allclose(
            a.origin, np.linalg.inv(pose_k)[:3] @ np.append(seq[j].origin, 1)
        )
        assert a.origin.dtype == np.float64
    past = s.input_points[s.input_time == -1]  # stride 2: scan 4
    np.testing.assert_allclose(_world(past, pose_k), seq[4].points_world(), atol=1e-3)


def test_crop_and_min_range(seq):
    crop = ((-10.0, 10.0), (-10.0, 10.0), (-4.5, 4.5))
    b = SampleBuilder(seq, n_input=2, n_past=1, n_future=1, crop=crop, min_range=3.0)
    s = b[5]
    cur = seq[5]
    r = np.linalg.norm(cur.points, axis=1)
    keep = (r >= 3.0) & crop_mask(cur.points, crop)
    assert np.array_equal(s.current.points, cur.points[keep])
    assert np.array_equal(s.current.semantic, cur.semantic[keep])
    assert not s.current.ego_mask.any() and cur.ego_mask.any()  # ego points are < 3 m away
    assert (np.abs(s.input_points[:, :2]) <= 10.0).all()
    for a in s.adjacent:
        assert (np.abs(a.points[:, :2]) <= 10.0).all()
    # the adjacent scan's own ego points are removed by min_range around its own sensor
    prev = s.adjacent[0]
    n_prev = int(
        (
            crop_mask(_to_current(seq, 4, 5), crop) & (np.linalg.norm(seq[4].points, axis=1) >= 3)
        ).sum()
    )
    assert len(prev.points) == n_prev


def _to_current(seq, j, k):
    T = np.linalg.inv(seq[k].pose) @ seq[j].pose
    return seq[j].points @ T[:3, :3].T + T[:3, 3]


def test_sequence_ends_give_shorter_lists(seq):
    b = SampleBuilder(seq, n_input=6, n_past=6, n_future=6, crop=None)
    first, last = b[0], b[len(seq) - 1]
    assert np.unique(first.input_time).tolist() == [0]
    assert [a.offset for a in first.adjacent] == [1, 2, 3, 4, 5, 6]
    assert [a.offset for a in last.adjacent] == [-6, -5, -4, -3, -2, -1]
    assert np.unique(b[2].input_time).tolist() == [-2, -1, 0]
    with pytest.raises(IndexError, match="out of range"):
        b[len(seq)]


def test_cache_loads_each_scan_once_in_order(seq):
    b = SampleBuilder(seq, n_input=6, n_past=6, n_future=6, crop=None)
    for k in range(len(b)):
        b[k]
    assert b.loads == len(seq)


def test_bad_settings():
    s = make_sequence(n_scans=2)
    with pytest.raises(ValueError, match="stride"):
        SampleBuilder(s, stride=0)
    with pytest.raises(ValueError, match="n_input"):
        SampleBuilder(s, n_input=0)
