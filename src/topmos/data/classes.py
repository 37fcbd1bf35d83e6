"""The semantic classes topmos uses internally and their mappings to the datasets' label spaces.

topmos keeps one small internal taxonomy (``Cls``) for the synthetic world and for class-group
statistics. Readers map dataset ids onto it; writers map it back onto SemanticKITTI ids and the
nuScenes-lidarseg 32-class index space, so a synthetic dataset on disk looks like the real one.

Class groups (paper, appendix): ``vehicle``, ``cycle``, ``human`` with speed thresholds
(static below / moving above, m/s): human 0.375 / 0.6, cycle 0.375 / 1.0, vehicle 0.5 / 1.0.
Speeds in between are ambiguous and labelled unknown (ignored).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

#: MOS label values used everywhere in topmos.
MOS_STATIC = 0
MOS_MOVING = 1
MOS_UNKNOWN = -1


class Cls(IntEnum):
    """topmos internal semantic classes."""

    UNLABELED = 0
    ROAD = 1
    SIDEWALK = 2
    TERRAIN = 3
    BUILDING = 4
    POLE = 5
    VEGETATION = 6
    TRUNK = 7
    FENCE = 8
    CAR = 9
    TRUCK = 10
    CYCLIST = 11  # bicycle with rider (a rider-less bicycle is CYCLE_PARKED)
    PEDESTRIAN = 12
    EGO = 13  # the ego vehicle's own body
    CYCLE_PARKED = 14
    OTHER_MOVABLE = 15  # barriers, cones, debris


CLASS_NAMES: dict[int, str] = {int(c): c.name.lower() for c in Cls}

#: class group of each internal class (None: not a movable object)
CLASS_GROUP: dict[int, str | None] = {int(c): None for c in Cls}
CLASS_GROUP.update(
    {
        Cls.CAR: "vehicle",
        Cls.TRUCK: "vehicle",
        Cls.CYCLIST: "cycle",
        Cls.CYCLE_PARKED: "cycle",
        Cls.PEDESTRIAN: "human",
        Cls.OTHER_MOVABLE: "human",  # paper: other movable objects use the human thresholds
    }
)

GROUPS: tuple[str, ...] = ("vehicle", "cycle", "human")

#: (static_below, moving_above) in m/s per class group
SPEED_THRESHOLDS: dict[str, tuple[float, float]] = {
    "human": (0.375, 0.6),
    "cycle": (0.375, 1.0),
    "vehicle": (0.5, 1.0),
}
#: ego vehicle points: static below 0.5, moving above 1.0 m/s (the vehicle thresholds)
EGO_THRESHOLDS: tuple[float, float] = (0.5, 1.0)


def mos_state_from_speed(speed: np.ndarray | float, group: str) -> np.ndarray:
    """MOS state (0 static, 1 moving, -1 unknown) of objects of one class group from their speed.

    speed: (M,) m/s. Static iff speed < static_below, moving iff speed > moving_above.
    """
    lo, hi = SPEED_THRESHOLDS[group]
    s = np.asarray(speed, dtype=np.float64)
    out = np.full(s.shape, MOS_UNKNOWN, dtype=np.int8)
    out[s < lo] = MOS_STATIC
    out[s > hi] = MOS_MOVING
    return out


# --- SemanticKITTI ------------------------------------------------------------------------------
#: internal class -> SemanticKITTI static id
KITTI_ID: dict[int, int] = {
    Cls.UNLABELED: 0,
    Cls.ROAD: 40,
    Cls.SIDEWALK: 48,
    Cls.TERRAIN: 72,
    Cls.BUILDING: 50,
    Cls.POLE: 80,
    Cls.VEGETATION: 70,
    Cls.TRUNK: 71,
    Cls.FENCE: 51,
    Cls.CAR: 10,
    Cls.TRUCK: 18,
    Cls.CYCLIST: 31,
    Cls.PEDESTRIAN: 30,
    Cls.EGO: 0,  # SemanticKITTI has no ego class; such points are unlabeled
    Cls.CYCLE_PARKED: 11,
    Cls.OTHER_MOVABLE: 99,
}
#: internal class -> SemanticKITTI moving id (only classes that have one)
KITTI_MOVING_ID: dict[int, int] = {
    Cls.CAR: 252,
    Cls.CYCLIST: 253,
    Cls.PEDESTRIAN: 254,
    Cls.TRUCK: 258,
}
#: SemanticKITTI id -> internal class (moving ids map to their static class)
KITTI_TO_CLS: dict[int, int] = {
    0: Cls.UNLABELED,
    1: Cls.UNLABELED,
    10: Cls.CAR,
    11: Cls.CYCLE_PARKED,
    13: Cls.TRUCK,
    15: Cls.CYCLIST,
    16: Cls.TRUCK,
    18: Cls.TRUCK,
    20: Cls.TRUCK,
    30: Cls.PEDESTRIAN,
    31: Cls.CYCLIST,
    32: Cls.CYCLIST,
    40: Cls.ROAD,
    44: Cls.ROAD,
    48: Cls.SIDEWALK,
    49: Cls.TERRAIN,
    50: Cls.BUILDING,
    51: Cls.FENCE,
    52: Cls.BUILDING,
    60: Cls.ROAD,
    70: Cls.VEGETATION,
    71: Cls.TRUNK,
    72: Cls.TERRAIN,
    80: Cls.POLE,
    81: Cls.POLE,
    99: Cls.OTHER_MOVABLE,
    252: Cls.CAR,
    253: Cls.CYCLIST,
    254: Cls.PEDESTRIAN,
    255: Cls.CYCLIST,
    256: Cls.TRUCK,
    257: Cls.TRUCK,
    258: Cls.TRUCK,
    259: Cls.TRUCK,
}

# --- nuScenes-lidarseg (32-class index space, alphabetical category index) ----------------------
NUSC_LIDARSEG_NAMES: tuple[str, ...] = (
    "noise",
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
    "flat.driveable_surface",
    "flat.other",
    "flat.sidewalk",
    "flat.terrain",
    "static.manmade",
    "static.other",
    "static.vegetation",
    "vehicle.ego",
)
NUSC_EGO_INDEX = 31

#: internal class -> nuScenes lidarseg index
NUSC_INDEX: dict[int, int] = {
    Cls.UNLABELED: 0,
    Cls.ROAD: 24,
    Cls.SIDEWALK: 26,
    Cls.TERRAIN: 27,
    Cls.BUILDING: 28,
    Cls.POLE: 28,
    Cls.VEGETATION: 30,
    Cls.TRUNK: 30,
    Cls.FENCE: 28,
    Cls.CAR: 17,
    Cls.TRUCK: 23,
    Cls.CYCLIST: 14,
    Cls.PEDESTRIAN: 2,
    Cls.EGO: 31,
    Cls.CYCLE_PARKED: 14,
    Cls.OTHER_MOVABLE: 9,
}


#: nuScenes category name -> class group (None: not an object class with a MOS state)
def nusc_category_group(name: str) -> str | None:
    """Class group of a nuScenes category name (``vehicle.bicycle`` -> ``cycle``)."""
    if name in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle"
    if name.startswith("vehicle.") and name != "vehicle.ego":
        return "vehicle"
    if name.startswith("human.") or name.startswith("movable_object.") or name == "animal":
        return "human"
    return None


#: nuScenes lidarseg 32 -> 16 challenge classes (0 = ignore)
NUSC_32_TO_16: np.ndarray = np.zeros(32, dtype=np.uint8)
for _i, _j in {
    9: 1,
    14: 2,
    15: 3,
    16: 3,
    17: 4,
    18: 5,
    21: 6,
    2: 7,
    3: 7,
    4: 7,
    6: 7,
    12: 8,
    22: 9,
    23: 10,
    24: 11,
    25: 12,
    26: 13,
    27: 14,
    28: 15,
    30: 16,
}.items():
    NUSC_32_TO_16[_i] = _j
NUSC_16_NAMES: tuple[str, ...] = (
    "ignore",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
)
