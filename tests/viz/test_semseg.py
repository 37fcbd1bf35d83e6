"""The semantic BEV picture: three panels, the error counts, and its input checks."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.data.label_spaces import NUSCENES_16
from topmos.viz.semseg import IGNORED_COLOR, class_colors, plot_semseg_bev


def test_picture_is_written_and_checks_its_inputs(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (300, 3))
    gt = rng.integers(0, 17, 300)
    pred = np.where(rng.random(300) < 0.7, gt, rng.integers(0, 17, 300))
    path = plot_semseg_bev(pts, gt, pred, NUSCENES_16.class_names, tmp_path / "a.png", "t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*"))  # written atomically
    with pytest.raises(ValueError, match="must be"):
        plot_semseg_bev(pts[:-1], gt, pred, NUSCENES_16.class_names, tmp_path / "b.png")
    with pytest.raises(ValueError, match="outside 0..16"):
        plot_semseg_bev(pts, gt, pred + 17, NUSCENES_16.class_names, tmp_path / "c.png")


def test_class_colours_are_distinct_and_ignored_is_grey():
    c = class_colors(17)
    assert c.shape == (17, 3) and tuple(c[0]) == IGNORED_COLOR
    assert len({tuple(x) for x in c[1:]}) == 16
