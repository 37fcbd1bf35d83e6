"""The point-wise MOS head and the fine-tuning network (encoder + head).

:class:`MOSHead` is a small :class:`~topmos.models.heads.MLP` on the encoder's per-point features
``F`` (N, d) giving one logit per point: ``sigmoid(logit)`` is the probability that the point is
moving (binary cross-entropy, moving vs static; unknown labels are ignored by the loss).

:class:`MOSNet` runs the sparse 4D UNet on a batch of 4D inputs and the head on the rows of the
current scans only (the points that carry MOS labels).
"""

from __future__ import annotations

from typing import Literal

from pydantic import field_validator
from torch import Tensor, nn

from topmos.config import Config
from topmos.models.encoder import EncoderConfig, SparseUNet4D
from topmos.models.heads import MLP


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


class MOSHead(nn.Module):
    """``(N, in_dim)`` point features -> ``(N,)`` moving logits (MLP ``in_dim -> hidden -> 1``)."""

    def __init__(self, in_dim: int, config: MOSHeadConfig | None = None) -> None:
        super().__init__()
        self.config = config or MOSHeadConfig()
        cfg = self.config
        self.in_dim = int(in_dim)
        self.mlp = MLP([self.in_dim, *cfg.hidden, 1], norm=cfg.norm, dropout=cfg.dropout)

    def forward(self, features: Tensor) -> Tensor:
        if features.ndim != 2 or features.shape[1] != self.in_dim:
            raise ValueError(
                f"MOSHead: features must be (N, {self.in_dim}), got {tuple(features.shape)}"
            )
        return self.mlp(features).squeeze(1)


class MOSNet(nn.Module):
    """Sparse 4D UNet encoder + point-wise MOS head.

    ``forward(points (M, 3), time_index (M,), batch_index (M,), current_index (N,))`` returns
    ``(N,)`` moving logits of the input rows ``current_index`` (the current scans' points, in
    the order given). The encoder's ``state_dict`` keys live under ``encoder.``, the head's under
    ``head.``.
    """

    def __init__(
        self, encoder: EncoderConfig | SparseUNet4D, head: MOSHeadConfig | None = None
    ) -> None:
        super().__init__()
        self.encoder = encoder if isinstance(encoder, SparseUNet4D) else SparseUNet4D(encoder)
        self.head = MOSHead(self.encoder.config.out_dim, head)

    def forward(
        self, points: Tensor, time_index: Tensor, batch_index: Tensor, current_index: Tensor
    ) -> Tensor:
        vox = self.encoder.voxelize(points, time_index, batch_index)
        rows = vox.point_to_voxel.index_select(0, current_index.long())
        # the final Linear on the current points' voxels only (12 % of a cpu-small step)
        return self.head(self.encoder.forward_voxels(vox, rows))  # (N, d) -> (N,)
