"""Neighbourhood queries: the points within a radius of each query, nearest first, capped.

ALSO's decoder reads every input point within 1 m of a query (at most 32). Its CUDA radius search
returns the first 32 hits in index order, a biased subset of the ball when points are in scan
order; this module returns the *nearest* ``max_neighbors`` within the radius instead (baselines.md
section 4 recommends this). KD-tree (scipy), numpy in and out.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def radius_neighbors(
    points: np.ndarray, queries: np.ndarray, radius: float, max_neighbors: int
) -> tuple[np.ndarray, np.ndarray]:
    """The nearest ``max_neighbors`` points within ``radius`` of every query (3D ball, closed).

    points: (N, 3); queries: (Q, 3), same frame.
    Returns ``(index (Q, K) int64, distance (Q, K) float64)`` with ``K = max_neighbors``, each
    row sorted by distance; missing neighbours are ``-1`` / ``inf``.
    """
    points = np.asarray(points, np.float64)
    queries = np.asarray(queries, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(
            f"radius_neighbors: points and queries must be (N, 3), got {points.shape}, "
            f"{queries.shape}"
        )
    if radius <= 0 or max_neighbors <= 0:
        raise ValueError(f"radius_neighbors: bad radius {radius} / max_neighbors {max_neighbors}")
    q, k = len(queries), int(max_neighbors)
    if len(points) == 0 or q == 0:
        return np.full((q, k), -1, np.int64), np.full((q, k), np.inf)
    tree = cKDTree(points)
    # a hair above the radius: cKDTree's bound is strict, ALSO's ball is closed
    dist, idx = tree.query(queries, k=k, distance_upper_bound=radius * (1 + 1e-9))
    dist = np.asarray(dist, np.float64).reshape(q, k)
    idx = np.asarray(idx, np.int64).reshape(q, k)
    missing = ~np.isfinite(dist) | (dist > radius)
    idx[missing] = -1
    dist[missing] = np.inf
    return idx, dist


def neighbor_pairs(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, K) padded neighbour table -> ``(query_row (P,), point_row (P,))`` for the valid pairs."""
    q, j = np.nonzero(index >= 0)
    return q.astype(np.int64), index[q, j].astype(np.int64)
