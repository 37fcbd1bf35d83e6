"""LiDAR beams as rays, and the free / occupied samples along them that the baselines learn from.

A beam goes from the sensor origin ``o`` to its return ``p``: range ``r = |p - o|`` and unit
direction ``u = (p - o) / r``. Space on the segment ``o -> p`` was seen to be empty (free); space
just behind ``p`` is inside the surface (occupied); space further behind is unknown and never
sampled. All positions are in one frame (the current sensor frame, after augmentation), in metres.

* :func:`also_queries`: ALSO's three query groups per scan (just behind, just in front, anywhere
  on the line of sight), one query per selected beam and group.
* :func:`free_occupied_samples`: UnO's balanced samples, ``n_free`` uniform on ``[0, r)`` and
  ``n_occupied`` uniform on ``[r, r + epsilon]`` per beam.
* :func:`choose_rays`: a uniform subset of beams without replacement (4DOcc, UnO).

Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: beams shorter than this (m) have no defined direction and are dropped
MIN_RANGE = 1e-3

#: ALSO query groups
ALSO_BEHIND, ALSO_FRONT, ALSO_FAR = 0, 1, 2


def beams(points: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directions and ranges of the beams ``origin -> points``.

    points: (K, 3) returns; origin: (3,) or (K, 3) sensor positions, same frame.
    Returns ``(u (K, 3) float64 unit directions, r (K,) float64 ranges, valid (K,) bool)``; rows
    with ``r < MIN_RANGE`` or non-finite coordinates are invalid (their direction is zero).
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"beams: points must be (K, 3), got {points.shape}")
    v = points - np.asarray(origin, np.float64)
    r = np.linalg.norm(v, axis=1)
    valid = np.isfinite(r) & (r >= MIN_RANGE)
    u = np.zeros_like(v)
    u[valid] = v[valid] / r[valid, None]
    return u, np.where(valid, r, 0.0), valid


def choose_rays(n_points: int, n_rays: int, rng: np.random.Generator) -> np.ndarray:
    """(min(n_rays, n_points),) int64 sorted indices of beams chosen uniformly without replacement."""
    if n_rays <= 0:
        raise ValueError(f"choose_rays: n_rays must be positive, got {n_rays}")
    if n_points <= n_rays:
        return np.arange(n_points, dtype=np.int64)
    return np.sort(rng.choice(n_points, size=n_rays, replace=False)).astype(np.int64)


@dataclass
class Queries:
    """Labelled query positions.

    xyz: (Q, 3) float32 positions; label: (Q,) float32, 1 occupied / 0 free;
    source: (Q,) int64 row of the beam (return point) each query was drawn from;
    kind: (Q,) int8 group (ALSO: behind / front / far; UnO: 1 occupied, 0 free).
    """

    xyz: np.ndarray
    label: np.ndarray
    source: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)


def also_queries(
    points: np.ndarray,
    origin: np.ndarray,
    n_queries: int,
    delta: float,
    rng: np.random.Generator,
) -> Queries:
    """ALSO's non-manifold queries for one scan (Boulch et al. 2023; split as in their code).

    points: (N, 3) returns; origin: (3,) sensor position. ``n_queries`` is split into
    ``n // 3`` in front, ``n // 3`` on the line of sight and the rest behind. Each group draws its
    own random beams (without replacement while the scan has enough), and per query
    ``U ~ Uniform(0, 1)``:

    * behind: ``p + delta * U * u`` -> occupied (1);
    * front:  ``p - delta * U * u`` -> free (0);
    * far:    ``o + U * (p - o)``   -> free (0), anywhere between the sensor and the return.
    """
    if n_queries < 3:
        raise ValueError(f"also_queries: need at least 3 queries, got {n_queries}")
    if delta <= 0:
        raise ValueError(f"also_queries: delta must be positive, got {delta}")
    u, r, valid = beams(points, origin)
    rows = np.flatnonzero(valid)
    if len(rows) == 0:
        raise ValueError("also_queries: the scan has no valid beam")
    origin = np.asarray(origin, np.float64)
    n_front = n_far = n_queries // 3
    n_behind = n_queries - n_front - n_far
    xyz, label, source, kind = [], [], [], []
    for group, n in ((ALSO_BEHIND, n_behind), (ALSO_FRONT, n_front), (ALSO_FAR, n_far)):
        pick = rows[rng.choice(len(rows), size=n, replace=n > len(rows))]
        s = rng.random(n)
        p = origin + u[pick] * r[pick, None]
        if group == ALSO_BEHIND:
            q = p + (delta * s)[:, None] * u[pick]
        elif group == ALSO_FRONT:
            q = p - (delta * s)[:, None] * u[pick]
        else:
            q = origin + (s * r[pick])[:, None] * u[pick]
        xyz.append(q)
        label.append(np.full(n, 1.0 if group == ALSO_BEHIND else 0.0))
        source.append(pick)
        kind.append(np.full(n, group))
    return Queries(
        xyz=np.concatenate(xyz).astype(np.float32),
        label=np.concatenate(label).astype(np.float32),
        source=np.concatenate(source).astype(np.int64),
        kind=np.concatenate(kind).astype(np.int8),
    )


def free_occupied_samples(
    points: np.ndarray,
    origin: np.ndarray,
    n_free: int,
    n_occupied: int,
    epsilon: float,
    rng: np.random.Generator,
) -> Queries:
    """UnO's balanced pseudo-labels along every beam ``origin -> points``.

    points: (R, 3) returns (already the chosen rays); origin: (3,) or (R, 3).
    Per valid beam: ``n_free`` samples ``o + U r u`` (free, 0) and ``n_occupied`` samples
    ``o + (r + U epsilon) u`` (occupied, 1), ``U ~ Uniform(0, 1)`` independently. Rows are grouped
    by beam (``n_free`` free then ``n_occupied`` occupied for beam 0, then beam 1, ...).
    """
    if n_free < 0 or n_occupied < 0 or n_free + n_occupied == 0:
        raise ValueError(f"free_occupied_samples: bad counts n_free={n_free}, n_occ={n_occupied}")
    if epsilon <= 0:
        raise ValueError(f"free_occupied_samples: epsilon must be positive, got {epsilon}")
    u, r, valid = beams(points, origin)
    rows = np.flatnonzero(valid)
    o = np.broadcast_to(np.asarray(origin, np.float64), (len(u), 3))[rows]
    u, r = u[rows], r[rows]
    k = n_free + n_occupied
    s = rng.random((len(rows), k))
    dist = np.concatenate([s[:, :n_free] * r[:, None], r[:, None] + epsilon * s[:, n_free:]], 1)
    xyz = o[:, None, :] + dist[..., None] * u[:, None, :]  # (R, k, 3)
    lab = np.concatenate([np.zeros(n_free), np.ones(n_occupied)])
    return Queries(
        xyz=xyz.reshape(-1, 3).astype(np.float32),
        label=np.tile(lab, len(rows)).astype(np.float32),
        source=np.repeat(rows, k).astype(np.int64),
        kind=np.tile(lab, len(rows)).astype(np.int8),
    )
