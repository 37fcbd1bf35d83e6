"""Settings of a few-shot fine-tuning run (paper Sec. 5 and appendix D): MOS or, with
``task: semseg``, semantic segmentation (the paper's Table 3).

Built by :func:`topmos.config.build` ``("finetune", profile, path, overrides)``, lowest priority
first, from a **profile** (``topmos/config/profiles/finetune-<profile>.yaml``: ``paper``,
``kitti`` or ``cpu-small``), an optional YAML file and dotted overrides, like the pre-training config.

``paper`` (appendix D, nuScenes): Adam, lr 1e-4 multiplied by 0.99 after every *epoch* (see
``lr_decay_unit`` below), batch 4 (the paper uses 8 for the 50 % subset, set it with
``--set train.batch_size=8``), 400 epochs, the paper's encoder, 6 input scans, subsets of scenes.

``kitti`` (Sec. 5.3, appendix D, SemanticKITTI transfer): the same optimiser, batch 2, 300
epochs, 6 input scans at 2 Hz (``stride: 5`` of the 10 Hz scans), subsets of scans.

``cpu-small``: the tiny channel plan, a few epochs, batch 2 and a 10x larger learning rate
(1e-3, as the pre-training ``cpu-small`` profile: the paper's 1e-4 is tuned for 400+ epochs, and
a few hundred steps at 1e-4 barely move the head), for laptops and the demo.

On the learning-rate decay unit: the paper says the rate decreases "by a factor of 0.99 after each
iteration". Taken per optimiser step, 1e-4 * 0.99^k falls below 1e-8 after ~920 steps, i.e. after
2-4 of the paper's 400+ epochs on a 5 % nuScenes subset (~1.4k keyframes / batch 4 = 350 steps per
epoch), and training would stop moving long before convergence. Per epoch, 0.99^400 = 0.018 gives
a conventional step decay over the paper's schedule. topmos therefore defaults to
``lr_decay_unit: epoch``; ``step`` reproduces the literal reading.

Tasks: ``task`` (``mos``, the default, or ``semseg``) selects the head, the loss, the labels and
the model-selection metrics (:data:`TASK_SELECTION_METRICS`); each profile's ``tasks:`` section
holds what a task sets on top of the profile (``paper``: semantic segmentation trains for 300
epochs at batch 4, appendix D). ``semseg`` configures the semantic head and the label space
(``nuscenes16`` / ``kitti19``; None: the one the dataset's reader provides).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from topmos.config.base import Config
from topmos.config.data import AugmentSettings, DataSettings
from topmos.config.model import EncoderConfig, MOSHeadConfig, SemsegHeadConfig
from topmos.config.pretrain import TrainSettings
from topmos.config.window import SampleWindow

#: the subset sizes of the paper's few-shot tables (any fraction in (0, 1] is accepted)
PAPER_FRACTIONS = (0.05, 0.1, 0.2, 0.5, 1.0)
#: metrics used for checkpoint selection (a separate best checkpoint for each)
SELECTION_METRICS = ("recall_obj", "iou_wo")
Task = Literal["mos", "semseg"]
#: the fine-tuning tasks and the validation metrics each selects checkpoints by
TASK_SELECTION_METRICS: dict[str, tuple[str, ...]] = {
    "mos": SELECTION_METRICS,
    "semseg": ("miou",),
}
#: the semantic label spaces (topmos.data.label_spaces) a semseg run may name
LabelSpaceName = Literal["nuscenes16", "kitti19"]


class FewShotSettings(Config):
    """Which training scans are labelled, and the validation set for model selection.

    The training split is shuffled with ``seed``; the first ``val_fraction`` of its sequences (at
    least 1) form the validation set, the others the pool. The labelled subset is drawn from the
    pool: ``fraction`` (at least one unit, rounded to the nearest count) of the whole training
    split's units (``fraction_of: train``, the paper's "subsets of the training set") or of the
    pool's (``pool``), the unit being a whole sequence (``unit: sequence``, nuScenes scenes) or a
    single scan (``scan``, SemanticKITTI's few long sequences). So subset and validation are
    disjoint and ``fraction: 1.0`` trains on the whole pool. ``val_split`` instead takes the
    validation sequences from another split of the dataset.
    """

    fraction: float = Field(0.1, gt=0.0, le=1.0)
    unit: Literal["sequence", "scan"] = "sequence"
    fraction_of: Literal["pool", "train"] = "train"
    seed: int = 0
    val_fraction: float = Field(0.1, gt=0.0, lt=1.0)
    val_split: str | None = None
    val_max_scans: int | None = Field(None, ge=1)  # seeded subset of validation scans (speed)
    test_split: str | None = None  # None: the dataset's labelled "test", else "val" split
    test_max_scans: int | None = Field(None, ge=1)  # seeded subset of test scans (smoke runs)


class FinetuneOptim(Config):
    """Adam with a step decay ``lr = lr * lr_decay ** n`` (n = epochs or steps done)."""

    lr: float = Field(1e-4, gt=0.0)
    lr_decay: float = Field(0.99, gt=0.0, le=1.0)
    lr_decay_unit: Literal["epoch", "step"] = "epoch"
    weight_decay: float = Field(0.0, ge=0.0)
    betas: tuple[float, float] = (0.9, 0.999)
    gradient_clip: float | None = Field(None, gt=0.0)


class LossSettings(Config):
    """Binary cross-entropy over labelled points; ``pos_weight`` scales the moving class."""

    pos_weight: float | None = Field(None, gt=0.0)
    threshold: float = Field(0.5, gt=0.0, lt=1.0)  # predicted moving when sigmoid > threshold


class SemsegSettings(Config):
    """The semantic-segmentation task: its head and label space (``task: semseg`` only).

    label_space: ``nuscenes16`` (the lidarseg challenge's 16 classes) or ``kitti19`` (the
    semantic-kitti-api learning map); None takes the one the dataset's reader provides.
    """

    head: SemsegHeadConfig = SemsegHeadConfig()
    label_space: LabelSpaceName | None = None


class FinetuneConfig(Config):
    """Everything a fine-tuning run needs besides the data path and the init checkpoint."""

    profile: Literal["paper", "kitti", "cpu-small"] = "paper"
    task: Task = "mos"
    model: EncoderConfig = EncoderConfig()
    head: MOSHeadConfig = MOSHeadConfig()  # the MOS head (task: mos)
    semseg: SemsegSettings = SemsegSettings()
    data: DataSettings = DataSettings(window=SampleWindow(n_past=0, n_future=0))
    fewshot: FewShotSettings = FewShotSettings()
    augment: AugmentSettings = AugmentSettings()
    optim: FinetuneOptim = FinetuneOptim()
    loss: LossSettings = LossSettings()
    train: TrainSettings = TrainSettings(epochs=400, batch_size=4)
    val_every_n_epochs: int = Field(1, ge=1)
    # validate every N optimiser steps, across epochs (instead of every N epochs); None: epochs
    val_every_n_steps: int | None = Field(None, ge=1)

    @property
    def selection_metrics(self) -> tuple[str, ...]:
        """The validation metrics of the task that select checkpoints (one best file each)."""
        return TASK_SELECTION_METRICS[self.task]

    @field_validator("data")
    @classmethod
    def _no_targets(cls, v: DataSettings) -> DataSettings:
        # MOS needs no adjacent target scans; asking for them would only slow loading down
        if v.window.n_past or v.window.n_future:
            raise ValueError(
                "fine-tuning uses no adjacent scans: data.window.n_past/n_future must be 0"
            )
        return v
