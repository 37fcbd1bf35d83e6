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


def test_perturbation_and_shift_options():
    """The TOP authors' extra rotation perturbation and global shift: off, nothing changes (not
    even the random draws); on, every position and direction gets the same affine map."""
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 3)) * 10
    r = np.linalg.norm(pts, axis=1)
    d = pts / r[:, None]
    base = AugmentConfig(jitter_sigma=0.0)
    opts = AugmentConfig(jitter_sigma=0.0, perturb_sigma=0.06, perturb_clip=0.18, shift=0.1)
    for seed in range(10):
        plain = Augmentation.sample(np.random.default_rng(seed), base)
        assert plain.translation is None and abs(plain.rotation[2, 2]) == 1.0  # about z only
        g = np.random.default_rng(seed)
        aug = Augmentation.sample(g, opts)
        # the same yaw, flips and scale as without the options (drawn first), then the extras
        assert aug.scale == plain.scale
        assert abs(abs(np.linalg.det(aug.rotation)) - 1) < 1e-12
        np.testing.assert_allclose(aug.rotation @ aug.rotation.T, np.eye(3), atol=1e-12)
        tilt = np.arccos(np.clip(abs(aug.rotation[2, 2]), -1, 1))
        assert 0 < tilt <= np.sqrt(2) * 0.18 + 1e-9  # at most the clipped x and y angles
        assert np.all(np.abs(aug.translation) <= 0.1) and np.any(aug.translation != 0)
        np.testing.assert_allclose(aug.positions(np.zeros((1, 3)))[0], aug.translation)
        # a target at the hit distance along the augmented beam is the augmented hit point
        np.testing.assert_allclose(aug.along(aug.directions(d), r), aug.positions(pts), atol=1e-9)
        np.testing.assert_allclose(aug.input_points(pts, g), aug.positions(pts), atol=1e-12)
    # a huge sigma is clipped to +-clip on every axis
    big = Augmentation.sample(
        np.random.default_rng(0), AugmentConfig(perturb_sigma=50.0, flip=False, rotation=False)
    )
    ang = np.arccos(np.clip(big.rotation[2, 2], -1, 1))
    assert ang > 0.18 and ang <= np.sqrt(2) * 0.18 + 1e-9
    # the settings section builds the config with the options
    from topmos.config import AugmentSettings

    built = AugmentSettings(perturb_sigma=0.06, shift=0.1).build()
    assert (built.perturb_sigma, built.perturb_clip, built.shift) == (0.06, 0.18, 0.1)
