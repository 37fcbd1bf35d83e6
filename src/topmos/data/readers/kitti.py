"""SemanticKITTI / SemanticKITTI-MOS reader (standard odometry layout).

``root/sequences/XX/{velodyne/NNNNNN.bin, labels/NNNNNN.label, poses.txt, calib.txt, times.txt}``

* Points: float32 (N, 4) x, y, z, remission in the Velodyne frame (x forward, y left, z up).
* Poses: ``poses.txt`` holds camera poses ``P_i = T_world<-cam0(i)``; the LiDAR poses are
  ``inv(Tr) @ P_i @ Tr`` with ``Tr`` (LiDAR -> cam0) from ``calib.txt`` (no re-anchoring).
* Labels (LiDAR-MOS convention): semantic id = low 16 bits, instance = high 16 bits; ids 0
  (unlabeled) and 1 (outlier) -> MOS unknown (-1, ignored), 251-259 -> moving, all others -> static.
  Sequences without a ``labels`` folder (the test split 11-21) have no labels (``mos`` is None).
* Semantic segmentation: ``extras["semantic19"]``, the 19-class train index of the semantic-kitti-api
  learning map (:data:`topmos.data.label_spaces.KITTI_19`, 0 ignored); ``label_space`` ``kitti19``.
* SemanticKITTI has no ego class: ``ego_mask`` is all False.
* Split: standard MOS split by default (train 00-07, 09, 10 / val 08 / test 11-21), configurable;
  a split lists only the sequences that exist on disk.
"""

from __future__ import annotations

import warnings
from functools import cached_property
from pathlib import Path

import numpy as np

from topmos.config.window import EGO_BOXES
from topmos.data.classes import KITTI_TO_CLS, MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, Cls
from topmos.data.label_spaces import KITTI_19
from topmos.data.readers import Dataset, DatasetError, check_not_empty, finite_mask
from topmos.data.scan import Scan, Sequence

#: the SemanticKITTI-MOS split (semantic-kitti-mos.yaml, LiDAR-MOS, 4DMOS)
MOS_SPLIT: dict[str, list[int]] = {
    "train": [0, 1, 2, 3, 4, 5, 6, 7, 9, 10],
    "val": [8],
    "test": list(range(11, 22)),
}

KITTI_BEAM_DIVERGENCE = 0.002

# LUTs over the 16-bit semantic id space (ids outside the maps: static, class UNLABELED)
_MOS_LUT = np.full(1 << 16, MOS_STATIC, np.int8)
_MOS_LUT[[0, 1]] = MOS_UNKNOWN
_MOS_LUT[251:260] = MOS_MOVING
_CLS_LUT = np.full(1 << 16, int(Cls.UNLABELED), np.int16)
for _k, _c in KITTI_TO_CLS.items():
    _CLS_LUT[_k] = int(_c)


def read_kitti_bin(path: Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, remission of a KITTI ``.bin`` (finite rows only)."""
    cloud, ok = _read_kitti_bin_raw(Path(path))
    return cloud if ok is None else cloud[ok]


def _read_kitti_bin_raw(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """All rows (N, 4) of a ``.bin`` and the finite-row mask (None when all rows are finite)."""
    size = path.stat().st_size
    if size % 16:
        raise DatasetError(
            f"{path}: file size {size} bytes is not a multiple of 16 (4 float32 per point): "
            "truncated or not a KITTI scan"
        )
    cloud = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    ok = finite_mask(cloud[:, :3], path)
    check_not_empty(len(cloud) if ok is None else int(ok.sum()), path)
    return cloud, ok


def parse_kitti_matrix_file(path: Path) -> dict[str, np.ndarray]:
    """``KEY: 12 floats`` lines of a calib file -> {KEY: (4, 4)}; blank lines skipped."""
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            vals = [float(v) for v in rest.split()]
        except ValueError as exc:
            raise DatasetError(f"{path}:{lineno}: {key.strip()} is not numeric") from exc
        if len(vals) != 12:
            continue  # e.g. calib_time or other non-matrix entries
        T = np.eye(4)
        T[:3, :] = np.reshape(vals, (3, 4))
        out[key.strip()] = T
    return out


def parse_kitti_poses(path: Path) -> np.ndarray:
    """(S, 4, 4) poses from a KITTI poses file (12 floats = row-major 3x4 per line)."""
    path = Path(path)
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError as exc:
            raise DatasetError(f"{path}:{lineno}: pose line is not numeric") from exc
        if len(vals) != 12:
            raise DatasetError(f"{path}:{lineno}: expected 12 numbers per pose, got {len(vals)}")
        T = np.eye(4)
        T[:3, :] = np.reshape(vals, (3, 4))
        rows.append(T)
    if not rows:
        return np.zeros((0, 4, 4))
    return np.stack(rows)


def decode_kitti_labels(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint32 labels (N,) -> (semantic Cls int16, instance int32, mos int8)."""
    sem_id = raw & 0xFFFF
    inst = (raw >> 16).astype(np.int32)
    return _CLS_LUT[sem_id], inst, _MOS_LUT[sem_id]


class KittiSequence(Sequence):
    """One SemanticKITTI sequence folder (``sequences/XX``)."""

    label_space = KITTI_19.name

    def __init__(self, folder: Path, beam_divergence: float = KITTI_BEAM_DIVERGENCE):
        self.folder = Path(folder)
        self.name = self.folder.name
        self.beam_divergence = beam_divergence
        self.ego_box = EGO_BOXES["kitti"]
        vel = self.folder / "velodyne"
        if not vel.is_dir():
            raise DatasetError(f"{vel}: missing velodyne folder")
        self.scan_files = sorted(vel.glob("*.bin"))
        if not self.scan_files:
            raise DatasetError(f"{vel}: no .bin scans")
        lab = self.folder / "labels"
        self.label_files: list[Path] | None = None
        if lab.is_dir():
            files = sorted(lab.glob("*.label"))
            by_stem = {f.stem: f for f in files}
            missing = [f.name for f in self.scan_files if f.stem not in by_stem]
            if missing:
                raise DatasetError(
                    f"{lab}: no label file for {len(missing)} scans (first: {missing[0]})"
                )
            self.label_files = [by_stem[f.stem] for f in self.scan_files]

    def __len__(self) -> int:
        return len(self.scan_files)

    @cached_property
    def calib_tr(self) -> np.ndarray:
        """(4, 4) LiDAR -> cam0 from ``calib.txt``."""
        path = self.folder / "calib.txt"
        if not path.is_file():
            raise DatasetError(f"{path}: calib file missing (needed to convert poses.txt)")
        mats = parse_kitti_matrix_file(path)
        if "Tr" not in mats:
            raise DatasetError(f"{path}: no 'Tr:' line (LiDAR -> camera, 12 numbers)")
        return mats["Tr"]

    @cached_property
    def _poses(self) -> np.ndarray:
        path = self.folder / "poses.txt"
        if not path.is_file():
            raise DatasetError(f"{path}: poses file missing (one 3x4 camera pose per scan)")
        cam = parse_kitti_poses(path)
        if len(cam) != len(self):
            raise DatasetError(f"{path}: {len(cam)} pose lines but {len(self)} scans in velodyne/")
        Tr = self.calib_tr
        return np.linalg.inv(Tr) @ cam @ Tr

    @cached_property
    def _times(self) -> np.ndarray:
        path = self.folder / "times.txt"
        if not path.is_file():
            warnings.warn(f"{path}: missing, assuming 10 Hz scans", stacklevel=2)
            return np.arange(len(self)) * 0.1
        try:
            t = np.array([float(v) for v in path.read_text().split()])
        except ValueError as exc:
            raise DatasetError(f"{path}: times are not numeric") from exc
        if len(t) != len(self):
            raise DatasetError(f"{path}: {len(t)} times but {len(self)} scans in velodyne/")
        return t

    def poses(self) -> np.ndarray:
        return self._poses.copy()

    def timestamps(self) -> np.ndarray:
        return self._times.copy()

    def load(self, index: int) -> Scan:
        path = self.scan_files[index]
        cloud, ok = _read_kitti_bin_raw(path)
        semantic = instance = mos = None
        extras: dict[str, np.ndarray] = {}
        if self.label_files is not None:
            lpath = self.label_files[index]
            size = lpath.stat().st_size
            if size % 4 or size // 4 != len(cloud):
                raise DatasetError(
                    f"{lpath}: {size / 4:g} labels but {path.name} has {len(cloud)} points"
                )
            raw = np.fromfile(lpath, dtype="<u4")
            raw = raw if ok is None else raw[ok]
            semantic, instance, mos = decode_kitti_labels(raw)
            extras[KITTI_19.extras_key] = KITTI_19.raw_to_train[raw & 0xFFFF]
        if ok is not None:
            cloud = cloud[ok]
        return Scan(
            points=cloud[:, :3],
            intensity=cloud[:, 3],
            timestamp=float(self._times[index]),
            pose=self._poses[index],
            semantic=semantic,
            instance=instance,
            mos=mos,
            ego_mask=np.zeros(len(cloud), bool),
            name=str(path),
            extras=extras,
        )


class KittiDataset(Dataset):
    """A SemanticKITTI root (the folder that holds ``sequences/``).

    splits: {split name: [sequence numbers]}; default :data:`MOS_SPLIT`.
    """

    kind = "kitti"

    def __init__(
        self,
        root: Path | str,
        splits: dict[str, list[int]] | None = None,
        beam_divergence: float = KITTI_BEAM_DIVERGENCE,
    ):
        super().__init__(root)
        seq_dir = self.root / "sequences"
        if not seq_dir.is_dir():
            raise DatasetError(f"{self.root}: no 'sequences' folder (SemanticKITTI layout)")
        self.splits = {k: list(v) for k, v in (splits or MOS_SPLIT).items()}
        self.beam_divergence = beam_divergence
        self._names = sorted(
            p.name for p in seq_dir.iterdir() if p.is_dir() and (p / "velodyne").is_dir()
        )

    def sequence_names(self) -> list[str]:
        return list(self._names)

    def split_names(self) -> list[str]:
        return list(self.splits)

    def split_sequence_names(self, split: str) -> list[str]:
        wanted = {f"{int(s):02d}" for s in self.splits[split]}
        return [n for n in self._names if n in wanted]

    def sequence(self, name: str) -> KittiSequence:
        key = str(name)
        if key.isdigit():
            key = f"{int(key):02d}"
        if key not in self._names:
            raise self._unknown_sequence(str(name))
        return KittiSequence(self.root / "sequences" / key, self.beam_divergence)
