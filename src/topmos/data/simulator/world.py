"""The procedural street: static structure (buildings, poles, trees, fences, hedges) and the
ground height field, generated from a :class:`WorldConfig` and a seeded generator.

World frame: x along the street (the ego drives towards +x), y to the left, z up. Ground height
is ``slope * x`` on the road and ``slope * x + curb_height`` beyond the curbs (|y| > road half
width), except across cross streets where the road level continues.

Cross section (one side, |y| growing): traffic lanes, bike lane, parking strip, curb, sidewalk,
building frontage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import model_validator

from topmos.config import Config
from topmos.data.classes import Cls


class WorldConfig(Config):
    """Seed-independent knobs of the synthetic street. Densities are counts per 100 m of street
    (both sides together); ranges are (min, max) drawn uniformly per sequence/object."""

    # --- street layout ---
    lanes_per_direction: int = 2
    lane_width: float = 3.5
    bike_lane_width: float = 1.5
    parking_width: float = 2.2
    sidewalk_width: float = 4.0
    curb_height: float = 0.15
    #: longitudinal slope (dz/dx), drawn in [-max_slope, max_slope] per sequence
    max_slope: float = 0.03
    cross_street_spacing: float = 110.0
    cross_street_width: float = 14.0
    # --- static structure ---
    building_length: tuple[float, float] = (8.0, 30.0)
    building_height: tuple[float, float] = (5.0, 22.0)
    building_setback: tuple[float, float] = (0.0, 3.0)
    building_gap_probability: float = 0.35
    poles_per_100m: float = 6.0
    trees_per_100m: float = 8.0
    #: share of beams that pass through tree crowns and hedges
    vegetation_porosity: float = 0.3
    # --- agents (per 100 m) ---
    parked_vehicles_per_100m: float = 9.0
    truck_fraction: float = 0.15
    moving_vehicles_per_100m: float = 5.0
    hesitating_vehicles_per_100m: float = 0.6
    turning_fraction: float = 0.3
    lane_stop_probability: float = 0.4
    moving_cyclists_per_100m: float = 2.0
    hesitating_cyclists_per_100m: float = 0.8
    parked_bicycles_per_100m: float = 2.0
    walking_pedestrians_per_100m: float = 7.0
    hesitating_pedestrians_per_100m: float = 2.0
    standing_pedestrians_per_100m: float = 4.0
    crossing_fraction: float = 0.2
    cones_per_100m: float = 1.0
    # --- ego vehicle ---
    ego_speed: tuple[float, float] = (4.0, 10.0)
    ego_stop_probability: float = 0.4
    ego_stop_duration: tuple[float, float] = (1.5, 5.0)

    @model_validator(mode="after")
    def _check(self) -> WorldConfig:
        for name, v in self:
            if isinstance(v, tuple) and (v[0] > v[1] or v[0] < 0):
                raise ValueError(f"{name}: need 0 <= min <= max, got {v}")
            if isinstance(v, float) and v < 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        for name in (
            "building_gap_probability",
            "turning_fraction",
            "lane_stop_probability",
            "crossing_fraction",
            "ego_stop_probability",
            "truck_fraction",
            "vegetation_porosity",
        ):
            if getattr(self, name) > 1:
                raise ValueError(f"{name} is a probability, got {getattr(self, name)}")
        if self.lanes_per_direction < 1:
            raise ValueError("lanes_per_direction must be >= 1")
        return self

    # derived cross-section positions (|y| of each zone)
    @property
    def lanes_half_width(self) -> float:
        return self.lanes_per_direction * self.lane_width

    @property
    def bike_lane_y(self) -> float:
        return self.lanes_half_width + self.bike_lane_width / 2

    @property
    def parking_y(self) -> float:
        return self.lanes_half_width + self.bike_lane_width + self.parking_width / 2

    @property
    def road_half_width(self) -> float:
        return self.lanes_half_width + self.bike_lane_width + self.parking_width

    @property
    def frontage_y(self) -> float:
        return self.road_half_width + self.sidewalk_width


#: diffuse reflectivity (0..1) drawn per primitive: class -> (min, max)
REFLECTIVITY: dict[int, tuple[float, float]] = {
    Cls.ROAD: (0.06, 0.12),
    Cls.SIDEWALK: (0.18, 0.28),
    Cls.TERRAIN: (0.25, 0.4),
    Cls.BUILDING: (0.15, 0.6),
    Cls.POLE: (0.35, 0.7),
    Cls.VEGETATION: (0.3, 0.5),
    Cls.TRUNK: (0.15, 0.3),
    Cls.FENCE: (0.2, 0.5),
    Cls.CAR: (0.1, 0.7),
    Cls.TRUCK: (0.2, 0.6),
    Cls.CYCLIST: (0.2, 0.5),
    Cls.PEDESTRIAN: (0.15, 0.45),
    Cls.EGO: (0.3, 0.5),
    Cls.CYCLE_PARKED: (0.2, 0.5),
    Cls.OTHER_MOVABLE: (0.6, 0.9),
}


@dataclass
class StaticScene:
    """Static primitives in the world frame (instance 0: stuff).

    boxes: center (Kb, 3), half (Kb, 3), yaw (Kb,), cls (Kb,) int16, refl (Kb,).
    cylinders: xy (Kc, 2), radius (Kc,), z0 (Kc,), z1 (Kc,), cls (Kc,) int16, refl (Kc,).
    """

    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    box_cls: np.ndarray
    box_refl: np.ndarray
    cyl_xy: np.ndarray
    cyl_radius: np.ndarray
    cyl_z0: np.ndarray
    cyl_z1: np.ndarray
    cyl_cls: np.ndarray
    cyl_refl: np.ndarray


class Ground:
    """Ground height field: road plane ``z = slope x`` and raised sidewalks/terrain."""

    def __init__(self, cfg: WorldConfig, slope: float, cross_streets: np.ndarray):
        self.slope = float(slope)
        self.rw = cfg.road_half_width
        self.frontage = cfg.frontage_y
        self.curb = cfg.curb_height
        self.cross = np.sort(np.asarray(cross_streets, dtype=np.float64))
        self.cross_half = cfg.cross_street_width / 2
        self.lane_w = cfg.lane_width
        self.lanes_half = cfg.lanes_half_width

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N,) ground height at world (x, y)."""
        return self.slope * x + np.where(self._road_zone(x, y), 0.0, self.curb)

    def _in_cross(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: x within a cross street (self.cross is sorted)."""
        x = np.asarray(x, dtype=np.float64)
        n = len(self.cross)
        if n == 0:
            return np.zeros(x.shape, dtype=bool)
        i = np.searchsorted(self.cross, x)
        lo = self.cross[np.clip(i - 1, 0, n - 1)]
        hi = self.cross[np.clip(i, 0, n - 1)]
        with np.errstate(invalid="ignore"):
            return (np.abs(x - lo) < self.cross_half) | (np.abs(x - hi) < self.cross_half)

    def _road_zone(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (np.abs(y) <= self.rw) | self._in_cross(x)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ranges (R,) of rays (origin (3,), dirs (R, 3), world) to the ground; inf for none.

        Also returns (R,) int16 class at the hit (road, sidewalk or terrain).
        """
        ox, oy, oz = origin
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        den = dz - self.slope * dx
        with np.errstate(divide="ignore", invalid="ignore"):
            t_road = (self.slope * ox - oz) / den
            t_side = (self.slope * ox + self.curb - oz) / den
        t_road = np.where(t_road > 0, t_road, np.inf)
        t_side = np.where(t_side > 0, t_side, np.inf)
        with np.errstate(invalid="ignore"):
            xr, yr = ox + t_road * dx, oy + t_road * dy
            xs, ys = ox + t_side * dx, oy + t_side * dy
            t_road = np.where(self._road_zone(xr, yr), t_road, np.inf)
            t_side = np.where(~self._road_zone(xs, ys), t_side, np.inf)
            # curb faces: vertical planes |y| = rw between road and sidewalk level
            t_curb = np.full(len(dirs), np.inf)
            for sign in (-1.0, 1.0):
                tc = (sign * self.rw - oy) / np.where(np.abs(dy) < 1e-12, 1e-12, dy)
                xc = ox + tc * dx
                zc = oz + tc * dz - self.slope * xc
                ok = (tc > 0) & (zc >= 0) & (zc <= self.curb) & ~self._in_cross(xc)
                t_curb = np.minimum(t_curb, np.where(ok, tc, np.inf))
        t = np.minimum(np.minimum(t_road, t_side), t_curb)
        cls = np.full(len(dirs), Cls.SIDEWALK, dtype=np.int16)
        cls[t == t_road] = Cls.ROAD
        xh, yh = ox + np.where(np.isfinite(t), t, 0) * dx, oy + np.where(np.isfinite(t), t, 0) * dy
        cls[(t == t_side) & (np.abs(yh) > self.frontage) & ~self._in_cross(xh)] = Cls.TERRAIN
        return t, cls

    def marking(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N,) bool: painted lane markings (dashed lane dividers, solid centre line)."""
        centre = np.abs(y) < 0.08
        ay = np.abs(y)
        k = np.round(ay / self.lane_w)
        divider = (
            (k >= 1) & (k < self.lanes_half / self.lane_w) & (np.abs(ay - k * self.lane_w) < 0.07)
        )
        dashed = divider & (np.mod(x, 9.0) < 3.0)
        return (centre | dashed) & ~self._in_cross(x)


def _rng_uniform(rng: np.random.Generator, lohi: tuple[float, float], n: int | None = None):
    return rng.uniform(lohi[0], lohi[1], n)


def generate_static(
    cfg: WorldConfig, rng: np.random.Generator, x_min: float, x_max: float, ground: Ground
) -> StaticScene:
    """Buildings, fences, hedges, poles and trees along [x_min, x_max] on both sides."""
    boxes: list[tuple] = []  # (cx, cy, cz, hx, hy, hz, yaw, cls)
    cyls: list[tuple] = []  # (x, y, r, z0, z1, cls)
    slope = ground.slope
    cross = ground.cross
    ch = cfg.cross_street_width / 2 + 1.0

    def blocked(x0: float, x1: float) -> bool:
        return bool(len(cross)) and bool(np.any((cross + ch > x0) & (cross - ch < x1)))

    def base(x: float, half_len: float = 0.0) -> float:
        # sink the base so an upright primitive never floats above the sloped ground
        return slope * x + cfg.curb_height - abs(slope) * half_len - 0.05

    for side in (-1.0, 1.0):
        x = x_min
        while x < x_max:
            length = float(_rng_uniform(rng, cfg.building_length))
            if rng.random() < cfg.building_gap_probability:
                gap = float(rng.uniform(3.0, 12.0))
                if not blocked(x, x + gap):
                    kind = rng.integers(3)  # 0: open terrain, 1: fence, 2: hedge
                    yf = side * (cfg.frontage_y + 0.3)
                    if kind == 1:
                        h = float(rng.uniform(1.0, 2.0))
                        b = base(x + gap / 2, gap / 2)
                        boxes.append(
                            (x + gap / 2, yf, b + h / 2, gap / 2, 0.05, h / 2, 0.0, Cls.FENCE)
                        )
                    elif kind == 2:
                        h = float(rng.uniform(0.6, 1.6))
                        b = base(x + gap / 2, gap / 2)
                        boxes.append(
                            (x + gap / 2, yf, b + h / 2, gap / 2, 0.5, h / 2, 0.0, Cls.VEGETATION)
                        )
                x += gap
                continue
            if blocked(x, x + length):
                x += 4.0
                continue
            depth = float(rng.uniform(8.0, 16.0))
            height = float(_rng_uniform(rng, cfg.building_height))
            setback = float(_rng_uniform(rng, cfg.building_setback))
            cx = x + length / 2
            cy = side * (cfg.frontage_y + setback + depth / 2)
            b = base(cx, length / 2) - 0.3
            boxes.append(
                (
                    cx,
                    cy,
                    b + (height + 0.3) / 2,
                    length / 2,
                    depth / 2,
                    (height + 0.3) / 2,
                    0.0,
                    Cls.BUILDING,
                )
            )
            x += length
        # poles near the curb, trees on the sidewalk
        n_poles = rng.poisson(cfg.poles_per_100m / 2 * (x_max - x_min) / 100)
        for px in np.sort(rng.uniform(x_min, x_max, n_poles)):
            if blocked(px, px):
                continue
            h = float(rng.uniform(4.0, 9.0))
            cyls.append(
                (
                    px,
                    side * (cfg.road_half_width + 0.4),
                    float(rng.uniform(0.07, 0.15)),
                    base(px),
                    base(px) + h,
                    Cls.POLE,
                )
            )
        n_trees = rng.poisson(cfg.trees_per_100m / 2 * (x_max - x_min) / 100)
        for tx in np.sort(rng.uniform(x_min, x_max, n_trees)):
            if blocked(tx, tx):
                continue
            ty = side * (cfg.road_half_width + float(rng.uniform(1.0, 1.8)))
            trunk_h = float(rng.uniform(1.8, 3.0))
            z0 = base(tx)
            cyls.append((tx, ty, float(rng.uniform(0.12, 0.28)), z0, z0 + trunk_h + 0.4, Cls.TRUNK))
            crown_r = float(rng.uniform(1.0, 2.4))
            cyls.append(
                (
                    tx,
                    ty,
                    crown_r,
                    z0 + trunk_h,
                    z0 + trunk_h + float(rng.uniform(1.5, 4.5)),
                    Cls.VEGETATION,
                )
            )

    bx = np.array(boxes, dtype=np.float64).reshape(-1, 8)
    cy = np.array(cyls, dtype=np.float64).reshape(-1, 6)
    box_cls = bx[:, 7].astype(np.int16)
    cyl_cls = cy[:, 5].astype(np.int16)
    return StaticScene(
        box_center=bx[:, 0:3].copy(),
        box_half=bx[:, 3:6].copy(),
        box_yaw=bx[:, 6].copy(),
        box_cls=box_cls,
        box_refl=_reflectivity(rng, box_cls),
        cyl_xy=cy[:, 0:2].copy(),
        cyl_radius=cy[:, 2].copy(),
        cyl_z0=cy[:, 3].copy(),
        cyl_z1=cy[:, 4].copy(),
        cyl_cls=cyl_cls,
        cyl_refl=_reflectivity(rng, cyl_cls),
    )


def _reflectivity(rng: np.random.Generator, cls: np.ndarray) -> np.ndarray:
    lo = np.array([REFLECTIVITY.get(int(c), (0.2, 0.4))[0] for c in cls], dtype=np.float64)
    hi = np.array([REFLECTIVITY.get(int(c), (0.2, 0.4))[1] for c in cls], dtype=np.float64)
    return lo + (hi - lo) * rng.random(len(cls))
