import numpy as np
import pytest
import torch

from tests.helpers.baseline_scene import make_sample
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.geometry.rays import ALSO_BEHIND
from topmos.pretext.also import AlsoConfig, AlsoTask
from topmos.pretext.registry import get_pretext

CFG = AlsoConfig(n_queries=96, hidden=32)


def _aug(seed=4):
    return Augmentation.sample(np.random.default_rng(seed), AugmentConfig(jitter_sigma=0.0))


def test_registered_with_its_defaults():
    assert get_pretext("also") is AlsoTask
    d = AlsoConfig()
    assert (d.n_queries, d.delta, d.radius, d.max_neighbors) == (2048, 0.1, 1.0, 32)


def test_targets_follow_the_augmentation():
    sample = make_sample()
    task = AlsoTask(16, CFG)
    aug = _aug()
    assert not np.allclose(aug.rotation, np.eye(3))
    t = task.make_targets(sample, aug, np.random.default_rng(0))
    pts = aug.positions(sample.current.points.astype(np.float64))
    q = t["query"].astype(np.float64)
    # occupied queries sit just behind an augmented hit, on its beam from the (augmented) sensor
    behind = t["kind"] == ALSO_BEHIND
    assert np.all(t["label"][behind] == 1) and np.all(t["label"][~behind] == 0)
    r_pts = np.linalg.norm(pts, axis=1)
    u = pts / r_pts[:, None]
    for qi in q[behind]:
        along = u @ qi
        off = np.linalg.norm(qi - along[:, None] * u, axis=1)
        ok = (off < 1e-4) & (along >= r_pts - 1e-4) & (along <= r_pts + 0.1 + 1e-4)
        assert ok.any()
    # pairs: offsets in the augmented frame, neighbours within the radius, labels copied
    np.testing.assert_allclose(
        t["pair_offset"], q[t["pair_query"]] - pts[t["pair_point"]], atol=1e-5
    )
    assert np.linalg.norm(t["pair_offset"], axis=1).max() <= 1.0 + 1e-5
    np.testing.assert_array_equal(t["pair_label"], t["label"][t["pair_query"]])
    assert np.bincount(t["pair_query"]).max() <= 32


def test_collate_offsets_point_rows():
    sample = make_sample()
    task = AlsoTask(16, CFG)
    rng = np.random.default_rng(0)
    t0 = task.make_targets(sample, _aug(1), rng)
    t1 = task.make_targets(sample, _aug(2), rng)
    n = len(sample.current)
    b = task.collate([t0, t1], [n, n])
    p0 = len(t0["pair_point"])
    assert b["pair_point"][:p0].tolist() == t0["pair_point"].tolist()
    assert (b["pair_point"][p0:] - n).tolist() == t1["pair_point"].tolist()
    assert (b["pair_query"][p0:] - len(t0["query"])).tolist() == t1["pair_query"].tolist()


def test_decoder_learns_on_fixed_features():
    torch.manual_seed(0)
    sample = make_sample()
    task = AlsoTask(16, CFG)
    rng = np.random.default_rng(0)
    n = len(sample.current)
    batch = task.collate([task.make_targets(sample, _aug(s), rng) for s in (1, 2)], [n, n])
    feats = torch.randn(2 * n, 16)
    opt = torch.optim.Adam(task.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss, logs = task.loss(feats, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.7 * losses[0]
    assert set(logs) >= {"bce", "iou_occupied", "accuracy"}


def test_intensity_head():
    sample = make_sample()
    task = AlsoTask(8, AlsoConfig(n_queries=30, hidden=16, intensity_weight=1.0))
    t = task.make_targets(sample, Augmentation.identity(), np.random.default_rng(0))
    near = t["pair_intensity"] >= 0
    np.testing.assert_allclose(t["pair_intensity"][near], 100.0 / 255.0, rtol=1e-6)
    n = len(sample.current)
    loss, logs = task.loss(torch.randn(n, 8), task.collate([t], [n]))
    assert "intensity_l1" in logs and torch.isfinite(loss)


def test_empty_scan_is_a_clear_error():
    sample = make_sample()
    sample.current = sample.current.select(np.zeros(len(sample.current), bool))
    with pytest.raises(ValueError, match="no current points"):
        AlsoTask(8, CFG).make_targets(sample, Augmentation.identity(), np.random.default_rng(0))
