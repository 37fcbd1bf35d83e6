import numpy as np
import pytest
import torch

from tests.helpers.baseline_scene import ego_origin, make_sample
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.pretext.registry import get_pretext
from topmos.pretext.uno import UnoConfig, UnoTask

CFG = UnoConfig(
    area=((-12.0, 12.0), (-12.0, 12.0), (-2.0, 2.0)),
    bev_cell=1.0,
    n_future=2,
    rays_per_sweep=40,
    n_free=4,
    n_occupied=4,
    bev_channels=16,
    neck_layers=3,
    pos_dim=16,
)


def _aug(seed=4):
    return Augmentation.sample(np.random.default_rng(seed), AugmentConfig(jitter_sigma=0.0))


def test_registered_with_its_defaults():
    assert get_pretext("uno") is UnoTask
    d = UnoConfig()
    assert (d.rays_per_sweep, d.n_free, d.n_occupied, d.epsilon, d.n_future) == (
        940,
        10,
        10,
        0.1,
        6,
    )
    assert d.grid().shape_zyx == (1, 350, 350)


def test_labels_on_known_rays_under_augmentation():
    sample = make_sample(n_future=2)
    task = UnoTask(16, CFG)
    aug = _aug()
    t = task.make_targets(sample, aug, np.random.default_rng(0))
    q, lab = t["query"].astype(np.float64), t["label"]
    assert abs(lab.mean() - 0.5) < 0.05  # balanced (up to queries cropped at the area)
    sweeps = {0: (sample.current.points, np.zeros(3), 0.0)}
    sweeps.update({a.offset: (a.points, a.origin, a.time) for a in sample.adjacent if a.offset > 0})
    for step, (pts, origin, time) in sweeps.items():
        m = t["step"] == step
        if step > CFG.n_future:
            assert not m.any()
            continue
        assert m.any() and np.allclose(q[m, 3], time)
        hits = aug.positions(pts.astype(np.float64))
        o = aug.positions(np.asarray(origin, np.float64)[None])[0]
        u = (hits - o) / np.linalg.norm(hits - o, axis=1, keepdims=True)
        r = np.linalg.norm(hits - o, axis=1)
        for xyz, y in zip(q[m, :3], lab[m], strict=True):
            along = u @ (xyz - o)
            on_beam = np.linalg.norm((xyz - o) - along[:, None] * u, axis=1) < 1e-4
            if y == 1:  # within epsilon behind an augmented return, on its augmented beam
                ok = on_beam & (along >= r - 1e-4) & (along <= r + 0.1 + 1e-4)
            else:  # between the augmented sensor and the return
                ok = on_beam & (along >= -1e-4) & (along <= r + 1e-4)
            assert ok.any()
    assert np.all(np.abs(q[:, :2]) < 12.0) and np.all((q[:, 2] >= -2) & (q[:, 2] < 2))
    # future origins really moved: the 1 s sweep's free samples include points near its origin
    o2 = aug.positions(ego_origin(1.0)[None])[0]
    assert np.linalg.norm(q[t["step"] == 2, :3] - o2, axis=1).min() < 1.0


def test_decoder_learns_on_fixed_features():
    torch.manual_seed(0)
    sample = make_sample(n_future=2)
    task = UnoTask(16, CFG)
    rng = np.random.default_rng(0)
    n = len(sample.current)
    targets = [task.make_targets(sample, _aug(s), rng) for s in (1, 2)]
    batch = task.collate(targets, [n, n])
    assert batch["query_batch"].bincount().tolist() == [len(t["query"]) for t in targets]
    feats = torch.randn(2 * n, 16)
    opt = torch.optim.Adam(task.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        loss, logs = task.loss(feats, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.7 * losses[0]
    assert set(logs) >= {"bce", "accuracy", "iou_occupied", "iou_free"}


def test_second_lookup_moves_with_learned_offsets():
    task = UnoTask(16, CFG)
    assert task.decoder.n_offsets == 1
    # offsets start at zero (the second read repeats the first); they receive gradient
    sample = make_sample(n_future=1)
    n = len(sample.current)
    batch = task.collate([task.make_targets(sample, _aug(), np.random.default_rng(0))], [n])
    loss, _ = task.loss(torch.randn(n, 16), batch)
    loss.backward()
    assert task.decoder.off_out.weight.grad.abs().sum() > 0
    no_off = UnoTask(16, CFG.model_copy(update={"n_offsets": 0}))
    assert not hasattr(no_off.decoder, "off_out")
    assert torch.isfinite(no_off.loss(torch.randn(n, 16), batch)[0])


def test_bad_config():
    with pytest.raises(ValueError):
        UnoConfig(pos_dim=12)
