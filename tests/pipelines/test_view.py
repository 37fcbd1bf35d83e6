"""`record_sequence`: the dataset opened, the sequence chosen, the recording written headless."""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers.extras import needs_rerun
from topmos.data.readers import DatasetError
from topmos.data.simulator import simulate_sequence
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.evaluation.predictions import kitti_prediction_path, write_prediction
from topmos.pipelines.view import record_sequence


@needs_rerun
def test_named_sequence_with_evaluate_predictions(tmp_path, monkeypatch):
    from topmos.viz.viewer import read_recording

    for i in range(2):
        write_kitti_sequence(simulate_sequence("kitti-small", 3, seed=i), tmp_path / "k", i)
    seq1 = simulate_sequence("kitti-small", 3, seed=1)
    state = (seq1[2].points[:, 0] > 0).astype(np.int8)
    write_prediction(kitti_prediction_path(tmp_path / "eval" / "predictions", "01", 2), state)
    monkeypatch.chdir(tmp_path)  # the default recording file is ./<sequence>.rrd
    res = record_sequence(
        tmp_path / "k", predictions=tmp_path / "eval", sequence="01", spawn=False, progress=False
    )
    assert res.sequence == "01" and res.recording.path.resolve() == tmp_path / "01.rrd"
    assert not res.viewer_started and res.viewer_error is None
    assert {"truth", "predicted", "outcome"} <= set(res.layers)
    rec = read_recording(tmp_path / "01.rrd", class_ids=True)
    assert rec.frames == [0, 1, 2]
    assert rec.entities["world/sensor/points/predicted"] == [2]  # only scan 2 was predicted
    assert np.array_equal(rec.class_ids["world/sensor/points/predicted"][2], state)
    with pytest.raises(DatasetError, match="unknown sequence '07'"):
        record_sequence(tmp_path / "k", sequence="07", spawn=False, progress=False)
