"""Ground plane fit on a hand-made sloped street with objects standing on it."""

from __future__ import annotations

import numpy as np

from topmos.geometry.ground import fit_ground_plane, ground_mask


def street(seed: int = 0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-40, 40, (5000, 2))
    z = 0.03 * xy[:, 0] - 0.01 * xy[:, 1] - 1.8 + rng.normal(0, 0.02, 5000)
    ground = np.c_[xy, z]
    poles = np.c_[rng.uniform(-20, 20, (400, 2)), rng.uniform(-1.0, 3.0, 400)]
    return np.vstack([ground, poles]), len(ground)


def test_plane_is_recovered_and_objects_are_kept():
    pts, n_ground = street()
    coef = fit_ground_plane(pts)
    assert np.allclose(coef, [0.03, -0.01, -1.8], atol=0.01)
    m = ground_mask(pts, margin=0.3)
    near = np.hypot(pts[:, 0], pts[:, 1]) <= 30
    assert m[:n_ground][near[:n_ground]].mean() > 0.99
    heights = pts[n_ground:, 2] - (pts[n_ground:, 0] * 0.03 - pts[n_ground:, 1] * 0.01 - 1.8)
    assert not m[n_ground:][heights > 0.35].any()


def test_no_plane_without_enough_points():
    pts = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    assert fit_ground_plane(pts) is None
    assert not ground_mask(pts).any()
