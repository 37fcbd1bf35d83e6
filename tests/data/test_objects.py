"""Ground-truth moving objects of a scan (boxes or instance ids), as the object metrics count them."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.data.classes import Cls
from topmos.data.objects import object_groups_from_classes, object_index_from_scan
from topmos.data.scan import Boxes, Scan
from topmos.evaluation.metrics import MOSMetrics


def _boxes():
    return Boxes(
        center=np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-10.0, 0.0, 0.0]]),
        size=np.array([[4.0, 2.0, 2.0], [1.0, 1.0, 2.0], [4.0, 2.0, 2.0]]),
        yaw=np.zeros(3),
        velocity=np.zeros((3, 3)),
        cls=np.array([Cls.CAR, Cls.PEDESTRIAN, Cls.CAR], np.int16),
        instance=np.array([7, 8, 9], np.int32),
        moving=np.array([1, 1, 0], np.int8),  # box 2 is a parked car
    )


def test_object_index_from_boxes():
    pts = np.array(
        [
            [10.0, 0.0, 0.0],  # in moving car, moving  -> 0
            [11.0, 0.5, 0.5],  # in moving car, moving  -> 0
            [10.5, 0.0, -0.9],  # in moving car, labelled static (ground) -> -1
            [9.5, 0.0, 0.0],  # in moving car, ego (contrived) -> -1
            [0.0, 10.0, 0.0],  # in pedestrian, moving -> 1
            [0.0, 10.2, 0.3],  # in pedestrian, unknown -> -1
            [-10.0, 0.0, 0.0],  # in parked car, labelled moving -> -1 (box not moving)
            [30.0, 0.0, 0.0],  # outside, moving -> -1
        ]
    )
    mos = np.array([1, 1, 0, 1, 1, -1, 1, 1], np.int8)
    ego = np.array([0, 0, 0, 1, 0, 0, 0, 0], bool)
    scan = Scan(pts, np.zeros(8), 0.0, np.eye(4), mos=mos, ego_mask=ego, boxes=_boxes())
    idx, groups = object_index_from_scan(scan)
    assert idx.tolist() == [0, 0, -1, -1, 1, -1, -1, -1]
    assert groups == {0: "vehicle", 1: "human"}
    # a margin makes a point just outside the pedestrian box count
    scan.points[7] = [0.0, 10.7, 0.0]
    assert object_index_from_scan(scan, margin=0.3)[0][7] == 1
    assert object_index_from_scan(scan)[0][7] == -1

    m = MOSMetrics()
    m.update_from_scan(scan, np.array([1, 0, 0, 1, 1, 1, 1, 1], bool))
    r = m.compute()
    assert r.num_objects == 2 and r.recall_obj == pytest.approx((0.5 + 1.0) / 2)


def test_object_index_from_instances_kitti_style():
    sem = np.array([Cls.CAR, Cls.CAR, Cls.PEDESTRIAN, Cls.PEDESTRIAN, Cls.ROAD, Cls.CAR], np.int16)
    inst = np.array([5, 5, 5, 6, 0, 9], np.int32)  # id 5 used by a car and a person
    mos = np.array([1, 1, 1, 1, 1, 0], np.int8)
    scan = Scan(np.zeros((6, 3)), np.zeros(6), 0.0, np.eye(4), sem, inst, mos, name="k")
    idx, groups = object_index_from_scan(scan)
    assert idx[0] == idx[1] and idx[0] != idx[2] and idx[2] != idx[3]
    assert idx[4] == -1 and idx[5] == -1  # no instance / not moving
    assert len(groups) == 3 and sorted(v for v in groups.values()) == ["human", "human", "vehicle"]
    assert groups[int(idx[0])] == "vehicle" and groups[int(idx[3])] == "human"
    with pytest.raises(ValueError, match="k: has no boxes"):
        object_index_from_scan(scan, source="boxes")
    bare = Scan(np.zeros((2, 3)), np.zeros(2), 0.0, np.eye(4), mos=np.ones(2, np.int8), name="b")
    with pytest.raises(ValueError, match="b: has neither boxes nor instance"):
        object_index_from_scan(bare)


def test_object_groups_from_classes():
    assert object_groups_from_classes({3: Cls.CYCLIST, 4: Cls.ROAD}) == {3: "cycle", 4: None}
    with pytest.raises(ValueError, match="not an internal class"):
        object_groups_from_classes({1: 999})
