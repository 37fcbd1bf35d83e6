"""Options of the pre-processing that change entries are in the cache key, and only then."""

import numpy as np

from tests.helpers.pretrain_data import tiny_sequence
from topmos.config import PreprocessConfig, SampleWindow
from topmos.data.overlap.compute import compute_entry
from topmos.data.overlap.format import entry_key, entry_settings
from topmos.data.sample import SampleBuilder


def test_coplanarity_normal_is_keyed_and_widens_the_pairs_only():
    unit, literal = PreprocessConfig(), PreprocessConfig(coplanarity_normal="unnormalised")
    assert "coplanarity_normal" not in entry_settings(unit, 0.003)  # caches of before
    assert entry_settings(literal, 0.003)["coplanarity_normal"] == "unnormalised"
    assert entry_key(entry_settings(unit, 0.003)) != entry_key(entry_settings(literal, 0.003))
    seq = tiny_sequence(n=4)
    sample = SampleBuilder.from_window(seq, SampleWindow(n_input=1, n_past=1, n_future=1))[1]
    cfg = {"k_free": None, "k_unknown": None}  # no capping: every sample is compared
    a, _ = compute_entry(sample, 0.003, unit.model_copy(update=cfg))
    b, sb = compute_entry(sample, 0.003, literal.model_copy(update=cfg))
    key_a = set(zip(a["beam_index"], a["slot"], a["distance"], strict=True))
    key_b = set(zip(b["beam_index"], b["slot"], b["distance"], strict=True))
    assert key_a < key_b  # more samples, and every sample of the unit normal is still there
    assert sum(sb["before"].values()) == len(b["label"]) > len(a["label"])
    assert np.isin(a["label"], [0, 1, 2]).all()
