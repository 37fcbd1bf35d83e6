"""The point-wise MOS head and the fine-tuning network (encoder + head).

:class:`MOSHead` is a small :class:`~topmos.models.heads.MLP` on the encoder's per-point features
``F`` (N, d) giving one logit per point: ``sigmoid(logit)`` is the probability that the point is
moving (binary cross-entropy, moving vs static; unknown labels are ignored by the loss).

:class:`MOSNet` runs the sparse 4D UNet on a batch of 4D inputs and the head on the rows of the
current scans only (the points that carry MOS labels).
"""

from __future__ import annotations

from torch import Tensor, nn

from topmos.config.model import EncoderConfig, MOSHeadConfig
from topmos.models.encoder import SparseUNet4D
from topmos.models.heads import MLP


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
        head = head or MOSHeadConfig()
        self.on_final = head.on == "features"
        in_dim = self.encoder.config.out_dim
        if not self.on_final:
            # the TOP authors' head: a fresh layer on the last block, the pre-trained 1x1 final
            # layer bypassed (frozen, so DDP and the optimiser leave it alone)
            in_dim = self.encoder.config.channels()[1][7]
            self.encoder.final.requires_grad_(False)
        self.head = MOSHead(in_dim, head)

    def forward(
        self,
        points: Tensor,
        time_index: Tensor,
        batch_index: Tensor,
        current_index: Tensor,
        intensity: Tensor | None = None,
    ) -> Tensor:
        feats = self.encoder.forward_rows(
            points, time_index, batch_index, current_index, final=self.on_final, intensity=intensity
        )  # (N, d) or (N, p7)
        return self.head(feats)
