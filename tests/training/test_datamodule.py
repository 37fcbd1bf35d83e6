"""Pre-training data: seeded sampler over DDP ranks, deterministic items, collate invariants."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers.pretrain_data import TINY, tiny_top
from topmos.config import build
from topmos.training.datamodule import EpochSampler, PretrainCollate, PretrainDataModule
from topmos.training.module import PretrainModule


def test_epoch_sampler_splits_ranks_and_reshuffles():
    n = 11
    per_rank = []
    for rank in range(3):
        s = EpochSampler(n, seed=4, num_replicas=3, rank=rank)
        s.set_epoch(2)
        items = list(s)
        assert len(items) == len(s) == 4 and all(e == 2 for _, e in items)
        per_rank.append([i for i, _ in items])
    flat = sum(per_rank, [])
    assert sorted(set(flat)) == list(range(n)) and len(flat) == 12  # padded by one wrap-around
    a, b = EpochSampler(n, seed=4), EpochSampler(n, seed=4)
    b.set_epoch(1)
    assert [i for i, _ in a] != [i for i, _ in b]
    assert [i for i, _ in a] == [i for i, _ in EpochSampler(n, seed=4)]  # reproducible
    with pytest.raises(ValueError):
        EpochSampler(n, num_replicas=2, rank=2)


@pytest.fixture(scope="module")
def datamodule(tiny_dataset):
    module, dm = tiny_top(*tiny_dataset)
    return dm, module


def test_items_depend_only_on_seed_epoch_and_item(datamodule):
    dm, _ = datamodule
    ds = dm.dataset
    assert len(ds) == 6  # keyframes 2..7 of 10 with 2 past / 2 future scans
    a, b, c = ds[(3, 0)], ds[(3, 0)], ds[(3, 1)]
    np.testing.assert_array_equal(a["points"], b["points"])
    np.testing.assert_array_equal(a["targets"]["overlap_xyzt"], b["targets"]["overlap_xyzt"])
    assert not np.array_equal(a["points"], c["points"])  # a new augmentation next epoch
    assert a["key"] == c["key"] and (a["time"][: a["n_current"]] == 0).all()


def test_collate_indexes_current_points(datamodule):
    dm, module = datamodule
    ds = dm.dataset
    items = [ds[(0, 0)], ds[(4, 0)]]
    batch = PretrainCollate(module.task)(items)
    n0, n1 = items[0]["n_current"], items[1]["n_current"]
    m0 = len(items[0]["points"])
    cur = batch["current_index"]
    assert len(cur) == n0 + n1 and batch["n_current"].tolist() == [n0, n1]
    torch.testing.assert_close(batch["points"][cur[:n0]], torch.from_numpy(items[0]["points"][:n0]))
    torch.testing.assert_close(batch["points"][cur[n0:]], torch.from_numpy(items[1]["points"][:n1]))
    assert (batch["time_index"][cur] == 0).all() and (batch["batch_index"][m0:] == 1).all()
    # the task's beam rows point at sample 1's block of the current features
    k0 = len(items[0]["targets"]["overlap_beam"])
    assert batch["targets"]["overlap_beam"][k0:].min() >= n0


def test_loader_yields_batches(datamodule):
    dm, _ = datamodule
    batches = list(dm.train_dataloader())
    assert [len(b["keys"]) for b in batches] == [2, 2, 2]
    keys = sorted(k for b in batches for k in b["keys"])
    assert keys == sorted(("00", k) for k in range(2, 8))


def test_cache_built_with_other_settings_is_refused(tiny_dataset):
    root, cache = tiny_dataset
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "data.window.n_past=3"])
    dm = PretrainDataModule(cfg, PretrainModule(cfg).task, root, cache)
    with pytest.raises(ValueError, match="n_past"):
        dm.setup("fit")
    cfg = build("pretrain", "cpu-small", overrides=TINY)
    with pytest.raises(ValueError, match="--cache"):
        PretrainDataModule(cfg, PretrainModule(cfg).task, root, None).setup("fit")
