"""Writing and reading per-scan MOS predictions.

Two formats, both one file per scan:

* **SemanticKITTI** ``.label``: raw little-endian uint32 per point, the semantic-kitti-api MOS ids
  ``9`` static, ``251`` moving, ``0`` for points never predicted (the api treats 0 as "unlabeled":
  a ground-truth moving point predicted 0 is a false negative). Upper 16 bits (instance) are 0.
  Layout ``<root>/sequences/<XX>/predictions/<NNNNNN>.label`` so that ``evaluate_mos.py -p <root>``
  reads it unchanged.
* **NumPy** ``.npy``: (N,) int8 per point, 1 moving, 0 static, -1 never predicted; layout
  ``<root>/<sequence>/<NNNNNN>.npy`` (or any path the caller chooses).

In memory a prediction is an (N,) int8 "state" array (1 / 0 / -1) or an (N,) bool moving mask
(every point predicted). All files are written atomically (:func:`topmos.io.atomic_write`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topmos.evaluation.kitti_api import (
    KITTI_MOS_INV,
    KittiMOSEvaluator,
    KittiMOSResult,
    kitti_mos_classes,
)
from topmos.io import atomic_write

KITTI_PRED_UNLABELED, KITTI_PRED_STATIC, KITTI_PRED_MOVING = KITTI_MOS_INV  # 0, 9, 251
#: state value of a point that received no prediction
NOT_PREDICTED = -1


def as_state(pred: np.ndarray, where: str = "prediction") -> np.ndarray:
    """(N,) bool moving mask or int state (1 moving, 0 static, -1 not predicted) -> (N,) int8."""
    a = np.asarray(pred)
    if a.ndim != 1:
        raise ValueError(f"{where}: must be a 1-D (N,) array, got shape {a.shape}")
    if a.dtype == np.bool_:
        return a.astype(np.int8)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{where}: must be bool or int (1/0/-1), got dtype {a.dtype}")
    if a.size and (a.min() < -1 or a.max() > 1):
        raise ValueError(f"{where}: states must be 1, 0 or -1, found [{a.min()}, {a.max()}]")
    return a.astype(np.int8)


def moving_mask(state: np.ndarray) -> np.ndarray:
    """(N,) bool predicted-moving mask of a state array (not predicted counts as not moving)."""
    return np.asarray(state) == 1


# --- SemanticKITTI .label ----------------------------------------------------------------------


def encode_kitti_prediction(pred: np.ndarray) -> np.ndarray:
    """(N,) bool or state -> (N,) uint32 label words: 251 moving, 9 static, 0 not predicted."""
    s = as_state(pred)
    out = np.full(len(s), KITTI_PRED_UNLABELED, dtype=np.uint32)
    out[s == 0] = KITTI_PRED_STATIC
    out[s == 1] = KITTI_PRED_MOVING
    return out


def write_kitti_prediction(path: str | Path, pred: np.ndarray) -> Path:
    """Write one scan's prediction as a SemanticKITTI ``.label`` file (little-endian uint32)."""
    path = Path(path)
    if path.suffix != ".label":
        raise ValueError(f"{path}: a SemanticKITTI prediction file must end in .label")
    atomic_write(path, encode_kitti_prediction(pred).astype("<u4").tobytes())
    return path


def read_kitti_label_words(path: str | Path, num_points: int | None = None) -> np.ndarray:
    """(N,) uint32 raw words of a ``.label`` file (labels or predictions), size-checked."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: label file not found")
    size = path.stat().st_size
    if size % 4:
        raise ValueError(f"{path}: size {size} B is not a multiple of 4 (uint32 per point)")
    words = np.fromfile(path, dtype="<u4")
    if num_points is not None and len(words) != num_points:
        raise ValueError(f"{path}: has {len(words)} entries but the scan has {num_points} points")
    return words


def read_kitti_prediction(path: str | Path, num_points: int | None = None) -> np.ndarray:
    """(N,) int8 state (1 moving, 0 static, -1 not predicted) of a ``.label`` prediction file.

    Ids are mapped like the api (lower 16 bits through the MOS learning map), so any moving id
    251..259 reads as moving, any static id as static, 0/1/unknown ids as not predicted.
    """
    words = read_kitti_label_words(path, num_points)
    return (kitti_mos_classes(words, str(path)) - 1).astype(np.int8)


def kitti_prediction_path(root: str | Path, sequence: str | int, index: int) -> Path:
    """``<root>/sequences/<XX>/predictions/<NNNNNN>.label`` (sequence zero-padded to 2 digits)."""
    return Path(root) / "sequences" / _seq_dir(sequence) / "predictions" / f"{int(index):06d}.label"


def _seq_dir(sequence: str | int) -> str:
    s = str(sequence)
    return f"{int(s):02d}" if s.isdigit() else s


# --- NumPy .npy --------------------------------------------------------------------------------


def write_npy_prediction(path: str | Path, pred: np.ndarray) -> Path:
    """Write one scan's prediction as an (N,) int8 ``.npy`` (1 moving, 0 static, -1 none)."""
    path = Path(path)
    if path.suffix != ".npy":
        raise ValueError(f"{path}: a NumPy prediction file must end in .npy")
    state = as_state(pred, str(path))  # checked before anything is written
    return atomic_write(path, lambda f: np.save(f, state, allow_pickle=False))


def read_npy_prediction(path: str | Path, num_points: int | None = None) -> np.ndarray:
    """(N,) int8 state of a ``.npy`` prediction (int8 states or a bool mask are accepted)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: prediction file not found")
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ValueError(f"{path}: not a readable .npy array: {exc}") from exc
    s = as_state(a, str(path))
    if num_points is not None and len(s) != num_points:
        raise ValueError(f"{path}: has {len(s)} entries but the scan has {num_points} points")
    return s


def npy_prediction_path(root: str | Path, sequence: str | int, index: int) -> Path:
    """``<root>/<sequence>/<NNNNNN>.npy``."""
    return Path(root) / str(sequence) / f"{int(index):06d}.npy"


# --- either format ---------------------------------------------------------------------------


def _by_suffix(path: str | Path) -> str:
    suffix = Path(path).suffix
    if suffix not in (".label", ".npy"):
        raise ValueError(f"{path}: unknown prediction format (use .label or .npy)")
    return suffix


def write_prediction(path: str | Path, pred: np.ndarray) -> Path:
    """Write by suffix: ``.label`` (SemanticKITTI) or ``.npy``."""
    write = {".label": write_kitti_prediction, ".npy": write_npy_prediction}[_by_suffix(path)]
    return write(path, pred)


def read_prediction(path: str | Path, num_points: int | None = None) -> np.ndarray:
    """(N,) int8 state (1 / 0 / -1) read by suffix: ``.label`` or ``.npy``."""
    read = {".label": read_kitti_prediction, ".npy": read_npy_prediction}[_by_suffix(path)]
    return read(path, num_points)


class PredictionWriter:
    """Writes one prediction file per scan under ``root`` in the ``kitti`` or ``npy`` layout."""

    def __init__(self, root: str | Path, layout: str = "npy") -> None:
        if layout not in ("kitti", "npy"):
            raise ValueError(f"unknown prediction layout {layout!r} (kitti or npy)")
        self.root = Path(root)
        self.layout = layout
        self.written: list[Path] = []

    def path(self, sequence: str | int, index: int) -> Path:
        if self.layout == "kitti":
            return kitti_prediction_path(self.root, sequence, index)
        return npy_prediction_path(self.root, sequence, index)

    def write(self, sequence: str | int, index: int, pred: np.ndarray) -> Path:
        """pred: (N,) bool moving mask or int8 state of scan ``index`` of ``sequence``."""
        p = write_prediction(self.path(sequence, index), pred)
        self.written.append(p)
        return p


def evaluate_kitti_predictions(
    dataset_root: str | Path,
    predictions_root: str | Path,
    sequences: Iterable[str | int],
    limit: int | None = None,
) -> KittiMOSResult:
    """The semantic-kitti-api ``evaluate_mos.py`` number computed from files on disk.

    Pairs ``<dataset_root>/sequences/XX/labels/*.label`` with
    ``<predictions_root>/sequences/XX/predictions/*.label`` by sorted name like the api, but a
    missing or extra prediction file is an error (the api silently mis-pairs the lists).
    """
    ev = KittiMOSEvaluator()
    for seq in sequences:
        for lp, pp in kitti_label_pairs(dataset_root, predictions_root, seq):
            ev.add(read_kitti_label_words(lp), read_kitti_label_words(pp), limit, where=str(pp))
    return ev.result()


def kitti_label_pairs(
    dataset_root: str | Path, predictions_root: str | Path, sequence: str | int
) -> list[tuple[Path, Path]]:
    """(label file, prediction file) pairs of one sequence in the semantic-kitti-api layout.

    Sorted by name like the api's evaluators; a missing or extra prediction file is an error
    (the api would silently pair the wrong scans).
    """
    d = _seq_dir(sequence)
    lab_dir = Path(dataset_root) / "sequences" / d / "labels"
    pred_dir = Path(predictions_root) / "sequences" / d / "predictions"
    labels = sorted(lab_dir.rglob("*.label"))
    preds = sorted(pred_dir.rglob("*.label"))
    if not labels:
        raise FileNotFoundError(f"{lab_dir}: no .label files")
    lab_names = [p.relative_to(lab_dir) for p in labels]
    pred_names = [p.relative_to(pred_dir) for p in preds]
    if lab_names != pred_names:
        missing = sorted(set(lab_names) - set(pred_names))
        extra = sorted(set(pred_names) - set(lab_names))
        raise ValueError(
            f"{pred_dir}: predictions do not match {lab_dir}: "
            f"missing {[str(m) for m in missing[:5]]} ({len(missing)}), "
            f"extra {[str(e) for e in extra[:5]]} ({len(extra)})"
        )
    return list(zip(labels, preds, strict=True))


# --- comparing two predictions -----------------------------------------------------------------


@dataclass(frozen=True)
class Agreement:
    """How far two predictions of the same scans agree (e.g. with estimated vs true poses).

    points: points predicted in both; agree: of them, same state; moving_a / moving_b /
    moving_both: predicted moving by a, by b, by both.
    """

    points: int
    agree: int
    moving_a: int
    moving_b: int
    moving_both: int

    @property
    def share(self) -> float:
        """Share of the points predicted in both that get the same state (NaN if none)."""
        return self.agree / self.points if self.points else float("nan")

    @property
    def moving_iou(self) -> float:
        """IoU of the two moving sets (NaN if neither predicts a moving point)."""
        union = self.moving_a + self.moving_b - self.moving_both
        return self.moving_both / union if union else float("nan")


def prediction_agreement(a: Iterable[np.ndarray], b: Iterable[np.ndarray]) -> Agreement:
    """Agreement of two lists of per-scan states (1 / 0 / -1 or bool), scan by scan.

    Points not predicted (-1) by either side are left out. Raises ValueError on a length mismatch.
    """
    n = agree = ma = mb = both = 0
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        sx, sy = as_state(x, f"a[{k}]"), as_state(y, f"b[{k}]")
        if sx.shape != sy.shape:
            raise ValueError(f"scan {k}: {len(sx)} vs {len(sy)} points")
        m = (sx >= 0) & (sy >= 0)
        sx, sy = sx[m], sy[m]
        n += int(m.sum())
        agree += int((sx == sy).sum())
        ma += int((sx == 1).sum())
        mb += int((sy == 1).sum())
        both += int(((sx == 1) & (sy == 1)).sum())
    return Agreement(n, agree, ma, mb, both)
