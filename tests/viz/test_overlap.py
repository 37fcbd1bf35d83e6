"""The overlap picture draws a sample stratified by class: every class stays visible."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.viz.overlap import plot_overlap_bev, stratified_sample


def test_stratified_sample_gives_each_class_an_equal_share():
    label = np.r_[np.ones(9000, np.uint8), np.zeros(600, np.uint8), np.full(40, 2, np.uint8)]
    keep = stratified_sample(label, 3000, seed=1)
    assert np.all(np.diff(keep) > 0) and len(keep) == 3000
    counts = np.bincount(label[keep], minlength=3)
    # unknown keeps its 40, free its 600, occupied takes what is left
    assert counts.tolist() == [600, 3000 - 640, 40]
    even = stratified_sample(np.repeat(np.arange(3, dtype=np.uint8), 5000), 3000)
    assert np.bincount(np.repeat(np.arange(3), 5000)[even]).tolist() == [1000, 1000, 1000]
    assert len(stratified_sample(label, 10**6)) == len(label)  # everything fits: all drawn
    assert len(stratified_sample(label, 0)) == 0
    assert len(np.unique(stratified_sample(label, 3000, seed=2))) == 3000  # no repeats
    with pytest.raises(ValueError, match="max_points"):
        stratified_sample(label, -1)


def test_picture_of_a_dominant_class_shows_every_class(tmp_path):
    """The stored order puts one class first (label, beam, ...): a picture capped at 30k must
    still draw free and unknown samples although 50k occupied ones come first."""
    rng = np.random.default_rng(0)
    label = np.r_[
        np.ones(50_000, np.uint8), np.zeros(20_000, np.uint8), np.full(5_000, 2, np.uint8)
    ]
    pos = rng.uniform(-40, 40, (len(label), 3)).astype(np.float32)
    cur = rng.uniform(-40, 40, (1000, 3))
    path, drawn = plot_overlap_bev(cur, pos, label, tmp_path / "ov.png", max_points=30_000)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # equal shares of 10k; unknown has 5k, its rest is shared by the two others
    assert drawn == {"free": 12_500, "occupied": 12_500, "unknown": 5_000}
    assert min(drawn.values()) > 0 and sum(drawn.values()) == 30_000
