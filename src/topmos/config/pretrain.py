"""Settings of a pre-training run: encoder, method, data, augmentation, optimiser, trainer.

A run's config is built by :func:`topmos.config.build` ``("pretrain", profile, path,
overrides)``, lowest priority first, from

1. a **profile** (``topmos/config/profiles/pretrain-<profile>.yaml``): ``paper`` (the paper's
   settings, appendix D: AdamW, weight decay 1e-4, warm-up cosine from the method's ``lr_start``
   to ``lr_max`` with 2 % warm-up, the method's epochs and batch; 6 input scans, 6 past + 6 future
   adjacent scans) or ``cpu-small`` (tiny channel plan, few epochs, a small subset of keyframes:
   minutes on a laptop CPU), each with a section per method (a method that needs, e.g., no past
   adjacent scans says so there);
2. an optional YAML file and 3. dotted overrides (``--set key=value``, typed CLI options).

``train.batch_size`` is the batch **per device**; the global batch is
``batch_size * devices * num_nodes * accumulate_grad_batches`` and is printed at the start of a
run. The method's own settings live in ``pretext``: a mapping validated by the method's
``config_class`` (:func:`topmos.pretext.registry.pretext_settings`), so a typo there is an error
too.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator

from topmos.config.base import Config
from topmos.config.data import AugmentSettings, DataSettings
from topmos.config.model import EncoderConfig

Profile = Literal["paper", "cpu-small"]


class OptimSettings(Config):
    """AdamW with a per-step warm-up cosine schedule (:func:`topmos.training.schedule.warmup_cosine`)."""

    lr_start: float = Field(5e-6, gt=0.0)
    lr_max: float = Field(5e-5, gt=0.0)
    lr_min: float = Field(0.0, ge=0.0)  # end of the cosine (the TOP authors' code: 0)
    warmup_fraction: float = Field(0.02, ge=0.0, lt=1.0)
    weight_decay: float = Field(1e-4, ge=0.0)
    betas: tuple[float, float] = (0.9, 0.999)
    gradient_clip: float | None = Field(None, gt=0.0)


class TrainSettings(Config):
    """The Lightning trainer."""

    epochs: int = Field(50, ge=1)
    max_steps: int = -1  # > 0 stops early (smoke runs, tests); the schedule still spans it
    batch_size: int = Field(8, ge=1)  # per device
    accumulate_grad_batches: int = Field(1, ge=1)
    num_workers: int = Field(4, ge=0)
    precision: str = "auto"  # auto: 16-mixed on CUDA, 32-true on CPU; or any Lightning value
    seed: int = 0
    deterministic: bool = False  # torch deterministic algorithms (slower; CPU runs are anyway)
    log_every_n_steps: int = Field(10, ge=1)
    find_unused_parameters: bool = False
    progress_bar: bool = True
    cpu_threads: int | None = Field(None, ge=1)  # torch threads per process on CPU
    # steps with a non-finite loss are skipped on every rank; more than this many in a row stop
    # the run (0: the first one does)
    max_nonfinite_steps: int = Field(10, ge=0)

    @field_validator("precision")
    @classmethod
    def _known_precision(cls, v: str) -> str:
        ok = {"auto", "32-true", "32", "16-mixed", "bf16-mixed", "64-true", "bf16-true", "16-true"}
        if v not in ok:
            raise ValueError(f"precision {v!r} not one of {sorted(ok)}")
        return v


class PretrainConfig(Config):
    """Everything a pre-training run needs besides the data and cache paths."""

    profile: Profile = "paper"
    method: str = "top"
    model: EncoderConfig = EncoderConfig()
    pretext: dict[str, Any] = {}
    data: DataSettings = DataSettings()
    augment: AugmentSettings = AugmentSettings()
    optim: OptimSettings = OptimSettings()
    train: TrainSettings = TrainSettings()

    def global_batch(self, devices: int, num_nodes: int) -> int:
        """Samples per optimiser step over all processes."""
        return self.train.batch_size * devices * num_nodes * self.train.accumulate_grad_batches
