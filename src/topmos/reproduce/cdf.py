"""The appendix's cumulative distribution of moving objects and their points by object size.

An object is one ground-truth moving object in one scan, its size the number of its counted points
(moving, labelled, not ego: the points Recall_obj scores, ``docs/metrics.md``). Sorting the objects
by size, the two curves are the cumulative share of objects and the cumulative share of the
points they hold; the paper reads them at 19 points (75.22 % of the objects, 15.49 % of the
points on nuScenes) and at the smallest 90.06 % of the objects (37.02 % of the points). The ego
vehicle's share of all moving points is reported beside them (76.72 % on nuScenes). Numpy; the
objects of a scan are the evaluation's own (:class:`~topmos.evaluation.metrics.MOSMetrics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from topmos.data.classes import MOS_MOVING
from topmos.data.scan import Scan
from topmos.evaluation.metrics import MOSMetrics

#: the sizes and shares the paper reads off its figure (appendix C and Sec. 4)
PAPER_SIZE = 19
PAPER_OBJECT_SHARE_AT_SIZE = 0.7522
PAPER_POINT_SHARE_AT_SIZE = 0.1549
PAPER_SMALLEST_SHARE = 0.9006
PAPER_POINT_SHARE_OF_SMALLEST = 0.3702
PAPER_EGO_SHARE = 0.7672


@dataclass(frozen=True)
class SizeCDF:
    """(K,) distinct object sizes ascending; the share of objects and of points held by objects
    of at most that size."""

    sizes: np.ndarray
    object_share: np.ndarray
    point_share: np.ndarray
    num_objects: int
    num_points: int

    def at_size(self, max_points: int) -> tuple[float, float]:
        """(object share, point share) of the objects with at most ``max_points`` points."""
        i = int(np.searchsorted(self.sizes, max_points, side="right")) - 1
        if i < 0:
            return 0.0, 0.0
        return float(self.object_share[i]), float(self.point_share[i])

    def to_dict(self) -> dict[str, Any]:
        return {
            "sizes": self.sizes.tolist(),
            "object_share": self.object_share.tolist(),
            "point_share": self.point_share.tolist(),
            "num_objects": self.num_objects,
            "num_points": self.num_points,
        }


def size_cdf(object_sizes: np.ndarray) -> SizeCDF:
    """The cumulative distribution of objects of ``object_sizes`` (M,) points (sizes < 1 are an
    error: an object without a counted point is not an object)."""
    s = np.asarray(object_sizes, dtype=np.int64).ravel()
    if len(s) and s.min() < 1:
        raise ValueError(f"object sizes must be >= 1 point, found {int(s.min())}")
    if len(s) == 0:
        empty = np.zeros(0)
        return SizeCDF(np.zeros(0, np.int64), empty, empty, 0, 0)
    sizes, counts = np.unique(s, return_counts=True)
    objects = np.cumsum(counts)
    points = np.cumsum(sizes * counts)
    return SizeCDF(sizes, objects / len(s), points / points[-1], int(len(s)), int(points[-1]))


def point_share_of_smallest(object_sizes: np.ndarray, share: float) -> float:
    """The share of all points held by the smallest ``ceil(share * M)`` of the M objects."""
    s = np.sort(np.asarray(object_sizes, dtype=np.int64).ravel())
    if len(s) == 0:
        return math.nan
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share}")
    k = math.ceil(share * len(s) - 1e-9)
    return float(s[:k].sum() / s.sum())


def ego_share(moving_ego_points: int, moving_points: int) -> float:
    """The ego vehicle's share of all (labelled) moving points."""
    return moving_ego_points / moving_points if moving_points > 0 else math.nan


class ObjectCensus:
    """Object sizes and moving-point counts gathered over scans (:meth:`add`)."""

    def __init__(self) -> None:
        self.sizes: list[np.ndarray] = []
        self.moving_points = self.moving_ego_points = self.scans = 0

    def add(self, scan: Scan) -> None:
        """Count one labelled scan: its moving objects' sizes as Recall_obj counts them (moving,
        labelled, non-ego points of each ground-truth moving object) and its moving points."""
        if scan.mos is None:
            return
        m = MOSMetrics()
        m.update_from_scan(scan, np.zeros(len(scan), bool))
        self.sizes.append(m.objects()["points"])
        moving = scan.mos == MOS_MOVING
        self.moving_points += int(moving.sum())
        if scan.ego_mask is not None:
            self.moving_ego_points += int((moving & scan.ego_mask).sum())
        self.scans += 1

    def object_sizes(self) -> np.ndarray:
        return np.concatenate(self.sizes) if self.sizes else np.zeros(0, np.int64)

    @property
    def ego_share(self) -> float:
        return ego_share(self.moving_ego_points, self.moving_points)
