"""Agents of the synthetic street and their motion: parked, standing, moving (with stop-and-go
and turns) and hesitating vehicles, cyclists and pedestrians, plus the ego vehicle.

Every trajectory is sampled on a shared time grid (``dt`` seconds) as x, y, yaw, speed arrays
(A, T) in the world frame; :meth:`Agents.state` interpolates them at any time. Headings are a
function of the travelled arc length (turns are arcs of fixed radius), so a turn's geometry does
not depend on the speed profile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topmos.data.classes import CLASS_GROUP, Cls, mos_state_from_speed
from topmos.data.simulator.world import REFLECTIVITY, Ground, WorldConfig

#: ambiguous speed bands (m/s) hesitating agents are drawn from, strictly inside the thresholds
HESITATING_SPEED: dict[str, tuple[float, float]] = {
    "human": (0.42, 0.56),
    "cycle": (0.45, 0.93),
    "vehicle": (0.58, 0.93),
}
#: cruise speeds (m/s) of moving agents
CRUISE_SPEED: dict[int, tuple[float, float]] = {
    Cls.CAR: (6.0, 13.0),
    Cls.TRUCK: (5.0, 10.0),
    Cls.CYCLIST: (3.0, 6.5),
    Cls.PEDESTRIAN: (0.9, 1.7),
}

PART_BOX = 0
PART_CYL = 1


def ramp(t: np.ndarray, a: float, b: float) -> np.ndarray:
    """Smooth step: 0 for t <= a, 1 for t >= b (cosine in between)."""
    u = np.clip((t - a) / max(b - a, 1e-9), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def stop_and_go(t: np.ndarray, t_stop: float, dec: float, hold: float, acc: float) -> np.ndarray:
    """(T,) speed factor: 1, ramping to 0 at ``t_stop`` over ``dec`` s, 0 for ``hold`` s, back to 1
    over ``acc`` s."""
    return (
        1.0
        - ramp(t, t_stop, t_stop + dec)
        + ramp(t, t_stop + dec + hold, t_stop + dec + hold + acc)
    )


def integrate(
    t: np.ndarray,
    x0: float,
    y0: float,
    yaw0: float,
    speed: np.ndarray,
    turns: list[tuple[float, float, float]] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions and headings (T,) from a speed profile (T,) and turns ``(s_start, length, angle)``
    given as arc-length intervals over which the heading changes linearly by ``angle`` (rad)."""
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    yaw = np.full(len(t), float(yaw0))
    for s0, length, angle in turns:
        yaw = yaw + angle * np.clip((s - s0) / max(length, 1e-9), 0.0, 1.0)
    vx, vy = speed * np.cos(yaw), speed * np.sin(yaw)
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = y0 + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return x, y, yaw


@dataclass
class AgentState:
    """State of all agents at one time (world frame): x, y, z (base height), yaw, speed, and the
    velocity (A, 3); mos (A,) int8 from the class-group thresholds."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    velocity: np.ndarray
    mos: np.ndarray


@dataclass
class Agents:
    """A agents (instance ids 1..A) with their part primitives and sampled trajectories.

    cls (A,) int16, instance (A,) int32, size (A, 3) box length/width/height, refl (A,),
    X/Y/YAW/SPEED (A, T) on the grid ``t0 + dt * k`` (t0 < 0: a rolling-shutter sector of the
    first sweep fires before its timestamp).
    Parts (P primitives): part_agent (P,), part_kind (P,) PART_BOX/PART_CYL, part_off (P, 2)
    xy offset in the agent frame, part_half (P, 2) half length/width (boxes) or (radius, radius),
    part_z (P, 2) z0, z1 above the agent's base.
    """

    cls: np.ndarray
    instance: np.ndarray
    size: np.ndarray
    refl: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    YAW: np.ndarray
    SPEED: np.ndarray
    dt: float
    t0: float
    part_agent: np.ndarray
    part_kind: np.ndarray
    part_off: np.ndarray
    part_half: np.ndarray
    part_z: np.ndarray

    def __len__(self) -> int:
        return len(self.cls)

    def state(self, time: float, ground: Ground) -> AgentState:
        """Interpolated state of every agent at ``time`` (s from the sequence start)."""
        T = self.X.shape[1]
        f = np.clip((time - self.t0) / self.dt, 0.0, T - 1 - 1e-9)
        i = int(f)
        w = f - i
        j = min(i + 1, T - 1)

        def lerp(a: np.ndarray) -> np.ndarray:
            return a[:, i] * (1 - w) + a[:, j] * w

        x, y, yaw, speed = lerp(self.X), lerp(self.Y), lerp(self.YAW), lerp(self.SPEED)
        z = ground.height(x, y)
        vel = np.stack(
            [speed * np.cos(yaw), speed * np.sin(yaw), speed * np.cos(yaw) * ground.slope], 1
        )
        mos = np.zeros(len(self), dtype=np.int8)
        for group in ("vehicle", "cycle", "human"):
            m = self.group_mask(group)
            mos[m] = mos_state_from_speed(speed[m], group)
        return AgentState(x=x, y=y, z=z, yaw=yaw, speed=speed, velocity=vel, mos=mos)

    def group_mask(self, group: str) -> np.ndarray:
        """(A,) bool: agents of class group ``group`` (cached)."""
        cache = self.__dict__.setdefault("_group_masks", {})
        if group not in cache:
            cache[group] = np.array([CLASS_GROUP[int(c)] == group for c in self.cls], dtype=bool)
        return cache[group]


class _Builder:
    """Collects agents (one row each) and their parts."""

    def __init__(self, t: np.ndarray, rng: np.random.Generator):
        self.t = t
        self.rng = rng
        self.rows: list[tuple] = []  # cls, size, refl, x, y, yaw, speed
        self.parts: list[tuple] = []  # agent, kind, offx, offy, h0, h1, z0, z1

    def add(self, cls: int, size, x, y, yaw, speed, parts: list[tuple]) -> None:
        a = len(self.rows)
        lo, hi = REFLECTIVITY[cls]
        self.rows.append((cls, size, self.rng.uniform(lo, hi), x, y, yaw, speed))
        for p in parts:
            self.parts.append((a, *p))

    def build(self) -> Agents:
        n, T = len(self.rows), len(self.t)
        if n == 0:
            e = np.zeros((0, T))
            return Agents(
                np.zeros(0, np.int16), np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros(0),
                e, e, e, e, float(self.t[1] - self.t[0]), float(self.t[0]), np.zeros(0, np.int64),
                np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)),
            )  # fmt: skip

        def stack(k: int) -> np.ndarray:
            return np.stack(
                [np.broadcast_to(np.asarray(r[k], np.float64), (T,)) for r in self.rows]
            )

        p = np.array(self.parts, dtype=np.float64)
        return Agents(
            cls=np.array([r[0] for r in self.rows], np.int16),
            instance=np.arange(1, n + 1, dtype=np.int32),
            size=np.array([r[1] for r in self.rows], np.float64),
            refl=np.array([r[2] for r in self.rows], np.float64),
            X=stack(3),
            Y=stack(4),
            YAW=stack(5),
            SPEED=stack(6),
            dt=float(self.t[1] - self.t[0]),
            t0=float(self.t[0]),
            part_agent=p[:, 0].astype(np.int64),
            part_kind=p[:, 1].astype(np.int64),
            part_off=p[:, 2:4].copy(),
            part_half=p[:, 4:6].copy(),
            part_z=p[:, 6:8].copy(),
        )


def _car_parts(ln: float, w: float, h: float) -> list[tuple]:
    body_top = 0.58 * h
    return [
        (PART_BOX, 0.0, 0.0, ln / 2, w / 2, 0.28, body_top),
        (PART_BOX, -0.06 * ln, 0.0, 0.28 * ln, 0.46 * w, body_top, h),
    ]


def _truck_parts(ln: float, w: float, h: float) -> list[tuple]:
    cab = 2.2
    return [
        (PART_BOX, ln / 2 - cab / 2, 0.0, cab / 2, w / 2, 0.45, 0.8 * h),
        (PART_BOX, -cab / 2 + 0.1, 0.0, (ln - cab - 0.2) / 2, w / 2, 0.6, h),
    ]


def _cyclist_parts(h: float) -> list[tuple]:
    return [
        (PART_BOX, 0.0, 0.0, 0.9, 0.18, 0.25, 1.05),
        (PART_CYL, -0.15, 0.0, 0.22, 0.22, 0.95, h),
    ]


def _vehicle(rng: np.random.Generator, truck: bool) -> tuple[int, tuple, list[tuple]]:
    if truck:
        ln, w, h = rng.uniform(6.5, 10.0), rng.uniform(2.3, 2.6), rng.uniform(2.8, 3.6)
        return Cls.TRUCK, (ln, w, h), _truck_parts(ln, w, h)
    ln, w, h = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.7)
    return Cls.CAR, (ln, w, h), _car_parts(ln, w, h)


def _count(rng: np.random.Generator, per_100m: float, length: float) -> int:
    return int(rng.poisson(per_100m * length / 100.0))


def _hesitating_speed(rng: np.random.Generator, group: str, t: np.ndarray) -> np.ndarray:
    """A slowly varying speed that stays inside the group's ambiguous band."""
    lo, hi = HESITATING_SPEED[group]
    mid, amp = rng.uniform(lo, hi), 0.0
    amp = 0.3 * min(mid - lo, hi - mid)
    return mid + amp * np.sin(2 * np.pi * t / rng.uniform(3.0, 8.0) + rng.uniform(0, 2 * np.pi))


def _maybe_stop(
    rng: np.random.Generator, t: np.ndarray, p: float, scale: float = 1.0
) -> np.ndarray:
    if rng.random() >= p:
        return np.ones(len(t))
    t_end = t[-1]
    return stop_and_go(
        t,
        rng.uniform(-2.0, max(t_end * 0.7, 0.1)),
        rng.uniform(1.0, 3.0) * scale,
        rng.uniform(1.0, 5.0),
        rng.uniform(1.5, 4.0) * scale,
    )


def generate_agents(
    cfg: WorldConfig,
    rng: np.random.Generator,
    t: np.ndarray,
    x_min: float,
    x_max: float,
    ground: Ground,
    ego_lane_y: float,
) -> Agents:
    """All non-ego agents for the street [x_min, x_max] over the time grid ``t`` (T,)."""
    b = _Builder(t, rng)
    length = x_max - x_min
    rw = cfg.road_half_width
    cross = ground.cross

    # --- moving vehicles: per lane, a shared cruise speed and stop schedule (traffic light) so
    # vehicles of one lane keep their spacing ---
    lanes = []
    for d in (1.0, -1.0):
        for k in range(cfg.lanes_per_direction):
            y = -d * (k + 0.5) * cfg.lane_width
            if abs(y - ego_lane_y) > 0.1:
                lanes.append((d, k, y))
    n_moving = _count(rng, cfg.moving_vehicles_per_100m, length)
    per_lane = np.bincount(rng.integers(len(lanes), size=n_moving), minlength=len(lanes))
    for (d, k, y), n in zip(lanes, per_lane, strict=True):
        v_lane = rng.uniform(*CRUISE_SPEED[Cls.CAR])
        factor = _maybe_stop(rng, t, cfg.lane_stop_probability, scale=1.5)
        xs = np.sort(rng.uniform(x_min, x_max, n))
        last = -np.inf
        outer = k == cfg.lanes_per_direction - 1
        for x0 in xs:
            if x0 - last < 16.0:
                continue
            last = x0
            cls, size, parts = _vehicle(rng, rng.random() < cfg.truck_fraction)
            v = v_lane * rng.uniform(0.97, 1.0) * (0.8 if cls == Cls.TRUCK else 1.0) * factor
            turns = []
            if outer and len(cross) and rng.random() < cfg.turning_fraction:
                ahead = cross[(cross - x0) * d > 8.0]
                if len(ahead):
                    xc = ahead[np.argmin(np.abs(ahead - x0))]
                    radius = 7.0
                    s0 = abs(xc - x0) - radius
                    turns = [(s0, np.pi / 2 * radius, -np.pi / 2)]  # right turn
            yaw0 = 0.0 if d > 0 else np.pi
            x, yy, yaw = integrate(t, x0, y, yaw0, v, turns)
            b.add(cls, size, x, yy, yaw, v, parts)

    # --- parking strips: parked vehicles, with creeping (hesitating) vehicles in reserved gaps ---
    n_parked = _count(rng, cfg.parked_vehicles_per_100m, length)
    n_hes = _count(rng, cfg.hesitating_vehicles_per_100m, length)
    for side in (-1.0, 1.0):
        slots = np.sort(rng.uniform(x_min, x_max, rng.binomial(n_parked + n_hes, 0.5)))
        hes_idx = (
            set(
                rng.choice(
                    len(slots), size=min(len(slots), rng.binomial(n_hes, 0.5)), replace=False
                ).tolist()
            )
            if len(slots)
            else set()
        )
        last = -np.inf
        for i, x0 in enumerate(slots):
            cls, size, parts = _vehicle(rng, rng.random() < cfg.truck_fraction * 0.5)
            need = size[0] + (12.0 if i in hes_idx else 1.0)
            if x0 - last < need:
                continue
            ys = side * cfg.parking_y + rng.normal(0.0, 0.1)
            if i in hes_idx:
                d = 1.0 if side < 0 else -1.0
                v = _hesitating_speed(rng, "vehicle", t)
                x, yy, yaw = integrate(t, x0, ys, 0.0 if d > 0 else np.pi, v)
                b.add(cls, size, x, yy, yaw, v, parts)
                last = x0 + 10.0
            else:
                yaw = (0.0 if rng.random() < 0.8 else np.pi) + (np.pi if side > 0 else 0.0)
                b.add(cls, size, x0, ys, yaw + rng.normal(0.0, 0.03), 0.0, parts)
                last = x0

    # --- cyclists: bike lanes (moving), sidewalks (hesitating), parked bicycles ---
    for _ in range(_count(rng, cfg.moving_cyclists_per_100m, length)):
        d = 1.0 if rng.random() < 0.5 else -1.0
        h = rng.uniform(1.65, 1.9)
        v = rng.uniform(*CRUISE_SPEED[Cls.CYCLIST]) * _maybe_stop(rng, t, 0.3)
        y0 = -d * cfg.bike_lane_y + rng.normal(0.0, 0.15)
        x, yy, yaw = integrate(t, rng.uniform(x_min, x_max), y0, 0.0 if d > 0 else np.pi, v)
        b.add(Cls.CYCLIST, (1.8, 0.6, h), x, yy, yaw, v, _cyclist_parts(h))
    for _ in range(_count(rng, cfg.hesitating_cyclists_per_100m, length)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        h = rng.uniform(1.65, 1.9)
        v = _hesitating_speed(rng, "cycle", t)
        y0 = side * (cfg.frontage_y - rng.uniform(0.8, 1.5))
        x, yy, yaw = integrate(t, rng.uniform(x_min, x_max), y0, rng.choice([0.0, np.pi]), v)
        b.add(Cls.CYCLIST, (1.8, 0.6, h), x, yy, yaw, v, _cyclist_parts(h))
    for _ in range(_count(rng, cfg.parked_bicycles_per_100m, length)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        yaw = side * np.pi / 2 + rng.normal(0.0, 0.2)
        b.add(
            Cls.CYCLE_PARKED,
            (1.7, 0.45, 1.05),
            rng.uniform(x_min, x_max),
            side * (rw + rng.uniform(0.9, 1.6)),
            yaw,
            0.0,
            [(PART_BOX, 0.0, 0.0, 0.85, 0.18, 0.2, 1.05)],
        )

    # --- pedestrians: walking (with stops, some crossing the street), hesitating, standing ---
    def ped(x0: float, y0: float, yaw0: float, v, turns=()) -> None:
        r, h = rng.uniform(0.2, 0.28), rng.uniform(1.55, 1.9)
        if np.ndim(v) == 0 and v == 0.0:
            x, yy, yaw = x0, y0, yaw0
        else:
            x, yy, yaw = integrate(t, x0, y0, yaw0, v, list(turns))
        b.add(
            Cls.PEDESTRIAN, (2 * r, 2 * r, h), x, yy, yaw, v, [(PART_CYL, 0.0, 0.0, r, r, 0.0, h)]
        )

    def sidewalk_y(side: float) -> float:
        return side * (rw + rng.uniform(2.0, cfg.sidewalk_width - 0.4))

    for _ in range(_count(rng, cfg.walking_pedestrians_per_100m, length)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        d = 1.0 if rng.random() < 0.5 else -1.0
        v = rng.uniform(*CRUISE_SPEED[Cls.PEDESTRIAN]) * _maybe_stop(rng, t, 0.3, scale=0.4)
        y0 = sidewalk_y(side)
        turns = []
        if rng.random() < cfg.crossing_fraction:
            # turn towards the other side, walk across, turn back to the original heading
            s0 = rng.uniform(0.0, 6.0)
            across = 2 * abs(y0)
            ang = -side * d * np.pi / 2
            turns = [(s0, 1.0, ang), (s0 + 1.0 + across - 2.0, 1.0, -ang)]
        ped(rng.uniform(x_min, x_max), y0, 0.0 if d > 0 else np.pi, v, turns)
    for _ in range(_count(rng, cfg.hesitating_pedestrians_per_100m, length)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        ped(
            rng.uniform(x_min, x_max),
            sidewalk_y(side),
            rng.uniform(-np.pi, np.pi),
            _hesitating_speed(rng, "human", t),
        )
    for _ in range(_count(rng, cfg.standing_pedestrians_per_100m, length)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        ped(rng.uniform(x_min, x_max), sidewalk_y(side), rng.uniform(-np.pi, np.pi), 0.0)

    # --- traffic cones near the curb ---
    for _ in range(_count(rng, cfg.cones_per_100m, length)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        b.add(
            Cls.OTHER_MOVABLE,
            (0.36, 0.36, 0.75),
            rng.uniform(x_min, x_max),
            side * (rw + 0.25),
            0.0,
            0.0,
            [(PART_CYL, 0.0, 0.0, 0.18, 0.18, 0.0, 0.75)],
        )
    return b.build()


def ego_trajectory(
    cfg: WorldConfig, rng: np.random.Generator, t: np.ndarray, lane_y: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ego x (T,) and speed (T,): a cruise speed with an optional full stop (stop-and-go)."""
    v = rng.uniform(*cfg.ego_speed) * np.ones(len(t))
    if rng.random() < cfg.ego_stop_probability:
        t_end = float(t[-1])
        hold = rng.uniform(*cfg.ego_stop_duration)
        v = v * stop_and_go(
            t,
            rng.uniform(-1.0, max(0.6 * t_end, 0.1)),
            rng.uniform(1.5, 3.0),
            hold,
            rng.uniform(2.0, 4.0),
        )
    x, _, _ = integrate(t, 0.0, lane_y, 0.0, v)
    return x, v
