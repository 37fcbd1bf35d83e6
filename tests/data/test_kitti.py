import numpy as np
import pytest

from tests.helpers.readers_synth import make_sequence
from topmos.data.classes import MOS_MOVING, MOS_UNKNOWN, Cls
from topmos.data.readers.kitti import MOS_SPLIT, KittiDataset, decode_kitti_labels
from topmos.data.writers.kitti import kitti_tr, write_kitti_sequence


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    seq = make_sequence(n_scans=4, dt=0.1, keyframe_every=1)
    write_kitti_sequence(seq, root, 8)
    return root, seq


def test_round_trip_points_labels_instances_poses(kitti_root):
    root, seq = kitti_root
    ds = KittiDataset(root)
    kseq = ds.sequence("08")
    assert len(kseq) == len(seq) and kseq.beam_divergence == 0.002
    np.testing.assert_allclose(kseq.poses(), seq.poses(), atol=1e-6)
    np.testing.assert_allclose(kseq.timestamps(), seq.timestamps(), atol=1e-9)
    for i in range(len(seq)):
        a, b = kseq[i], seq[i]
        assert a.points.dtype == np.float32
        assert np.array_equal(a.points, b.points)  # float32 exact
        assert np.array_equal(a.intensity, b.intensity)
        assert np.array_equal(a.instance, b.instance)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)
        # ego points: SemanticKITTI has no ego class -> unlabeled -> ignored
        ego = b.semantic == Cls.EGO
        assert (a.mos[ego] == MOS_UNKNOWN).all()
        assert np.array_equal(a.mos[~ego], b.mos[~ego])
        known = ~ego & (b.mos != MOS_UNKNOWN)
        assert np.array_equal(a.semantic[known], b.semantic[known])
        assert not a.ego_mask.any()


def test_label_bit_layout_and_camera_frame_poses(kitti_root):
    root, seq = kitti_root
    folder = root / "sequences" / "08"
    raw = np.fromfile(folder / "labels" / "000000.label", dtype=np.uint32)
    scan = seq[0]
    moving_car = (scan.semantic == Cls.CAR) & (scan.mos == MOS_MOVING)
    assert moving_car.any()
    assert ((raw[moving_car] & 0xFFFF) == 252).all()
    assert ((raw[moving_car] >> 16) == 1).all()  # instance 1 in the high 16 bits
    parked = (scan.semantic == Cls.CAR) & (scan.instance == 2)
    assert ((raw[parked] & 0xFFFF) == 10).all() and ((raw[parked] >> 16) == 2).all()
    hesitating = scan.instance == 4
    assert ((raw[hesitating] & 0xFFFF) == 0).all()
    road = scan.semantic == Cls.ROAD
    assert (raw[road] == 40).all()
    # poses.txt is in the camera frame: P = Tr T Tr^-1, independent of the reader
    P = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    Tr = kitti_tr()
    assert np.allclose(Tr[:3, :3] @ Tr[:3, :3].T, np.eye(3), atol=1e-12)
    expect = Tr @ seq[2].pose @ np.linalg.inv(Tr)
    np.testing.assert_allclose(P[2], expect[:3], atol=1e-9)
    calib = (folder / "calib.txt").read_text()
    assert calib.count("\n") == 5 and "Tr:" in calib and "P2:" in calib


def test_keyframes_only_for_sweep_sequences(tmp_path):
    seq = make_sequence(n_scans=21, keyframe_every=10)
    write_kitti_sequence(seq, tmp_path, 0)
    kseq = KittiDataset(tmp_path).sequence("0")
    assert len(kseq) == 3
    assert np.array_equal(kseq[2].points, seq[20].points)
    np.testing.assert_allclose(kseq.timestamps(), [0.0, 0.5, 1.0], atol=1e-9)


def test_decode_lidar_mos_convention():
    sem = np.array([0, 1, 9, 10, 40, 251, 252, 254, 259, 260], np.uint32)
    raw = sem | (np.arange(10, dtype=np.uint32) << 16)
    cls, inst, mos = decode_kitti_labels(raw)
    assert mos.tolist() == [-1, -1, 0, 0, 0, 1, 1, 1, 1, 0]
    assert inst.tolist() == list(range(10))
    assert cls[3] == Cls.CAR and cls[6] == Cls.CAR and cls[7] == Cls.PEDESTRIAN


def test_splits_default_and_configurable(tmp_path):
    seq = make_sequence(n_scans=2, keyframe_every=1)
    for sid in (0, 8, 12):
        write_kitti_sequence(seq, tmp_path, sid)
    ds = KittiDataset(tmp_path)
    assert ds.split_names() == list(MOS_SPLIT)
    assert [s.name for s in ds.sequences("train")] == ["00"]
    assert [s.name for s in ds.sequences("val")] == ["08"]
    assert [s.name for s in ds.sequences("test")] == ["12"]
    assert [s.name for s in ds.sequences()] == ["00", "08", "12"]
    custom = KittiDataset(tmp_path, splits={"mine": [8, 12]})
    assert [s.name for s in custom.sequences("mine")] == ["08", "12"]


def test_sequence_without_labels_has_no_mos(tmp_path):
    seq = make_sequence(n_scans=2, keyframe_every=1)
    folder = write_kitti_sequence(seq, tmp_path, 11)
    for f in (folder / "labels").iterdir():
        f.unlink()
    (folder / "labels").rmdir()
    scan = KittiDataset(tmp_path).sequence("11")[0]
    assert scan.mos is None and scan.instance is None and len(scan) == len(seq[0])


def test_simulator_round_trip(tmp_path):
    from topmos.data.simulator import simulate_sequence

    sim = simulate_sequence("kitti-small", 3, seed=5)
    write_kitti_sequence(sim, tmp_path, 2)
    seq = KittiDataset(tmp_path).sequence("02")
    np.testing.assert_allclose(seq.poses(), sim.poses(), atol=1e-6)
    np.testing.assert_allclose(seq.timestamps(), sim.timestamps() - sim[0].timestamp, atol=1e-9)
    for i in range(len(sim)):
        a, b = seq[i], sim[i]
        assert np.array_equal(a.points, b.points) and np.array_equal(a.intensity, b.intensity)
        assert np.array_equal(a.instance, b.instance)
        labelled = b.semantic != Cls.EGO  # KITTI has no ego class: ego points come back unlabeled
        assert np.array_equal(a.mos[labelled], b.mos[labelled])
        assert (a.mos[~labelled] == MOS_UNKNOWN).all()
        assert (b.mos == MOS_MOVING).any()
    # the nuScenes preset contributes only its keyframes to the KITTI layout
    nus = simulate_sequence("nuscenes-small", 21, seed=1)
    write_kitti_sequence(nus, tmp_path, 3)
    kseq = KittiDataset(tmp_path).sequence("03")
    assert len(kseq) == 3 and np.array_equal(kseq[1].points, nus[10].points)
