"""Dataset readers: SemanticKITTI, nuScenes (through the official devkit) and custom scan folders.

Every reader returns a :class:`Dataset` whose sequences are :class:`topmos.data.scan.Sequence`
objects with lazy ``load(i)``; ``timestamps()`` and ``poses()`` never read point files. Use
:func:`topmos.data.registry.open_dataset` rather than the reader classes directly.

Shared helpers here: the error type every reader raises (:class:`DatasetError`, the message always
names the file and what is wrong), and the NaN/inf filter all point loaders apply.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from topmos.data.scan import Sequence
from topmos.errors import UserError


class DatasetError(UserError):
    """A dataset file or folder is missing or malformed; the message names the path."""


class NonFinitePointsWarning(UserWarning):
    """Points with NaN/inf coordinates were dropped while reading a scan."""


def finite_mask(points: np.ndarray, path: Path | str) -> np.ndarray | None:
    """(N,) bool mask of finite rows of ``points`` (N, C), or None when all rows are finite.

    Warns (naming the file and the count) when rows are dropped, so nothing is silently lost.
    """
    ok = np.isfinite(points).all(axis=1)
    if ok.all():
        return None
    bad = int((~ok).sum())
    warnings.warn(
        f"{path}: dropped {bad} of {len(points)} points with NaN/inf coordinates",
        NonFinitePointsWarning,
        stacklevel=3,
    )
    return ok


def check_not_empty(n_points: int, path: Path | str) -> None:
    if n_points == 0:
        raise DatasetError(f"{path}: the scan has no points (empty file or all points invalid)")


class Dataset(ABC):
    """A dataset on disk: named sequences and named splits.

    kind: the registry name (``kitti``, ``nuscenes``, ``custom``).
    root: the dataset folder.
    """

    kind: str = ""

    def __init__(self, root: Path | str):
        self.root = Path(root)

    @abstractmethod
    def sequence_names(self) -> list[str]:
        """All sequence names present on disk, in order."""

    @abstractmethod
    def split_names(self) -> list[str]:
        """Names accepted by :meth:`sequences` (``split``)."""

    @abstractmethod
    def split_sequence_names(self, split: str) -> list[str]:
        """Names of the sequences of ``split`` that exist on disk."""

    @abstractmethod
    def sequence(self, name: str) -> Sequence:
        """One sequence by name; raises :class:`DatasetError` for an unknown name."""

    def sequences(self, split: str | None = None) -> list[Sequence]:
        """The sequences of ``split`` (all sequences when None), in order."""
        if split is None:
            names = self.sequence_names()
        else:
            if split not in self.split_names():
                raise DatasetError(
                    f"{self.root}: unknown split {split!r}; known splits: "
                    + ", ".join(self.split_names())
                )
            names = self.split_sequence_names(split)
        return [self.sequence(n) for n in names]

    def _unknown_sequence(self, name: str) -> DatasetError:
        have = self.sequence_names()
        shown = ", ".join(have[:20]) + (" ..." if len(have) > 20 else "")
        return DatasetError(
            f"{self.root}: unknown sequence {name!r} ({self.kind}); available: {shown or 'none'}"
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, sequences={len(self.sequence_names())})"


__all__ = [
    "Dataset",
    "DatasetError",
    "NonFinitePointsWarning",
    "check_not_empty",
    "finite_mask",
]
