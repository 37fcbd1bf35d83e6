"""The point-wise semantic-segmentation head, the fine-tuning network and its loss.

:class:`SemsegHead` is a small :class:`~topmos.models.heads.MLP` on the encoder's per-point
features ``F`` (N, d) giving one logit per **scored** class of a label space
(:mod:`topmos.data.label_spaces`): ``num_classes`` = 16 (nuScenes) or 19 (SemanticKITTI). The
ignored train index 0 gets no logit, so a prediction is always a real class:
logit column ``j`` is train index ``j + 1`` (:func:`logits_to_labels`).

:class:`SemsegNet` runs the sparse 4D UNet on a batch of 4D inputs and the head on the rows of the
current scans only (the points that carry labels), exactly as :class:`~topmos.models.mos_head.MOSNet`.

:func:`semseg_loss` is cross-entropy over the points whose label is not ignored (train index 0).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from topmos.config import EncoderConfig, SemsegHeadConfig
from topmos.data.label_spaces import IGNORE_INDEX
from topmos.models.encoder import SparseUNet4D
from topmos.models.heads import MLP


class SemsegHead(nn.Module):
    """``(N, in_dim)`` point features -> ``(N, num_classes)`` logits of train indices 1..C."""

    def __init__(self, in_dim: int, num_classes: int, config: SemsegHeadConfig | None = None):
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"SemsegHead: num_classes must be >= 1, got {num_classes}")
        self.config = config or SemsegHeadConfig()
        cfg = self.config
        self.in_dim = int(in_dim)
        self.num_classes = int(num_classes)
        self.mlp = MLP(
            [self.in_dim, *cfg.hidden, self.num_classes], norm=cfg.norm, dropout=cfg.dropout
        )

    def forward(self, features: Tensor) -> Tensor:
        if features.ndim != 2 or features.shape[1] != self.in_dim:
            raise ValueError(
                f"SemsegHead: features must be (N, {self.in_dim}), got {tuple(features.shape)}"
            )
        return self.mlp(features)


class SemsegNet(nn.Module):
    """Sparse 4D UNet encoder + point-wise semantic head.

    ``forward(points (M, 3), time_index (M,), batch_index (M,), current_index (N,))`` returns
    ``(N, num_classes)`` logits of the input rows ``current_index`` (the current scans' points, in
    the order given). The encoder's ``state_dict`` keys live under ``encoder.`` (so
    ``--init`` files fit it as they fit :class:`~topmos.models.mos_head.MOSNet`), the head's under
    ``head.``.
    """

    def __init__(
        self,
        encoder: EncoderConfig | SparseUNet4D,
        num_classes: int,
        head: SemsegHeadConfig | None = None,
    ) -> None:
        super().__init__()
        self.encoder = encoder if isinstance(encoder, SparseUNet4D) else SparseUNet4D(encoder)
        self.head = SemsegHead(self.encoder.config.out_dim, num_classes, head)

    @property
    def num_classes(self) -> int:
        return self.head.num_classes

    def forward(
        self,
        points: Tensor,
        time_index: Tensor,
        batch_index: Tensor,
        current_index: Tensor,
        intensity: Tensor | None = None,
    ) -> Tensor:
        return self.head(
            self.encoder.forward_rows(
                points, time_index, batch_index, current_index, intensity=intensity
            )
        )


def logits_to_labels(logits: Tensor) -> Tensor:
    """(N, C) logits -> (N,) int64 predicted train indices in 1..C (never the ignored 0)."""
    return logits.argmax(dim=1) + 1


def semseg_loss(logits: Tensor, labels: Tensor, class_weights: Tensor | None = None) -> Tensor:
    """Mean cross-entropy over the points whose label is not ignored (train index 0).

    logits: (N, C) for train indices 1..C; labels: (N,) train indices 0..C (0 = ignored);
    class_weights: optional (C,) weight per scored class. A batch with no labelled point gives a
    zero loss that still depends on ``logits`` (no NaN, no gradient).
    """
    if logits.ndim != 2 or labels.shape != logits.shape[:1]:
        raise ValueError(
            f"semseg_loss: logits (N, C) and labels (N,) expected, got {tuple(logits.shape)} "
            f"and {tuple(labels.shape)}"
        )
    c = logits.shape[1]
    labels = labels.long()
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) > c):
        raise ValueError(
            f"semseg_loss: labels must be train indices 0..{c}, found "
            f"[{int(labels.min())}, {int(labels.max())}]"
        )
    keep = labels != IGNORE_INDEX
    if not bool(keep.any()):
        return logits.sum() * 0.0
    # train index k (1..C) is logit column k - 1; the ignored index has no column
    target = torch.where(keep, labels - 1, torch.full_like(labels, -100))
    weight = None if class_weights is None else class_weights.to(logits.dtype)
    return F.cross_entropy(logits, target, weight=weight, ignore_index=-100)
