"""Vectorized ray casting against planes, yaw-oriented boxes and vertical cylinders (numpy only).

Conventions: a ray is ``o + t d`` with ``d`` a unit vector, so the returned ``t`` is the range in
metres; ``inf`` means no hit (or a hit behind the origin, or an origin inside the primitive).
Boxes are upright (rotated about +z by ``yaw``), given by centre and half extents; cylinders are
vertical, given by the axis position (x, y), radius and z extent [z0, z1].

Two ways to call:
* ``ray_*_pairs`` take arrays that broadcast against each other (one ray per primitive, or an
  origin of shape (3,) shared by all pairs);
* ``ray_boxes`` / ``ray_cylinders`` give the dense (R, M) matrix, chunked over rays.

For a spinning LiDAR (all rays of a sweep share one origin and lie on an elevation x azimuth
grid), :func:`grid_candidates` is the broad phase: each primitive's corners bound its azimuth and
elevation interval, so only the (ray, primitive) pairs inside that window are tested.
:func:`nearest_hits` then keeps the nearest hit per ray (occlusion).
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _safe_inv(d: np.ndarray) -> np.ndarray:
    """1 / d with |d| clamped away from 0 (keeps the sign so slab tests stay valid)."""
    d = np.asarray(d, dtype=np.float64)
    return 1.0 / np.where(np.abs(d) < _EPS, np.where(d < 0, -_EPS, _EPS), d)


def ray_plane(
    origins: np.ndarray, dirs: np.ndarray, normal: np.ndarray, offset: float | np.ndarray
) -> np.ndarray:
    """Range to the plane ``normal . p = offset``.

    origins: (..., 3) (or (3,)), dirs: (..., 3) unit, normal: (3,) or (..., 3).
    Returns (...,) t > 0 or inf (parallel rays and hits behind the origin miss).
    """
    normal = np.asarray(normal, dtype=np.float64)
    nd = np.sum(dirs * normal, axis=-1)
    no = np.sum(origins * normal, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - no) / nd
    return np.where((np.abs(nd) > _EPS) & (t > 0), t, np.inf)


def ray_box_pairs(
    origins: np.ndarray, dirs: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: np.ndarray
) -> np.ndarray:
    """Range to upright boxes, elementwise (slab method in the box frame).

    origins, dirs: (..., 3); center, half: (..., 3) (half extents along the box's length, width,
    height); yaw: (...) heading about +z. All broadcast together. Returns (...) t or inf.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    ox = origins[..., 0] - center[..., 0]
    oy = origins[..., 1] - center[..., 1]
    oz = origins[..., 2] - center[..., 2]
    # rotate by -yaw into the box frame
    lo = (c * ox + s * oy, -s * ox + c * oy, oz)
    ld = (c * dirs[..., 0] + s * dirs[..., 1], -s * dirs[..., 0] + c * dirs[..., 1], dirs[..., 2])
    tmin = tmax = None
    for k in range(3):
        inv = _safe_inv(ld[k])
        h = half[..., k]
        t1 = (-h - lo[k]) * inv
        t2 = (h - lo[k]) * inv
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        tmin = near if tmin is None else np.maximum(tmin, near)
        tmax = far if tmax is None else np.minimum(tmax, far)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def ray_cylinder_pairs(
    origins: np.ndarray,
    dirs: np.ndarray,
    center_xy: np.ndarray,
    radius: np.ndarray,
    z0: np.ndarray,
    z1: np.ndarray,
) -> np.ndarray:
    """Range to vertical cylinders (side surface and both caps), elementwise.

    origins, dirs: (..., 3); center_xy: (..., 2); radius, z0, z1: (...). Returns (...) t or inf.
    """
    ox = origins[..., 0] - center_xy[..., 0]
    oy = origins[..., 1] - center_xy[..., 1]
    oz = origins[..., 2]
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    r2 = radius * radius
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    cc = ox * ox + oy * oy - r2
    disc = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, _EPS)
    z_side = oz + t_side * dz
    side_ok = (disc >= 0) & (a > _EPS) & (t_side > 0) & (z_side >= z0) & (z_side <= z1)
    t = np.where(side_ok, t_side, np.inf)
    inv = _safe_inv(dz)
    for zc in (z1, z0):  # caps (a ray from above enters through the top)
        tc = (zc - oz) * inv
        px, py = ox + tc * dx, oy + tc * dy
        ok = (tc > 0) & (px * px + py * py <= r2)
        t = np.minimum(t, np.where(ok, tc, np.inf))
    return t


def box_normals(
    points: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: np.ndarray
) -> np.ndarray:
    """(N, 3) outward unit normals of upright boxes at points on (or near) their surface.

    points, center, half: (N, 3); yaw: (N,). The face is the box axis along which the point lies
    furthest out relative to the half extent (exact on the surface)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, np.float64) - center
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    rel = np.abs(local) / np.maximum(half, _EPS)
    axis = np.argmax(rel, axis=1)
    sign = np.sign(local[np.arange(len(local)), axis])
    sign[sign == 0] = 1.0
    n_local = np.zeros_like(local)
    n_local[np.arange(len(local)), axis] = sign
    # rotate back by +yaw
    return np.stack(
        [
            c * n_local[:, 0] - s * n_local[:, 1],
            s * n_local[:, 0] + c * n_local[:, 1],
            n_local[:, 2],
        ],
        1,
    )


def cylinder_normals(
    points: np.ndarray, center_xy: np.ndarray, radius: np.ndarray, z0: np.ndarray, z1: np.ndarray
) -> np.ndarray:
    """(N, 3) outward unit normals of vertical cylinders at points on (or near) their surface:
    a cap's (0, 0, +-1) where the point is nearer a cap plane than the side, else radial."""
    p = np.asarray(points, np.float64)
    dx, dy = p[:, 0] - center_xy[:, 0], p[:, 1] - center_xy[:, 1]
    rho = np.hypot(dx, dy)
    d_side = np.abs(rho - radius)
    d_top, d_bot = np.abs(p[:, 2] - z1), np.abs(p[:, 2] - z0)
    cap = np.minimum(d_top, d_bot) < d_side
    inv = 1.0 / np.maximum(rho, _EPS)
    out = np.stack([dx * inv, dy * inv, np.zeros_like(rho)], 1)
    out[cap] = 0.0
    out[cap, 2] = np.where(d_top[cap] <= d_bot[cap], 1.0, -1.0)
    return out


def _dense(fn, origins: np.ndarray, dirs: np.ndarray, params: tuple, chunk: int) -> np.ndarray:
    origins = np.broadcast_to(np.asarray(origins, np.float64), dirs.shape)
    m = len(params[0])
    out = np.empty((len(dirs), m))
    p = tuple(np.asarray(x, np.float64)[None] for x in params)
    step = max(1, chunk // max(m, 1))
    for i in range(0, len(dirs), step):
        out[i : i + step] = fn(origins[i : i + step, None], dirs[i : i + step, None], *p)
    return out


def ray_boxes(
    origins: np.ndarray,
    dirs: np.ndarray,
    center: np.ndarray,
    half: np.ndarray,
    yaw: np.ndarray,
    chunk: int = 1 << 20,
) -> np.ndarray:
    """(R, M) ranges of R rays (origins (R, 3) or (3,), dirs (R, 3)) to M boxes (see pairs)."""
    return _dense(ray_box_pairs, origins, dirs, (center, half, yaw), chunk)


def ray_cylinders(
    origins: np.ndarray,
    dirs: np.ndarray,
    center_xy: np.ndarray,
    radius: np.ndarray,
    z0: np.ndarray,
    z1: np.ndarray,
    chunk: int = 1 << 20,
) -> np.ndarray:
    """(R, M) ranges of R rays to M vertical cylinders (see :func:`ray_cylinder_pairs`)."""
    return _dense(ray_cylinder_pairs, origins, dirs, (center_xy, radius, z0, z1), chunk)


def box_corners(center: np.ndarray, half: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners of upright boxes."""
    signs = np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
    )
    local = signs[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = np.empty_like(local)
    out[..., 0] = c * local[..., 0] - s * local[..., 1] + center[:, None, 0]
    out[..., 1] = s * local[..., 0] + c * local[..., 1] + center[:, None, 1]
    out[..., 2] = local[..., 2] + center[:, None, 2]
    return out


def cylinder_corners(
    center_xy: np.ndarray, radius: np.ndarray, z0: np.ndarray, z1: np.ndarray
) -> np.ndarray:
    """(M, 8, 3) corners of the axis-aligned boxes bounding vertical cylinders."""
    half = np.stack([radius, radius, (z1 - z0) / 2.0], axis=1)
    center = np.column_stack([center_xy, (z0 + z1) / 2.0])
    return box_corners(center, half, np.zeros(len(radius)))


def grid_candidates(
    corners: np.ndarray,
    elevations: np.ndarray,
    n_cols: int,
    margin: float = 1e-3,
    max_pairs: int = 50_000_000,
    col_window: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Broad phase for a spinning sensor at the origin: candidate (ray, primitive) pairs.

    corners: (K, C, 3) points whose convex hull contains each primitive, in the sensor frame.
    elevations: (B,) ascending beam elevations (rad); column c has azimuth ``2 pi c / n_cols``.
    Rays are numbered column-major, ``ray = c * B + b``.
    col_window: optional (K, 2) int column range [start, stop) with 0 <= start <= stop <= n_cols
    per primitive; only columns inside it are paired (a rolling-shutter sector, say).
    Returns (ray (P,) int64, prim (P,) int64), every pair whose ray could hit the primitive.
    """
    k = len(corners)
    nb = len(elevations)
    if k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    x, y, z = corners[..., 0], corners[..., 1], corners[..., 2]
    # horizontal distance interval from the xy bounding box (conservative)
    dx = np.maximum(np.maximum(x.min(1), -x.max(1)), 0.0)
    dy = np.maximum(np.maximum(y.min(1), -y.max(1)), 0.0)
    hmin = np.hypot(dx, dy)
    hmax = np.hypot(x, y).max(1)
    zmin, zmax = z.min(1), z.max(1)
    el_hi = np.where(zmax >= 0, np.arctan2(zmax, hmin), np.arctan2(zmax, hmax))
    el_lo = np.where(zmin < 0, np.arctan2(zmin, hmin), np.arctan2(zmin, hmax))
    b0 = np.searchsorted(elevations, el_lo - margin, side="left")
    b1 = np.searchsorted(elevations, el_hi + margin, side="right")
    nbk = np.maximum(b1 - b0, 0)
    # azimuth interval relative to the centroid direction (handles the +-pi wrap)
    ref = np.arctan2(y.mean(1), x.mean(1))
    rel = np.angle(np.exp(1j * (np.arctan2(y, x) - ref[:, None])))
    a0 = ref + rel.min(1)
    a1 = ref + rel.max(1)
    step = 2.0 * np.pi / n_cols
    c0 = np.ceil((a0 - margin) / step).astype(np.int64)
    c1 = np.floor((a1 + margin) / step).astype(np.int64)
    nck = np.clip(c1 - c0 + 1, 0, n_cols)
    full = (hmin <= 1e-9) | (a1 - a0 >= np.pi)  # origin above/inside: every column
    c0 = np.where(full, 0, c0)
    nck = np.where(full, n_cols, nck)
    if col_window is not None:
        # intersect the circular interval [c0, c0 + nck) with the window (shifted by -W, 0, W):
        # at most two pieces per primitive, each becomes its own row
        win = np.asarray(col_window, dtype=np.int64)
        shifts = np.array([-n_cols, 0, n_cols], dtype=np.int64)
        lo = np.maximum(c0[:, None], win[:, :1] + shifts)
        hi = np.minimum((c0 + nck)[:, None], win[:, 1:2] + shifts)
        keep = hi > lo
        rows = np.nonzero(keep)[0]
        c0, nck, nbk, b0 = lo[keep], (hi - lo)[keep], nbk[rows], b0[rows]
        owner = rows
    else:
        owner = np.arange(k, dtype=np.int64)
    nbk = np.where(nck > 0, nbk, 0)
    counts = nck * nbk
    total = int(counts.sum())
    if total > max_pairs:
        raise MemoryError(f"grid_candidates: {total} pairs exceed max_pairs={max_pairs}")
    row = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    start = np.cumsum(counts) - counts
    local = np.arange(total, dtype=np.int64) - start[row]
    nb_p = nbk[row]
    col = (c0[row] + local // nb_p) % n_cols
    beam = b0[row] + local % nb_p
    return col * nb + beam, owner[row]


def nearest_hits(
    ray: np.ndarray, t: np.ndarray, prim: np.ndarray, n_rays: int
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit per ray from candidate pairs (ray (P,), t (P,), prim (P,)).

    Returns (t_best (n_rays,) float64 with inf for no hit, prim_best (n_rays,) int64, -1 for none).
    Ties go to the lowest pair index, so the result is deterministic.
    """
    t_best = np.full(n_rays, np.inf)
    np.minimum.at(t_best, ray, t)
    win = np.isfinite(t) & (t == t_best[ray])
    prim_best = np.full(n_rays, -1, dtype=np.int64)
    # reversed assignment: the first winning pair of each ray is written last
    prim_best[ray[win][::-1]] = prim[win][::-1]
    return t_best, prim_best
