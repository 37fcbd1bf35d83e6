import numpy as np
import pytest

from topmos.geometry.neighbors import neighbor_pairs, radius_neighbors


def _brute(points, queries, radius, k):
    d = np.linalg.norm(queries[:, None] - points[None], axis=2)
    rows = []
    for i in range(len(queries)):
        inside = np.flatnonzero(d[i] <= radius)
        rows.append(inside[np.argsort(d[i, inside], kind="stable")][:k])
    return rows, d


def test_matches_brute_force_radius_search():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, size=(800, 3))
    qs = rng.uniform(-3.5, 3.5, size=(200, 3))
    idx, dist = radius_neighbors(pts, qs, 1.0, 8)
    ref, d = _brute(pts, qs, 1.0, 8)
    capped = 0
    for i in range(len(qs)):
        got = idx[i][idx[i] >= 0]
        assert len(got) == len(ref[i])
        # same set (ties broken arbitrarily are vanishingly unlikely with random floats)
        np.testing.assert_array_equal(np.sort(got), np.sort(ref[i]))
        np.testing.assert_allclose(dist[i, : len(got)], d[i, got])
        assert np.all(np.diff(dist[i, : len(got)]) >= 0)
        assert np.all(np.isinf(dist[i, len(got) :]))
        capped += (d[i] <= 1.0).sum() > 8
    assert capped > 10  # the cap was exercised


def test_ball_is_closed_and_empty_cases():
    pts = np.array([[1.0, 0, 0], [2.0, 0, 0]])
    idx, _ = radius_neighbors(pts, np.zeros((1, 3)), 1.0, 4)
    assert idx[0].tolist() == [0, -1, -1, -1]
    idx, _ = radius_neighbors(np.zeros((0, 3)), np.zeros((2, 3)), 1.0, 3)
    assert (idx == -1).all() and idx.shape == (2, 3)
    q, p = neighbor_pairs(np.array([[3, -1], [-1, -1], [0, 2]]))
    assert q.tolist() == [0, 2, 2] and p.tolist() == [3, 0, 2]
    with pytest.raises(ValueError):
        radius_neighbors(np.zeros((3, 2)), np.zeros((1, 3)), 1.0, 3)
