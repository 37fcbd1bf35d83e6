import numpy as np
import pytest

from topmos.data.classes import (
    CLASS_GROUP,
    EGO_THRESHOLDS,
    MOS_MOVING,
    MOS_STATIC,
    MOS_UNKNOWN,
    Cls,
    mos_state_from_speed,
)
from topmos.data.sensors import get_sensor
from topmos.data.simulator import WorldConfig, build_world, simulate_keyframes, simulate_sequence
from topmos.data.simulator.agents import integrate, stop_and_go
from topmos.viz.bev import plot_scan_bev


@pytest.fixture(scope="module")
def seq():
    return simulate_sequence("nuscenes-small", 30, seed=5)


def _scans_equal(a, b):
    assert np.array_equal(a.points, b.points)
    for f in ("intensity", "semantic", "instance", "mos", "ego_mask"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.timestamp == b.timestamp and np.array_equal(a.pose, b.pose)
    for f in a.boxes.__dataclass_fields__:
        assert np.array_equal(getattr(a.boxes, f), getattr(b.boxes, f)), f
    assert np.array_equal(a.extras["ring"], b.extras["ring"])


def test_scans_have_the_sensor_layout(seq):
    sensor = get_sensor("nuscenes-small")
    assert len(seq) == 30 and seq.keyframe_every == 10 and seq.sensor == sensor
    assert seq.beam_divergence == pytest.approx(0.003)
    np.testing.assert_allclose(np.diff([s.timestamp for s in seq]), 0.05)
    for s in seq:
        n = len(s)
        assert 3000 < n <= sensor.azimuth_steps * sensor.n_beams
        assert s.points.dtype == np.float32 and s.intensity.dtype == np.float32
        assert s.semantic.dtype == np.int16 and s.instance.dtype == np.int32
        assert s.mos.dtype == np.int8 and s.ego_mask.dtype == bool
        r = np.linalg.norm(s.points, axis=1)
        assert r.min() >= sensor.min_range and r.max() <= sensor.max_range
        assert 0 <= s.intensity.min() and s.intensity.max() <= 255 and s.intensity.max() > 50
        assert set(np.unique(s.extras["ring"])) <= set(range(32))
        # stuff carries no instance and is static
        stuff = (s.instance == 0) & ~s.ego_mask
        assert (s.mos[stuff] == MOS_STATIC).all()
        assert {Cls.ROAD, Cls.SIDEWALK, Cls.BUILDING, Cls.CAR, Cls.PEDESTRIAN} <= set(
            s.semantic.tolist()
        )


def _check_moving_points_in_boxes(seq, skew: bool) -> int:
    checked = 0
    for s in seq:
        b = s.boxes
        for k in np.flatnonzero(b.moving == MOS_MOVING):
            mine = s.instance == b.instance[k]
            if mine.sum() < 3:
                continue
            # rolling shutter: an agent is posed up to half a sweep away from the scan time
            margin = 0.1 + (b.speed[k] * seq.sensor.scan_period / 2 if skew else 0.0)
            # a mixed return at the object's silhouette lies up to r * divergence / 2 beside it
            r = np.linalg.norm(s.points[mine], axis=1).max()
            margin += r * seq.beam_divergence / 2
            one = b.select(np.arange(len(b)) == k)
            assert (one.points_inside(s.points[mine], margin=margin) == 0).all()
            assert (s.semantic[mine] == b.cls[k]).all()
            assert (s.mos[mine] == MOS_MOVING).all()
            checked += 1
    return checked


def test_moving_object_points_lie_in_their_box_and_carry_its_instance(seq):
    assert _check_moving_points_in_boxes(seq, skew=True) >= 20
    # without the rolling shutter the points lie in the box up to range noise
    sensor = get_sensor("nuscenes-small").model_copy(update={"time_skew_sectors": 1})
    assert _check_moving_points_in_boxes(simulate_sequence(sensor, 4, seed=5), skew=False) >= 3


def test_rolling_shutter_skews_moving_objects_only():
    base = get_sensor("nuscenes-small")
    a = simulate_sequence(base.model_copy(update={"time_skew_sectors": 1}), 2, seed=8)[1]
    b = simulate_sequence(base, 2, seed=8)[1]
    static = (a.instance == 0) & ~a.ego_mask
    static_b = (b.instance == 0) & ~b.ego_mask
    # static structure is untouched where no agent occludes it differently
    assert abs(int(static.sum()) - int(static_b.sum())) < 0.02 * static.sum()
    moved = 0
    for inst in np.unique(a.instance[a.mos == MOS_MOVING]):
        pa, pb = a.points[a.instance == inst], b.points[b.instance == inst]
        if len(pa) > 10 and len(pb) > 10:
            moved += np.linalg.norm(pa.mean(0) - pb.mean(0)) > 0.02
    assert moved >= 2


def test_no_ray_passes_through_an_object(seq):
    """Occlusion: every point inside a (slightly shrunk) box belongs to that box's object."""
    total = 0
    for s in seq.scans[::3]:
        b = s.boxes
        shrunk = b.select(np.ones(len(b), bool))
        shrunk.size = np.maximum(b.size - 0.3, 0.05)  # clear of ground and range noise
        k = shrunk.points_inside(s.points)
        inside = k >= 0
        total += inside.sum()
        assert (s.instance[inside] == b.instance[k[inside]]).all()
    assert total > 100  # points on inner surfaces (cabins, riders) are inside the boxes


def test_moving_flags_follow_the_speed_thresholds(seq):
    states = set()
    for s in seq:
        b = s.boxes
        assert len(b) > 20
        speed = b.speed
        for k in range(len(b)):
            group = CLASS_GROUP[int(b.cls[k])]
            expect = mos_state_from_speed(speed[k], group)
            assert b.moving[k] == expect
            lo, hi = {"human": (0.375, 0.6), "cycle": (0.375, 1.0), "vehicle": (0.5, 1.0)}[group]
            assert (b.moving[k] == MOS_UNKNOWN) == (lo <= speed[k] <= hi)
            states.add(int(b.moving[k]))
            pts = s.instance == b.instance[k]
            assert (s.mos[pts] == b.moving[k]).all()
    # parked/standing, moving and hesitating (ambiguous band) objects all occur
    assert states == {MOS_STATIC, MOS_MOVING, MOS_UNKNOWN}
    assert any((s.mos == MOS_UNKNOWN).any() for s in seq)


def _by_ray(scan, sensor):
    """{ray id: range} using the ring and the (exact) column of each point."""
    p = scan.points.astype(np.float64)
    col = np.round(np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi / sensor.azimuth_steps))
    key = (col.astype(np.int64) % sensor.azimuth_steps) * sensor.n_beams + scan.extras["ring"]
    return dict(zip(key.tolist(), np.linalg.norm(p, axis=1).tolist(), strict=True))


def test_beam_divergence_adds_mixed_returns_at_depth_edges():
    base = get_sensor("nuscenes-small")
    sharp = base.model_copy(update={"beam_divergence": 0.0})
    a = _by_ray(simulate_sequence(sharp, 1, seed=9)[0], base)
    b = _by_ray(simulate_sequence(base, 1, seed=9)[0], base)
    common = a.keys() & b.keys()
    nearer = sum(b[k] < a[k] - 0.2 for k in common)
    farther = sum(b[k] > a[k] + 0.2 for k in common)
    assert len(common) > 0.98 * len(a)
    assert 10 <= nearer < 0.05 * len(common)  # edge returns pulled towards the nearer surface
    assert farther == 0


def test_box_velocity_is_in_the_sensor_frame(seq):
    a, b = seq[10], seq[11]
    dt = b.timestamp - a.timestamp
    wa = a.boxes.transformed(a.pose)
    wb = b.boxes.transformed(b.pose)
    common = np.intersect1d(wa.instance, wb.instance)
    moved = 0
    for inst in common:
        i, j = np.flatnonzero(wa.instance == inst)[0], np.flatnonzero(wb.instance == inst)[0]
        step = wb.center[j, :2] - wa.center[i, :2]
        v_mid = (wa.velocity[i, :2] + wb.velocity[j, :2]) / 2
        np.testing.assert_allclose(step, v_mid * dt, atol=0.01)
        moved += np.linalg.norm(step) > 0.1
    assert moved >= 3


def test_road_points_lie_on_the_ground_plane(seq):
    s = seq[0]
    p = s.points_world()[s.semantic == Cls.ROAD]
    A = np.column_stack([p[:, 0], np.ones(len(p))])
    coef, *_ = np.linalg.lstsq(A, p[:, 2], rcond=None)
    assert abs(coef[0]) <= WorldConfig().max_slope + 1e-9
    assert np.std(p[:, 2] - A @ coef) < 0.03  # range noise 2 cm, nothing else


def test_same_seed_is_bit_identical_and_different_seed_differs():
    a = simulate_sequence("nuscenes-small", 3, seed=11)
    b = simulate_sequence("nuscenes-small", 3, seed=11)
    c = simulate_sequence("nuscenes-small", 3, seed=12)
    for x, y in zip(a, b, strict=True):
        _scans_equal(x, y)
    assert not np.array_equal(a[0].points[:100], c[0].points[:100]) or len(a[0]) != len(c[0])
    assert not np.array_equal(a[0].pose, c[0].pose) or len(a[0].boxes) != len(c[0].boxes)


def test_keyframes_only_equals_the_keyframes_of_a_full_run():
    full = simulate_sequence("nuscenes-small", 30, seed=3)
    kf = simulate_keyframes("nuscenes-small", 3, seed=3)
    assert len(kf) == 3 and kf.keyframe_every == 1 and list(kf.sweep_indices) == [0, 10, 20]
    for j, i in enumerate((0, 10, 20)):
        _scans_equal(kf[j], full[i])


def test_ego_points_near_sensor_moving_iff_ego_moves():
    world = WorldConfig(
        ego_speed=(6.0, 6.0), ego_stop_probability=1.0, ego_stop_duration=(3.0, 3.0)
    )
    seq = simulate_keyframes("nuscenes-small", 20, seed=2, world=world)
    speed = seq.ego_speed
    # the recorded ego speed is the pose's speed (central differences over 0.5 s)
    pos = np.array([s.origin for s in seq])
    fd = np.linalg.norm(pos[2:, :2] - pos[:-2, :2], axis=1) / 1.0
    np.testing.assert_allclose(fd, (speed[2:] + speed[:-2] + 2 * speed[1:-1]) / 4, atol=0.5)
    assert (speed > 1.0).any() and (speed < EGO_THRESHOLDS[0]).any()
    for s, v in zip(seq, speed, strict=True):
        ego = s.ego_mask
        assert 20 <= ego.sum() < 0.1 * len(s)
        assert np.linalg.norm(s.points[ego], axis=1).max() < 3.0
        assert (s.semantic[ego] == Cls.EGO).all() and (s.instance[ego] == 0).all()
        assert ((s.mos[ego] == MOS_MOVING).all()) == (v > 1.0)
        if v < EGO_THRESHOLDS[0]:
            assert (s.mos[ego] == MOS_STATIC).all()
        assert (s.semantic[~ego] != Cls.EGO).all()


def test_kitti_small_remission_and_no_keyframe_subsampling():
    seq = simulate_sequence("kitti-small", 2, seed=1)
    assert seq.keyframe_every == 1 and seq.beam_divergence == pytest.approx(0.002)
    s = seq[1]
    assert s.timestamp == pytest.approx(0.1)
    assert 0.0 <= s.intensity.min() and s.intensity.max() <= 1.0
    assert np.linalg.norm(s.points, axis=1).min() >= 2.5


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="n_scans"):
        simulate_sequence("nuscenes-small", 0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        simulate_sequence("nuscenes-small", 2, seed=-1)
    with pytest.raises(ValueError, match="unknown sensor preset"):
        simulate_sequence("hdl", 2, seed=0)
    with pytest.raises(ValueError, match="ego_speed"):
        WorldConfig(ego_speed=(5.0, 1.0))


def test_preview_png_is_written(seq, tmp_path):
    s = seq[0]
    for color_by in ("class", "mos"):
        out = plot_scan_bev(s, tmp_path / f"{color_by}.png", title="t", color_by=color_by)
        data = out.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    labels = (s.mos == MOS_MOVING).astype(int)
    plot_scan_bev(s, tmp_path / "o.png", labels=labels, label_colors={0: (0, 0, 1), 1: (1, 0, 0)})
    assert (tmp_path / "o.png").is_file()
    with pytest.raises(ValueError, match="colors"):
        plot_scan_bev(s, tmp_path / "bad.png", colors=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="color_by"):
        plot_scan_bev(s, tmp_path / "bad.png", color_by="speed")


def test_right_turn_is_a_quarter_circle_of_the_given_radius():
    t = np.arange(0, 10.0, 0.001)
    v = np.full(len(t), 5.0)
    radius = 7.0
    x, y, yaw = integrate(t, 0.0, 0.0, 0.0, v, [(10.0, np.pi / 2 * radius, -np.pi / 2)])
    s_end = 10.0 + np.pi / 2 * radius  # arc length at the end of the turn
    i = int(round(s_end / 5.0 / 0.001))
    assert x[i] == pytest.approx(10.0 + radius, abs=0.02)
    assert y[i] == pytest.approx(-radius, abs=0.02)
    assert yaw[-1] == pytest.approx(-np.pi / 2)
    # stop and go: full stop in the middle, back to cruise speed
    f = stop_and_go(t, 2.0, 1.0, 3.0, 2.0)
    assert f[0] == 1.0 and f[int(4.5 / 0.001)] == 0.0 and f[-1] == 1.0


def test_world_has_every_kind_of_motion():
    turning = stop_go = hesitating = still = 0
    for seed in range(3):
        w = build_world(get_sensor("nuscenes-small"), 200, seed, WorldConfig())  # 10 s
        sp, yaw = w.agents.SPEED, w.agents.YAW
        turning += int((np.ptp(yaw, axis=1) > 1.0).sum())
        stop_go += int(((sp.max(1) > 2.0) & (sp.min(1) < 0.3)).sum())
        hesitating += int(((sp.min(1) > 0.375) & (sp.max(1) < 1.0) & (sp.max(1) > 0)).sum())
        still += int((sp.max(1) == 0).sum())
    assert turning >= 2 and stop_go >= 3 and hesitating >= 5 and still >= 30


def test_intensity_follows_the_incidence_angle_and_nothing_else_moves(monkeypatch):
    """With the incidence factor switched off (floor 1) the same returns come back; the ratio of
    the two intensities of a road return is ``floor + (1 - floor) |cos theta|``, theta between the
    beam and the road plane's normal fitted to the points (an independent reference)."""
    import topmos.data.simulator.caster as caster

    shaded = simulate_sequence("nuscenes-small", 1, seed=5)[0]
    monkeypatch.setattr(caster, "INCIDENCE_FLOOR", 1.0)
    flat = simulate_sequence("nuscenes-small", 1, seed=5)[0]
    assert np.array_equal(shaded.points, flat.points)
    assert np.array_equal(shaded.semantic, flat.semantic)
    road = (shaded.semantic == Cls.ROAD) & (flat.intensity < 255) & (flat.intensity > 1)
    p = shaded.points_world()[road]
    A = np.column_stack([p[:, 0], np.ones(len(p))])
    (slope, _), *_ = np.linalg.lstsq(A, p[:, 2], rcond=None)
    normal = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)
    u = p - shaded.pose[:3, 3]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    floor = 0.2
    expect = floor + (1 - floor) * np.abs(u @ normal)
    ratio = shaded.intensity[road].astype(np.float64) / flat.intensity[road]
    # float32 intensities, 2 cm range noise in the direction of the fitted points
    np.testing.assert_allclose(ratio, expect, rtol=2e-3, atol=2e-3)
    assert expect.min() < 0.4 and expect.max() > 0.6  # grazing far road and steep near road


def test_intensity_depends_on_range_and_material():
    """Far returns of one material are darker than near ones; lane markings and buildings are
    brighter than asphalt at the same incidence and range."""
    s = simulate_sequence("nuscenes-small", 1, seed=5)[0]
    r = np.linalg.norm(s.points, axis=1)
    for c in (Cls.BUILDING, Cls.CAR):
        m = s.semantic == c
        near, far = m & (r < np.median(r[m])), m & (r >= np.median(r[m]))
        assert s.intensity[near].mean() > s.intensity[far].mean(), c
    road = s.semantic == Cls.ROAD
    bld = (s.semantic == Cls.BUILDING) & (r < 25)
    assert s.intensity[bld].mean() > 2 * s.intensity[road & (r < 25)].mean()
