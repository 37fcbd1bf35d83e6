"""The 3D recording: frames gathered from a sequence, written to a Rerun file, reopened, and
checked entity by entity against the data they came from."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.helpers.extras import needs_rerun
from topmos.config import PreprocessConfig
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.preprocess import preprocess
from topmos.data.simulator import simulate_sequence
from topmos.data.writers.custom import write_custom_sequence
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.evaluation.predictions import kitti_prediction_path, write_prediction
from topmos.extras import MissingExtraError
from topmos.viz.viewer import (
    OUTCOME_CLASSES,
    outcome_classes,
    predicted_classes,
    prediction_candidates,
    sequence_frames,
    truth_classes,
    write_recording,
)

PREP = PreprocessConfig(
    window={"n_past": 1, "n_future": 1, "n_input": 1, "crop": ((-20, 20), (-20, 20), (-3, 3))}
)


@pytest.fixture(scope="module")
def seq():
    return simulate_sequence("kitti-small", 5, seed=1, name="drive")


def fake_prediction(scan) -> np.ndarray:
    """A fixed rule, independent of the labels: points left of the sensor moving, far ones -1."""
    state = (scan.points[:, 1] > 0).astype(np.int8)
    state[np.linalg.norm(scan.points, axis=1) > 40] = -1
    return state


def test_class_ids_by_hand():
    mos = np.array([0, 1, -1, 1, 0], np.int8)
    ego = np.array([0, 0, 0, 0, 1], bool)
    assert truth_classes(mos, ego).tolist() == [0, 1, 2, 1, 3]
    state = np.array([1, 1, 0, -1, 1], np.int8)
    assert predicted_classes(state).tolist() == [1, 1, 0, 2, 1]
    names = [OUTCOME_CLASSES[int(c)][0] for c in outcome_classes(state, mos, ego)]
    # FP, TP, ignored (unknown), FN (-1 is not moving), ignored (ego)
    assert names == ["FP", "TP", "ignored", "FN", "ignored"]


def test_predictions_are_found_in_the_layouts_topmos_writes(tmp_path, seq):
    from topmos.data.readers.custom import CustomDataset
    from topmos.data.readers.kitti import KittiDataset

    write_custom_sequence(seq, tmp_path / "own")
    own = CustomDataset(tmp_path / "own").sequence("drive")
    write_prediction(
        tmp_path / "own" / "drive" / "predictions" / "000003.npy", fake_prediction(seq[3])
    )
    frames = list(sequence_frames(own))  # predict's layout is found without --predictions
    assert [f.predicted is not None for f in frames] == [False, False, False, True, False]
    assert np.array_equal(frames[3].predicted, fake_prediction(seq[3]))

    write_kitti_sequence(seq, tmp_path / "kitti", 8)
    k = KittiDataset(tmp_path / "kitti").sequence("08")
    out = tmp_path / "eval"  # evaluate --out: <out>/predictions/sequences/08/predictions/*.label
    write_prediction(kitti_prediction_path(out / "predictions", "08", 1), fake_prediction(seq[1]))
    frames = list(sequence_frames(k, predictions=out, every=1))
    assert frames[1].predicted is not None and frames[0].predicted is None
    assert np.array_equal(frames[1].predicted, fake_prediction(seq[1]))
    assert any(p.suffix == ".label" for p in prediction_candidates(k, 1, out))
    with pytest.raises(FileNotFoundError, match="no prediction files for sequence '08'"):
        sequence_frames(k, predictions=tmp_path / "nothing")


def test_every_and_max_scans(seq):
    assert [f.index for f in sequence_frames(seq, every=2)] == [0, 2, 4]
    assert [f.index for f in sequence_frames(seq, every=2, max_scans=2)] == [0, 2]


@needs_rerun
def test_recording_is_written_reopened_and_holds_what_was_logged(tmp_path, seq):
    from topmos.viz.viewer import read_recording

    preds = tmp_path / "preds"
    for i in range(len(seq)):
        write_prediction(preds / f"{i:06d}.npy", fake_prediction(seq[i]))
    preprocess([seq], tmp_path / "cache", PREP, progress=False)
    path = tmp_path / "rec" / "drive.rrd"
    res = write_recording(
        sequence_frames(seq, predictions=preds, overlap_cache=tmp_path / "cache"),
        path,
        name="drive",
    )
    assert res.frames == 5 and path.is_file()
    assert not list(path.parent.glob(".*tmp*"))  # written via a temporary file and renamed
    rec = read_recording(path, class_ids=True)
    assert rec.application_id == "topmos" and rec.frames == [0, 1, 2, 3, 4]
    for ent in ("world/sensor", "world/sensor/points/truth", "world/sensor/points/predicted",
                "world/sensor/points/outcome", "world/sensor/boxes"):  # fmt: skip
        assert rec.entities[ent] == [0, 1, 2, 3, 4], ent
    assert rec.entities["world/trajectory"] == []  # static
    assert "world/sensor/points/scan" not in rec.entities  # only when nothing is known
    for i in range(5):
        scan = seq[i]
        assert rec.points["world/sensor/points/truth"][i] == len(scan)
        ids = rec.class_ids
        assert np.array_equal(
            ids["world/sensor/points/truth"][i], truth_classes(scan.mos, scan.ego_mask)
        )
        assert np.array_equal(
            ids["world/sensor/points/predicted"][i], predicted_classes(fake_prediction(scan))
        )
    # overlap samples only at the cached keyframes (those with a past and a future scan)
    cached = sorted(i for _, i in OverlapCache(tmp_path / "cache").keyframes())
    assert cached == [1, 2, 3]
    assert rec.entities["world/sensor/overlap"] == cached
    assert set(np.unique(np.concatenate(list(ids["world/sensor/overlap"].values())))) <= {0, 1, 2}


@needs_rerun
def test_unlabelled_scans_get_the_plain_layer(tmp_path, seq):
    from topmos.data.readers.custom import CustomDataset
    from topmos.viz.viewer import read_recording

    write_custom_sequence(seq, tmp_path / "own")
    own = CustomDataset(tmp_path / "own").sequence("drive")
    res = write_recording(sequence_frames(own, max_scans=3), tmp_path / "own.rrd")
    rec = read_recording(res.path)
    assert rec.entities["world/sensor/points/scan"] == [0, 1, 2]
    assert rec.points["world/sensor/points/scan"] == {i: len(seq[i]) for i in range(3)}


def test_missing_extra_names_the_pip_extra(tmp_path, seq, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'topmos\[viewer\]'"):
        write_recording(sequence_frames(seq), tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()
