import numpy as np
import pytest
import torch

from tests.helpers.baseline_scene import make_sample
from topmos.data.scan import Scan
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.geometry.rays import ALSO_BEHIND, ALSO_FAR
from topmos.pretext.also import AlsoConfig, AlsoTask, intensity_targets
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


def _with_intensity(sample, values):
    sample.current = Scan(
        points=sample.current.points,
        intensity=values,
        timestamp=0.0,
        pose=sample.current.pose,
    )
    return sample


def test_intensity_targets_sit_on_their_augmented_returns():
    """Every supervised pair's target is the intensity (/255) of the augmented return whose beam
    its query lies on, within delta of it; line-of-sight queries are not supervised."""
    sample = make_sample()
    n = len(sample.current)
    inten = (np.arange(n) * 7 % 250 + 3).astype(np.float32)  # distinct-ish, nuScenes range
    sample = _with_intensity(sample, inten)
    task = AlsoTask(8, AlsoConfig(n_queries=90, hidden=16))  # intensity on by default (weight 1)
    assert task.config.intensity_weight == 1.0
    aug = _aug(5)
    t = task.make_targets(sample, aug, np.random.default_rng(1))
    pts = aug.positions(sample.current.points.astype(np.float64))
    r = np.linalg.norm(pts, axis=1)
    u = pts / r[:, None]
    q = t["query"].astype(np.float64)
    sup = t["pair_intensity"] >= 0
    assert sup.any() and (~sup).any()
    np.testing.assert_array_equal(t["kind"][t["pair_query"][~sup]], ALSO_FAR)
    assert not np.any(t["kind"][t["pair_query"][sup]] == ALSO_FAR)
    for qi in np.unique(t["pair_query"][sup]):
        along = u @ q[qi]
        on_beam = np.linalg.norm(q[qi] - along[:, None] * u, axis=1) < 1e-4
        near = on_beam & (np.abs(along - r) <= 0.1 + 1e-4)
        targets = t["pair_intensity"][t["pair_query"] == qi]
        assert np.all(targets == targets[0])
        assert np.any(np.isclose(inten[near] / 255.0, targets[0], rtol=1e-6)), qi
    feats = torch.randn(n, 8)
    loss, logs = task.loss(feats, task.collate([t], [n]))
    assert logs["intensity_l1"] > 0 and torch.isfinite(loss)


def test_intensity_scale_and_scans_without_intensity():
    np.testing.assert_allclose(intensity_targets(np.array([0.0, 0.5, 1.0])), [0.0, 0.5, 1.0])
    np.testing.assert_allclose(intensity_targets(np.array([0.0, 51.0, 255.0])), [0, 0.2, 1.0])
    np.testing.assert_allclose(intensity_targets(np.array([2.0]), divisor=4.0), [0.5])
    np.testing.assert_array_equal(intensity_targets(np.zeros(3)), [-1.0, -1.0, -1.0])
    sample = _with_intensity(make_sample(), np.zeros(len(make_sample().current), np.float32))
    task = AlsoTask(8, AlsoConfig(n_queries=30, hidden=16))
    t = task.make_targets(sample, Augmentation.identity(), np.random.default_rng(0))
    assert np.all(t["pair_intensity"] == -1.0)
    n = len(sample.current)
    loss, logs = task.loss(torch.randn(n, 8), task.collate([t], [n]))
    assert logs["intensity_l1"] == 0 and torch.isfinite(loss)
    assert AlsoTask(8, AlsoConfig(intensity_weight=0.0)).decoder[-1].out_features == 1


def test_empty_scan_is_a_clear_error():
    sample = make_sample()
    sample.current = sample.current.select(np.zeros(len(sample.current), bool))
    with pytest.raises(ValueError, match="no current points"):
        AlsoTask(8, CFG).make_targets(sample, Augmentation.identity(), np.random.default_rng(0))
