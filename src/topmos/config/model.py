"""Settings of the networks: the sparse 4D UNet encoder, the MOS and semantic heads (no torch)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import field_validator, model_validator

from topmos.config.base import Config

# (stem width, (p0..p7)); "paper" is the TOP authors' plan, "4dmos" the 4DMOS narrow net.
CHANNEL_PLANS: dict[str, tuple[int, tuple[int, ...]]] = {
    "paper": (8, (8, 32, 128, 256, 256, 128, 32, 8)),
    "4dmos": (8, (8, 16, 32, 64, 64, 32, 16, 8)),
    "tiny": (4, (4, 8, 8, 16, 16, 8, 8, 4)),
}


#: the encoder's input features per point (a voxel gets the mean over its points) and their
#: channels: ``constant`` 0.5 (the paper, 4DMOS); ``intensity`` in [0, 1]; ``xyz_intensity`` the
#: point's x, y, z in metres in the (augmented) current sensor frame, then the intensity
INPUT_CHANNELS: dict[str, int] = {"constant": 1, "intensity": 1, "xyz_intensity": 4}
InputFeatures = Literal["constant", "intensity", "xyz_intensity"]


class EncoderConfig(Config):
    """Encoder settings. ``stem_channels`` / ``planes`` override the named ``plan`` when given.

    ``input_features`` (:data:`INPUT_CHANNELS`) fixes ``in_channels``; fine-tuning, evaluation
    and prediction take it from the checkpoint or export they start from.
    """

    engine: Literal["spconv", "torch", "auto"] = "auto"
    voxel_size: float = 0.1
    plan: Literal["paper", "4dmos", "tiny"] = "paper"
    stem_channels: int | None = None
    planes: list[int] | None = None
    input_features: InputFeatures = "constant"
    in_channels: int = 1  # set by input_features
    out_dim: int = 128
    bn_momentum: float = 0.1
    # time extent of the stem kernel (5, 5, 5, t) and of the down/up kernels (2, 2, 2, t): 1 and 1
    # as 4DMOS's MinkUNet; the TOP authors' code has 5 and 2 (a 5^4 stem, 2^4 down/up)
    stem_time_kernel: Literal[1, 3, 5] = 1
    updown_time_kernel: Literal[1, 2] = 1

    @model_validator(mode="before")
    @classmethod
    def _channels_of_inputs(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        kind = data.get("input_features", "constant")
        if kind not in INPUT_CHANNELS:
            return data  # the Literal reports it
        want = INPUT_CHANNELS[kind]
        given = data.get("in_channels")
        if given is None:
            return {**data, "in_channels": want}
        if given != want:
            raise ValueError(
                f"in_channels={given} does not fit input_features={kind!r} ({want} channel"
                f"{'s' if want > 1 else ''}); set input_features only"
            )
        return data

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
    """Widths between the encoder's features and the single logit.

    ``on: features``: the head reads the encoder's ``out_dim`` (d = 128) output, whose final 1x1
    layer comes pre-trained with the encoder. ``on: last_block``: as the TOP authors' fine-tuning,
    the pre-trained final layer is bypassed (frozen, unused) and the head reads the UNet's last
    block (``p7`` channels); with ``hidden: []`` the head is then one fresh linear layer, the
    authors' ``final``.
    """

    on: Literal["features", "last_block"] = "features"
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
