"""The MOS dataset: labelled 4D samples, the full-scan mask, batching, and mapping predictions back."""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers.mos_scene import make_sequence, small_config
from topmos.data.sample import current_mask
from topmos.mos.dataset import MOSCollate, MOSDataset
from topmos.mos.evaluate import full_scan_prediction


def test_dataset_items_labels_and_full_scan_mask():
    cfg = small_config("data.window.crop=[[-10,10],[-10,10],[-3,3]]", "data.window.min_range=1.0")
    seq = make_sequence(4, seed=5)
    ds = MOSDataset([seq], cfg.data, evaluation=True)
    item = ds[(2, 0)]
    scan = seq[2]
    mask = current_mask(scan.points, cfg.data.window)
    n = item["n_current"]
    assert n == mask.sum() and 0 < n < len(scan)
    np.testing.assert_array_equal(item["targets"], scan.mos[mask])
    np.testing.assert_allclose(item["points"][:n], scan.points[mask])
    assert set(np.unique(item["time"]).tolist()) == {0, -1, -2}
    assert np.array_equal(item["eval"]["mask"], mask)
    batch = MOSCollate()([ds[0], item])
    assert batch["targets"].shape == batch["current_index"].shape
    assert len(batch["eval"]) == 2
    # predictions of the masked points land on the right rows of the full scan
    moving = np.arange(n) % 2 == 0
    pred, state = full_scan_prediction(moving, mask, len(scan))
    assert np.array_equal(pred[mask], moving) and not pred[~mask].any()
    assert np.all(state[~mask] == -1) and np.array_equal(state[mask], moving.astype(np.int8))
    with pytest.raises(ValueError, match="predictions"):
        full_scan_prediction(moving[:-1], mask, len(scan))


def test_training_refuses_unlabelled_scans():
    seq = make_sequence(2, seed=0)
    for s in seq.scans:
        s.mos = None
    with pytest.raises(ValueError, match="no MOS labels"):
        MOSDataset([seq], small_config().data)[0]
