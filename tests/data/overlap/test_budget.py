"""The per-keyframe sample budget (``max_samples``): the rule, its exactness, its key."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from tests.helpers.pretrain_data import tiny_sequence
from topmos.config import PreprocessConfig, SampleWindow
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.compute import budget_counts, compute_entry
from topmos.data.overlap.format import CacheError, entry_key, entry_settings
from topmos.data.overlap.preprocess import preprocess
from topmos.data.sample import SampleBuilder

WINDOW = SampleWindow(n_input=1, n_past=1, n_future=1, crop=None)


@pytest.fixture(scope="module")
def sample():
    return SampleBuilder.from_window(tiny_sequence(n=4), WINDOW)[1]


def _set(a: dict, *more: str) -> set:
    names = ("label", "beam_index", "slot", "distance", *more)
    return set(zip(*(a[n].tolist() for n in names), strict=True))


def test_budget_rule_by_hand():
    cfg = PreprocessConfig(max_samples=1600)  # caps 10 and 5: B = 1600 // 16 = 100
    assert cfg.occupied_budget() == 100
    assert budget_counts((5000, 400, 900), cfg) == (1000, 100, 500)  # budget binds
    assert budget_counts((5000, 30, 900), cfg) == (300, 30, 150)  # caps bind
    assert budget_counts((20, 30, 7), cfg) == (20, 30, 7)  # everything kept
    assert budget_counts((20, 0, 7), cfg) == (0, 0, 0)  # no occupied: nothing (paper's rule)
    assert PreprocessConfig(max_samples=1000, k_free=3, k_unknown=0.5).occupied_budget() == 222
    # keeping all free or unknown samples leaves no ratio to share a budget in: none
    assert PreprocessConfig(max_samples=1000, k_free=None).max_samples is None
    assert PreprocessConfig(max_samples=1000, k_unknown=None).occupied_budget() is None
    with pytest.raises(ValidationError, match="holds no occupied sample"):
        PreprocessConfig(max_samples=15)


def test_budgeted_entry_is_a_uniform_subset_of_the_full_one(sample):
    full, fs = compute_entry(sample, 0.003, PreprocessConfig(k_free=None, k_unknown=None))
    cfg = PreprocessConfig(max_samples=400)  # B = 25 occupied
    a, st = compute_entry(sample, 0.003, cfg)
    assert st["before"] == fs["before"] and fs["before"]["occupied"] > 25  # the budget binds
    want = budget_counts([st["before"][n] for n in ("free", "occupied", "unknown")], cfg)
    assert [st["after"][n] for n in ("free", "occupied", "unknown")] == list(want)
    assert len(a["label"]) == sum(want) <= cfg.max_samples
    # every stored sample (label, beam, slot, distance, confidence) is one of the full computation
    assert _set(a, "confidence") <= _set(full, "confidence")

    order = np.lexsort((a["distance"], a["slot"], a["beam_index"], a["label"]))
    np.testing.assert_array_equal(order, np.arange(len(order)))  # the entry order
    again, _ = compute_entry(sample, 0.003, cfg)
    assert all(np.array_equal(again[n], a[n]) for n in a)  # deterministic
    other, _ = compute_entry(sample, 0.003, cfg.model_copy(update={"seed": 1}))
    assert _set(other) != _set(a)  # the seed picks another subset


def test_a_budget_that_does_not_bind_keeps_what_the_caps_keep(sample):
    capped, cs = compute_entry(sample, 0.003, PreprocessConfig())
    big, bs = compute_entry(sample, 0.003, PreprocessConfig(max_samples=10**9))
    assert bs["after"] == cs["after"] and bs["before"] == cs["before"]
    occ = big["label"] == 1
    assert _set({n: v[occ] for n, v in big.items()}) == _set(
        {n: v[capped["label"] == 1] for n, v in capped.items()}
    )


def test_budget_is_in_the_key_and_caches_without_it_keep_theirs(tmp_path):
    plain, budget = PreprocessConfig(), PreprocessConfig(max_samples=800_000)
    assert "max_samples" not in entry_settings(plain, 0.003)  # caches of before keep their key
    assert entry_key(entry_settings(plain, 0.003)) == "d1a2713d8df0ec0e"
    assert entry_settings(budget, 0.003)["max_samples"] == 800_000
    keys = {entry_key(entry_settings(PreprocessConfig(max_samples=m), 0.003)) for m in (800, 1600)}
    assert len(keys | {entry_key(entry_settings(plain, 0.003))}) == 3
    seq = tiny_sequence(n=4)
    cfg = PreprocessConfig(window=WINDOW, max_samples=400)
    preprocess([seq], tmp_path, cfg, progress=False)
    entry = OverlapCache(tmp_path).load(seq.name, 1)
    assert len(entry) <= 400 and OverlapCache(tmp_path).config.max_samples == 400
    assert OverlapCache(tmp_path).verify() == []
    rerun = preprocess([seq], tmp_path, cfg, progress=False)
    assert rerun.computed == 0 and rerun.skipped == rerun.keyframes == 2  # a rerun reuses them
    with pytest.raises(CacheError, match="max_samples"):
        preprocess([seq], tmp_path, cfg.model_copy(update={"max_samples": 800}), progress=False)
