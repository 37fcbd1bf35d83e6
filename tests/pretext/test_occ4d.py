import numpy as np
import pytest
import torch

from tests.helpers.baseline_scene import make_sample
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.models.render import render_depth
from topmos.pretext.occ4d import Occ4DConfig, Occ4DTask
from topmos.pretext.registry import get_pretext

CFG = Occ4DConfig(
    area=((-12.0, 12.0), (-12.0, 12.0), (-2.0, 2.0)),
    cell=0.5,
    n_future=3,
    rays_per_sweep=60,
    head_channels=16,
    head_layers=3,
)


def _aug(seed=4):
    return Augmentation.sample(np.random.default_rng(seed), AugmentConfig(jitter_sigma=0.0))


def test_registered_with_its_defaults():
    assert get_pretext("occ4d") is Occ4DTask
    d = Occ4DConfig()
    assert d.grid().shape_xyz == (700, 700, 45) and d.n_future == 6 and d.rays_per_sweep == 1000
    with pytest.raises(ValueError):
        Occ4DConfig(area=((1, 0), (0, 1), (0, 1)))


def test_rays_are_augmented_future_returns():
    sample = make_sample(n_future=3)
    task = Occ4DTask(16, CFG)
    aug = _aug()
    t = task.make_targets(sample, aug, np.random.default_rng(0))
    assert sorted(set(t["ray_step"].tolist())) == [0, 1, 2]
    for adj in sample.adjacent:
        if adj.offset < 1:
            continue
        m = t["ray_step"] == adj.offset - 1
        assert m.sum() == min(60, len(adj.points))
        # every origin is the augmented sensor position, every end an augmented future return
        np.testing.assert_allclose(
            t["ray_origin"][m], aug.positions(adj.origin[None]).repeat(m.sum(), 0), atol=1e-5
        )
        fut = aug.positions(adj.points.astype(np.float64))
        d = np.linalg.norm(t["ray_end"][m][:, None] - fut[None], axis=2).min(1)
        assert d.max() < 1e-4
    np.testing.assert_allclose(t["points"], aug.positions(sample.current.points), atol=1e-5)


def test_oracle_density_renders_the_true_depth_under_augmentation():
    """A density grid built from the (augmented) future points renders their ranges."""
    sample = make_sample(n_future=3, n_az=120, n_el=10)
    task = Occ4DTask(16, CFG)
    aug = _aug(7)
    t = task.make_targets(sample, aug, np.random.default_rng(0))
    grid = CFG.grid()
    occ = np.stack(
        [grid.occupancy(aug.positions(a.points.astype(np.float64))) for a in sample.adjacent[1:]]
    )
    sigma = torch.tensor(occ * 50.0)
    r = render_depth(
        sigma,
        torch.tensor(t["ray_origin"]),
        torch.tensor(t["ray_end"]),
        grid,
        torch.tensor(t["ray_step"]),
    )
    err = (r.depth - r.target)[r.valid].abs().numpy()
    assert r.valid.float().mean() > 0.9
    assert np.median(err) < grid.cell and np.mean(err < 2 * grid.cell) > 0.9
    # the same grid without the augmentation (TOP's port's bug) does not explain the rays
    occ_raw = np.stack([grid.occupancy(a.points) for a in sample.adjacent[1:]])
    r2 = render_depth(
        torch.tensor(occ_raw * 50.0),
        torch.tensor(t["ray_origin"]),
        torch.tensor(t["ray_end"]),
        grid,
        torch.tensor(t["ray_step"]),
    )
    err2 = (r2.depth - r2.target)[r2.valid].abs().numpy()
    assert np.mean(err2) > 3 * np.mean(err) and np.mean(err2 < 2 * grid.cell) < 0.8


def test_collate_and_decoder_learns():
    torch.manual_seed(0)
    sample = make_sample(n_future=3)
    task = Occ4DTask(16, CFG)
    rng = np.random.default_rng(0)
    n = len(sample.current)
    targets = [task.make_targets(sample, _aug(s), rng) for s in (1, 2)]
    batch = task.collate(targets, [n, n])
    assert batch["ray_batch"].tolist() == [0] * len(targets[0]["ray_end"]) + [1] * len(
        targets[1]["ray_end"]
    )
    sigma = task.density(torch.randn(2 * n, 16), batch)
    assert sigma.shape == (2, 3, *CFG.grid().shape_zyx) and bool((sigma >= 0).all())
    feats = torch.randn(2 * n, 16)
    opt = torch.optim.Adam(task.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss, logs = task.loss(feats, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.7 * losses[0]
    assert set(logs) >= {"l1", "abs_rel", "valid_rays"}
    with pytest.raises(ValueError, match="points"):
        task.collate(targets, [n, n + 1])


def test_no_future_is_a_clear_error():
    sample = make_sample(n_future=0)
    with pytest.raises(ValueError, match="no future sweep"):
        Occ4DTask(16, CFG).make_targets(sample, Augmentation.identity(), np.random.default_rng(0))
