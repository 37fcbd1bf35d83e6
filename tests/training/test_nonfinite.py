"""Rank-agreed handling of non-finite losses: skip the optimiser step, count, fail after N.

The 2-process test runs the real DDP path on gloo with a NaN on one rank only: both ranks must
skip the same step (one all-reduce), keep identical weights, and count the skip.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import lightning as L
import pytest
import torch

from tests.helpers.mos_scene import small_config
from tests.helpers.pretrain_data import TINY
from topmos.config import build
from topmos.training.datamodule import PretrainDataModule
from topmos.training.module import NonFiniteGuard, PretrainModule
from topmos.training.mos_module import MOSModule


class _Net(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.a = torch.nn.Linear(3, 2)
        self.bn = torch.nn.BatchNorm1d(2)


def _attach(module: L.LightningModule, other_ranks_bad: int, world: int = 2) -> None:
    """A stand-in trainer whose all-reduce adds ``other_ranks_bad`` non-finite ranks."""
    strategy = SimpleNamespace(reduce=lambda t, reduce_op: t + float(other_ranks_bad))
    module._trainer = SimpleNamespace(world_size=world, strategy=strategy, global_step=7)


def test_finite_loss_passes_and_resets_the_run_of_skips():
    net = _Net()
    guard = NonFiniteGuard(limit=2)
    loss = torch.tensor(1.5, requires_grad=True)
    assert guard.check(net, loss, ["s/0"]) == (loss, False)
    out, skipped = guard.check(net, torch.tensor(float("nan")), ["s/1"])
    assert skipped and guard.consecutive == 1 and guard.take_pending() and not guard.take_pending()
    assert guard.check(net, loss, ["s/2"])[1] is False and guard.consecutive == 0
    assert guard.skipped == 1


def test_skipped_loss_is_zero_and_reaches_every_parameter():
    net = _Net()
    out, skipped = NonFiniteGuard(limit=3).check(net, torch.tensor(float("inf")), ["s/0"])
    assert skipped and out.item() == 0.0
    out.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.count_nonzero(p.grad) == 0, name


def test_fails_after_more_than_the_limit_in_a_row_naming_the_samples():
    net = _Net()
    guard = NonFiniteGuard(limit=2, what="pre-training loss", hint="lower optim.lr_max")
    for _ in range(2):
        assert guard.check(net, torch.tensor(float("nan")), ["a/1"])[1]
    with pytest.raises(FloatingPointError, match=r"3 step\(s\) in a row.*a/1.*lower optim.lr_max"):
        guard.check(net, torch.tensor(float("nan")), ["a/1"])
    with pytest.raises(FloatingPointError, match="max_nonfinite_steps=0"):
        NonFiniteGuard(limit=0).check(net, torch.tensor(float("nan")), ["b/2"])


def test_a_finite_rank_skips_when_another_rank_is_not_finite():
    net = _Net()
    _attach(net, other_ranks_bad=1)
    guard = NonFiniteGuard(limit=5)
    out, skipped = guard.check(net, torch.tensor(0.7, requires_grad=True), ["mine/3"])
    assert skipped and out.item() == 0.0 and guard.skipped == 1
    _attach(net, other_ranks_bad=0)
    loss = torch.tensor(0.7)
    assert guard.check(net, loss, ["mine/4"]) == (loss, False)
    _attach(net, other_ranks_bad=1)
    with pytest.raises(FloatingPointError, match=r"2 of 2 ranks.*this rank's loss nan"):
        NonFiniteGuard(limit=0).check(net, torch.tensor(float("nan")), ["mine/5"])


def test_non_finite_batch_norm_statistics_stop_at_once():
    net = _Net()
    net.bn.running_mean.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="batch-norm"):
        NonFiniteGuard(limit=5).check(net, torch.tensor(float("nan")), ["c/0"])


def test_both_jobs_take_the_limit_from_their_train_settings():
    assert build("pretrain", "paper").train.max_nonfinite_steps == 10
    assert build("finetune", "paper").train.max_nonfinite_steps == 10
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.max_nonfinite_steps=4"])
    assert PretrainModule(cfg).nonfinite.limit == 4
    assert MOSModule(small_config("train.max_nonfinite_steps=2")).nonfinite.limit == 2


def test_finetuning_step_skips_a_non_finite_loss_and_fails_after_the_limit():
    module = MOSModule(small_config("train.max_nonfinite_steps=1"))
    module.forward = lambda batch: torch.full((4,), float("nan"))  # logits of 4 points
    batch = {"targets": torch.tensor([0, 1, 1, -1]), "keys": [("seq", 3)]}
    with pytest.warns(UserWarning, match="non-finite fine-tuning loss.*optimiser step skipped"):
        loss = module.training_step(batch, 0)
    assert loss.item() == 0.0 and module.nonfinite.take_pending()
    loss.backward()  # a zero joined to every parameter: each gets a (zero) gradient
    assert all(p.grad is not None and not p.grad.any() for p in module.parameters())
    with pytest.raises(FloatingPointError, match=r"2 step\(s\) in a row.*lower optim.lr"):
        module.training_step(batch, 1)


class _Watch(L.Callback):
    """Parameters before and after each batch, and the loss each step returned."""

    def __init__(self):
        self.changed: list[bool] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self._before = [p.detach().clone() for p in pl_module.parameters()]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        after = list(pl_module.parameters())
        self.changed.append(
            any(not torch.equal(a, b) for a, b in zip(self._before, after, strict=True))
        )


SCALE = 2.0**8  # GradScaler's start scale in the AMP case


@pytest.mark.parametrize("amp", [False, True], ids=["32-true", "16-mixed+GradScaler"])
def test_lightning_run_skips_the_non_finite_step_and_continues(tiny_dataset, amp):
    """Also through AMP's grad scaler (CPU fp16 autocast stands in for CUDA's ``16-mixed``)."""
    from lightning.pytorch.plugins.precision import MixedPrecision

    root, cache = tiny_dataset
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.epochs=1"])
    torch.manual_seed(0)  # the initial weights: not whatever the tests before left in the RNG
    module = PretrainModule(cfg)
    loss_fn, calls = module.task.loss, []

    def nan_on_second(features, batch):
        loss, logs = loss_fn(features, batch)
        calls.append(1)
        return (loss * float("nan") if len(calls) == 2 else loss), logs

    module.task.loss = nan_on_second
    dm = PretrainDataModule(cfg, module.task, root, cache)
    watch = _Watch()
    trainer = L.Trainer(
        accelerator="cpu",
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[watch],
        num_sanity_val_steps=0,
        limit_val_batches=0,
        use_distributed_sampler=False,
        # a start scale at which a real fp16 step does not overflow (at the default 2^16 some
        # initial weights overflow a bias gradient in step 1, which the scaler then skips too)
        plugins=[MixedPrecision("16-mixed", "cpu", scaler=torch.amp.GradScaler("cpu", SCALE))]
        if amp
        else None,
    )
    with pytest.warns(UserWarning, match="optimiser step skipped"):
        trainer.fit(module, datamodule=dm)
    # 6 keyframes, batch 2: 3 steps; the 2nd left every weight (and AdamW's state) untouched
    assert trainer.global_step == 3 and watch.changed == [True, False, True]
    assert module.nonfinite.skipped == 1
    assert trainer.callback_metrics["train/nonfinite_steps"].item() == 1.0
    assert torch.isfinite(trainer.callback_metrics["train/loss_epoch"])
    if amp:  # no back-off: the skipped step fed the scaler no infinite gradients
        assert trainer.precision_plugin.scaler.get_scale() == SCALE


@pytest.mark.slow
@pytest.mark.skipif(sys.platform == "win32", reason="gloo DDP on POSIX")
def test_two_process_ddp_agrees_to_skip_a_nan_on_one_rank(tiny_dataset, tmp_path):
    root, cache = tiny_dataset
    report = tmp_path / "report"
    script = tmp_path / "nan_ddp.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import json, sys
            import lightning as L
            import torch
            from topmos.config import build
            from topmos.pipelines.pretrain import run_pretrain
            from topmos.pretext.registry import PRETEXT
            from topmos.pretext.top import TOPTask


            class NaNOnRankOne(TOPTask):
                name = "top-nan-rank1"

                def loss(self, features, batch):
                    loss, logs = super().loss(features, batch)
                    self.calls = getattr(self, "calls", 0) + 1
                    if torch.distributed.get_rank() == 1 and self.calls == 2:
                        loss = loss * float("nan")
                    return loss, logs


            # registered in every process (DDP re-runs this script for rank 1); TOP's settings
            PRETEXT[NaNOnRankOne.name] = NaNOnRankOne


            class Report(L.Callback):
                def on_train_end(self, trainer, pl_module):
                    rank = trainer.global_rank
                    total = sum(float(p.double().sum()) for p in pl_module.parameters())
                    with open({str(report)!r} + f".{{rank}}.json", "w") as fh:
                        json.dump({{"skipped": pl_module.nonfinite.skipped, "param_sum": total,
                                   "step": trainer.global_step}}, fh)


            cfg = build("pretrain", "cpu-small", overrides={[*TINY, "train.epochs=1"]!r})
            cfg = cfg.model_copy(update={{"method": NaNOnRankOne.name}})
            run_pretrain(cfg, sys.argv[1], sys.argv[2], sys.argv[3], devices=2,
                         accelerator="cpu", extra_callbacks=[Report()])
            """
        )
    )
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    cmd = [sys.executable, str(script), str(root), str(cache), str(tmp_path / "run")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0, r1 = (json.loads((tmp_path / f"report.{r}.json").read_text()) for r in (0, 1))
    # rank 0's own loss was finite at that step, yet it skipped too: the weights stayed equal
    assert r0["skipped"] == r1["skipped"] == 1
    assert r0["step"] == r1["step"] == 2
    assert r0["param_sum"] == r1["param_sum"]
