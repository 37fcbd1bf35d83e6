"""The ground plane of one scan, found by iterative least squares on its lowest points.

Used to take the ground out of scan registration: a spinning LiDAR scans flat ground in rings
that move with the sensor, so point-to-point ICP on the ground alone is pulled towards zero
motion (a degeneracy strongest on perfectly flat, synthetic roads).
"""

from __future__ import annotations

import numpy as np


def fit_ground_plane(
    points: np.ndarray,
    radius: float = 30.0,
    band: float = 0.3,
    iterations: int = 3,
) -> np.ndarray | None:
    """(3,) plane ``z = a x + b y + c`` through the ground of ``points`` (N, 3), sensor frame.

    Seeds with the points within ``radius`` m (horizontal) whose z lies within 0.5 m of their
    5th percentile, then refits ``iterations`` times on the points within ``band`` m of the plane.
    None when fewer than 50 points support a plane.
    """
    p = np.asarray(points, dtype=np.float64)
    near = p[np.hypot(p[:, 0], p[:, 1]) <= radius]
    if len(near) < 50:
        return None
    sel = near[near[:, 2] <= np.percentile(near[:, 2], 5.0) + 0.5]
    coef = None
    for _ in range(iterations + 1):
        if len(sel) < 50:
            return coef
        A = np.c_[sel[:, 0], sel[:, 1], np.ones(len(sel))]
        coef, *_ = np.linalg.lstsq(A, sel[:, 2], rcond=None)
        resid = near[:, 2] - (near[:, 0] * coef[0] + near[:, 1] * coef[1] + coef[2])
        sel = near[np.abs(resid) <= band]
    return coef


def ground_mask(points: np.ndarray, margin: float = 0.3, radius: float = 30.0) -> np.ndarray:
    """(N,) bool: points within ``margin`` m above (or anywhere below) the fitted ground plane.

    All False when no plane is found.
    """
    p = np.asarray(points, dtype=np.float64)
    coef = fit_ground_plane(p, radius=radius, band=margin)
    if coef is None:
        return np.zeros(len(p), dtype=bool)
    height = p[:, 2] - (p[:, 0] * coef[0] + p[:, 1] * coef[1] + coef[2])
    return height <= margin
