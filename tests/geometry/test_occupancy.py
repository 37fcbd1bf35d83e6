"""Reconstruction samples and class-balanced subsampling."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.geometry.occupancy import balanced_subsample, reconstruction_samples
from topmos.geometry.overlap import FREE, OCCUPIED, UNKNOWN


def test_reconstruction_samples_intervals_and_layout():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 1, (200, 3)) * rng.uniform(0.5, 60, (200, 1))
    pts[7] = 0.0  # not a beam
    s = reconstruction_samples(pts, np.random.default_rng(1), n_occupied=5, n_free=25)
    assert len(s) == 199 * 30
    assert s.beam_index.dtype == np.int32 and s.distance.dtype == np.float32
    assert 7 not in set(s.beam_index.tolist())
    r = np.linalg.norm(pts, axis=1).astype(np.float32)[s.beam_index]
    occ, free = s.label == OCCUPIED, s.label == FREE
    assert occ.sum() == 199 * 5 and free.sum() == 199 * 25
    assert (s.distance[occ] > r[occ]).all()
    assert (s.distance[occ] <= r[occ] - np.log(0.9) + 1e-5).all()
    assert (s.distance[free] > 0).all() and (s.distance[free] < r[free]).all()
    # per beam: 5 occupied then 25 free, contiguous
    lab = s.label.reshape(199, 30)
    assert (lab[:, :5] == OCCUPIED).all() and (lab[:, 5:] == FREE).all()
    # positions lie on the beams
    pos = s.positions(pts)
    d = pts[s.beam_index] / np.linalg.norm(pts[s.beam_index], axis=1, keepdims=True)
    np.testing.assert_allclose(np.cross(pos, d), 0, atol=1e-4)


def test_reconstruction_samples_are_uniform_and_seeded():
    pts = np.array([[10.0, 0.0, 0.0]] * 4000)
    s = reconstruction_samples(pts, np.random.default_rng(3))
    free = s.distance[s.label == FREE]
    occ = s.distance[s.label == OCCUPIED] - 10.0
    # uniform on (0, 10): mean 5, sd 10/sqrt(12); occupied uniform on (0, -ln 0.9]
    assert abs(free.mean() - 5.0) < 0.05 and abs(free.std() - 10 / np.sqrt(12)) < 0.05
    assert abs(occ.mean() + np.log(0.9) / 2) < 0.002
    again = reconstruction_samples(pts, np.random.default_rng(3))
    np.testing.assert_array_equal(s.distance, again.distance)
    other = reconstruction_samples(pts, np.random.default_rng(4))
    assert not np.array_equal(s.distance, other.distance)


def test_reconstruction_samples_bad_input():
    with pytest.raises(ValueError, match="current_points"):
        reconstruction_samples(np.zeros((3, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="lambda_occ"):
        reconstruction_samples(np.ones((3, 3)), np.random.default_rng(0), lambda_occ=1.5)


def test_balanced_subsample_ratios():
    rng = np.random.default_rng(0)
    label = np.array([FREE] * 1000 + [OCCUPIED] * 20 + [UNKNOWN] * 300, np.uint8)
    rng.shuffle(label)
    idx = balanced_subsample(label, np.random.default_rng(1))
    assert (np.diff(idx) > 0).all()
    c = np.bincount(label[idx], minlength=3)
    assert c.tolist() == [100, 20, 20]
    # every occupied sample is kept
    assert set(np.flatnonzero(label == OCCUPIED)) <= set(idx.tolist())
    capped = balanced_subsample(label, np.random.default_rng(1), free_ratio=10, unknown_ratio=5)
    assert np.bincount(label[capped], minlength=3).tolist() == [200, 20, 100]
    keep_all = balanced_subsample(label, np.random.default_rng(1), None, None)
    assert len(keep_all) == len(label)
    # fewer available than wanted: all of them
    few = balanced_subsample(label, np.random.default_rng(1), free_ratio=100, unknown_ratio=100)
    assert np.bincount(label[few], minlength=3).tolist() == [1000, 20, 300]
    # seeded: same generator state, same subset; another seed, another subset
    np.testing.assert_array_equal(idx, balanced_subsample(label, np.random.default_rng(1)))
    assert not np.array_equal(idx, balanced_subsample(label, np.random.default_rng(2)))


def test_balanced_subsample_without_occupied():
    label = np.array([FREE] * 10 + [UNKNOWN] * 3, np.uint8)
    assert len(balanced_subsample(label, np.random.default_rng(0))) == 0
    assert len(balanced_subsample(label, np.random.default_rng(0), None, 1.0)) == 10
    with pytest.raises(ValueError, match="ratios"):
        balanced_subsample(label, np.random.default_rng(0), free_ratio=-1)
