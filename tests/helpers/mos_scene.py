"""Tiny labelled MOS sequences for the fine-tuning and evaluation tests (no simulator needed).

World: a flat ground (z = 0), two static walls and parked boxes, and cars that drive along +x at
``car_speed`` m per scan on the lanes y = +-4 m. The ego sensor (1.8 m up) drives along +x at 1 m
per scan. Points are sampled uniformly on the visible surfaces (no ray casting: the tests need
labels, not realism). Labels: car points moving (1), everything else static (0), a random 3 %
unknown (-1); a few returns within 1.5 m of the sensor are ego points (labelled moving, as the
nuScenes ego returns). Each scan carries the moving cars' boxes in its sensor frame.
"""

from __future__ import annotations

import numpy as np

from topmos.config import FinetuneConfig, build
from topmos.data.classes import Cls
from topmos.data.scan import Boxes, InMemorySequence, Scan


def _box_surface(rng: np.random.Generator, center, size, n: int) -> np.ndarray:
    """(n, 3) points uniformly on the 4 sides and the top of an axis-aligned box."""
    c, s = np.asarray(center, float), np.asarray(size, float)
    face = rng.integers(0, 5, n)
    u = rng.uniform(-0.5, 0.5, (n, 3))
    p = u * s
    p[face == 0, 0] = s[0] / 2
    p[face == 1, 0] = -s[0] / 2
    p[face == 2, 1] = s[1] / 2
    p[face == 3, 1] = -s[1] / 2
    p[face == 4, 2] = s[2] / 2
    return p + c


def make_sequence(
    n_scans: int = 10,
    seed: int = 0,
    name: str = "seq",
    n_cars: int = 2,
    car_speed: float = 3.0,
    ground_points: int = 900,
    car_points: int = 120,
) -> InMemorySequence:
    rng = np.random.default_rng(seed)
    car_size = np.array([4.0, 1.8, 1.5])
    car_x0 = rng.uniform(-10.0, 10.0, n_cars)
    car_y = np.where(np.arange(n_cars) % 2 == 0, 4.0, -4.0)
    car_dir = np.where(car_y > 0, 1.0, -1.0)
    parked = [(rng.uniform(-15, 25), s * 8.0, 0.75) for s in (1, -1) for _ in range(2)]
    scans = []
    for t in range(n_scans):
        ego = np.array([float(t), 0.0, 1.8])
        parts: list[tuple[np.ndarray, int, Cls, int]] = []
        centers = []

        def add(p: np.ndarray, label: int, cls: Cls, instance: int = 0, out=parts) -> None:
            out.append((p, label, cls, instance))

        g = np.c_[rng.uniform(-20, 20, (ground_points, 2)) + ego[:2], np.zeros(ground_points)]
        add(g, 0, Cls.ROAD)
        for side in (1, -1):  # walls at y = +-11
            add(
                _box_surface(rng, (ego[0], side * 11.0, 2.0), (40.0, 0.3, 4.0), 300),
                0,
                Cls.BUILDING,
            )
        for j, c in enumerate(parked):
            add(_box_surface(rng, c, car_size, 80), 0, Cls.CAR, 100 + j)
        for k in range(n_cars):
            c = np.array([car_x0[k] + car_dir[k] * car_speed * t, car_y[k], 0.75])
            centers.append(c)
            add(_box_surface(rng, c, car_size, car_points), 1, Cls.CAR, 1 + k)
        add(ego + rng.uniform(-1.0, 1.0, (20, 3)) * np.array([1.2, 0.6, 0.2]), 1, Cls.EGO)
        world = np.concatenate([p for p, *_ in parts])
        mos = np.concatenate([np.full(len(p), lab, np.int8) for p, lab, _, _ in parts])
        sem = np.concatenate([np.full(len(p), int(c), np.int16) for p, _, c, _ in parts])
        inst = np.concatenate([np.full(len(p), i, np.int32) for p, _, _, i in parts])
        ego_mask = np.zeros(len(world), bool)
        ego_mask[-20:] = True
        unknown = rng.random(len(world)) < 0.03
        mos[unknown & ~ego_mask] = -1
        pose = np.eye(4)
        pose[:3, 3] = ego
        pts = (world - ego).astype(np.float32)  # sensor frame (no rotation)
        boxes = Boxes(
            center=np.asarray(centers) - ego,
            size=np.tile(car_size, (n_cars, 1)),
            yaw=np.zeros(n_cars),
            velocity=np.c_[car_dir * car_speed * 2.0, np.zeros(n_cars), np.zeros(n_cars)],
            cls=np.full(n_cars, int(Cls.CAR), np.int16),
            instance=np.arange(1, n_cars + 1, dtype=np.int32),
            moving=np.ones(n_cars, np.int8),
        )
        scans.append(
            Scan(
                points=pts,
                intensity=np.zeros(len(pts), np.float32),
                timestamp=0.5 * t,
                pose=pose,
                semantic=sem,
                instance=inst,
                mos=mos,
                ego_mask=ego_mask,
                boxes=boxes,
                name=f"{name}/{t:06d}",
            )
        )
    return InMemorySequence(scans, name=name)


def small_config(*extra: str) -> FinetuneConfig:
    """A tiny, single-threaded ``cpu-small`` fine-tuning config for the hand-built scenes."""
    return build(
        "finetune",
        "cpu-small",
        overrides=[
            "model.voxel_size=0.2",
            "data.window.n_input=3",
            "data.window.crop=null",
            "train.batch_size=2",
            "train.num_workers=0",
            "train.progress_bar=false",
            "train.cpu_threads=1",
            *extra,
        ],
    )
