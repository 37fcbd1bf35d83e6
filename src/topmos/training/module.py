"""The method-agnostic pre-training LightningModule: shared 4D encoder + one pretext task.

``training_step``: voxelize the batch's 4D input, run the encoder, take the features of every
sample's current points (``batch["current_index"]``, sample 0's first) and hand them to
``task.loss``. Every scalar the task returns is logged under ``train/`` (per step and as an epoch
mean, synchronised over DDP ranks). The optimiser is AdamW with a per-step warm-up cosine
schedule (:func:`topmos.training.schedule.warmup_cosine`) spanning the whole run.

The whole :class:`~topmos.config.pretrain.PretrainConfig` is stored in the checkpoint's
hyper-parameters (``hparams["config"]``), so a checkpoint alone rebuilds its encoder
(:mod:`topmos.training.export`).
"""

from __future__ import annotations

import time
from typing import Any

import lightning as L
import torch
from torch import Tensor

from topmos.config import PretrainConfig
from topmos.models.encoder import SparseUNet4D
from topmos.mos.torchfile import stamp
from topmos.pretext.registry import get_pretext, pretext_settings
from topmos.training.schedule import warmup_cosine


class PretrainModule(L.LightningModule):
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

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # the last hook before the file is written: its content checksum (mos.torchfile),
        # verified by every topmos load
        stamp(checkpoint)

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
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite pre-training loss {loss.item()} at step {self.global_step} "
                f"(samples {batch['keys']}); lower optim.lr_max or check the data"
            )
        bs = len(batch["keys"])
        for key, value in logs.items():
            self.log(
                f"train/{key}",
                value,
                on_step=True,
                on_epoch=True,
                prog_bar=key == "loss",
                batch_size=bs,
                sync_dist=True,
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
