"""The coplanarity normal option (``normal="unnormalised"``: the paper's ``d_i x a/|a|`` literally,
as the TOP authors' code) against the all-pairs reference; it changes the pair set and nothing
else."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from tests.geometry.test_overlap import SCENES, _scene
from tests.helpers.overlap_reference import reference_overlap
from topmos.geometry.overlap import coplanar_pairs, temporal_overlap

LITERAL = "unnormalised"


def _compare(cur, adj, a, theta, chunk_size=1 << 20):
    fast = temporal_overlap(cur, adj, a, theta, normal=LITERAL, chunk_size=chunk_size)
    ref = reference_overlap(cur, adj, a, theta, normal=LITERAL)
    assert len(fast) == len(ref["beam_index"]), (len(fast), len(ref["beam_index"]))
    for name in ("beam_index", "adjacent_index", "label", "scenario"):
        np.testing.assert_array_equal(getattr(fast, name), ref[name])
    np.testing.assert_allclose(fast.distance, ref["distance"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(fast.confidence, ref["confidence"], atol=1e-5, rtol=0)
    return fast


@pytest.mark.parametrize("name", sorted(SCENES))
def test_literal_normal_matches_the_all_pairs_reference(name):
    a, yaw, theta = SCENES[name]
    cur, adj = _scene(np.random.default_rng(zlib.crc32(name.encode())), a, yaw=yaw)
    fast = _compare(cur, adj, a, theta)
    assert len(fast) > 50


@pytest.mark.parametrize("seed", range(6))
def test_literal_normal_matches_the_reference_on_random_scenes(seed):
    rng = np.random.default_rng(2000 + seed)
    n, m = rng.integers(50, 200, size=2)
    cur = rng.normal(0, 1, (n, 3)) * rng.uniform(1, 40, (n, 1))
    a = rng.normal(0, 1, 3) * 10 ** rng.uniform(-2.5, 1.3)
    near = cur[rng.integers(0, n, m // 2)] + rng.normal(0, 0.3, (m // 2, 3))
    adj = np.concatenate([near, rng.normal(0, 15, (m - m // 2, 3))])
    _compare(
        cur, adj, a, float(10 ** rng.uniform(-2.5, -0.8)), chunk_size=int(rng.integers(7, 5000))
    )


def test_literal_pairs_are_the_all_pairs_matrix_and_a_superset_of_the_unit_ones():
    """What changes is the pair set (wider by 1/rho_i); the samples of the pairs both keep are
    the same."""
    a, yaw, theta = SCENES["forward"]
    cur, adj = _scene(np.random.default_rng(7), a, yaw=yaw)
    a = np.asarray(a, float)
    d_i = cur / np.linalg.norm(cur, axis=1, keepdims=True)
    d_j = (adj - a) / np.linalg.norm(adj - a, axis=1, keepdims=True)
    mask = np.abs(np.cross(d_i, a / np.linalg.norm(a)) @ d_j.T) <= np.sin(theta / 2)
    got = coplanar_pairs(cur, adj, a, theta, chunk_size=999, normal=LITERAL)
    np.testing.assert_array_equal(got[0], np.nonzero(mask)[0])
    np.testing.assert_array_equal(got[1], np.nonzero(mask)[1])
    unit = set(zip(*coplanar_pairs(cur, adj, a, theta), strict=True))
    literal = set(zip(*got, strict=True))
    assert unit < literal and len(literal) > 1.1 * len(unit)
    s_unit = temporal_overlap(cur, adj, a, theta)
    s_lit = temporal_overlap(cur, adj, a, theta, normal=LITERAL)
    shared = np.array(
        [(i, j) in unit for i, j in zip(s_lit.beam_index, s_lit.adjacent_index, strict=True)]
    )
    for name in ("beam_index", "adjacent_index", "distance", "label", "confidence", "scenario"):
        np.testing.assert_array_equal(getattr(s_lit, name)[shared], getattr(s_unit, name))


@pytest.mark.parametrize("margin", [-1e-13, 1e-13])
def test_literal_normal_on_its_coplanarity_boundary(margin):
    """Adjacent beams tilted by almost exactly sin(theta/2)/rho_i out of the reference plane (the
    literal test's boundary): the grouped window must still be conservative."""
    rng = np.random.default_rng(12)
    theta = 0.003
    a = np.array([1.3, 0.4, 0.1])
    cur = rng.normal(0, 1, (150, 3)) * rng.uniform(3, 30, (150, 1))
    d_i = cur / np.linalg.norm(cur, axis=1, keepdims=True)
    n = np.cross(d_i, a / np.linalg.norm(a))
    rho = np.linalg.norm(n, axis=1, keepdims=True)
    n /= rho
    in_plane = np.cross(n, a / np.linalg.norm(a))
    tilt = np.minimum(np.sin(theta / 2) / rho, 0.5) * (1 + margin) * rng.choice([-1, 1], (150, 1))
    d_j = in_plane * np.sqrt(1 - tilt**2) + n * tilt
    adj = a + d_j * rng.uniform(3, 30, (150, 1))
    fast = _compare(cur, adj, a, theta)
    if margin < 0:
        assert len(fast) > 0


def test_static_sensor_and_bad_values():
    a, yaw, theta = SCENES["static_ego"]
    cur, adj = _scene(np.random.default_rng(3), a, yaw=yaw)
    s_unit = temporal_overlap(cur, adj, a, theta)
    s_lit = temporal_overlap(cur, adj, a, theta, normal=LITERAL)  # no plane: no normal
    np.testing.assert_array_equal(s_unit.distance, s_lit.distance)
    with pytest.raises(ValueError, match="normal"):
        temporal_overlap(cur, adj, a, theta, normal="unit-ish")
