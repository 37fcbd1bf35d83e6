"""Data for semantic-segmentation fine-tuning and evaluation: :class:`MOSDataset` items with
semantic targets.

The 4D input, augmentation, batching (:class:`~topmos.mos.dataset.MOSCollate`) and the
evaluation mask are the MOS fine-tuning's; only the labels differ:

* ``targets``: (N,) int64 train indices of the current (cropped) scan in the label space
  (:mod:`topmos.data.label_spaces`), 0 = ignored;
* evaluation items carry ``eval["semseg"]``: the (num_points,) train indices of the **full** scan,
  with ``eval["mask"]`` saying which of its points entered the network.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from topmos.config import DataSettings
from topmos.data.label_spaces import LabelSpace, common_label_space, semseg_labels
from topmos.data.scan import Scan, Sequence
from topmos.geometry.augment import AugmentConfig
from topmos.mos.dataset import MOSDataset


class SemsegDataset(MOSDataset):
    """Labelled 4D samples of the current scans with semantic targets.

    space: the label space (default: the one the sequences' reader provides; all sequences must
    share it). Other arguments as :class:`MOSDataset`; ``require_labels``: raise (naming the scan)
    when a scan has no semantic labels, else its points are all ignored. with_points: evaluation
    items also carry the full scan's (num_points, 3) coordinates as ``eval["points"]`` (what
    prediction files that need a class on every point are filled from).
    """

    def __init__(
        self,
        sequences: list[Sequence],
        data: DataSettings,
        space: LabelSpace | None = None,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        keyframes: list[tuple[int, int]] | None = None,
        evaluation: bool = False,
        require_labels: bool = True,
        with_points: bool = False,
    ):
        super().__init__(sequences, data, augment, seed, keyframes, evaluation, require_labels)
        self.with_points = with_points
        self.space = common_label_space(sequences) if space is None else space

    def targets(self, scan: Scan, where: str) -> np.ndarray:
        labels = semseg_labels(scan, self.space)
        if labels is None:
            if self.require_labels:
                raise ValueError(
                    f"{where}: scan has no {self.space.name} semantic labels (needed for "
                    "semantic fine-tuning)"
                )
            return np.zeros(len(scan), np.int64)
        return labels.astype(np.int64)

    def eval_labels(self, scan: Scan) -> dict[str, Any]:
        labels = semseg_labels(scan, self.space)
        out: dict[str, Any] = {} if labels is None else {"semseg": labels}
        if self.with_points:
            out["points"] = np.ascontiguousarray(scan.points[:, :3], dtype=np.float32)
        return out
