"""The semantic-segmentation fine-tuning LightningModule (the paper's Table 3 task).

Same protocol and optimiser as MOS fine-tuning (:class:`~topmos.training.mos_module.MOSModule`:
Adam, step decay ``optim.lr_decay`` per epoch or step; the paper trains semantic segmentation for
300 epochs at batch 4); only the head and the loss differ:

``training_step``: encoder + :class:`~topmos.models.semseg_head.SemsegNet` head on the batch's 4D
input, cross-entropy over the current points whose label is not ignored
(:func:`~topmos.models.semseg_head.semseg_loss`); the epoch's pooled train mIoU over the classes
present in the batch labels is logged as ``train/miou``.

``validation_step``: predictions are mapped back onto the full scans (points that never entered
the network are "not predicted", a miss of their class) and accumulated in one
:class:`~topmos.evaluation.semseg.SemsegConfusion`; at the end of the epoch ``val/miou`` (the label
space's official convention: devkit for nuScenes, api for SemanticKITTI) and ``val/miou_present``
are logged, and the report is kept in :attr:`SemsegModule.val_report` for model selection.

Hyper-parameters hold the :class:`FinetuneConfig` (``task: semseg``, ``semseg.label_space`` and
``semseg.head`` filled in), and ``task`` / ``label_space`` as plain strings, so a checkpoint alone
rebuilds its network.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import numpy as np
import torch
from torch import Tensor

from topmos.config import ConfigError, FinetuneConfig
from topmos.data.label_spaces import label_space
from topmos.evaluation.semseg import CONVENTION_OF_SPACE, SemsegConfusion, SemsegReport
from topmos.models.semseg_head import SemsegNet, logits_to_labels, semseg_loss
from topmos.mos.semseg_evaluate import update_semseg
from topmos.mos.torchfile import stamp
from topmos.training.mos_module import MOSModule

TASK = "semseg"


class SemsegModule(L.LightningModule):
    """Encoder + semantic head over the classes of a label space (``nuscenes16``, ``kitti19``).

    config: a FinetuneConfig or its ``model_dump(mode="json")``; its ``semseg.head`` sizes the
    head. space: the label space (default: ``config.semseg.label_space``; one of them is needed).
    The stored config says ``task: semseg`` and names the space, so a checkpoint alone rebuilds
    the network (:func:`topmos.mos.checkpoint.load_finetuned`).
    """

    def __init__(self, config: FinetuneConfig | dict[str, Any], space: str | None = None):
        super().__init__()
        cfg = FinetuneConfig.model_validate(config)
        name = space or cfg.semseg.label_space
        if name is None:
            raise ConfigError(
                "semantic fine-tuning needs a label space: set semseg.label_space or read the "
                "data with a reader that provides one"
            )
        self.space = label_space(name)
        cfg = cfg.model_copy(
            update={
                "task": TASK,
                "semseg": cfg.semseg.model_copy(update={"label_space": self.space.name}),
            }
        )
        self.cfg = cfg
        # plain dicts and strings only (checkpoints load with weights_only=True)
        self.save_hyperparameters(
            {
                "config": cfg.model_dump(mode="json"),
                "task": TASK,
                "label_space": self.space.name,
            }
        )
        self.net = SemsegNet(cfg.model, self.space.num_valid, cfg.semseg.head)
        self.convention = CONVENTION_OF_SPACE[self.space.name]
        self.val_confusion = SemsegConfusion.for_space(self.space)
        self.val_report: SemsegReport | None = None
        c = self.space.num_classes
        self._train_conf = torch.zeros(c * c, dtype=torch.long)
        self.train_miou_history: list[float] = []  # pooled train mIoU of each epoch

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # the last hook before the file is written: its content checksum (mos.torchfile)
        stamp(checkpoint)

    def forward(self, batch: dict[str, Any]) -> Tensor:
        """(sum N_b, C) logits of the batch's current points (``current_index`` order)."""
        return self.net(
            batch["points"],
            batch["time_index"],
            batch["batch_index"],
            batch["current_index"],
            batch.get("intensity"),
        )

    # -- training ------------------------------------------------------------------------------
    def on_train_epoch_start(self) -> None:
        self._train_conf = torch.zeros_like(self._train_conf, device=self.device)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        logits = self(batch)
        labels = batch["targets"]
        loss = semseg_loss(logits, labels)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite fine-tuning loss {loss.item()} at step {self.global_step} "
                f"(samples {batch['keys']}); lower optim.lr or check the data"
            )
        with torch.no_grad():
            c = self.space.num_classes
            idx = labels.long() * c + logits_to_labels(logits)
            counts = torch.bincount(idx, minlength=c * c)
            self._train_conf = self._train_conf.to(counts.device) + counts
        bs = len(batch["keys"])
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=bs)
        return loss

    def on_train_epoch_end(self) -> None:
        counts = self._train_conf
        if self.trainer is not None and self.trainer.world_size > 1:
            counts = self.all_gather(counts).sum(0)
        conf = SemsegConfusion.for_space(self.space)
        conf.conf = counts.cpu().numpy().reshape(conf.conf.shape).astype(np.int64)
        miou = conf.compute(self.convention).miou_present
        miou = 0.0 if np.isnan(miou) else miou
        self.train_miou_history.append(miou)
        self.log("train/miou", miou, on_step=False, on_epoch=True, prog_bar=True, batch_size=1)

    # -- validation ----------------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        self.val_confusion = SemsegConfusion.for_space(self.space)

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        update_semseg(self.val_confusion, batch, self(batch))

    def on_validation_epoch_end(self) -> None:
        conf = self.val_confusion
        if self.trainer is not None and self.trainer.world_size > 1:
            gathered: list[Any] = [None] * self.trainer.world_size
            torch.distributed.all_gather_object(gathered, conf)
            conf = SemsegConfusion.for_space(self.space)
            for g in gathered:
                conf.merge(g)
        report = conf.compute(self.convention)  # type: ignore[arg-type]
        self.val_report = report
        for name in ("miou", "miou_present"):
            v = getattr(report, name)
            # NaN (no labelled point in the validation scans) is logged as -1: never "best"
            self.log(f"val/{name}", -1.0 if np.isnan(v) else v, prog_bar=True, batch_size=1)

    # -- optimiser -----------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        # the MOS fine-tuning's Adam + step decay (it reads only self.cfg.optim and parameters)
        return MOSModule.configure_optimizers(self)  # type: ignore[arg-type]
