import numpy as np
import pytest

from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.geometry.grid import BoxGrid
from topmos.geometry.rays import (
    ALSO_BEHIND,
    ALSO_FAR,
    ALSO_FRONT,
    also_queries,
    beams,
    choose_rays,
    free_occupied_samples,
)


def _ray_coords(q, origin, hit):
    """Distance along the beam origin->hit and distance off it, per query."""
    u = (hit - origin) / np.linalg.norm(hit - origin, axis=1, keepdims=True)
    v = q - origin
    along = np.einsum("ij,ij->i", v, u)
    off = np.linalg.norm(v - along[:, None] * u, axis=1)
    return along, off


def test_beams_drop_degenerate():
    u, r, ok = beams(np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0, 0]]), np.zeros(3))
    np.testing.assert_allclose(u[0], [0.6, 0.8, 0.0])
    assert r[0] == pytest.approx(5.0)
    assert ok.tolist() == [True, False, False]


def test_also_queries_on_hand_built_rays():
    # three beams from an off-centre sensor, hits at known ranges
    origin = np.array([1.0, -2.0, 0.5])
    hits = origin + np.array([[10.0, 0, 0], [0, 5.0, 0], [3.0, 4.0, 0]])
    q = also_queries(hits, origin, 300, delta=0.1, rng=np.random.default_rng(0))
    assert len(q) == 300
    assert (q.kind == ALSO_FRONT).sum() == 100 and (q.kind == ALSO_FAR).sum() == 100
    r = np.linalg.norm(hits - origin, axis=1)[q.source]
    along, off = _ray_coords(q.xyz.astype(np.float64), origin, hits[q.source])
    assert off.max() < 1e-5  # every query is on its beam
    behind, front, far = (q.kind == k for k in (ALSO_BEHIND, ALSO_FRONT, ALSO_FAR))
    # occupied just after the hit, free just before, free anywhere on the line of sight
    assert np.all(q.label[behind] == 1) and np.all(q.label[front | far] == 0)
    assert np.all((along[behind] >= r[behind] - 1e-5) & (along[behind] <= r[behind] + 0.1 + 1e-5))
    assert np.all((along[front] <= r[front] + 1e-5) & (along[front] >= r[front] - 0.1 - 1e-5))
    assert np.all((along[far] >= -1e-5) & (along[far] <= r[far] + 1e-5))
    # the far group really spreads over the line of sight
    assert (along[far] / r[far]).min() < 0.2 and (along[far] / r[far]).max() > 0.8


def test_also_queries_reject_bad_input():
    with pytest.raises(ValueError, match="no valid beam"):
        also_queries(np.zeros((4, 3)), np.zeros(3), 30, 0.1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="delta"):
        also_queries(np.ones((4, 3)), np.zeros(3), 30, 0.0, np.random.default_rng(0))


def test_free_occupied_labels_on_known_ray():
    origin = np.array([0.0, 0.0, 1.0])
    hit = np.array([[0.0, 8.0, 1.0], [6.0, 0.0, -1.0]])
    q = free_occupied_samples(hit, origin, 10, 7, epsilon=0.1, rng=np.random.default_rng(1))
    assert len(q) == 2 * 17
    assert q.label.sum() == 14  # balanced as asked, per ray
    along, off = _ray_coords(q.xyz.astype(np.float64), origin, hit[q.source])
    r = np.linalg.norm(hit - origin, axis=1)[q.source]
    assert off.max() < 1e-5
    free, occ = q.label == 0, q.label == 1
    assert np.all(along[free] < r[free] + 1e-5) and np.all(along[free] >= -1e-6)
    assert np.all(along[occ] >= r[occ] - 1e-5) and np.all(along[occ] <= r[occ] + 0.1 + 1e-5)
    # rows are grouped per ray: 10 free then 7 occupied
    np.testing.assert_array_equal(q.label[:17], [0] * 10 + [1] * 7)
    np.testing.assert_array_equal(q.source, np.repeat([0, 1], 17))


def test_samples_follow_the_augmentation():
    """Sampling after transforming hits and origin == transforming samples (uniforms scaled)."""
    rng = np.random.default_rng(5)
    origin = np.array([2.0, 1.0, 0.3])
    hits = rng.normal(size=(50, 3)) * 10
    aug = Augmentation.sample(np.random.default_rng(9), AugmentConfig(jitter_sigma=0.0))
    q = free_occupied_samples(
        aug.positions(hits), aug.positions(origin[None])[0], 3, 3, 0.1, np.random.default_rng(2)
    )
    # occupied samples lie on the augmented beam, just behind the augmented hit
    ah, ao = aug.positions(hits)[q.source], aug.positions(origin[None])[0]
    along, off = _ray_coords(q.xyz.astype(np.float64), ao, ah)
    r = np.linalg.norm(ah - ao, axis=1)
    occ = q.label == 1
    assert off.max() < 1e-4
    assert np.all((along[occ] >= r[occ] - 1e-4) & (along[occ] <= r[occ] + 0.1 + 1e-4))


def test_choose_rays():
    idx = choose_rays(100, 10, np.random.default_rng(0))
    assert len(np.unique(idx)) == 10 and idx.max() < 100
    np.testing.assert_array_equal(choose_rays(5, 10, np.random.default_rng(0)), np.arange(5))


def test_box_grid():
    g = BoxGrid.from_bounds((-2, -1, 0, 2, 1, 1), 0.5)
    assert g.shape_xyz == (8, 4, 2) and g.shape_zyx == (2, 4, 8)
    occ = g.occupancy(np.array([[-1.9, -0.9, 0.1], [1.99, 0.99, 0.99], [5, 0, 0]]))
    assert occ.sum() == 2 and occ[0, 0, 0] and occ[1, 3, 7]
    with pytest.raises(ValueError, match="whole number"):
        BoxGrid((0, 0, 0), (1, 1, 1), 0.3)
