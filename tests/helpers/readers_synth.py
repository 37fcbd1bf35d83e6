"""Hand-built sequences for the reader/writer tests (independent of the simulator).

A straight road along world +x. The ego drives at ``ego_speed`` m/s; the sensor frame is LIDAR_TOP
style (x right, y forward) rotated from the ego's heading by -90 deg. Objects (boxes with known
speeds): a car driving at 6 m/s, a parked car, a pedestrian walking at 1.4 m/s, a hesitating
pedestrian at 0.5 m/s (inside the human band -> unknown), a parked bicycle. Each object returns a
small grid of points on its box faces; the ground returns a ring of points; a few ego points sit
just below the sensor.
"""

from __future__ import annotations

import numpy as np

from topmos.data.classes import MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, SPEED_THRESHOLDS, Cls
from topmos.data.scan import Boxes, InMemorySequence, Scan

MOUNT = np.array(
    [[0.0, 1.0, 0.0, 0.94], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.84], [0.0, 0.0, 0.0, 1.0]]
)  # ego <- lidar (x right, y forward)

#: (class, start world xy, velocity world xy, size l,w,h, group)
OBJECTS = [
    (Cls.CAR, (12.0, 3.5), (6.0, 0.0), (4.2, 1.8, 1.5), "vehicle"),
    (Cls.CAR, (20.0, -4.0), (0.0, 0.0), (4.0, 1.8, 1.5), "vehicle"),
    (Cls.PEDESTRIAN, (8.0, 6.0), (0.0, 1.4), (0.6, 0.6, 1.75), "human"),
    (Cls.PEDESTRIAN, (15.0, -6.0), (0.5, 0.0), (0.6, 0.6, 1.75), "human"),
    (Cls.CYCLE_PARKED, (25.0, 5.5), (0.0, 0.0), (1.8, 0.6, 1.1), "cycle"),
]


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _box_surface(size, n=6) -> np.ndarray:
    """Points on the 4 side faces of a box centred at 0 (its own frame), shrunk 2 % inside."""
    length, width, height = (0.98 * np.asarray(size)) / 2
    u = np.linspace(-1, 1, n)
    a, b = np.meshgrid(u, u)
    a, b = a.ravel(), b.ravel()
    faces = [
        np.stack([np.full_like(a, length), a * width, b * height], 1),
        np.stack([np.full_like(a, -length), a * width, b * height], 1),
        np.stack([a * length, np.full_like(a, width), b * height], 1),
        np.stack([a * length, np.full_like(a, -width), b * height], 1),
    ]
    return np.concatenate(faces)


def make_sequence(
    n_scans: int = 21,
    dt: float = 0.05,
    ego_speed: float = 5.0,
    keyframe_every: int = 10,
    seed: int = 0,
    name: str = "synthetic",
    shutter: float = 0.0,
) -> InMemorySequence:
    """shutter: sweep duration (s); > 0 displaces each object point along the object's velocity by
    a uniform time in [-shutter/2, shutter/2] (a rolling shutter), boxes stay at the scan time."""
    rng = np.random.default_rng(seed)
    scans = []
    ring = np.stack(
        [
            np.cos(th := np.linspace(0, 2 * np.pi, 180, endpoint=False)),
            np.sin(th),
        ],
        1,
    )
    for i in range(n_scans):
        t = i * dt
        ego = np.eye(4)
        ego[:3, 3] = [ego_speed * t, 0.0, 0.0]
        pose = ego @ MOUNT  # sensor -> world
        inv = np.linalg.inv(pose)
        pts, sem, inst, mos, ego_m = [], [], [], [], []
        # ground ring at 6..30 m around the ego (static road)
        for r in (6.0, 12.0, 24.0):
            g = np.zeros((len(ring), 3))
            g[:, :2] = ring * r + ego[:2, 3]
            g += rng.normal(0, 0.01, g.shape) * [1, 1, 0]
            pts.append(g)
            sem.append(np.full(len(g), Cls.ROAD))
            inst.append(np.zeros(len(g)))
            mos.append(np.zeros(len(g)))
            ego_m.append(np.zeros(len(g), bool))
        centers, sizes, yaws, vels, clss, insts, movs = [], [], [], [], [], [], []
        for k, (c, xy, v, size, group) in enumerate(OBJECTS):
            lo, hi = SPEED_THRESHOLDS[group]
            speed = float(np.hypot(*v))
            state = MOS_STATIC if speed < lo else MOS_MOVING if speed > hi else MOS_UNKNOWN
            yaw = float(np.arctan2(v[1], v[0])) if speed > 0 else 0.3
            center = np.array([xy[0] + v[0] * t, xy[1] + v[1] * t, size[2] / 2])
            p = _box_surface(size) @ _rz(yaw).T + center
            if shutter > 0:
                u = rng.uniform(-shutter / 2, shutter / 2, (len(p), 1))
                p = p + u * np.array([v[0], v[1], 0.0])
            pts.append(p)
            sem.append(np.full(len(p), c))
            inst.append(np.full(len(p), k + 1))
            mos.append(np.full(len(p), state))
            ego_m.append(np.zeros(len(p), bool))
            centers.append(center)
            sizes.append(size)
            yaws.append(yaw)
            vels.append([v[0], v[1], 0.0])
            clss.append(c)
            insts.append(k + 1)
            movs.append(state)
        # ego body points just below and in front of the sensor (ego frame)
        e = np.array([[1.5 + 0.2 * j, y, 1.5] for j in range(5) for y in (-0.5, 0.0, 0.5)])
        pts.append(e)
        sem.append(np.full(len(e), Cls.EGO))
        inst.append(np.zeros(len(e)))
        ego_state = MOS_MOVING if ego_speed > 1.0 else MOS_STATIC if ego_speed < 0.5 else -1
        mos.append(np.full(len(e), ego_state))
        ego_m.append(np.ones(len(e), bool))
        world = np.concatenate(pts[:-1])
        sensor_pts = np.concatenate(
            [world @ inv[:3, :3].T + inv[:3, 3], e @ MOUNT[:3, :3] - MOUNT[:3, 3] @ MOUNT[:3, :3]]
        )
        boxes_world = Boxes(
            center=np.array(centers),
            size=np.array(sizes, float),
            yaw=np.array(yaws),
            velocity=np.array(vels),
            cls=np.array(clss, np.int16),
            instance=np.array(insts, np.int32),
            moving=np.array(movs, np.int8),
        )
        n = len(sensor_pts)
        scans.append(
            Scan(
                points=sensor_pts,
                intensity=rng.uniform(0, 255, n).round(),
                timestamp=t,
                pose=pose,
                semantic=np.concatenate(sem).astype(np.int16),
                instance=np.concatenate(inst).astype(np.int32),
                mos=np.concatenate(mos).astype(np.int8),
                ego_mask=np.concatenate(ego_m),
                boxes=boxes_world.transformed(inv),
                name=f"{name}/{i}",
            )
        )
    seq = InMemorySequence(scans, name=name)
    seq.keyframe_every = keyframe_every
    return seq
