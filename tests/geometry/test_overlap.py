"""temporal_overlap against the all-pairs reference, hand-computed cases and invariants."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from tests.helpers.overlap_reference import reference_overlap
from topmos.geometry.overlap import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    OverlapSamples,
    coplanar_pairs,
    temporal_overlap,
)


def _cast(origin, dirs, spheres):
    """Ray-cast a tiny world (ground z=-1.7, cylinder wall r=30 about (0,0), spheres)."""
    t = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (-1.7 - origin[2]) / dirs[:, 2]
    t = np.where(tg > 0, np.minimum(t, tg), t)
    # vertical cylinder x^2 + y^2 = 30^2 (origin inside)
    A = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
    B = 2 * (origin[0] * dirs[:, 0] + origin[1] * dirs[:, 1])
    C = origin[0] ** 2 + origin[1] ** 2 - 30.0**2
    with np.errstate(invalid="ignore", divide="ignore"):
        tc = (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)
    t = np.where(np.isfinite(tc) & (tc > 0), np.minimum(t, tc), t)
    for centre, radius in spheres:
        oc = origin - np.asarray(centre)
        b = dirs @ oc
        disc = b * b - (oc @ oc - radius**2)
        with np.errstate(invalid="ignore"):
            ts = -b - np.sqrt(disc)
        t = np.where((disc > 0) & (ts > 0), np.minimum(t, ts), t)
    ok = np.isfinite(t)
    return origin + dirs[ok] * t[ok, None]


def _lidar_dirs(rng, n_rings=8, n_az=40, yaw=0.0, jitter=2e-3):
    el = np.deg2rad(np.linspace(-25, 8, n_rings))[:, None] + rng.normal(0, jitter, (n_rings, n_az))
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)[None] + rng.uniform(0, 0.01)
    az = az + rng.normal(0, jitter, (n_rings, n_az)) + yaw
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az], -1)
    return d.reshape(-1, 3)


def _scene(rng, a, yaw=0.0, moving=((8.0, 2.0, -0.8), 1.0), shift=(1.5, 0.0, 0.0), **kw):
    """Current scan at 0 and an adjacent scan at ``a`` (rotated by yaw), in the current frame."""
    static = [((-6.0, -5.0, -0.5), 1.5), ((3.0, -9.0, 0.0), 2.0)]
    cur = _cast(np.zeros(3), _lidar_dirs(rng, **kw), static + [moving])
    moved = (tuple(np.asarray(moving[0]) + np.asarray(shift)), moving[1])
    adj = _cast(np.asarray(a, float), _lidar_dirs(rng, yaw=yaw, **kw), static + [moved])
    return cur, adj


def _compare(cur, adj, a, theta, **kw):
    fast = temporal_overlap(cur, adj, a, theta, **kw)
    ref = reference_overlap(cur, adj, a, theta, **kw)
    assert len(fast) == len(ref["beam_index"]), (len(fast), len(ref["beam_index"]))
    np.testing.assert_array_equal(fast.beam_index, ref["beam_index"])
    np.testing.assert_array_equal(fast.adjacent_index, ref["adjacent_index"])
    np.testing.assert_array_equal(fast.label, ref["label"])
    np.testing.assert_array_equal(fast.scenario, ref["scenario"])
    np.testing.assert_allclose(fast.distance, ref["distance"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(fast.confidence, ref["confidence"], atol=1e-5, rtol=0)
    return fast


SCENES = {
    # name: (origin a of the adjacent scan, its yaw, theta)
    "forward": ((2.0, 0.0, 0.0), 0.0, 0.003),
    "forward_wide_theta": ((2.0, 0.0, 0.0), 0.0, 0.03),
    "reversing": ((-1.5, 0.0, 0.0), 0.0, 0.01),
    "turning": ((3.0, 1.0, 0.02), 0.3, 0.01),
    "lateral": ((0.0, 1.2, 0.0), 0.0, 0.02),
    "vertical": ((0.0, 0.0, 0.7), 0.0, 0.02),
    "tiny_baseline": ((0.0015, 0.0006, 0.0), 0.0, 0.02),
    "large_baseline": ((25.0, -8.0, 0.3), -0.5, 0.01),
    "static_ego": ((0.0, 0.0, 0.0), 0.0, 0.02),
    "almost_static": ((0.0004, -0.0003, 0.0), 0.01, 0.03),
    "big_theta": ((1.0, 0.5, 0.0), 0.1, 0.1),
}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_matches_all_pairs_reference_on_structured_scenes(name):
    a, yaw, theta = SCENES[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    cur, adj = _scene(rng, a, yaw=yaw)
    fast = _compare(cur, adj, a, theta)
    assert len(fast) > 50, f"{name}: scene too poor to test anything ({len(fast)} samples)"


def test_structured_scenes_cover_both_scenarios_and_all_labels():
    seen_scen, seen_lab = set(), set()
    for name, (a, yaw, theta) in SCENES.items():
        cur, adj = _scene(np.random.default_rng(zlib.crc32(name.encode())), a, yaw=yaw)
        s = temporal_overlap(cur, adj, a, theta)
        seen_scen |= set(np.unique(s.scenario).tolist())
        seen_lab |= set(np.unique(s.label).tolist())
    assert seen_scen == {1, 2}
    assert seen_lab == {FREE, OCCUPIED, UNKNOWN}


@pytest.mark.parametrize("seed", range(12))
def test_matches_reference_on_random_scenes(seed):
    rng = np.random.default_rng(1000 + seed)
    n, m = rng.integers(50, 250, size=2)
    cur = rng.normal(0, 1, (n, 3)) * rng.uniform(1, 40, (n, 1))
    # Some adjacent hits near current hits (overlap), the rest anywhere.
    a = rng.normal(0, 1, 3) * 10 ** rng.uniform(-2.5, 1.3)
    if seed % 4 == 0:
        a = a * 1e-4  # static
    near = cur[rng.integers(0, n, m // 2)] + rng.normal(0, 0.3, (m // 2, 3))
    far = rng.normal(0, 15, (m - m // 2, 3))
    adj = np.concatenate([near, far])
    theta = float(10 ** rng.uniform(-2.5, -0.8))
    _compare(
        cur,
        adj,
        a,
        theta,
        max_range=float(rng.uniform(20, 100)),
        min_confidence=float(rng.uniform(0.05, 0.5)),
    )


def test_small_chunks_give_the_same_result():
    rng = np.random.default_rng(5)
    a = (1.0, 0.3, 0.0)
    cur, adj = _scene(rng, a)
    big = temporal_overlap(cur, adj, a, 0.02)
    small = temporal_overlap(cur, adj, a, 0.02, chunk_size=17)
    for f in ("beam_index", "adjacent_index", "distance", "label", "confidence", "scenario"):
        np.testing.assert_array_equal(getattr(big, f), getattr(small, f))
    sb = temporal_overlap(cur, adj, (0, 0, 0), 0.02)
    ss = temporal_overlap(cur, adj, (0, 0, 0), 0.02, chunk_size=5)
    np.testing.assert_array_equal(sb.adjacent_index, ss.adjacent_index)


def test_beams_along_the_baseline():
    """Adjacent beams within theta/2 of the baseline are coplanar with every current beam."""
    rng = np.random.default_rng(3)
    a = np.array([2.0, 0.0, 0.0])
    cur = rng.normal(0, 1, (120, 3)) * 10
    adj = np.concatenate(
        [
            a + np.array([[10.0, 0.0, 0.0], [-7.0, 0.0, 0.0], [5.0, 0.004, 0.0]]),
            rng.normal(0, 8, (60, 3)),
        ]
    )
    cur = np.concatenate([cur, [[7.0, 0.0, 0.0], [3.0, 1e-7, 0.0]]])  # current beams on the axis
    # antiparallel pairs (parallel centre lines, skipped) and nearly antiparallel ones
    d = np.array([5.0, 5.0, 1.0]) / np.sqrt(51.0)
    cur = np.concatenate([cur, [d * 9.0, d * 12.0]])
    adj = np.concatenate([adj, [a - 4.0 * d, a - 6.0 * d + np.array([0.0, 0.0, 1e-4])]])
    _compare(cur, adj, a, 0.003)


def test_hand_computed_scenario_1():
    """Current beam along +x hitting a wall at 10 m; adjacent sensor at (0, -5, 0) looking at
    (6, 0, 0) and hitting something at (8, 4/3*... ) beyond: the centre lines cross at x=6."""
    cur = np.array([[10.0, 0.0, 0.0]])
    a = np.array([0.0, -5.0, 0.0])
    d = np.array([6.0, 5.0, 0.0]) / np.hypot(6, 5)
    r_j = np.hypot(6, 5) + 0.05  # the adjacent beam ends 5 cm past the crossing
    adj = a + d * r_j
    s = temporal_overlap(cur, adj[None], a, 0.003)
    assert len(s) == 1 and s.scenario[0] == 1
    assert s.distance[0] == pytest.approx(6.0, abs=1e-5)
    # u = |q - a| = sqrt(61) < r_j: free
    assert s.label[0] == FREE and s.confidence[0] == pytest.approx(1.0)
    # Now the adjacent beam stops 0.5 m short of the crossing: q lies 0.5 m behind its hit.
    adj2 = a + d * (np.hypot(6, 5) - 0.5)
    s2 = temporal_overlap(cur, adj2[None], a, 0.003)
    assert s2.label[0] == UNKNOWN and s2.confidence[0] == pytest.approx(np.exp(-0.5), rel=1e-5)
    adj3 = a + d * (np.hypot(6, 5) - 0.05)
    s3 = temporal_overlap(cur, adj3[None], a, 0.003)
    assert s3.label[0] == OCCUPIED and s3.confidence[0] == pytest.approx(np.exp(-0.05), rel=1e-5)
    # Out of plane by more than theta/2: no pair.
    adj4 = adj + np.array([0.0, 0.0, 0.05])
    assert len(temporal_overlap(cur, adj4[None], a, 0.003)) == 0
    # Too far behind the adjacent hit (w < min_confidence): dropped.
    adj5 = a + d * (np.hypot(6, 5) - 3.0)
    assert len(temporal_overlap(cur, adj5[None], a, 0.003)) == 0


def test_hand_computed_static_sensor():
    cur = np.array([[10.0, 0.0, 0.0]])
    # within theta of the current beam: 0 and 2; 1 is 0.05 rad away
    adj = np.array([[12.0, 0.01, 0.0], [8.0, 0.0, 0.4], [9.95, 0.005, 0.0]])
    s = temporal_overlap(cur, adj, np.zeros(3), 0.003)
    np.testing.assert_array_equal(s.adjacent_index, [0, 0, 0, 2, 2, 2])
    assert (s.scenario == 2).all()
    # s1 = r_i = 10, s2 = p_j . d_i, s3 = midpoint; all in front of adjacent 0's hit (free);
    # for adjacent 2 (hit at ~9.95 m) s2 is just in front (free), 9.975 and 10 are 2.5 and 5 cm
    # behind the hit: occupied (w = exp(-0.05) > 0.9).
    np.testing.assert_allclose(s.distance, [10.0, 11.0, 12.0, 9.95, 9.975, 10.0], atol=1e-4)
    np.testing.assert_array_equal(s.label, [FREE, FREE, FREE, FREE, OCCUPIED, OCCUPIED])
    np.testing.assert_allclose(s.confidence[-1], np.exp(-0.05), rtol=1e-4)


def test_output_types_sorting_and_positions():
    rng = np.random.default_rng(9)
    a = (1.5, 0.2, 0.0)
    cur, adj = _scene(rng, a)
    s = temporal_overlap(cur, adj, a, 0.02)
    assert s.beam_index.dtype == np.int32 and s.adjacent_index.dtype == np.int32
    assert s.distance.dtype == np.float32 and s.confidence.dtype == np.float32
    assert s.label.dtype == np.uint8 and s.scenario.dtype == np.uint8
    key = np.lexsort((s.distance, s.adjacent_index, s.beam_index))
    np.testing.assert_array_equal(key, np.arange(len(s)))
    pos = s.positions(cur)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), s.distance, rtol=1e-5)
    assert sum(s.counts().values()) == len(s)
    assert len(s.select(s.label == FREE)) == s.counts()["free"]
    assert len(OverlapSamples.empty()) == 0


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="current_points"):
        temporal_overlap(np.zeros((3, 2)), np.zeros((3, 3)), np.zeros(3), 0.003)
    with pytest.raises(ValueError, match="beam_divergence"):
        temporal_overlap(np.ones((3, 3)), np.ones((3, 3)), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        temporal_overlap(np.full((3, 3), np.nan), np.ones((3, 3)), np.zeros(3), 0.003)
    assert len(temporal_overlap(np.zeros((0, 3)), np.ones((3, 3)), np.ones(3), 0.003)) == 0


@pytest.mark.parametrize("margin", [-1e-13, 1e-13, 1e-9])
def test_pairs_on_the_coplanarity_boundary(margin):
    """Adjacent beams tilted out of the reference plane by almost exactly theta/2: the window
    must be conservative so that the exact test, not the window, decides."""
    rng = np.random.default_rng(11)
    theta = 0.003
    a = np.array([1.3, 0.4, 0.1])
    cur = rng.normal(0, 1, (150, 3)) * rng.uniform(3, 30, (150, 1))
    d_i = cur / np.linalg.norm(cur, axis=1, keepdims=True)
    n = np.cross(d_i, a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    in_plane = np.cross(n, a / np.linalg.norm(a))  # a direction inside each reference plane
    tilt = np.sin(theta / 2) * (1 + margin) * rng.choice([-1, 1], (150, 1))
    d_j = in_plane * np.sqrt(1 - tilt**2) + n * tilt
    adj = a + d_j * rng.uniform(3, 30, (150, 1))
    fast = _compare(cur, adj, a, theta)
    if margin < 0:
        assert len(fast) > 0


@pytest.mark.parametrize("name", ["forward", "turning", "lateral", "static_ego", "big_theta"])
def test_coplanar_pairs_match_an_all_pairs_matrix(name):
    a, yaw, theta = SCENES[name]
    cur, adj = _scene(np.random.default_rng(zlib.crc32(name.encode())), a, yaw=yaw)
    a = np.asarray(a, float)
    d_i = cur / np.linalg.norm(cur, axis=1, keepdims=True)
    d_j = (adj - a) / np.linalg.norm(adj - a, axis=1, keepdims=True)
    if np.linalg.norm(a) < 1e-3:
        mask = np.arccos(np.clip(d_i @ d_j.T, -1, 1)) <= theta
    else:
        n = np.cross(d_i, a)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        mask = np.abs(n @ d_j.T) <= np.sin(theta / 2)
    want_i, want_j = np.nonzero(mask)
    got_i, got_j = coplanar_pairs(cur, adj, a, theta, chunk_size=1000)
    np.testing.assert_array_equal(got_i, want_i)
    np.testing.assert_array_equal(got_j, want_j)
