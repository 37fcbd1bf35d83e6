import numpy as np
import pytest

from tests.helpers.readers_synth import make_sequence

pytest.importorskip("nuscenes")

from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import points_in_box

from topmos.data.classes import MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, Cls
from topmos.data.readers import nuscenes_labels as nl
from topmos.data.readers.nuscenes import NuScenesDataset
from topmos.data.writers.nuscenes import rotation_to_quaternion, write_nuscenes


def test_unmodified_devkit_loads_the_dataset(nus):
    root, driving, _, _ = nus
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    assert [s["name"] for s in nusc.scene] == ["scene-0061", "scene-0103"]
    scene = nusc.scene[0]
    assert scene["nbr_samples"] == 4
    sample = nusc.get("sample", scene["first_sample_token"])
    sample = nusc.get("sample", sample["next"])  # keyframe 1 = simulated scan 10
    sd = sample["data"]["LIDAR_TOP"]
    path, boxes, _ = nusc.get_sample_data(sd)
    pts = np.fromfile(path, np.float32).reshape(-1, 5)
    assert np.array_equal(pts[:, :3], driving[10].points)
    cars = []
    for ann in sample["anns"]:
        rec = nusc.get("sample_annotation", ann)
        assert rec["num_lidar_pts"] == 144 or rec["category_name"] != "vehicle.car"
        if rec["category_name"] == "vehicle.car":
            cars.append(nusc.box_velocity(ann)[:2])
    # driving car: 6 m/s along world x (the central difference is exact); parked car: 0
    cars.sort(key=lambda v: -v[0])
    np.testing.assert_allclose(cars, [[6.0, 0.0], [0.0, 0.0]], atol=1e-6)
    # devkit points_in_box on sensor-frame boxes finds each object's own points
    scan = driving[10]
    for box in boxes:
        inside = points_in_box(box, scan.points.T.astype(np.float64))
        insts = np.unique(scan.instance[inside])
        assert len(insts) == 1 and insts[0] > 0


def test_reader_gives_the_labels_the_world_knew(nus):
    _, driving, parked, ds = nus
    seq = ds.sequence("scene-0061")
    assert len(seq) == 4 and seq.beam_divergence == 0.003
    np.testing.assert_allclose(seq.poses(), driving.poses()[::10], atol=1e-9)
    for k in range(len(seq)):
        a, b = seq[k], driving[10 * k]
        assert np.array_equal(a.points, b.points)
        # includes: moving car, pedestrian 1.4 m/s moving, hesitating pedestrian unknown,
        # parked car / bicycle static, road static, ego points moving (ego drives at 5 m/s)
        assert np.array_equal(a.mos, b.mos)
        assert np.array_equal(a.ego_mask, b.ego_mask)
        assert np.array_equal(a.instance, b.instance)
        assert np.array_equal(a.semantic[~b.ego_mask], b.semantic[~b.ego_mask])
        assert (a.mos[a.instance == 4] == MOS_UNKNOWN).all() and (a.instance == 4).any()
        assert (a.mos[a.ego_mask] == MOS_MOVING).all()
        np.testing.assert_allclose(a.boxes.center, b.boxes.center, atol=1e-6)
        np.testing.assert_allclose(np.cos(a.boxes.yaw - b.boxes.yaw), 1.0, atol=1e-9)
        np.testing.assert_allclose(a.boxes.size, b.boxes.size, atol=1e-9)
        assert np.array_equal(a.boxes.moving, b.boxes.moving)
        np.testing.assert_allclose(a.boxes.velocity, b.boxes.velocity, atol=1e-6)
        assert a.extras["semantic16"][a.semantic == Cls.CAR].tolist() == [4] * int(
            (a.semantic == Cls.CAR).sum()
        )
    still = ds.sequence("scene-0103")[1]
    assert still.ego_mask.any() and (still.mos[still.ego_mask] == MOS_STATIC).all()
    assert np.array_equal(still.mos, parked[10].mos)


def test_splits_are_settings(nus):
    _, _, _, ds = nus
    assert ds.split_names() == ["mini_train", "mini_val", "train", "val"]
    assert [s.name for s in ds.sequences("mini_train")] == ["scene-0061"]
    assert [s.name for s in ds.sequences("mini_val")] == ["scene-0103"]
    # on v1.0-mini, train / val alias the mini splits (the commands' default split is train)
    assert [s.name for s in ds.sequences("train")] == ["scene-0061"]
    assert [s.name for s in ds.sequences("val")] == ["scene-0103"]


@pytest.mark.parametrize(
    "cat,attrs,speed,expect",
    [
        ("vehicle.car", ["vehicle.moving"], 1.2, MOS_MOVING),
        ("vehicle.car", ["vehicle.moving"], 0.8, MOS_UNKNOWN),  # moving attr needs > 1.0
        ("vehicle.car", ["vehicle.moving"], 0.2, MOS_UNKNOWN),
        ("vehicle.car", ["vehicle.parked"], 0.4, MOS_STATIC),
        ("vehicle.car", ["vehicle.stopped"], 0.7, MOS_UNKNOWN),  # static attr needs < 0.5
        ("vehicle.car", ["vehicle.parked"], 3.0, MOS_UNKNOWN),
        ("vehicle.car", [], 0.7, MOS_UNKNOWN),
        ("vehicle.car", [], 1.1, MOS_MOVING),
        ("human.pedestrian.adult", ["pedestrian.moving"], 0.65, MOS_MOVING),
        ("human.pedestrian.adult", ["pedestrian.moving"], 0.55, MOS_UNKNOWN),
        ("human.pedestrian.adult", ["pedestrian.standing"], 0.3, MOS_STATIC),
        ("human.pedestrian.adult", ["pedestrian.sitting_lying_down"], 0.4, MOS_UNKNOWN),
        ("vehicle.bicycle", ["cycle.with_rider"], 0.9, MOS_UNKNOWN),  # speed alone, cycle band
        ("vehicle.bicycle", ["cycle.with_rider"], 1.1, MOS_MOVING),
        ("vehicle.bicycle", ["cycle.without_rider"], 0.3, MOS_STATIC),
        ("vehicle.motorcycle", ["cycle.without_rider"], 0.5, MOS_UNKNOWN),
        ("movable_object.trafficcone", [], 0.5, MOS_UNKNOWN),  # human thresholds
        ("movable_object.trafficcone", [], 0.3, MOS_STATIC),
        ("animal", [], 0.7, MOS_MOVING),
        ("vehicle.car", ["vehicle.parked"], float("nan"), MOS_UNKNOWN),
    ],
)
def test_box_state_rule(cat, attrs, speed, expect):
    assert nl.box_state(cat, attrs, speed) == expect


def test_lidarseg_class_must_match_the_box(nus):
    _, driving, _, ds = nus
    seq = ds.sequence("scene-0061")
    cloud, seg, _ = seq._points(1)
    seg = seg.copy()
    car = driving[10].instance == 1
    seg[np.flatnonzero(car)[:5]] = 2  # relabel 5 moving-car points as pedestrian
    lab = nl.keyframe_labels(ds.nusc, seq.sd_tokens[1], cloud[:, :3], seg, seq.instance_ids)
    idx = np.flatnonzero(car)
    assert (lab.mos[idx[:5]] == MOS_UNKNOWN).all() and (lab.instance[idx[:5]] == 0).all()
    assert (lab.mos[idx[5:]] == MOS_MOVING).all()
    # without lidarseg: in-box points take the box state; the ego footprint gives the ego points
    lab2 = nl.keyframe_labels(ds.nusc, seq.sd_tokens[1], cloud[:, :3], None, seq.instance_ids)
    assert np.array_equal(lab2.ego_mask, driving[10].ego_mask)
    assert np.array_equal(lab2.mos, driving[10].mos)


def test_quaternion_round_trip():
    from pyquaternion import Quaternion

    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        R = Quaternion(q / np.linalg.norm(q)).rotation_matrix
        np.testing.assert_allclose(
            Quaternion(rotation_to_quaternion(R)).rotation_matrix, R, atol=1e-12
        )


# --- simulator -> nuScenes layout -> unmodified devkit -> reader --------------------------------
def _state(speed, group):
    from topmos.data.classes import SPEED_THRESHOLDS

    lo, hi = SPEED_THRESHOLDS[group]
    return 0 if speed < lo else 1 if speed > hi else -1


def _clear_instances(sim, k, every):
    """Sim instances at keyframe k whose labels a finite difference must reproduce.

    The devkit's box_velocity is the central difference of the neighbouring keyframes' centres
    (+-0.5 s), not the instantaneous speed the simulator thresholds. They agree when the object's
    true speed keeps the same MOS state at k-1, k, k+1 and stays clear of the thresholds (0.25 m/s;
    0.03 m/s inside an ambiguous band), so only those objects are compared exactly.
    """
    from topmos.data.classes import CLASS_GROUP

    def speeds(i):
        b = sim[i].boxes
        return {
            int(n): (float(s), int(c)) for n, s, c in zip(b.instance, b.speed, b.cls, strict=True)
        }

    here = speeds(k * every)
    nbrs = [speeds(j * every) for j in (k - 1, k + 1) if 0 <= j * every < len(sim)]
    out = set()
    for inst, (sp, cls) in here.items():
        group = CLASS_GROUP.get(cls)
        if group is None or not nbrs or any(inst not in n for n in nbrs):
            continue
        from topmos.data.classes import SPEED_THRESHOLDS

        lo, hi = SPEED_THRESHOLDS[group]
        all_sp = [sp] + [n[inst][0] for n in nbrs]
        states = {_state(s, group) for s in all_sp}
        margin = 0.03 if states == {-1} else 0.25
        if len(states) == 1 and min(min(abs(s - lo), abs(s - hi)) for s in all_sp) >= margin:
            out.add(inst)
    return out


def test_simulator_round_trip_through_the_devkit(tmp_path):
    from topmos.data.simulator import simulate_sequence

    sims = [simulate_sequence("nuscenes-small", 41, seed=s) for s in (3, 4)]
    write_nuscenes(sims, tmp_path, version="v1.0-mini")
    ds = NuScenesDataset(tmp_path, version="v1.0-mini")
    compared = hesitating = ego_moving = 0
    total = agree = 0
    for sim, name in zip(sims, ["scene-0061", "scene-0103"], strict=True):
        seq = ds.sequence(name)
        assert len(seq) == 5
        for k in range(len(seq)):
            a, b = seq[k], sim[10 * k]
            assert np.array_equal(a.points, b.points)
            np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)
            # stuff and ego points: exactly the simulator's labels (the ego drives steadily)
            stuff = b.instance == 0
            assert np.array_equal(a.mos[stuff], b.mos[stuff])
            assert np.array_equal(a.ego_mask, b.ego_mask)
            ego_moving += int((a.mos[a.ego_mask] == MOS_MOVING).sum())
            # objects clear of the threshold bands: exactly the simulator's labels
            clear = np.isin(b.instance, list(_clear_instances(sim, k, 10)))
            assert np.array_equal(a.mos[clear], b.mos[clear])
            compared += int(clear.sum())
            hesitating += int((clear & (b.mos == MOS_UNKNOWN)).sum())
            # instances: the same partition of the object points (ids are renumbered)
            obj = b.instance > 0
            pairs = set(
                zip(
                    a.instance[obj & (a.instance > 0)],
                    b.instance[obj & (a.instance > 0)],
                    strict=True,
                )
            )
            assert len({p[0] for p in pairs}) == len(pairs) == len({p[1] for p in pairs})
            total += len(a)
            agree += int((a.mos == b.mos).sum())
    assert compared > 500 and ego_moving > 100
    assert agree / total > 0.99
    assert hesitating > 0, "no hesitating agent compared: pick other seeds"


def test_boxes_match_the_devkits_get_sample_data(nus):
    _, _, _, ds = nus
    seq = ds.sequence("scene-0061")
    for k in range(len(seq)):
        scan = seq[k]
        _, boxes, _ = ds.nusc.get_sample_data(seq.sd_tokens[k])
        assert len(boxes) == len(scan.boxes)
        for b, box in enumerate(boxes):
            np.testing.assert_allclose(scan.boxes.center[b], box.center, atol=1e-9)
            np.testing.assert_allclose(scan.boxes.size[b], box.wlh[[1, 0, 2]], atol=1e-12)
            rm = box.rotation_matrix
            assert abs(np.cos(scan.boxes.yaw[b] - np.arctan2(rm[1, 0], rm[0, 0])) - 1) < 1e-12


def test_rolling_shutter_smear_is_caught_by_the_swept_box(tmp_path):
    # the 6 m/s car's returns are spread +-0.15 m along its path (beyond the 0.1 m box margin)
    seq = make_sequence(n_scans=21, shutter=0.05, seed=7)
    write_nuscenes([seq], tmp_path)
    ds = NuScenesDataset(tmp_path)
    rs = ds.sequence("scene-0061")
    for k in range(len(rs)):
        a, b = rs[k], seq[10 * k]
        car = b.instance == 1
        box = b.boxes.select(b.boxes.instance == 1)
        assert (box.points_inside(b.points[car], margin=0.1) < 0).any()  # outside the tight box
        assert np.array_equal(a.mos, b.mos)
        # without the sweep those returns are unknown
        cloud, seg, _ = rs._points(k)
        lab = nl.keyframe_labels(
            ds.nusc, rs.sd_tokens[k], cloud[:, :3], seg, rs.instance_ids, shutter_window=None
        )
        assert (lab.mos[car] == MOS_UNKNOWN).any() and (lab.mos[car] != MOS_UNKNOWN).any()
