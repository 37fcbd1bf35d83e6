"""Settings of the networks: the sparse 4D UNet encoder, the MOS and semantic heads (no torch)."""

from __future__ import annotations

from typing import Literal

from pydantic import field_validator

from topmos.config.base import Config

# (stem width, (p0..p7)); "paper" is the TOP authors' plan, "4dmos" the 4DMOS narrow net.
CHANNEL_PLANS: dict[str, tuple[int, tuple[int, ...]]] = {
    "paper": (8, (8, 32, 128, 256, 256, 128, 32, 8)),
    "4dmos": (8, (8, 16, 32, 64, 64, 32, 16, 8)),
    "tiny": (4, (4, 8, 8, 16, 16, 8, 8, 4)),
}


class EncoderConfig(Config):
    """Encoder settings. ``stem_channels`` / ``planes`` override the named ``plan`` when given."""

    engine: Literal["spconv", "torch", "auto"] = "auto"
    voxel_size: float = 0.1
    plan: Literal["paper", "4dmos", "tiny"] = "paper"
    stem_channels: int | None = None
    planes: list[int] | None = None
    in_channels: int = 1
    out_dim: int = 128
    bn_momentum: float = 0.1

    @field_validator("planes")
    @classmethod
    def _eight_planes(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (len(v) != 8 or any(c < 1 for c in v)):
            raise ValueError(f"planes must be 8 positive widths, got {v}")
        return v

    @field_validator("voxel_size")
    @classmethod
    def _positive(cls, v: float) -> float:
        if v <= 0:
            raise ValueError(f"voxel_size must be > 0, got {v}")
        return v

    def channels(self) -> tuple[int, tuple[int, ...]]:
        """(stem width, 8 plane widths) after applying overrides to the named plan."""
        stem, planes = CHANNEL_PLANS[self.plan]
        if self.stem_channels is not None:
            stem = self.stem_channels
        if self.planes is not None:
            planes = tuple(self.planes)
        return stem, planes


class MOSHeadConfig(Config):
    """Widths between the encoder's ``out_dim`` features and the single logit."""

    hidden: list[int] = [64]
    norm: Literal["layer", "batch"] | None = None
    dropout: float = 0.0

    @field_validator("hidden")
    @classmethod
    def _positive(cls, v: list[int]) -> list[int]:
        if any(c < 1 for c in v):
            raise ValueError(f"hidden widths must be >= 1, got {v}")
        return v


class SemsegHeadConfig(MOSHeadConfig):
    """Widths between the encoder's ``out_dim`` features and the class logits (semantic
    segmentation: one logit per scored class of the label space)."""
