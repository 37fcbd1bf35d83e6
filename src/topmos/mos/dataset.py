"""Data for MOS fine-tuning, evaluation and inference: labelled 4D samples and their batching.

One item (in a data-loader worker, numpy only)::

    rng    = default_rng([seed, epoch, item])          # reproducible whatever the worker layout
    sample = SampleBuilder(sequence, n_input, ...)[k]   # current-frame 4D input (no targets)
    points = Augmentation.sample(rng).input_points(sample.input_points)   # training only
    mos    = sample.current.mos                         # (N,) 0 static, 1 moving, -1 unknown

Batches are the network's 4D input (:func:`topmos.models.batch.collate_inputs`: points, time and
batch index, rows of the current points) with the MOS labels as ``targets``. Evaluation items
also carry what the metrics need on the **full** scan: the mask of the scan's points that entered
the network (min-range and crop, as the sample builder applies them), the labels, the ego mask
and the ground-truth objects.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from topmos.config import DataSettings, SampleWindow
from topmos.data.objects import object_index_from_scan
from topmos.data.readers import DatasetError
from topmos.data.sample import KeyframeSamples, resolve_window
from topmos.data.scan import Scan, Sequence
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.models.batch import collate_inputs


def sample_keyframes(
    sequences: list[Sequence],
    max_scans: int | None,
    seed: int,
    salt: int = 0,
    window: SampleWindow | None = None,
    keys: list[tuple[int, int]] | None = None,
) -> list[tuple[int, int]]:
    """The (sequence position, scan index) pairs to use, or a seeded sorted subset of ``max_scans``.

    The pairs are ``keys`` when given, else every scan, or with ``window`` its keyframes
    (:meth:`SampleWindow.keyframes`: with ``full_window`` only scans with all ``n_input`` input
    scans; MOS windows have no adjacent scans).
    """
    if keys is None:
        keys = [
            (s, k)
            for s, seq in enumerate(sequences)
            for k in (window.keyframes(len(seq)) if window is not None else range(len(seq)))
        ]
    if max_scans is not None and len(keys) > max_scans:
        rng = np.random.default_rng([seed, 13, salt])
        pick = np.sort(rng.choice(len(keys), max_scans, replace=False))
        keys = [keys[i] for i in pick]
    return keys


def excluded_scans(sequences: list[Sequence], window: SampleWindow) -> int:
    """How many scans of ``sequences`` are not keyframes of ``window`` (with ``full_window``: the
    scans that lack some of the ``n_input`` input scans, the first ``(n_input - 1) * stride`` of
    each sequence)."""
    return sum(len(seq) - len(window.keyframes(len(seq))) for seq in sequences)


class MOSDataset(KeyframeSamples, Dataset):
    """Labelled 4D samples of the current scans (MOS needs no adjacent target scans).

    sequences: the sequences to draw scans from (every scan is a keyframe unless ``keyframes``).
    data: the data settings; their window's input part (``n_input``, ``stride``, ``crop``,
        ``min_range``) builds the samples.
    augment: the random augmentation (training) or None (validation, test, inference).
    evaluation: items also carry the full-scan ground truth for :class:`MOSMetrics`.
    require_labels: raise (naming the scan) when a scan has no MOS labels.
    """

    def __init__(
        self,
        sequences: list[Sequence],
        data: DataSettings,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        keyframes: list[tuple[int, int]] | None = None,
        evaluation: bool = False,
        require_labels: bool = True,
    ):
        self.data = data
        self.augment = augment
        self.seed = int(seed)
        self.evaluation = evaluation
        self.require_labels = require_labels
        if keyframes is None:
            keyframes = sample_keyframes(sequences, None, 0)
        if not keyframes:
            raise DatasetError("no scans to load: the sequences are empty")
        # MOS needs no adjacent target scans, whatever the settings say
        super().__init__(sequences, resolve_window(data.window.for_inputs(), sequences), keyframes)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        item, epoch, s, k = self.locate(key)
        sample = self.builder(s)[k]
        cur = sample.current
        where = cur.name or f"{sample.sequence}[{k}]"
        targets = self.targets(cur, where)
        points = sample.input_points
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, epoch, item])
            aug = Augmentation.sample(rng, self.augment)
            points = aug.input_points(points, rng)
        out: dict[str, Any] = {
            "points": np.ascontiguousarray(points, dtype=np.float32),
            "time": np.asarray(sample.input_time, dtype=np.int64),
            "intensity": sample.input_intensity,
            "n_current": int(sample.n_current),
            "targets": targets,
            "key": (sample.sequence, int(k)),
        }
        if self.evaluation:
            out["eval"] = self._eval_info(s, k, sample.n_current, where)
        return out

    def _eval_info(self, s: int, k: int, n_current: int, where: str) -> dict[str, Any]:
        # the builder just loaded this scan; its cache spares a second read from disk
        scan = self.builder(s).full_scan(k)
        mask = self.builder(s).current_mask(scan.points)
        if int(mask.sum()) != n_current:
            raise RuntimeError(
                f"{where}: {int(mask.sum())} points pass min_range/ego_box/crop but the sample has "
                f"{n_current} current points (sample builder and evaluation disagree)"
            )
        info: dict[str, Any] = {"mask": mask, "name": scan.name or where, "num_points": len(scan)}
        info.update(self.eval_labels(scan))
        return info

    def targets(self, scan: Scan, where: str) -> np.ndarray:
        """(N,) int64 training labels of the (cropped) current scan: MOS 0 / 1, -1 unknown.
        Subclasses for other tasks (semantic segmentation) override this and :meth:`eval_labels`."""
        if scan.mos is None:
            if self.require_labels:
                raise DatasetError(f"{where}: scan has no MOS labels (needed for fine-tuning)")
            return np.full(len(scan), -1, np.int64)
        return scan.mos.astype(np.int64)

    def eval_labels(self, scan: Scan) -> dict[str, Any]:
        """The full-scan ground truth the metrics need: MOS labels, ego mask and objects (none
        when the scan is unlabelled)."""
        if scan.mos is None:
            return {}
        obj, groups = object_index_from_scan(scan)
        return {"mos": scan.mos, "ego_mask": scan.ego_mask, "object_index": obj, "groups": groups}


class MOSCollate:
    """Batch :class:`MOSDataset` items (picklable).

    Returns the batched 4D input (:func:`topmos.models.batch.collate_inputs`: ``points``,
    ``time_index``, ``batch_index``, ``current_index``, ``n_current``, ``keys``) with ``targets`` =
    (sum N_b,) int64 MOS labels of the current points in ``current_index`` order, plus ``eval``:
    the items' full-scan ground truth (evaluation datasets) or None.
    """

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        batch = collate_inputs(items)
        batch["targets"] = torch.from_numpy(
            np.concatenate([it["targets"] for it in items]).astype(np.int64)
        )
        batch["eval"] = [it["eval"] for it in items] if "eval" in items[0] else None
        return batch
