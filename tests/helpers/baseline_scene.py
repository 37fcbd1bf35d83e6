"""A tiny hand-built 4D sample for the baseline pre-text tests: ground plane + one moving box.

Ray casting is analytic (plane and slab intersections), so every return, origin and range is
known exactly. The ego drives along +x at 5 m/s, the box along +x at 2 m/s; sweeps every 0.5 s.
All positions are in the current sensor frame (sensor at the origin, 1.8 m above the ground).
"""

from __future__ import annotations

import numpy as np

from topmos.data.sample import AdjacentScan, Sample4D
from topmos.data.scan import Scan

GROUND_Z = -1.8
BOX_SIZE = np.array([4.0, 2.0, 2.0])


def box_center(t: float) -> np.ndarray:
    return np.array([6.0 + 2.0 * t, 2.0, GROUND_Z + 1.0])


def ego_origin(t: float) -> np.ndarray:
    return np.array([5.0 * t, 0.0, 0.0])


def cast(origin: np.ndarray, t: float, n_az: int = 60, n_el: int = 6, max_range: float = 25.0):
    """(K, 3) returns of a spinning sensor at ``origin`` at time ``t`` (misses dropped)."""
    el = np.deg2rad(np.linspace(-20.0, 2.0, n_el))
    az = np.linspace(0.0, 2 * np.pi, n_az, endpoint=False)
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    best = np.full(len(d), np.inf)
    down = d[:, 2] < -1e-9
    best[down] = (GROUND_Z - origin[2]) / d[down, 2]
    lo = box_center(t) - BOX_SIZE / 2 - origin
    hi = box_center(t) + BOX_SIZE / 2 - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = lo / d, hi / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    best[hit] = np.minimum(best[hit], tmin[hit])
    ok = best < max_range
    return (origin + best[ok, None] * d[ok]).astype(np.float32)


def make_sample(n_future: int = 3, n_az: int = 60, n_el: int = 6) -> Sample4D:
    pts = cast(ego_origin(0.0), 0.0, n_az, n_el)
    current = Scan(points=pts, intensity=np.full(len(pts), 100.0), timestamp=0.0, pose=np.eye(4))
    past = cast(ego_origin(-0.5), -0.5, n_az, n_el)
    adjacent = [AdjacentScan(past, ego_origin(-0.5), -1, -0.5)]
    for k in range(1, n_future + 1):
        t = 0.5 * k
        adjacent.append(AdjacentScan(cast(ego_origin(t), t, n_az, n_el), ego_origin(t), k, t))
    return Sample4D(
        sequence="synthetic",
        index=0,
        current=current,
        input_points=np.concatenate([pts, past]),
        input_time=np.concatenate([np.zeros(len(pts)), -np.ones(len(past))]).astype(np.int16),
        adjacent=adjacent,
    )
