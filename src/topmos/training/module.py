"""The method-agnostic pre-training LightningModule: shared 4D encoder + one pretext task.

``training_step``: voxelize the batch's 4D input, run the encoder, take the features of every
sample's current points (``batch["current_index"]``, sample 0's first) and hand them to
``task.loss``. Every scalar the task returns is logged under ``train/``: ``<name>_step`` is this
rank's value of the step (no collective between forward and backward), ``<name>_epoch`` the
epoch mean over all samples of all DDP ranks (synchronised once, at the end of the epoch). The
task must return the same names on every step (``task.log_keys()``, checked here), and the
values are moved to the module's device (NCCL reduces CUDA tensors only). The optimiser is AdamW
with a per-step warm-up cosine schedule (:func:`topmos.training.schedule.warmup_cosine`) spanning
the whole run.

A non-finite loss (e.g. a float16 overflow) skips the optimiser step on every rank, agreed by one
all-reduce per step (:class:`NonFiniteGuard`), and is counted (``train/nonfinite_steps``); the
run stops after more than ``train.max_nonfinite_steps`` consecutive skipped steps.

The whole :class:`~topmos.config.pretrain.PretrainConfig` is stored in the checkpoint's
hyper-parameters (``hparams["config"]``), so a checkpoint alone rebuilds its encoder
(:mod:`topmos.training.export`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor

from topmos.config import PretrainConfig
from topmos.models.encoder import SparseUNet4D
from topmos.pretext.base import PretextTask, zero_loss
from topmos.pretext.registry import get_pretext, pretext_settings
from topmos.training.schedule import warmup_cosine


def checked_logs(
    task: PretextTask, logs: dict[str, Tensor], device: torch.device
) -> dict[str, Tensor]:
    """The task's metrics in ``task.log_keys()`` order as 0-d float32 tensors on ``device``.

    Raises if the names differ from ``log_keys()``: every rank must log the same names in the
    same order, or DDP's metric synchronisation mismatches its collectives (crash or hang).
    """
    want = task.log_keys()
    if set(logs) != set(want):
        raise RuntimeError(
            f"{type(task).__name__}.loss returned the metrics {sorted(logs)} but its log_keys() "
            f"are {sorted(want)}: every step must log the same names (DDP)"
        )
    out = {}
    for key in want:
        v = logs[key].detach()
        if v.numel() != 1:
            raise RuntimeError(f"{type(task).__name__}: metric {key!r} is not a scalar")
        out[key] = v.reshape(()).to(device=device, dtype=torch.float32, non_blocking=True)
    return out


class NonFiniteGuard:
    """Rank-agreed handling of non-finite losses: skip the optimiser step, count, fail after N.

    ``check(module, loss, keys)`` is called in ``training_step``. Each rank contributes whether
    its loss is finite to one sum all-reduce (the one host sync of the step), so all ranks take
    the same decision: either all train on the step, or all replace the loss by a zero joined to
    every parameter (DDP still gets a gradient for each of them) and skip the optimiser step
    (:meth:`NonFiniteSkipMixin.optimizer_step`). More than ``limit`` consecutive skipped steps
    raise ``FloatingPointError`` on every rank at the same step (0: the first one raises).
    Batch-norm running statistics of a skipped forward are not rolled back; if they became
    non-finite the run stops at once.
    """

    def __init__(self, limit: int, what: str = "loss", hint: str = "check the data"):
        self.limit = int(limit)
        self.what, self.hint = what, hint
        self.skipped = 0  # steps skipped so far (this process)
        self.consecutive = 0
        self.pending = False  # a batch of the coming optimiser step was skipped

    def check(self, module: L.LightningModule, loss: Tensor, keys: Any) -> tuple[Tensor, bool]:
        """``(loss to back-propagate, skipped)``."""
        bad = (~torch.isfinite(loss.detach())).to(torch.float32).reshape(())
        trainer = module._trainer
        world = trainer.world_size if trainer is not None else 1
        n_bad = trainer.strategy.reduce(bad, reduce_op="sum") if world > 1 else bad
        n_bad = int(round(float(n_bad)))
        if n_bad == 0:
            self.consecutive = 0
            return loss, False
        self.skipped += 1
        self.consecutive += 1
        step = module.global_step
        here = (
            f"this rank's {self.what} {float(loss.detach())} on samples {keys}"
            if bool(bad)
            else f"this rank's {self.what} was finite (samples {keys})"
        )
        where = f" on {n_bad} of {world} ranks" if world > 1 else ""
        if self.consecutive > self.limit:
            raise FloatingPointError(
                f"non-finite {self.what}{where} at step {step}, {self.consecutive} step(s) in a "
                f"row (train.max_nonfinite_steps={self.limit}); {here}; {self.hint}"
            )
        buffers = [b for b in module.buffers() if b.is_floating_point()]
        if buffers and not bool(torch.stack([torch.isfinite(b).all() for b in buffers]).all()):
            raise FloatingPointError(
                f"non-finite {self.what} at step {step} made batch-norm statistics non-finite; "
                f"{here}; {self.hint}"
            )
        rank_zero_warn(
            f"non-finite {self.what}{where} at step {step}: optimiser step skipped on every "
            f"rank ({self.skipped} so far, {self.consecutive} in a row); {here}"
        )
        self.pending = True
        return zero_loss(module), True

    def take_pending(self) -> bool:
        """True (once) when a batch of the optimiser step being taken was skipped."""
        pending, self.pending = self.pending, False
        return pending


class NonFiniteSkipMixin:
    """``optimizer_step`` that runs the closure (forward + backward) and then skips the step when
    :class:`NonFiniteGuard` flagged one of its batches. The global step and the schedule still
    advance (as when AMP's grad scaler skips a step)."""

    nonfinite: NonFiniteGuard

    def optimizer_step(
        self,
        epoch: int,
        batch_idx: int,
        optimizer: Any,
        optimizer_closure: Callable[[], Any] | None = None,
    ) -> None:
        if optimizer_closure is None:
            optimizer.step()
            return
        result = optimizer_closure()  # training_step + backward (DDP's gradient all-reduce)
        if self.nonfinite.take_pending():
            optimizer.zero_grad()
            return
        optimizer.step(closure=lambda: result)


class PretrainModule(NonFiniteSkipMixin, L.LightningModule):
    """Encoder + pretext task. ``config``: a PretrainConfig or its ``model_dump(mode="json")``."""

    def __init__(self, config: PretrainConfig | dict[str, Any]):
        super().__init__()
        if isinstance(config, PretrainConfig):
            config = config.model_dump(mode="json")
        self.save_hyperparameters({"config": config})
        self.cfg = PretrainConfig.model_validate(config)
        self.encoder = SparseUNet4D(self.cfg.model)
        task_cls = get_pretext(self.cfg.method)
        self.task = task_cls(feature_dim=self.cfg.model.out_dim, config=pretext_settings(self.cfg))
        self.nonfinite = NonFiniteGuard(
            self.cfg.train.max_nonfinite_steps,
            "pre-training loss",
            "lower optim.lr_max, try train.precision=32-true or check the data",
        )

    def current_features(self, batch: dict[str, Any]) -> Tensor:
        """(sum N_b, d) encoder features of the batch's current points, sample 0's first."""
        enc = self.encoder
        vox = enc.voxelize(batch["points"], batch["time_index"], batch["batch_index"])
        voxel_features = enc.forward_voxels(vox)
        rows = vox.point_to_voxel.index_select(0, batch["current_index"])
        return voxel_features.index_select(0, rows)

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        features = self.current_features(batch)
        return self.task.loss(features, batch["targets"])

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        loss, logs = self(batch)
        logs = checked_logs(self.task, logs, loss.device)
        loss, skipped = self.nonfinite.check(self, loss, batch["keys"])
        bs = len(batch["keys"])
        # the same value on every rank (the decision is agreed): no synchronisation needed
        self.log("train/nonfinite_steps", float(self.nonfinite.skipped), batch_size=bs)
        if skipped:
            return loss  # a non-finite step's metrics would poison the epoch means
        for key, value in logs.items():
            # per step: this rank's value, no collective; per epoch: mean over all ranks, one
            # reduction per name at the end of the epoch
            name = f"train/{key}"
            bar = key == "loss"
            self.log(
                f"{name}_step", value, on_step=True, on_epoch=False, prog_bar=bar, batch_size=bs
            )
            self.log(
                f"{name}_epoch", value, on_step=False, on_epoch=True, batch_size=bs, sync_dist=True
            )
        return loss

    def configure_optimizers(self) -> Any:
        o = self.cfg.optim
        opt = torch.optim.AdamW(
            self.parameters(), lr=o.lr_max, betas=o.betas, weight_decay=o.weight_decay
        )
        total = int(self.trainer.estimated_stepping_batches)

        def factor(step: int) -> float:
            lr = warmup_cosine(step, total, o.lr_start, o.lr_max, o.lr_min, o.warmup_fraction)
            return lr / o.lr_max

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class SamplesPerSecond(L.Callback):
    """Logs the global training throughput ``samples_per_s`` (progress bar + loggers).

    Measured between consecutive batch ends, so data loading is included; averaged over the
    last ``window`` steps.
    """

    def __init__(self, window: int = 10):
        self.window = window
        self._times: list[float] = []
        self._samples: list[int] = []

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._times = [time.perf_counter()]
        self._samples = []

    def on_train_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        self._times.append(time.perf_counter())
        self._samples.append(len(batch["keys"]) * trainer.world_size)
        self._times = self._times[-(self.window + 1) :]
        self._samples = self._samples[-self.window :]
        dt = self._times[-1] - self._times[0]
        if dt > 0:
            pl_module.log(
                "samples_per_s",
                float(sum(self._samples)) / dt,
                on_step=True,
                on_epoch=False,
                prog_bar=True,
                batch_size=len(batch["keys"]),
            )
        opt = trainer.optimizers[0] if trainer.optimizers else None
        if opt is not None:
            pl_module.log(
                "lr", opt.param_groups[0]["lr"], on_step=True, on_epoch=False, batch_size=1
            )
