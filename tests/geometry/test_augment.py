import numpy as np

from topmos.geometry.augment import Augmentation, AugmentConfig


def test_targets_stay_aligned_with_inputs():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(100, 3)) * 10
    r = np.linalg.norm(pts, axis=1)
    d = pts / r[:, None]
    for seed in range(10):
        aug = Augmentation.sample(np.random.default_rng(seed), AugmentConfig(jitter_sigma=0.0))
        # a target on the beam at the hit distance lands on the transformed hit point
        target = aug.directions(d) * aug.distances(r)[:, None]
        np.testing.assert_allclose(target, aug.input_points(pts, rng), atol=1e-9)
        # directions stay unit, rotation orthogonal with det +-1
        np.testing.assert_allclose(np.linalg.norm(aug.directions(d), axis=1), 1.0, atol=1e-12)
        assert abs(abs(np.linalg.det(aug.rotation)) - 1) < 1e-12


def test_jitter_only_on_inputs_and_bounded():
    aug = Augmentation.sample(np.random.default_rng(0), AugmentConfig(jitter_sigma=0.5))
    pts = np.zeros((1000, 3))
    moved = aug.input_points(pts, np.random.default_rng(1))
    assert np.abs(moved).max() <= 0.05 + 1e-12 and np.abs(moved).max() > 0
    np.testing.assert_array_equal(aug.positions(pts), pts)


def test_disabled_is_identity():
    aug = Augmentation.sample(np.random.default_rng(0), AugmentConfig(enabled=False))
    x = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(aug.positions(x), x)
