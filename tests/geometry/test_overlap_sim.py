"""temporal_overlap against the all-pairs reference on (subsampled) simulated LiDAR keyframes.

Real scan patterns contain what random scenes rarely do: beams along the direction of travel
(nearly parallel to the baseline and to each other), rings of equal elevation, long flat ground.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers.overlap_reference import reference_overlap
from topmos.data.sample import SampleBuilder
from topmos.data.simulator import simulate_keyframes
from topmos.geometry.overlap import temporal_overlap


@pytest.fixture(scope="module")
def sample():
    seq = simulate_keyframes("nuscenes-small", 4, seed=3)
    return SampleBuilder(seq, n_input=1, n_past=1, n_future=2)[1]


@pytest.mark.parametrize("slot", [0, 1, 2])
def test_simulated_keyframe_matches_reference(sample, slot):
    rng = np.random.default_rng(slot)
    cur = sample.current.points
    adj = sample.adjacent[slot]
    ci = np.sort(rng.choice(len(cur), min(len(cur), 900), replace=False))
    aj = np.sort(rng.choice(len(adj.points), min(len(adj.points), 900), replace=False))
    # keep the beams pointing along the travel direction (the ill-conditioned ones) as well
    a_hat = adj.origin / np.linalg.norm(adj.origin)
    d = cur / np.linalg.norm(cur, axis=1, keepdims=True)
    ci = np.union1d(ci, np.argsort(-np.abs(d @ a_hat))[:60])
    c, p = cur[ci], adj.points[aj]
    for theta in (0.003, 0.02):
        fast = temporal_overlap(c, p, adj.origin, theta)
        ref = reference_overlap(c, p, adj.origin, theta)
        assert len(fast) == len(ref["beam_index"]) > 20
        np.testing.assert_array_equal(fast.beam_index, ref["beam_index"])
        np.testing.assert_array_equal(fast.adjacent_index, ref["adjacent_index"])
        np.testing.assert_array_equal(fast.label, ref["label"])
        np.testing.assert_array_equal(fast.scenario, ref["scenario"])
        np.testing.assert_allclose(fast.distance, ref["distance"], atol=1e-4, rtol=0)
