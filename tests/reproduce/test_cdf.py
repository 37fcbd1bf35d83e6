"""The appendix CDF of moving objects and their points, on hand-built objects and scans."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.data.scan import Scan
from topmos.reproduce.cdf import ObjectCensus, point_share_of_smallest, size_cdf


def test_size_cdf_by_hand() -> None:
    sizes = np.array([1, 1, 2, 5, 10, 20, 100, 1])
    c = size_cdf(sizes)
    assert c.sizes.tolist() == [1, 2, 5, 10, 20, 100]
    assert c.num_objects == 8 and c.num_points == 140
    # objects with <= 19 points: 6 of 8, holding 1+1+1+2+5+10 = 20 of 140 points
    assert c.at_size(19) == (pytest.approx(6 / 8), pytest.approx(20 / 140))
    assert c.at_size(0) == (0.0, 0.0)
    assert c.at_size(1000) == (1.0, 1.0)
    assert c.object_share[-1] == 1.0 and c.point_share[-1] == 1.0
    # the smallest half (4 objects: 1, 1, 1, 2) hold 5 points
    assert point_share_of_smallest(sizes, 0.5) == pytest.approx(5 / 140)
    assert point_share_of_smallest(sizes, 1.0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=">= 1"):
        size_cdf(np.array([3, 0]))
    assert size_cdf(np.zeros(0)).num_objects == 0


def _scan(mos: list[int], instance: list[int], ego: list[bool]) -> Scan:
    n = len(mos)
    return Scan(
        points=np.arange(3 * n, dtype=np.float32).reshape(n, 3),
        intensity=np.zeros(n),
        timestamp=0.0,
        pose=np.eye(4),
        instance=np.array(instance, np.int32),
        mos=np.array(mos, np.int8),
        ego_mask=np.array(ego, bool),
    )


def test_census_counts_objects_as_recall_obj_does() -> None:
    # object 7: 3 moving points + 1 unknown; object 9: 2 moving points + 1 static; two moving ego
    # points (never part of an object); 3 static points
    scan = _scan(
        mos=[1, 1, 1, -1, 1, 1, 0, 1, 1, 0, 0, 0],
        instance=[7, 7, 7, 7, 9, 9, 9, 0, 0, 0, 0, 0],
        ego=[False] * 7 + [True, True] + [False] * 3,
    )
    # a second scan: one moving object of 1 point, nothing ego
    small = _scan(mos=[1, 0, 0], instance=[4, 0, 0], ego=[False, False, False])
    census = ObjectCensus()
    census.add(scan)
    census.add(small)
    census.add(Scan(np.zeros((2, 3)), np.zeros(2), 0.0, np.eye(4)))  # unlabelled: skipped
    assert sorted(census.object_sizes().tolist()) == [1, 2, 3]
    assert census.scans == 2
    assert census.moving_points == 8  # 5 object points + 2 ego + 1
    assert census.moving_ego_points == 2
    assert census.ego_share == pytest.approx(2 / 8)
    cdf = size_cdf(census.object_sizes())
    assert cdf.at_size(2) == (pytest.approx(2 / 3), pytest.approx(3 / 6))
