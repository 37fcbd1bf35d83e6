"""Settings of a pre-training run: encoder, method, data, augmentation, optimiser, trainer.

A run's config is built, lowest priority first, from

1. a **profile**: ``paper`` (the paper's settings, appendix D: AdamW, weight decay 1e-4, warm-up
   cosine from the method's ``lr_start`` to ``lr_max`` with 2 % warm-up, the method's epochs and
   batch; 6 input scans, 6 past + 6 future adjacent scans) or ``cpu-small`` (tiny channel plan,
   few epochs, a small subset of keyframes: minutes on a laptop CPU);
2. the method's own profile overrides (``PretextTask.profiles[profile]``, optional: a method that
   needs, e.g., no past adjacent scans says so there);
3. an optional YAML file and 4. dotted ``--set key=value`` overrides.

``train.batch_size`` is the batch **per device**; the global batch is
``batch_size * devices * num_nodes * accumulate_grad_batches`` and is printed at the start of a
run. The method's own settings live in ``pretext`` (a mapping validated by the method's
``config_class``, so a typo there is an error too).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator

from topmos.config import Config, ConfigError, apply_override, read_yaml_mapping
from topmos.geometry.augment import AugmentConfig
from topmos.models.encoder import EncoderConfig

PROFILES = ("paper", "cpu-small")
Profile = Literal["paper", "cpu-small"]

#: the paper's bounded area ((xmin, xmax), (ymin, ymax), (zmin, zmax)) in m, as 4DOcc / UnO
PAPER_CROP = ((-70.0, 70.0), (-70.0, 70.0), (-4.5, 4.5))
Pair = tuple[float, float]


class DataSettings(Config):
    """Which keyframes a run trains on and how each 4D sample is built."""

    kind: str | None = None  # reader name for ``open_dataset``; None = detect from the layout
    split: str | None = "train"  # None = every sequence
    sequences: list[str] | None = None  # restrict to these sequence names
    n_input: int = Field(6, ge=1)  # input scans incl. the current one
    n_past: int = Field(6, ge=0)  # adjacent past scans (targets)
    n_future: int = Field(6, ge=0)  # adjacent future scans (targets)
    stride: int = Field(1, ge=1)  # scan stride (KITTI at 10 Hz: 5 gives 2 Hz)
    crop: tuple[Pair, Pair, Pair] | None = PAPER_CROP  # current sensor frame, inclusive
    min_range: float = Field(0.0, ge=0.0)
    full_window: bool = True  # only keyframes with all input, past and future scans (as TOP)
    max_samples: int | None = Field(None, ge=1)  # seeded subset of keyframes (small runs)
    options: dict[str, Any] = {}  # extra keyword options of the reader

    def sample_builder(self, sequence: Any) -> Any:
        """The :class:`topmos.data.sample.SampleBuilder` of ``sequence`` with these settings."""
        from topmos.data.sample import SampleBuilder

        return SampleBuilder(
            sequence,
            n_input=self.n_input,
            n_past=self.n_past,
            n_future=self.n_future,
            stride=self.stride,
            crop=self.crop,
            min_range=self.min_range,
        )


class AugmentSettings(Config):
    """:class:`topmos.geometry.augment.AugmentConfig` as a validated config section."""

    enabled: bool = True
    rotation: bool = True
    flip: bool = True
    scale: tuple[float, float] = (0.95, 1.05)
    jitter_sigma: float = Field(0.01, ge=0.0)
    jitter_clip: float = Field(0.05, ge=0.0)

    def build(self) -> AugmentConfig:
        return AugmentConfig(**self.model_dump())


class OptimSettings(Config):
    """AdamW with a per-step warm-up cosine schedule (see :func:`warmup_cosine`)."""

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

    @classmethod
    def build(
        cls,
        method: str = "top",
        profile: str = "paper",
        path: str | Path | None = None,
        overrides: list[str] | None = None,
    ) -> PretrainConfig:
        """Profile defaults for ``method``, then the YAML file ``path``, then ``overrides``."""
        from topmos.pretext.base import get_pretext

        task_cls = get_pretext(method)
        data = profile_defaults(method, profile)
        where = ""
        if path is not None:
            path = Path(path)
            where = f"{path}: "
            loaded = read_yaml_mapping(path)
            for key in ("method", "profile"):
                if loaded and key in loaded and loaded[key] != data[key]:
                    raise ConfigError(
                        f"{path}: {key} is {loaded[key]!r} but the command asked for "
                        f"{data[key]!r}; pass it on the command line instead"
                    )
            deep_merge(data, loaded)
        for item in overrides or []:
            apply_override(data, item)
        try:
            cfg = cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"{where}invalid config:\n{exc}") from exc
        try:
            task_cls.config_class.model_validate(cfg.pretext)
        except ValidationError as exc:
            raise ConfigError(f"{where}invalid 'pretext' settings for {method!r}:\n{exc}") from exc
        return cfg

    def pretext_config(self) -> Any:
        """The validated method settings (an instance of the method's ``config_class``)."""
        from topmos.pretext.base import get_pretext

        return get_pretext(self.method).config_class.model_validate(self.pretext)

    def global_batch(self, devices: int, num_nodes: int) -> int:
        """Samples per optimiser step over all processes."""
        return self.train.batch_size * devices * num_nodes * self.train.accumulate_grad_batches


def profile_defaults(method: str, profile: str) -> dict[str, Any]:
    """The config mapping of ``profile`` for ``method`` (before any file or override)."""
    from topmos.pretext.base import get_pretext

    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}; available: {', '.join(PROFILES)}")
    task_cls = get_pretext(method)
    sched = task_cls.schedule
    data: dict[str, Any] = {
        "profile": profile,
        "method": method,
        "optim": {
            "lr_start": sched.lr_start,
            "lr_max": sched.lr_max,
            "warmup_fraction": sched.warmup_fraction,
            "weight_decay": sched.weight_decay,
        },
        "train": {"epochs": sched.epochs, "batch_size": sched.batch_size},
    }
    if profile == "cpu-small":
        # tiny network, short schedule, a few keyframes; a 60x larger lr so that a few dozen
        # steps visibly learn (the paper's 5e-5 is tuned for ~170k steps of a wider network)
        deep_merge(
            data,
            {
                "model": {"plan": "tiny"},
                "data": {"max_samples": 16},
                "optim": {"lr_start": 1e-4, "lr_max": 3e-3, "warmup_fraction": 0.05},
                "train": {
                    "epochs": 5,
                    "batch_size": 2,
                    "num_workers": 1,
                    "log_every_n_steps": 2,
                    # one torch thread: on a busy 2-core machine the patched spconv CPU path ran
                    # a tiny-plan step 25x slower with 2 threads than with 1 (measured here)
                    "cpu_threads": 1,
                },
            },
        )
    method_profiles: dict[str, dict[str, Any]] = getattr(task_cls, "profiles", {}) or {}
    deep_merge(data, copy.deepcopy(method_profiles.get(profile, {})))
    return data


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """Merge ``extra`` into ``base`` in place (nested mappings merged, other values replaced)."""
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            deep_merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


def warmup_cosine(
    step: int | float,
    total_steps: int,
    lr_start: float,
    lr_max: float,
    lr_min: float = 0.0,
    warmup_fraction: float = 0.02,
) -> float:
    """Learning rate at optimiser step ``step`` of ``total_steps`` (paper, appendix D).

    Linear from ``lr_start`` to ``lr_max`` over the first ``warmup_fraction`` of the steps, then a
    half cosine from ``lr_max`` down to ``lr_min`` at the last step.
    """
    total = max(int(total_steps), 1)
    warm = int(math.ceil(warmup_fraction * total))
    step = min(max(float(step), 0.0), float(total))
    if warm > 0 and step < warm:
        return lr_start + (lr_max - lr_start) * step / warm
    span = max(total - warm, 1)
    progress = min((step - warm) / span, 1.0)
    return lr_min + (lr_max - lr_min) * 0.5 * (1.0 + math.cos(math.pi * progress))
