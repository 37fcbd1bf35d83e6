"""Common random numbers across inits within a seed: for one cell and seed every init is
fine-tuned on the same subset, with the same head initialisation, batch order and augmentation
draws; only the encoder's initial weights differ (what makes the paired difference paired)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import lightning as L
import torch

from tests.helpers.mos_scene import make_sequence, small_config
from topmos.models.encoder import EXPORT_FORMAT, EXPORT_VERSION, SparseUNet4D
from topmos.mos.torchfile import save
from topmos.reproduce.plan import ReproduceOptions, build_plan, expand
from topmos.reproduce.scales import EXTRA_INITS, SMOKE


def test_the_configs_of_one_cell_and_seed_differ_only_in_the_init(tmp_path: Path) -> None:
    plan, planner = build_plan(ReproduceOptions(expand(["table1"]), SMOKE, tmp_path))
    for seed in SMOKE.seeds:
        stages = [plan.stages[c["finetune"]] for c in planner.cells["table1"] if c["seed"] == seed]
        stages = [s for s in stages if s.name.endswith(f"/f5/s{seed}")]
        own = [s for s in stages if s.name.split("/")[3] in EXTRA_INITS["table1"]]
        stages = [s for s in stages if s not in own]
        assert len(stages) == len(SMOKE.inits)
        assert all(s.params == stages[0].params for s in stages)  # subset, seeds, schedule
        assert {s.deps.get("init") for s in stages} == {
            None,
            *(f"export/nus/{m}" for m in SMOKE.inits if m != "scratch"),
        }
        # the own-inputs rows pair with each other: the same config, other encoder inputs
        assert len(own) == 2 and own[0].params == own[1].params != stages[0].params


def _digest(*tensors: torch.Tensor) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class Recorder(L.Callback):
    """What a run draws: the head and encoder at the start, every training batch."""

    def __init__(self) -> None:
        self.start: dict[str, str] = {}
        self.batches: list[str] = []

    def on_fit_start(self, trainer: Any, pl_module: Any) -> None:
        net = pl_module.net
        self.start = {
            "head": _digest(*net.head.state_dict().values()),
            "encoder": _digest(*net.encoder.state_dict().values()),
        }

    def on_train_batch_start(self, trainer: Any, pl_module: Any, batch: Any, idx: int) -> None:
        self.batches.append(_digest(batch["points"], batch["targets"]) + str(batch["keys"]))


def _export(cfg: Any, seed: int, path: Path) -> Path:
    torch.manual_seed(seed)
    enc = SparseUNet4D(cfg.model.model_copy(update={"engine": "torch"}))
    state = {k: v.detach().cpu() for k, v in enc.state_dict().items()}
    obj = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "config": cfg.model.model_dump(mode="json"),
        "state_dict": state,
        "source": {"checkpoint": "", "method": "test", "global_step": 0, "epoch": 0},
    }
    return save(obj, path)


def test_inits_of_one_seed_draw_the_same_head_batches_and_augmentations(tmp_path: Path) -> None:
    from topmos.training.finetune import fit_mos

    # augmentation on (the draws must be shared), 3 steps over 2 epochs of the 2 sequences
    cfg = small_config("train.epochs=2", "train.max_steps=3", "augment.enabled=true")
    assert cfg.augment.enabled
    train = [make_sequence(5, seed=1, name="a"), make_sequence(5, seed=2, name="b")]
    val = [make_sequence(4, seed=3, name="v")]
    runs = {}
    for init in ("scratch", "one", "two"):
        rec = Recorder()
        path = (
            None if init == "scratch" else _export(cfg, 7 if init == "one" else 8, tmp_path / init)
        )
        fit_mos(cfg, train, val, tmp_path / f"run-{init}", init=path, extra_callbacks=[rec])
        runs[init] = rec
    assert len(runs["scratch"].batches) == 3
    heads = {r.start["head"] for r in runs.values()}
    batches = {tuple(r.batches) for r in runs.values()}
    encoders = {r.start["encoder"] for r in runs.values()}
    assert len(heads) == 1 and len(batches) == 1  # the same head init, batches, augmentations
    assert len(encoders) == 3  # only the encoder's initial weights differ
    # and the draws do depend on the seed (the test would see a seed that is ignored)
    other = Recorder()
    fit_mos(
        small_config("train.epochs=2", "train.max_steps=3", "augment.enabled=true", "train.seed=5"),
        train,
        val,
        tmp_path / "run-seed5",
        extra_callbacks=[other],
    )
    assert other.start["head"] not in heads and tuple(other.batches) not in batches
