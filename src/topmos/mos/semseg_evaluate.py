"""Running a fine-tuned semantic-segmentation network over scans: the runner and its helpers.

:func:`evaluate_semseg_model` runs the network over sequences and pools one
:class:`~topmos.evaluation.semseg.SemsegConfusion` over every labelled scan; predictions are
mapped back onto the full scans (:func:`full_scan_semseg`: points outside the crop or inside
``min_range`` get train index 0, "not predicted", which the metrics count as a miss of the point's
class) and can be handed to a writer per scan. The fine-tuning validation uses the same
:func:`update_semseg`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from topmos.config import DataSettings
from topmos.data.label_spaces import LabelSpace
from topmos.data.scan import Sequence
from topmos.evaluation.semseg import SemsegConfusion
from topmos.models.semseg_head import logits_to_labels
from topmos.mos.evaluate import run_network
from topmos.mos.semseg_dataset import SemsegDataset


class SemsegScanWriter(Protocol):
    """Receives every evaluated scan's full-scan train indices (0 = not predicted) and its
    evaluation info (``points``: the scan's (N, 3) coordinates; ``semseg``: the ground truth when
    labelled; ``name``)."""

    def write(self, sequence: str, index: int, pred: np.ndarray, info: dict[str, Any]) -> Path: ...


def full_scan_semseg(labels: np.ndarray, mask: np.ndarray, num_points: int) -> np.ndarray:
    """Predicted train indices of the network's current points on the whole scan.

    labels: (N_in,) predictions of the points that entered the network, in scan order.
    mask: (num_points,) bool, which points of the scan entered the network.
    Returns (num_points,) uint8 with 0 ("not predicted") outside the mask.
    """
    if int(mask.sum()) != len(labels):
        raise ValueError(f"{len(labels)} predictions for {int(mask.sum())} masked points")
    out = np.zeros(num_points, np.uint8)
    out[mask] = labels
    return out


def update_semseg(
    confusion: SemsegConfusion, batch: dict[str, Any], logits: Tensor
) -> list[tuple[str, int, np.ndarray, dict[str, Any]]]:
    """Add the batch's scans to ``confusion``; returns ``(sequence, index, prediction, eval info)``
    per scan with the full-scan uint8 train indices (0 = not predicted). Unlabelled scans are only
    predicted."""
    pred = logits_to_labels(logits).cpu().numpy()
    out = []
    start = 0
    for (seq, idx), n, info in zip(
        batch["keys"], batch["n_current"].tolist(), batch["eval"], strict=True
    ):
        full = full_scan_semseg(pred[start : start + n], info["mask"], info["num_points"])
        start += n
        if "semseg" in info:
            confusion.update(info["semseg"], full, where=info["name"])
        out.append((seq, idx, full, info))
    return out


def evaluate_semseg_model(
    net: torch.nn.Module,
    sequences: list[Sequence],
    data: DataSettings,
    space: LabelSpace,
    batch_size: int = 1,
    num_workers: int = 0,
    device: torch.device | str = "cpu",
    keyframes: list[tuple[int, int]] | None = None,
    writer: SemsegScanWriter | None = None,
    keep: set[tuple[str, int]] | None = None,
    progress: bool = True,
    description: str = "evaluate",
    console: Any = None,
) -> tuple[SemsegConfusion, dict[tuple[str, int], np.ndarray], int]:
    """Run ``net`` (a :class:`~topmos.models.semseg_head.SemsegNet`) over the scans of
    ``sequences`` (all, or ``keyframes``) and pool the confusion matrix in ``space``.

    Returns ``(confusion, kept, num_scans)``; ``kept`` maps each ``(sequence, index)`` in ``keep``
    to its full-scan uint8 train indices (0 = not predicted). ``writer`` receives every scan's
    prediction with the scan's coordinates. Labelled scans enter the matrix; unlabelled ones
    (custom scans) are only predicted.
    """
    ds = SemsegDataset(
        sequences,
        data,
        space,
        keyframes=keyframes,
        evaluation=True,
        require_labels=False,
        with_points=writer is not None,
    )
    confusion = SemsegConfusion.for_space(space)
    kept: dict[tuple[str, int], np.ndarray] = {}

    def score(batch: dict[str, Any], logits: Tensor) -> None:
        for seq, idx, pred, info in update_semseg(confusion, batch, logits):
            if writer is not None:
                writer.write(seq, idx, pred, info)
            if keep is not None and (seq, idx) in keep:
                kept[(seq, idx)] = pred

    run_network(net, ds, score, batch_size, num_workers, device, progress, description, console)
    return confusion, kept, len(ds)
