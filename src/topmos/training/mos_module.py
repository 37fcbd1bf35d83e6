"""The MOS fine-tuning LightningModule (checkpoints are read by :mod:`topmos.mos.checkpoint`).

``training_step``: encoder + MOS head on the batch's 4D input, binary cross-entropy on the current
points whose label is known (``mos != -1``); the pooled train IoU of the epoch (labelled points,
threshold ``loss.threshold``) is logged as ``train/iou``.

``validation_step``: predictions are mapped back onto the full scans and accumulated in a
:class:`~topmos.evaluation.metrics.MOSMetrics` (points that never entered the network count as
predicted static); at the end of the epoch ``val/recall_obj``, ``val/iou_wo`` and ``val/iou`` are
logged and the report is kept in :attr:`MOSModule.val_report` for checkpoint selection.

Optimiser: Adam, lr ``optim.lr`` multiplied by ``optim.lr_decay`` after every epoch or every step
(``optim.lr_decay_unit``). The whole :class:`FinetuneConfig` is stored in the checkpoint's
hyper-parameters (``hparams["config"]``), so a checkpoint alone rebuilds its network
(:func:`topmos.mos.checkpoint.load_mos_checkpoint`).
"""

from __future__ import annotations

from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from topmos.config import FinetuneConfig
from topmos.evaluation.metrics import MOSMetrics, MOSReport
from topmos.models.mos_head import MOSNet
from topmos.mos.evaluate import update_metrics
from topmos.mos.torchfile import stamp
from topmos.training.module import NonFiniteGuard, NonFiniteSkipMixin


class MOSModule(NonFiniteSkipMixin, L.LightningModule):
    """Encoder + MOS head. ``config``: a FinetuneConfig or its ``model_dump(mode="json")``."""

    def __init__(self, config: FinetuneConfig | dict[str, Any]):
        super().__init__()
        if isinstance(config, FinetuneConfig):
            config = config.model_dump(mode="json")
        self.save_hyperparameters({"config": config})
        self.cfg = FinetuneConfig.model_validate(config)
        self.net = MOSNet(self.cfg.model, self.cfg.head)
        self.val_metrics = MOSMetrics()
        self.val_report: MOSReport | None = None
        self._train_counts = torch.zeros(3, dtype=torch.long)  # tp, fp, fn of the epoch
        self.train_iou_history: list[float] = []  # pooled train IoU of each epoch (this process)
        # a non-finite loss skips the step on every rank (training.module.NonFiniteGuard)
        self.nonfinite = NonFiniteGuard(
            self.cfg.train.max_nonfinite_steps,
            "fine-tuning loss",
            "lower optim.lr or check the data",
        )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # the last hook before the file is written: its content checksum (mos.torchfile),
        # verified by every topmos load
        stamp(checkpoint)

    @property
    def threshold_logit(self) -> float:
        p = self.cfg.loss.threshold
        return float(np.log(p / (1.0 - p)))

    def forward(self, batch: dict[str, Any]) -> Tensor:
        """(sum N_b,) moving logits of the batch's current points (``current_index`` order)."""
        return self.net(
            batch["points"],
            batch["time_index"],
            batch["batch_index"],
            batch["current_index"],
            batch.get("intensity"),
        )

    def bce(self, logits: Tensor, labels: Tensor) -> Tensor:
        """Mean binary cross-entropy over the labelled points (labels 0/1; -1 ignored)."""
        keep = labels >= 0
        if not bool(keep.any()):
            return logits.sum() * 0.0  # a batch of only unknown points: no gradient, no NaN
        pw = self.cfg.loss.pos_weight
        pos_weight = None if pw is None else torch.tensor(pw, device=logits.device)
        return F.binary_cross_entropy_with_logits(
            logits[keep], labels[keep].to(logits.dtype), pos_weight=pos_weight
        )

    # -- training ------------------------------------------------------------------------------
    def on_train_epoch_start(self) -> None:
        self._train_counts = torch.zeros(3, dtype=torch.long, device=self.device)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        logits = self(batch)
        labels = batch["targets"]
        loss, skipped = self.nonfinite.check(self, self.bce(logits, labels), batch["keys"])
        if skipped:
            return loss
        with torch.no_grad():
            keep = labels >= 0
            pred = (logits > self.threshold_logit) & keep
            gt = (labels == 1) & keep
            tp = (pred & gt).sum()
            counts = torch.stack([tp, pred.sum() - tp, gt.sum() - tp])
            self._train_counts = self._train_counts.to(counts.device) + counts
        bs = len(batch["keys"])
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=bs)
        return loss

    def on_train_epoch_end(self) -> None:
        counts = self._train_counts
        if self.trainer is not None and self.trainer.world_size > 1:
            counts = self.all_gather(counts).sum(0)
        tp, fp, fn = (int(c) for c in counts)
        iou = tp / (tp + fp + fn) if tp + fp + fn > 0 else 0.0
        self.train_iou_history.append(iou)
        self.log("train/iou", iou, on_step=False, on_epoch=True, prog_bar=True, batch_size=1)

    # -- validation ----------------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        self.val_metrics = MOSMetrics()

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        logits = self(batch)
        update_metrics(self.val_metrics, batch, logits, self.threshold_logit)

    def on_validation_epoch_end(self) -> None:
        metrics = self.val_metrics
        if self.trainer is not None and self.trainer.world_size > 1:
            gathered: list[Any] = [None] * self.trainer.world_size
            torch.distributed.all_gather_object(gathered, metrics)
            metrics = MOSMetrics(metrics.size_bins)
            for m in gathered:
                metrics.merge(m)
        report = metrics.compute()
        self.val_report = report
        for name in ("recall_obj", "iou_wo", "iou"):
            v = getattr(report, name)
            # NaN (e.g. no moving object in the validation scans) is logged as -1: never "best"
            self.log(
                f"val/{name}", -1.0 if np.isnan(v) else v, prog_bar=name != "iou", batch_size=1
            )

    # -- optimiser -----------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        o = self.cfg.optim
        opt = torch.optim.Adam(
            self.parameters(), lr=o.lr, betas=o.betas, weight_decay=o.weight_decay
        )
        gamma = o.lr_decay
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda n: gamma**n)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": o.lr_decay_unit}}
