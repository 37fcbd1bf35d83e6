"""Semantic-segmentation label spaces, and the labels the readers expose in them.

The expected class of every internal (simulator) class is written out by name below, independently
of the writers' lookup tables, so a wrong entry in any table of the chain simulator -> writer ->
reader shows up.
"""

import json

import numpy as np
import pytest

from topmos.data.classes import MOS_UNKNOWN, Cls
from topmos.data.label_spaces import (
    KITTI_19,
    KITTI_API_LUT_SIZE,
    NUSCENES_16,
    label_space,
    label_space_of,
    semseg_labels,
)
from topmos.data.readers.kitti import KittiDataset
from topmos.data.scan import InMemorySequence
from topmos.data.writers.kitti import write_kitti_sequence

#: internal class -> nuScenes-lidarseg challenge class name (written by hand)
NUSC_EXPECT = {
    Cls.UNLABELED: "ignore",
    Cls.ROAD: "driveable_surface",
    Cls.SIDEWALK: "sidewalk",
    Cls.TERRAIN: "terrain",
    Cls.BUILDING: "manmade",
    Cls.POLE: "manmade",
    Cls.VEGETATION: "vegetation",
    Cls.TRUNK: "vegetation",
    Cls.FENCE: "manmade",
    Cls.CAR: "car",
    Cls.TRUCK: "truck",
    Cls.CYCLIST: "bicycle",
    Cls.PEDESTRIAN: "pedestrian",
    Cls.EGO: "ignore",  # vehicle.ego
    Cls.CYCLE_PARKED: "bicycle",
    Cls.OTHER_MOVABLE: "barrier",
}
#: internal class -> SemanticKITTI 19-class name (written by hand)
KITTI_EXPECT = {
    Cls.UNLABELED: "unlabeled",
    Cls.ROAD: "road",
    Cls.SIDEWALK: "sidewalk",
    Cls.TERRAIN: "terrain",
    Cls.BUILDING: "building",
    Cls.POLE: "pole",
    Cls.VEGETATION: "vegetation",
    Cls.TRUNK: "trunk",
    Cls.FENCE: "fence",
    Cls.CAR: "car",
    Cls.TRUCK: "truck",
    Cls.CYCLIST: "bicyclist",
    Cls.PEDESTRIAN: "person",
    Cls.EGO: "unlabeled",  # SemanticKITTI has no ego class
    Cls.CYCLE_PARKED: "bicycle",
    Cls.OTHER_MOVABLE: "unlabeled",  # written as 99 other-object, which the 19 classes ignore
}


def _expected(space, semantic: np.ndarray, table: dict) -> np.ndarray:
    idx = {n: i for i, n in enumerate(space.class_names)}
    return np.array([idx[table[Cls(int(c))]] for c in semantic], np.uint8)


def test_kitti_learning_map_entries():
    names = dict(enumerate(KITTI_19.class_names))
    raw = np.array([0, 1, 10, 252, 13, 257, 16, 20, 40, 60, 44, 52, 99, 81, 255, 300, 358])
    got = [names[int(i)] for i in KITTI_19.to_train(raw)]
    assert got == [
        "unlabeled", "unlabeled", "car", "car", "other-vehicle", "other-vehicle",
        "other-vehicle", "other-vehicle", "road", "road", "parking", "unlabeled", "unlabeled",
        "traffic-sign", "motorcyclist", "unlabeled", "unlabeled",
    ]  # fmt: skip
    assert KITTI_API_LUT_SIZE == 359 and KITTI_19.num_valid == 19
    # the inverse map gives back an id of the same class, and ids the api prints names for
    inv = KITTI_19.to_submission(np.arange(1, 20))
    assert np.array_equal(KITTI_19.to_train(inv), np.arange(1, 20))
    assert inv.tolist()[:5] == [10, 11, 15, 18, 20] and inv[-1] == 81
    with pytest.raises(ValueError, match="1..19"):
        KITTI_19.to_submission(np.array([0, 3]))
    with pytest.raises(ValueError, match="scan.label: SemanticKITTI id 70000"):
        KITTI_19.to_train(np.array([70000]), "scan.label")


def test_nuscenes_space_and_registry():
    assert NUSCENES_16.num_valid == 16 and NUSCENES_16.class_names[0] == "ignore"
    assert NUSCENES_16.to_submission(np.array([1, 16])).tolist() == [1, 16]
    with pytest.raises(ValueError, match="1..16"):
        NUSCENES_16.to_submission(np.array([17]))
    with pytest.raises(ValueError, match="lidarseg index 32"):
        NUSCENES_16.to_train(np.array([32]))
    assert label_space("kitti19") is KITTI_19
    with pytest.raises(ValueError, match="unknown label space 'x'"):
        label_space("x")
    with pytest.raises(ValueError, match="has no semantic label space"):
        label_space_of(InMemorySequence([], name="mem"))


def test_kitti_simulator_writer_reader_round_trip(tmp_path):
    from topmos.data.simulator import simulate_sequence

    sim = simulate_sequence("kitti-small", 3, seed=5)
    write_kitti_sequence(sim, tmp_path, 8)
    seq = KittiDataset(tmp_path).sequence("08")
    assert label_space_of(seq) is KITTI_19
    seen = set()
    for i in range(len(sim)):
        a, b = seq[i], sim[i]
        got = semseg_labels(a, KITTI_19)
        expect = _expected(KITTI_19, b.semantic, KITTI_EXPECT)
        # points whose MOS state is unknown are written unlabeled (0) by the KITTI writer
        expect[b.mos == MOS_UNKNOWN] = 0
        assert got.dtype == np.uint8 and np.array_equal(got, expect)
        seen |= set(np.unique(got).tolist())
    assert len(seen - {0}) >= 8  # the street has most of the classes
    # a sequence without labels has no semantic labels either
    for f in (tmp_path / "sequences" / "08" / "labels").iterdir():
        f.unlink()
    (tmp_path / "sequences" / "08" / "labels").rmdir()
    assert semseg_labels(KittiDataset(tmp_path).sequence("08")[0], KITTI_19) is None


def test_kitti_reader_maps_raw_words_like_the_api(tmp_path):
    """Hand-made label words: instance bits are dropped, moving ids fold onto their class."""
    from tests.helpers.readers_synth import make_sequence

    write_kitti_sequence(make_sequence(n_scans=1, keyframe_every=1), tmp_path, 0)
    folder = tmp_path / "sequences" / "00"
    n = len(np.fromfile(folder / "velodyne" / "000000.bin", np.float32)) // 4
    words = np.array([(3 << 16) | 252, 254, 40, 52, 1, (7 << 16) | 81], np.uint32)
    raw = np.resize(words, n).astype("<u4")
    raw.tofile(folder / "labels" / "000000.label")
    got = semseg_labels(KittiDataset(tmp_path).sequence("00")[0], KITTI_19)
    assert np.array_equal(got, np.resize(np.array([1, 6, 9, 0, 0, 19], np.uint8), n))


def test_semseg_labels_checks_the_count():
    from tests.helpers.readers_synth import make_sequence

    scan = make_sequence(n_scans=1)[0]
    assert semseg_labels(scan, NUSCENES_16) is None
    scan.extras["semantic16"] = np.zeros(3, np.uint8)
    with pytest.raises(ValueError, match="3 nuscenes16 labels but"):
        semseg_labels(scan, NUSCENES_16)


# --- nuScenes through the devkit ------------------------------------------------------------------


@pytest.fixture(scope="module")
def nus_sim(tmp_path_factory):
    pytest.importorskip("nuscenes")
    from topmos.data.simulator import simulate_sequence
    from topmos.data.writers.nuscenes import write_nuscenes

    root = tmp_path_factory.mktemp("nus_sem")
    sims = [simulate_sequence("nuscenes-small", 11, seed=s) for s in (3, 4)]
    write_nuscenes(sims, root, version="v1.0-mini")
    return root, sims


def test_nuscenes_simulator_writer_reader_round_trip(nus_sim):
    from topmos.data.readers.nuscenes import NuScenesDataset

    root, sims = nus_sim
    ds = NuScenesDataset(root, version="v1.0-mini")
    seen = set()
    for sim, name in zip(sims, ["scene-0061", "scene-0103"], strict=True):
        seq = ds.sequence(name)
        assert label_space_of(seq) is NUSCENES_16 and len(seq) == 2
        for k in range(len(seq)):
            a, b = seq[k], sim[10 * k]
            got = semseg_labels(a, NUSCENES_16)
            assert np.array_equal(got, _expected(NUSCENES_16, b.semantic, NUSC_EXPECT))
            assert (got[b.ego_mask] == 0).all() and b.ego_mask.any()
            seen |= set(np.unique(got).tolist())
    assert len(seen - {0}) >= 8


def test_devkit_finds_lidarseg_records_by_sample_data_token(nus_sim):
    """The devkit's own lookup and class mapper give the reader's labels."""
    from nuscenes.eval.lidarseg.utils import LidarsegClassMapper
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_io import load_bin_file

    from topmos.data.readers.nuscenes import NuScenesDataset

    root, _ = nus_sim
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    mapper = LidarsegClassMapper(nusc)
    assert mapper.fine_idx_2_coarse_idx_mapping == {
        i: int(NUSCENES_16.raw_to_train[i]) for i in range(32)
    }
    seq = NuScenesDataset(root, version="v1.0-mini").sequence("scene-0061")
    for k, sd_token in enumerate(seq.sd_tokens):
        rec = nusc.get("lidarseg", sd_token)  # KeyError with a record token of its own
        assert rec["token"] == rec["sample_data_token"] == sd_token
        devkit = mapper.convert_label(load_bin_file(str(root / rec["filename"])))
        assert np.array_equal(devkit, semseg_labels(seq[k], NUSCENES_16))


def test_reader_accepts_lidarseg_records_with_their_own_token(nus_sim, tmp_path):
    import shutil

    from topmos.data.readers.nuscenes import NuScenesDataset

    root, _ = nus_sim
    copy = tmp_path / "old"
    shutil.copytree(root, copy)
    path = copy / "v1.0-mini" / "lidarseg.json"
    records = json.loads(path.read_text())
    for r in records:
        r["token"] = "own-" + r["sample_data_token"]  # the layout of earlier topmos writers
    path.write_text(json.dumps(records))
    new = NuScenesDataset(root, version="v1.0-mini").sequence("scene-0103")
    old = NuScenesDataset(copy, version="v1.0-mini").sequence("scene-0103")
    for k in range(len(new)):
        a, b = semseg_labels(new[k], NUSCENES_16), semseg_labels(old[k], NUSCENES_16)
        assert a is not None and np.array_equal(a, b)


def test_reader_rejects_a_lidarseg_index_outside_the_32_classes(nus_sim, tmp_path):
    import shutil

    from topmos.data.readers import DatasetError
    from topmos.data.readers.nuscenes import NuScenesDataset

    root, _ = nus_sim
    copy = tmp_path / "bad"
    shutil.copytree(root, copy)
    seq = NuScenesDataset(copy, version="v1.0-mini").sequence("scene-0061")
    f = seq.dataset.lidarseg_file(seq.sd_tokens[0])
    seg = np.fromfile(f, np.uint8)
    seg[5] = 40
    seg.tofile(f)
    with pytest.raises(DatasetError, match="lidarseg index 40 is not one of the 32"):
        seq[0]
