"""The ego-vehicle box (``window.ego_box``): removed exactly, in each scan's own frame, keyed."""

import json

import numpy as np
import pytest

from topmos.config import EGO_BOXES, Box, PreprocessConfig, SampleWindow
from topmos.data.overlap.format import entry_key, entry_settings
from topmos.data.overlap.preprocess import preprocess
from topmos.data.readers.custom import CustomDataset
from topmos.data.sample import SampleBuilder, current_mask, resolve_window
from topmos.data.scan import InMemorySequence, Scan
from topmos.data.sensors import get_sensor, preset_ego_box

BOX = Box(x=(-1.0, 1.0), y=(-2.0, 2.0), z=(-1.0, 1.0))
# own-frame points: inside, on the boundary (inclusive: removed), just outside, far away
POINTS = np.array(
    [
        [0.0, 0.0, 0.0],  # inside
        [1.0, 2.0, 1.0],  # corner: inside (bounds inclusive)
        [-1.0, 0.0, -1.0],  # face: inside
        [1.001, 0.0, 0.0],  # outside (x)
        [0.0, 2.01, 0.0],  # outside (y)
        [0.0, 0.0, 1.5],  # outside (z)
        [3.0, 0.0, 0.0],  # outside in its own frame, inside the box of the scan 3 m ahead
        [8.0, 5.0, 0.5],
    ],
    np.float32,
)
INSIDE = np.array([1, 1, 1, 0, 0, 0, 0, 0], bool)


def _sequence(ego_box=None) -> InMemorySequence:
    scans = []
    for j in range(3):
        pose = np.eye(4)
        pose[0, 3] = 3.0 * j  # the sensor drives 3 m along x per scan
        n = len(POINTS)
        scans.append(
            Scan(
                points=POINTS,
                intensity=np.zeros(n),
                timestamp=0.5 * j,
                pose=pose,
                mos=np.zeros(n, np.int8),
                ego_mask=INSIDE.copy(),
                name=f"s/{j}",
            )
        )
    seq = InMemorySequence(scans, name="s")
    seq.ego_box = ego_box
    return seq


def test_box_removes_exactly_the_points_inside_it_from_every_scan():
    seq = _sequence()
    b = SampleBuilder(seq, n_input=2, n_past=1, n_future=1, crop=None, ego_box=BOX)
    s = b[1]
    assert np.array_equal(s.current.points, POINTS[~INSIDE])
    assert not s.current.ego_mask.any()  # the hand-labelled ego points are exactly those removed
    # the past input scan and both adjacent scans lose the same own-frame points: in the current
    # frame they sit 3 m behind / ahead, so a current-frame test would remove other points
    past = s.input_points[s.input_time == -1]
    np.testing.assert_allclose(past, POINTS[~INSIDE] + [-3.0, 0.0, 0.0], atol=1e-6)
    for a in s.adjacent:
        np.testing.assert_allclose(a.points, POINTS[~INSIDE] + [3.0 * a.offset, 0, 0], atol=1e-6)
    assert np.array_equal(b.current_mask(POINTS), ~INSIDE)
    # without a box nothing is removed (and the builder is unchanged otherwise)
    s0 = SampleBuilder(seq, n_input=2, n_past=1, n_future=1, crop=None)[1]
    assert np.array_equal(s0.current.points, POINTS) and len(s0.input_points) == 2 * len(POINTS)


def test_auto_is_each_sequences_box_and_none_keeps_everything():
    seq = _sequence(BOX)
    auto = SampleWindow(n_input=1, n_past=0, n_future=0, crop=None, ego_box="auto")
    assert np.array_equal(SampleBuilder.from_window(seq, auto)[0].current.points, POINTS[~INSIDE])
    none = auto.model_copy(update={"ego_box": None})
    assert np.array_equal(SampleBuilder.from_window(seq, none)[0].current.points, POINTS)
    assert resolve_window(auto, [seq]).ego_box == BOX
    assert np.array_equal(current_mask(POINTS, resolve_window(auto, [seq])), ~INSIDE)
    with pytest.raises(ValueError, match="resolve"):
        current_mask(POINTS, auto)
    with pytest.raises(ValueError, match="different ego boxes"):
        resolve_window(auto, [seq, _sequence(None)])
    # flat ``data.ego_box`` (the spelling) lands in the window
    from topmos.config import DataSettings

    assert DataSettings.model_validate({"ego_box": "auto"}).window.ego_box == "auto"


def test_dataset_presets():
    assert EGO_BOXES["nuscenes"].pairs[:2] == ((-0.865, 0.865), (-1.5, 2.5))
    assert EGO_BOXES["kitti"].pairs[:2] == ((-1.56, 2.75), (-1.05, 1.05))
    assert preset_ego_box(get_sensor("nuscenes-small")) == EGO_BOXES["nuscenes"]
    assert preset_ego_box(get_sensor("kitti")) == EGO_BOXES["kitti"]
    custom = get_sensor("kitti").model_copy(update={"name": "my-lidar"})
    assert preset_ego_box(custom) is None


def test_simulated_ego_returns_fall_inside_the_preset_box():
    from topmos.data.simulator import simulate_keyframes

    seq = simulate_keyframes("nuscenes-small", 2, seed=3)
    assert seq.ego_box == EGO_BOXES["nuscenes"]
    scan = seq[1]
    assert scan.ego_mask.any()
    inside = ~current_mask(scan.points, SampleWindow(crop=None, ego_box=seq.ego_box))
    assert inside[scan.ego_mask].all()  # every ego return is removed ...
    assert inside.sum() == scan.ego_mask.sum()  # ... and nothing else


def test_custom_reader_option(tmp_path):
    folder = tmp_path / "seq"
    folder.mkdir()
    np.save(folder / "000000.npy", POINTS)
    (folder / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    assert CustomDataset(tmp_path).sequence("seq").ego_box is None
    assert CustomDataset(tmp_path, ego_box="kitti").sequence("seq").ego_box == EGO_BOXES["kitti"]
    assert CustomDataset(tmp_path, ego_box=BOX.model_dump()).sequence("seq").ego_box == BOX
    from topmos.data.readers import DatasetError

    with pytest.raises(DatasetError, match="ego_box option"):
        CustomDataset(tmp_path, ego_box="bus")


def test_ego_box_is_part_of_the_cache_key(tmp_path):
    base = PreprocessConfig()
    boxed = PreprocessConfig(window={"ego_box": BOX.model_dump()})
    assert entry_key(entry_settings(base, 0.003)) != entry_key(entry_settings(boxed, 0.003))
    assert "ego_box" not in entry_settings(base, 0.003)  # the key of caches of before
    with pytest.raises(ValueError, match="resolve"):
        entry_settings(PreprocessConfig(window={"ego_box": "auto"}), 0.003)
    # the pre-processing records the box "auto" stood for, and a run with another box is refused
    seq = _sequence(BOX)
    cfg = PreprocessConfig(window={"n_past": 1, "n_future": 1, "crop": None, "ego_box": "auto"})
    preprocess([seq], tmp_path / "c", cfg, progress=False)
    params = json.loads((tmp_path / "c" / "params.json").read_text())
    assert params["settings"]["window"]["ego_box"] == BOX.model_dump()
    from topmos.data.overlap.cache import OverlapCache
    from topmos.data.overlap.format import CacheError

    cache = OverlapCache(tmp_path / "c")
    cache.check_window(SampleWindow(n_past=1, n_future=1, crop=None, ego_box=BOX))
    with pytest.raises(CacheError, match="ego_box"):
        cache.check_window(SampleWindow(n_past=1, n_future=1, crop=None, ego_box=None))
    with pytest.raises(CacheError, match="other settings"):
        preprocess(
            [seq],
            tmp_path / "c",
            cfg.model_copy(update={"window": SampleWindow(n_past=1, n_future=1, crop=None)}),
            progress=False,
        )
