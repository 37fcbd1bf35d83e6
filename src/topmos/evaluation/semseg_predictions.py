"""Semantic-segmentation prediction files in the official layouts, one file per scan.

* **nuScenes-lidarseg submission** (what ``nuscenes.eval.lidarseg.evaluate`` and
  ``validate_submission`` read)::

      <root>/lidarseg/<split>/<sample_data_token>_lidarseg.bin   uint8 per point, challenge index 1..16
      <root>/<split>/submission.json                             {"meta": {"use_camera": ..., ...}}

  Points are in the order of the LiDAR file; 0 (ignore) is not a valid prediction.
  ``python -m nuscenes.eval.lidarseg.evaluate --result_path <root> --eval_set <split>
  --dataroot <data> --version <version>`` scores the folder.
* **SemanticKITTI** ``.label``: little-endian uint32 per point holding the *original* id of the
  predicted class (``learning_map_inv``: 10 car, 40 road, ...), instance bits 0, in
  ``<root>/sequences/<XX>/predictions/<NNNNNN>.label``, what semantic-kitti-api
  ``evaluate_semantics.py -p <root>`` reads.

In memory a prediction is an (N,) array of train indices of the label space
(:mod:`topmos.data.label_spaces`), 1..C-1. Files are written atomically.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from topmos.data.label_spaces import KITTI_19, NUSCENES_16
from topmos.evaluation.predictions import (
    kitti_label_pairs,
    kitti_prediction_path,
    read_kitti_label_words,
)
from topmos.evaluation.semseg import SemsegConfusion, SemsegReport, kitti_semantic_classes
from topmos.io import atomic_write

#: the devkit's required submission meta keys (all bool); a LiDAR-only method
NUSC_SUBMISSION_META: dict[str, bool] = {
    "use_camera": False,
    "use_lidar": True,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}


def fill_unpredicted(points: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """A copy of ``pred`` (N,) where every 0 ("not predicted", e.g. outside the network's crop)
    takes the class of the nearest predicted point (3D); points (N, 3) in one frame.

    For the submission files only, which need a class on every point: topmos's own metrics
    score the unfilled prediction, counting such points as misses.
    """
    pred = np.asarray(pred)
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) != len(pred):
        raise ValueError(f"fill_unpredicted: points {pts.shape} and pred {pred.shape} do not match")
    out = pred.copy()
    hole = out == 0
    if not hole.any():
        return out
    have = np.flatnonzero(~hole)
    if len(have) == 0:
        raise ValueError("fill_unpredicted: no point of the scan was predicted")
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(pts[have]).query(pts[hole])
    out[hole] = out[have[np.asarray(nearest)]]
    return out


# --- nuScenes-lidarseg ----------------------------------------------------------------------------


def nuscenes_lidarseg_prediction_path(root: str | Path, split: str, sd_token: str) -> Path:
    """``<root>/lidarseg/<split>/<sample_data_token>_lidarseg.bin``."""
    return Path(root) / "lidarseg" / split / f"{sd_token}_lidarseg.bin"


def write_nuscenes_lidarseg_prediction(path: str | Path, pred: np.ndarray) -> Path:
    """Write one scan's (N,) challenge indices 1..16 as a uint8 ``_lidarseg.bin``."""
    path = Path(path)
    if not path.name.endswith("_lidarseg.bin"):
        raise ValueError(f"{path}: a nuScenes-lidarseg prediction must be <token>_lidarseg.bin")
    data = NUSCENES_16.to_submission(pred, str(path)).astype(np.uint8)
    atomic_write(path, data.tobytes())
    return path


def read_nuscenes_lidarseg_prediction(
    path: str | Path, num_points: int | None = None
) -> np.ndarray:
    """(N,) uint8 challenge indices of a ``_lidarseg.bin`` prediction, checked like the devkit."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: prediction file not found")
    pred = np.fromfile(path, dtype=np.uint8)
    if num_points is not None and len(pred) != num_points:
        raise ValueError(
            f"{path}: has {len(pred)} predictions but the scan has {num_points} points"
        )
    if len(pred) and (pred.min() < 1 or pred.max() > NUSCENES_16.num_valid):
        raise ValueError(
            f"{path}: predictions must lie in 1..{NUSCENES_16.num_valid}, "
            f"found [{pred.min()}, {pred.max()}]"
        )
    return pred


def write_nuscenes_submission_meta(
    root: str | Path, split: str, meta: dict[str, bool] | None = None
) -> Path:
    """``<root>/<split>/submission.json`` with the five boolean ``meta`` keys the devkit checks."""
    meta = dict(NUSC_SUBMISSION_META if meta is None else meta)
    if set(meta) != set(NUSC_SUBMISSION_META) or not all(
        isinstance(v, bool) for v in meta.values()
    ):
        raise ValueError(
            f"submission meta needs exactly the bool keys {sorted(NUSC_SUBMISSION_META)}"
        )
    path = Path(root) / split / "submission.json"
    atomic_write(path, json.dumps({"meta": meta}, indent=2).encode())
    return path


class NuScenesLidarsegWriter:
    """A nuScenes-lidarseg submission folder for one split: ``write`` per keyframe, then
    ``finish`` (writes ``submission.json``)."""

    def __init__(self, root: str | Path, split: str, meta: dict[str, bool] | None = None) -> None:
        self.root = Path(root)
        self.split = split
        self.meta = meta
        self.written: list[Path] = []

    def write(self, sd_token: str, pred: np.ndarray) -> Path:
        """pred: (N,) challenge indices 1..16 of every point of the keyframe's LiDAR file."""
        p = write_nuscenes_lidarseg_prediction(
            nuscenes_lidarseg_prediction_path(self.root, self.split, sd_token), pred
        )
        self.written.append(p)
        return p

    def finish(self) -> Path:
        return write_nuscenes_submission_meta(self.root, self.split, self.meta)


# --- SemanticKITTI ------------------------------------------------------------------------------


def encode_kitti_semantic_prediction(pred: np.ndarray, where: str = "") -> np.ndarray:
    """(N,) 19-class train indices 1..19 -> (N,) uint32 original SemanticKITTI ids."""
    return KITTI_19.to_submission(pred, where).astype(np.uint32)


def write_kitti_semantic_prediction(path: str | Path, pred: np.ndarray) -> Path:
    """Write one scan's (N,) train indices 1..19 as a ``.label`` of original ids (uint32)."""
    path = Path(path)
    if path.suffix != ".label":
        raise ValueError(f"{path}: a SemanticKITTI prediction file must end in .label")
    atomic_write(path, encode_kitti_semantic_prediction(pred, str(path)).astype("<u4").tobytes())
    return path


def read_kitti_semantic_prediction(path: str | Path, num_points: int | None = None) -> np.ndarray:
    """(N,) train indices (0..19) of a ``.label`` file, mapped as ``evaluate_semantics.py`` does."""
    words = read_kitti_label_words(path, num_points)
    return kitti_semantic_classes(words, str(path))


class KittiSemanticWriter:
    """Writes ``<root>/sequences/<XX>/predictions/<NNNNNN>.label`` files of original ids."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.written: list[Path] = []

    def write(self, sequence: str | int, index: int, pred: np.ndarray) -> Path:
        p = write_kitti_semantic_prediction(kitti_prediction_path(self.root, sequence, index), pred)
        self.written.append(p)
        return p


def evaluate_kitti_semantic_predictions(
    dataset_root: str | Path,
    predictions_root: str | Path,
    sequences: Iterable[str | int],
    limit: int | None = None,
) -> tuple[SemsegConfusion, SemsegReport]:
    """semantic-kitti-api ``evaluate_semantics.py`` on files: ``(confusion, kitti report)``.

    Pairs ``<dataset_root>/sequences/XX/labels/*.label`` with
    ``<predictions_root>/sequences/XX/predictions/*.label`` by name; unlike the api, a missing or
    extra prediction file is an error. ``limit``: only the first N points of each scan, as the
    api's ``--limit``.
    """
    conf = SemsegConfusion.for_space(KITTI_19)
    for seq in sequences:
        for lp, pp in kitti_label_pairs(dataset_root, predictions_root, seq):
            gt = kitti_semantic_classes(read_kitti_label_words(lp), str(lp))
            pr = kitti_semantic_classes(read_kitti_label_words(pp), str(pp))
            if limit is not None:
                gt, pr = gt[:limit], pr[:limit]
            conf.update(gt, pr, where=str(pp))
    return conf, conf.compute("kitti")
