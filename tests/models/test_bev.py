import numpy as np
import pytest
import torch

from topmos.models.bev import BEVNeck, bilinear_lookup, splat_bev


def test_splat_mean_and_count():
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0], [10.0, 0.0], [7.0, 7.0]])
    xy = torch.tensor([[0.1, 0.1], [0.4, 0.2], [1.6, 0.9], [9.0, 0.0]])  # last: outside
    batch = torch.tensor([0, 0, 1, 0])
    bev = splat_bev(feats, xy, batch, 2, (0.0, 0.0), 0.5, (2, 4))
    assert bev.shape == (2, 3, 2, 4)
    torch.testing.assert_close(bev[0, :2, 0, 0], torch.tensor([2.0, 3.0]))
    torch.testing.assert_close(bev[0, 2, 0, 0], torch.log(torch.tensor(3.0)))
    torch.testing.assert_close(bev[1, :2, 1, 3], torch.tensor([10.0, 0.0]))
    assert bev[0, :2].abs().sum() == 5.0 and bev[1, 2].sum() == torch.log(torch.tensor(2.0))


def _bilinear_reference(bev, x, y, b, lower, cell):
    """Explicit 4-corner interpolation with cell centres at lower + (i + 0.5) cell, 0 outside."""
    _, _, ny, nx = bev.shape
    fx, fy = (x - lower[0]) / cell - 0.5, (y - lower[1]) / cell - 0.5
    x0, y0 = int(np.floor(fx)), int(np.floor(fy))
    out = np.zeros(bev.shape[1])
    for cx, cy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
        w = (1 - abs(fx - cx)) * (1 - abs(fy - cy))
        if 0 <= cx < nx and 0 <= cy < ny:
            out += w * bev[b, :, cy, cx]
    return out


def test_bilinear_matches_explicit_interpolation():
    rng = np.random.default_rng(0)
    bev = torch.tensor(rng.normal(size=(3, 4, 5, 7)))
    lower, cell = (-3.5, -2.5), 1.0
    xy = torch.tensor(rng.uniform(-4.5, 4.5, size=(60, 2)))
    batch = torch.tensor(rng.integers(0, 3, size=60))  # unsorted, uneven counts
    got = bilinear_lookup(bev, xy, batch, lower, cell).numpy()
    for i in range(60):
        ref = _bilinear_reference(bev.numpy(), *xy[i].tolist(), int(batch[i]), lower, cell)
        np.testing.assert_allclose(got[i], ref, atol=1e-12)
    # gradients reach both the map and the query positions (UnO's learned offsets)
    bev.requires_grad_(True)
    xy.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda m, p: bilinear_lookup(m, p, batch, lower, cell), (bev, xy), atol=1e-6
    )


def test_neck_shapes_and_gradient():
    neck = BEVNeck(4, 6, (0.0, 0.0), 1.0, (3, 5), hidden=8, n_layers=3)
    f = torch.randn(10, 4, requires_grad=True)
    out = neck(f, torch.rand(10, 2) * 3, torch.zeros(10, dtype=torch.long), 1)
    assert out.shape == (1, 6, 3, 5)
    out.sum().backward()
    assert f.grad is not None and f.grad.abs().sum() > 0


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP spin-waiting on a busy shared CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_context_stage_widens_the_receptive_field():
    torch.manual_seed(0)
    shape = (24, 20)
    f = torch.randn(1, 4)
    xy = torch.tensor([[2.5, 2.5]])  # one point in cell (2, 2)
    b = torch.zeros(1, dtype=torch.long)
    for levels, reach in ((0, False), (3, True)):
        neck = BEVNeck(4, 3, (0.0, 0.0), 1.0, shape, hidden=8, n_layers=2, context_levels=levels)
        neck.eval()  # BN with running stats: a change at the point is the only signal
        x = f.clone().requires_grad_(True)
        out = neck(x, xy, b, 1)
        assert out.shape == (1, 3, *shape)
        out[0, :, 20, 17].sum().backward()  # a cell 15+ cells away from the point
        assert (x.grad.abs().sum() > 0) == reach


# -- half-precision inputs (CUDA autocast): accumulated and sampled in float32 --------------
def test_splat_accumulates_in_float32():
    """3000 points in one cell: a float16 count stops at 2048 (2049 = 2048 + 1 rounds down)."""
    n = 3000
    feats = torch.full((n, 2), 0.1, dtype=torch.float16)
    feats[:, 1] = torch.linspace(-1, 1, n, dtype=torch.float16)
    xy = torch.full((n, 2), 0.5)
    out = splat_bev(feats, xy, torch.zeros(n, dtype=torch.long), 1, (0.0, 0.0), 1.0, (2, 2))
    assert out.dtype == torch.float32
    assert out[0, 2, 0, 0].item() == pytest.approx(np.log1p(n), rel=1e-6)
    want = feats.float().mean(0)
    torch.testing.assert_close(out[0, :2, 0, 0], want, atol=1e-6, rtol=1e-5)
    assert out[0, :, 1, 1].abs().sum() == 0  # empty cells stay 0


def test_bilinear_lookup_reads_half_maps_at_float32_positions():
    """A ramp map in fp16 read at positions between cell centres: exact to fp16 map values."""
    nx = 400
    ramp = torch.arange(nx, dtype=torch.float32).repeat(4, 1)[None, None]  # value = ix
    xy = torch.tensor([[350.25, 1.5], [399.5 - 0.3, 2.5]], dtype=torch.float32)
    got = bilinear_lookup(ramp.half(), xy, torch.zeros(2, dtype=torch.long), (0.0, 0.0), 1.0)
    assert got.dtype == torch.float32
    # cell centres at ix + 0.5: position x reads value x - 0.5 (fp16 holds integers <= 2048)
    torch.testing.assert_close(got[:, 0], xy[:, 0] - 0.5, atol=1e-3, rtol=0)
