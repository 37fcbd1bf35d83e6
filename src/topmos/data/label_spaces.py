"""The semantic-segmentation label spaces of the benchmarks: nuScenes-lidarseg 16, SemanticKITTI 19.

A :class:`LabelSpace` maps a dataset's raw per-point label ids onto **train indices**
``0..num_classes - 1`` where ``0`` is the ignored class, and maps train indices back onto the ids
its official evaluator reads from prediction files.

* ``nuscenes16``: the 16 classes of the nuScenes-lidarseg challenge. Raw ids are the 32 fine
  lidarseg indices (``category.json`` ``index``); the mapping is the devkit's
  ``LidarsegClassMapper`` (:data:`topmos.data.classes.NUSC_32_TO_16`). Ignored (0): noise,
  animal, personal_mobility, stroller, wheelchair, debris, pushable_pullable, bicycle_rack,
  ambulance, police, static.other, vehicle.ego. Submission files hold the train index itself
  (uint8, 1..16).
* ``kitti19``: the 19 classes of the SemanticKITTI single-scan benchmark, the semantic-kitti-api
  ``config/semantic-kitti.yaml`` ``learning_map``. Raw ids are the lower 16 bits of a ``.label``
  word. Moving ids fold onto their static class (252 -> car, ...); 0 unlabeled, 1 outlier,
  52 other-structure and 99 other-object are ignored (0); so is any id the map does not list, as
  in the api's zero-filled lookup table. Submission files hold the original id of the class
  (``learning_map_inv``: 1 -> 10 car, ..., 19 -> 81 traffic-sign).

Readers put a scan's train indices in ``scan.extras[space.extras_key]`` (``semantic16`` /
``semantic19``) and name the space of their sequences in ``Sequence.label_space``;
:func:`semseg_labels` reads them back whatever the dataset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topmos.data.classes import NUSC_16_NAMES, NUSC_32_TO_16
from topmos.data.scan import Scan, Sequence

#: the ignored train index in every label space
IGNORE_INDEX = 0


@dataclass(frozen=True, eq=False)
class LabelSpace:
    """One benchmark's semantic classes.

    name: registry name (``nuscenes16``, ``kitti19``).
    class_names: (C,) names of the train indices; ``class_names[0]`` is the ignored class.
    raw_to_train: LUT raw id -> train index (ids past its end are errors).
    train_to_submission: (C,) id written to a prediction file for each train index.
    extras_key: the ``Scan.extras`` key the readers store the train indices under.
    raw_name: what a raw id is, for messages.
    """

    name: str
    class_names: tuple[str, ...]
    raw_to_train: np.ndarray
    train_to_submission: np.ndarray
    extras_key: str
    raw_name: str

    @property
    def num_classes(self) -> int:
        """Train indices including the ignored one (17 / 20)."""
        return len(self.class_names)

    @property
    def num_valid(self) -> int:
        """Classes that are learned and scored (16 / 19): train indices 1..num_valid."""
        return len(self.class_names) - 1

    @property
    def valid_names(self) -> tuple[str, ...]:
        return self.class_names[1:]

    def to_train(self, raw: np.ndarray, where: str = "") -> np.ndarray:
        """(N,) raw ids -> (N,) uint8 train indices (0 = ignored)."""
        r = np.asarray(raw).reshape(-1).astype(np.int64, copy=False)
        if r.size and (r.min() < 0 or r.max() >= len(self.raw_to_train)):
            bad = int(r.min()) if r.min() < 0 else int(r.max())
            raise ValueError(
                f"{where + ': ' if where else ''}{self.raw_name} {bad} is outside the "
                f"{self.name} label map (0..{len(self.raw_to_train) - 1})"
            )
        return self.raw_to_train[r]

    def to_submission(self, train: np.ndarray, where: str = "") -> np.ndarray:
        """(N,) train indices 1..num_valid -> (N,) ids the official evaluator reads.

        0 (ignored) is refused: every point of a submission needs a class.
        """
        t = np.asarray(train).reshape(-1).astype(np.int64, copy=False)
        if t.size and (t.min() < 1 or t.max() > self.num_valid):
            raise ValueError(
                f"{where + ': ' if where else ''}predictions must be train indices "
                f"1..{self.num_valid} of {self.name}, found [{int(t.min())}, {int(t.max())}]"
            )
        return self.train_to_submission[t]


# --- nuScenes-lidarseg challenge ------------------------------------------------------------------
NUSCENES_16 = LabelSpace(
    name="nuscenes16",
    class_names=NUSC_16_NAMES,
    raw_to_train=NUSC_32_TO_16,
    train_to_submission=np.arange(len(NUSC_16_NAMES), dtype=np.uint8),
    extras_key="semantic16",
    raw_name="lidarseg index",
)

# --- SemanticKITTI (semantic-kitti-api config/semantic-kitti.yaml) ---------------------------------
KITTI_19_NAMES: tuple[str, ...] = (
    "unlabeled",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "bicyclist",
    "motorcyclist",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
)
#: learning_map: raw SemanticKITTI id -> train index (ids not listed -> 0)
KITTI_LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}  # fmt: skip
#: learning_map_inv: train index -> the original id written in prediction files
KITTI_LEARNING_MAP_INV: tuple[int, ...] = (
    0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81,
)  # fmt: skip
#: the api's lookup table has max_key + 100 = 359 entries; larger ids crash its evaluator
KITTI_API_LUT_SIZE = max(KITTI_LEARNING_MAP) + 100
_kitti_lut = np.zeros(1 << 16, np.uint8)  # every 16-bit id (readers); unlisted ids -> 0
_kitti_lut[list(KITTI_LEARNING_MAP)] = list(KITTI_LEARNING_MAP.values())

KITTI_19 = LabelSpace(
    name="kitti19",
    class_names=KITTI_19_NAMES,
    raw_to_train=_kitti_lut,
    train_to_submission=np.asarray(KITTI_LEARNING_MAP_INV, np.uint32),
    extras_key="semantic19",
    raw_name="SemanticKITTI id",
)

LABEL_SPACES: dict[str, LabelSpace] = {s.name: s for s in (NUSCENES_16, KITTI_19)}


def label_space(name: str) -> LabelSpace:
    """A label space by name (``nuscenes16``, ``kitti19``)."""
    try:
        return LABEL_SPACES[name]
    except KeyError:
        raise ValueError(
            f"unknown label space {name!r}; known: {', '.join(LABEL_SPACES)}"
        ) from None


def label_space_of(sequence: Sequence) -> LabelSpace:
    """The label space a sequence's reader exposes semantic labels in.

    Raises when the sequence has none (custom scan folders, in-memory sequences).
    """
    name = getattr(sequence, "label_space", None)
    if name is None:
        raise ValueError(
            f"sequence {sequence.name!r} ({type(sequence).__name__}) has no semantic label space "
            "(only the nuScenes and SemanticKITTI readers provide semantic labels)"
        )
    return label_space(name)


def common_label_space(sequences: list[Sequence]) -> LabelSpace:
    """The one label space all ``sequences`` share (an error when they mix spaces or have none)."""
    spaces = {label_space_of(s).name for s in sequences}
    if len(spaces) != 1:
        raise ValueError(
            f"the sequences mix label spaces: {', '.join(sorted(spaces))}"
            if spaces
            else "no sequences to take a label space from"
        )
    return label_space(spaces.pop())


def semseg_labels(scan: Scan, space: LabelSpace) -> np.ndarray | None:
    """(N,) uint8 train indices of ``scan`` in ``space`` (0 ignored), or None when unlabelled."""
    labels = scan.extras.get(space.extras_key)
    if labels is None:
        return None
    if len(labels) != len(scan):
        raise ValueError(
            f"{scan.name or 'scan'}: {len(labels)} {space.name} labels but {len(scan)} points"
        )
    return labels
