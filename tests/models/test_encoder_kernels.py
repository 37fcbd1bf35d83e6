"""The TOP authors' kernels as options: a 5^4 stem (``stem_time_kernel: 5``) and 2^4 down / up
convs (``updown_time_kernel: 2``, MinkowskiEngine's even-kernel offsets [0, 1] in t)."""

from __future__ import annotations

import pytest
import torch

from tests.models.test_encoder import _window, needs_spconv
from topmos.config import EncoderConfig
from topmos.models.encoder import SparseUNet4D
from topmos.models.sparse_torch import down_kernel_map, sparse_conv

AUTHORS = {"stem_time_kernel": 5, "updown_time_kernel": 2}


def _sites(n: int = 400, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    idx = torch.cat(
        [
            torch.randint(0, 2, (n, 1), generator=g),
            torch.randint(0, 9, (n, 3), generator=g),
            torch.randint(0, 4, (n, 1), generator=g),
        ],
        dim=1,
    )
    return torch.unique(idx, dim=0)


def test_time_kernel_2_down_map_against_a_direct_sum():
    """out[o] = sum over inputs i with floor(xyz_i / 2) = xyz_o and t_i - t_o in {0, 1} of
    W[rx, ry, rz, t_i - t_o] x_i, on the coarse sites of the inputs (MinkowskiEngine's rule)."""
    idx = _sites()
    shape = [10, 10, 10, 4]
    kmap, coarse, out_shape = down_kernel_map(idx, shape, (2, 2, 2, 1), time_kernel=2)
    one, coarse1, _ = down_kernel_map(idx, shape, (2, 2, 2, 1))
    assert torch.equal(coarse, coarse1) and out_shape[3] == 4  # same output sites as kernel 1
    assert len(kmap.in_idx) == 16
    g = torch.Generator().manual_seed(1)
    x = torch.randn(len(idx), 3, generator=g, dtype=torch.float64)
    w = torch.randn(5, 2, 2, 2, 2, 3, generator=g, dtype=torch.float64)  # KRSC
    got = sparse_conv(x, w, kmap)
    want = torch.zeros(len(coarse), 5, dtype=torch.float64)
    row = {tuple(c.tolist()): r for r, c in enumerate(coarse)}
    for i, c in enumerate(idx.tolist()):
        b, xx, yy, zz, t = c
        for dt in (0, 1):
            o = row.get((b, xx // 2, yy // 2, zz // 2, t - dt))
            if o is not None:
                want[o] += w[:, xx % 2, yy % 2, zz % 2, dt, :] @ x[i]
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    # the dt = 0 half is exactly the kernel-1 map
    w1 = torch.randn(5, 2, 2, 2, 1, 3, generator=g, dtype=torch.float64)
    w2 = torch.cat([w1, torch.zeros_like(w1)], dim=4)
    torch.testing.assert_close(sparse_conv(x, w2, kmap), sparse_conv(x, w1, one))


def _embedded(default: SparseUNet4D, cfg: EncoderConfig) -> SparseUNet4D:
    """The options' encoder holding the default's weights at the time offsets the default uses
    (stem: the centre slice t = 0; down / up: dt = 0) and zeros elsewhere."""
    m = SparseUNet4D(cfg).double()
    state = {}
    for k, v in default.state_dict().items():
        target = m.state_dict()[k]
        if v.shape == target.shape:
            state[k] = v
            continue
        w = torch.zeros_like(target)
        if v.shape[4] == 1 and target.shape[4] == 5:
            w[:, :, :, :, 2] = v[:, :, :, :, 0]  # stem centre
        else:
            w[:, :, :, :, :1] = v  # down / up: dt = 0
        state[k] = w
    m.load_state_dict(state)
    return m


@pytest.mark.parametrize("engine", ["torch", pytest.param("spconv", marks=needs_spconv)])
def test_authors_kernels_change_only_the_time_extent(engine):
    torch.manual_seed(0)
    base = EncoderConfig(engine=engine, plan="tiny")
    default = SparseUNet4D(base).double().eval()
    opts = SparseUNet4D(base.model_copy(update=AUTHORS)).double().eval()
    shapes = {k: tuple(v.shape) for k, v in opts.state_dict().items()}
    assert shapes["stem.0.weight"][1:5] == (5, 5, 5, 5)
    assert shapes["down.0.0.weight"][1:5] == (2, 2, 2, 2)
    assert shapes["up.0.0.weight"][1:5] == (2, 2, 2, 2)
    pts, t, b = _window(300)
    pts = pts.double()
    with torch.no_grad():
        ref = default(pts, t, b)
        # the default's weights embedded at the offsets it uses: the same function
        torch.testing.assert_close(_embedded(default, opts.config).eval()(pts, t, b), ref)
        # the extra time offsets are used: random weights there change the features
        assert not torch.allclose(opts(pts, t, b), ref, atol=1e-3)


@needs_spconv
def test_authors_kernels_same_on_both_engines():
    torch.manual_seed(0)
    cfg = EncoderConfig(plan="tiny", **AUTHORS)
    ms = SparseUNet4D(cfg.model_copy(update={"engine": "spconv"})).double()
    mt = SparseUNet4D(cfg.model_copy(update={"engine": "torch"})).double()
    mt.load_state_dict(ms.state_dict())
    pts, t, b = _window(300, seed=3)
    out_s, out_t = ms(pts.double(), t, b), mt(pts.double(), t, b)
    torch.testing.assert_close(out_s, out_t, atol=1e-10, rtol=1e-10)
    g = torch.randn_like(out_s)
    (out_s * g).sum().backward()
    (out_t * g).sum().backward()
    ps = dict(ms.named_parameters())
    for name, p in mt.named_parameters():
        torch.testing.assert_close(p.grad, ps[name].grad, atol=1e-9, rtol=1e-8)
