"""Which data a run uses (:class:`DataSettings`) and how training samples are augmented."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from topmos.config.base import Config
from topmos.config.window import Windowed
from topmos.geometry.augment import AugmentConfig


class DataSettings(Windowed):
    """Which keyframes a run trains or evaluates on, and the :class:`SampleWindow` of each."""

    kind: str | None = None  # reader name for ``open_dataset``; None = detect from the layout
    split: str | None = "train"  # None = every sequence
    sequences: list[str] | None = None  # restrict to these sequence names
    max_samples: int | None = Field(None, ge=1)  # seeded subset of keyframes (small runs)
    options: dict[str, Any] = {}  # extra keyword options of the reader


class AugmentSettings(Config):
    """:class:`topmos.geometry.augment.AugmentConfig` as a validated config section."""

    enabled: bool = True
    rotation: bool = True
    flip: bool = True
    scale: tuple[float, float] = (0.95, 1.05)
    jitter_sigma: float = Field(0.01, ge=0.0)
    jitter_clip: float = Field(0.05, ge=0.0)
    # the TOP authors' (and 4DMOS's) code also perturbs the rotation (sigma 0.06, clip 0.18 rad
    # about x, y, z) and shifts by U(-0.1, 0.1) m; off by default (the paper does not list them)
    perturb_sigma: float = Field(0.0, ge=0.0)
    perturb_clip: float = Field(0.18, ge=0.0)
    shift: float = Field(0.0, ge=0.0)

    def build(self) -> AugmentConfig:
        return AugmentConfig(**self.model_dump())
