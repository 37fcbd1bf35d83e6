"""How the pre-training module logs: no collective per step, one per name at the epoch end, and
the same names in the same order on every step, on the module's device."""

from __future__ import annotations

import pytest
import torch

from tests.helpers.pretrain_data import tiny_top
from topmos.training.datamodule import PretrainCollate
from topmos.training.module import checked_logs


@pytest.fixture(scope="module")
def module_and_batch(tiny_dataset):
    module, dm = tiny_top(*tiny_dataset)
    batch = PretrainCollate(module.task)([dm.dataset[(0, 0)], dm.dataset[(1, 0)]])
    return module, batch


def test_step_values_are_not_synced_and_epoch_means_are(module_and_batch, monkeypatch):
    module, batch = module_and_batch
    calls = []
    monkeypatch.setattr(module, "log", lambda name, value, **kw: calls.append((name, value, kw)))
    module.training_step(batch, 0)
    keys = module.task.log_keys()
    step = [c for c in calls if c[2].get("on_step", True) and not c[2].get("on_epoch", False)]
    epoch = [c for c in calls if c[2].get("on_epoch")]
    assert [c[0] for c in epoch] == [f"train/{k}_epoch" for k in keys]  # log_keys() order
    assert all(c[2]["sync_dist"] and not c[2]["on_step"] for c in epoch)
    assert {c[0] for c in step} == {f"train/{k}_step" for k in keys} | {"train/nonfinite_steps"}
    assert not any(c[2].get("sync_dist", False) for c in step)
    for name, value, _ in calls:
        if isinstance(value, torch.Tensor):
            assert value.dtype == torch.float32 and value.dim() == 0, name


def test_checked_logs_orders_moves_and_rejects_other_names(module_and_batch):
    module, batch = module_and_batch
    _, logs = module(batch)
    shuffled = dict(reversed(list(logs.items())))
    out = checked_logs(module.task, shuffled, torch.device("meta"))
    assert list(out) == list(module.task.log_keys())
    assert all(v.device.type == "meta" and v.dtype == torch.float32 for v in out.values())
    with pytest.raises(RuntimeError, match="same names"):
        checked_logs(module.task, {**logs, "extra": torch.tensor(1.0)}, torch.device("cpu"))
    missing = dict(logs)
    missing.pop("loss")
    with pytest.raises(RuntimeError, match="log_keys"):
        checked_logs(module.task, missing, torch.device("cpu"))
