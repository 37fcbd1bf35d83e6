"""The dataset registry: one entry per on-disk format, and auto-detection from a folder.

``open_dataset(path)`` looks at the folder and picks the reader whose ``detect`` accepts it
(checked in the order of :data:`READERS`), or uses ``kind`` when given. Adding a dataset is one
entry in :data:`READERS`: a detection function and a factory taking ``(root, **options)`` (a
reader module imports optional heavy libraries, e.g. the nuScenes devkit, only when opened).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from topmos.config import DataSettings
from topmos.data.readers import Dataset, DatasetError
from topmos.data.readers.custom import CustomDataset, find_scan_folders
from topmos.data.readers.kitti import KittiDataset
from topmos.data.readers.nuscenes import NuScenesDataset
from topmos.data.scan import Sequence


@dataclass(frozen=True)
class ReaderEntry:
    """detect(root) -> bool; open(root, **options) -> Dataset; describe: what it expects."""

    detect: Callable[[Path], bool]
    open: Callable[..., Dataset]
    describe: str


def _detect_kitti(root: Path) -> bool:
    seq = root / "sequences"
    return seq.is_dir() and any((p / "velodyne").is_dir() for p in seq.iterdir())


def _detect_nuscenes(root: Path) -> bool:
    versions = [p for p in root.glob("v1.0-*") if p.is_dir()]
    return bool(versions) or ((root / "samples").is_dir() and (root / "sweeps").is_dir())


def _detect_custom(root: Path) -> bool:
    return bool(find_scan_folders(root))


#: name -> reader; order = detection priority
READERS: dict[str, ReaderEntry] = {
    "kitti": ReaderEntry(_detect_kitti, KittiDataset, "sequences/XX/velodyne/*.bin"),
    "nuscenes": ReaderEntry(
        _detect_nuscenes, NuScenesDataset, "v1.0-*/ tables (+ samples/, sweeps/)"
    ),
    "custom": ReaderEntry(
        _detect_custom, CustomDataset, "scan files (.bin/.pcd/.ply/.npy) directly or in subfolders"
    ),
}


def detect_kind(path: Path | str) -> str:
    """The registry name of the dataset in ``path``; raises DatasetError if none matches."""
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root}: no such folder")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder (give the dataset's root folder)")
    for name, entry in READERS.items():
        if entry.detect(root):
            return name
    expected = "; ".join(f"{k}: {e.describe}" for k, e in READERS.items())
    raise DatasetError(f"{root}: not a recognised dataset folder (looked for {expected})")


def open_dataset(path: Path | str, kind: str | None = None, **options: Any) -> Dataset:
    """Open the dataset in ``path`` (auto-detected unless ``kind`` is given).

    options go to the reader: kitti ``splits``, ``beam_divergence``; nuscenes ``version``,
    ``label_cache``, ``beam_divergence``, ``verbose``; custom ``poses``, ``beam_divergence``,
    ``scan_period``, ``ego_box``, ``point_layout``. Raises :class:`~topmos.data.readers.DatasetError` naming the folder.
    """
    root = Path(path)
    if kind is None:
        kind = detect_kind(root)
    if kind not in READERS:
        raise DatasetError(f"{root}: unknown dataset kind {kind!r}; known: {', '.join(READERS)}")
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder")
    factory = READERS[kind].open
    accepted = [n for n in inspect.signature(factory).parameters if n != "root"]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise DatasetError(
            f"{root}: unknown option(s) {', '.join(unknown)} for the {kind} reader; it takes "
            f"{', '.join(accepted) or 'none'}"
        )
    return factory(root, **options)


def open_sequences(path: Path | str, data: DataSettings) -> list[Sequence]:
    """The sequences of ``data.split`` (and ``data.sequences``) of the dataset at ``path``,
    opened with ``data.kind`` and ``data.options``; DatasetError if none."""
    ds = open_dataset(path, kind=data.kind, **data.options)
    seqs = ds.sequences(data.split)
    if data.sequences is not None:
        by_name = {s.name: s for s in seqs}
        missing = [n for n in data.sequences if n not in by_name]
        if missing:
            raise DatasetError(
                f"{path}: sequences {missing} not in split {data.split!r}; "
                f"available: {sorted(by_name)}"
            )
        seqs = [by_name[n] for n in data.sequences]
    if not seqs:
        raise DatasetError(f"{path}: split {data.split!r} has no sequences")
    return seqs
