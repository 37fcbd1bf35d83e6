"""spconv (patched) vs the pure-PyTorch engine, and the torch engine vs a slow dict reference."""

from __future__ import annotations

import itertools

import pytest
import torch

from tests.helpers.sparse_sites import random_sites
from topmos.models import engine as E
from topmos.models import sparse_torch
from topmos.models.spconv_compat import SPCONV_AVAILABLE

needs_spconv = pytest.mark.skipif(not SPCONV_AVAILABLE, reason="spconv not installed")
SHAPE = (16, 16, 16, 4)
TOL = {torch.float64: dict(atol=1e-10, rtol=1e-10), torch.float32: dict(atol=2e-5, rtol=1e-4)}


def _site_key(idx: torch.Tensor) -> torch.Tensor:
    return (idx.long() * torch.tensor([10**8, 10**6, 10**4, 10**2, 1])).sum(1)


def _pair(layer, cin, cout, dtype, **kw):
    ms = getattr(E, layer)(cin, cout, engine="spconv", **kw).to(dtype)
    mt = getattr(E, layer)(cin, cout, engine="torch", **kw).to(dtype)
    assert ms.state_dict().keys() == mt.state_dict().keys()
    mt.load_state_dict(ms.state_dict())
    return ms, mt


def _grads(out_s, out_t, fs, ft, ms, mt, perm_t_to_s=None):
    g = torch.randn(out_t.features.shape, dtype=out_t.features.dtype)
    gs = g if perm_t_to_s is None else g[perm_t_to_s]
    (out_s.features * gs).sum().backward()
    (out_t.features * g).sum().backward()
    return [(fs.grad, ft.grad)] + [
        (ps.grad, pt.grad)
        for (_, ps), (_, pt) in zip(ms.named_parameters(), mt.named_parameters(), strict=True)
    ]


@needs_spconv
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kernel", [(3, 3, 3, 3), (5, 5, 5, 1)])
def test_subm_spconv_matches_torch(dtype, kernel):
    torch.manual_seed(1)
    idx = random_sites(1500, SHAPE)
    ms, mt = _pair("SubMConv4d", 3, 5, dtype, kernel_size=kernel, indice_key="a", bias=True)
    f = torch.randn(idx.shape[0], 3, dtype=dtype)
    fs, ft = f.clone().requires_grad_(), f.clone().requires_grad_()
    out_s = ms(E.make_sparse_tensor(fs, idx, SHAPE, 2, "spconv"))
    out_t = mt(E.make_sparse_tensor(ft, idx, SHAPE, 2, "torch"))
    assert torch.equal(out_s.indices.long(), idx) and torch.equal(out_t.indices, idx)
    assert out_s.features.abs().max() > 0.1
    torch.testing.assert_close(out_s.features, out_t.features, **TOL[dtype])
    for a, b in _grads(out_s, out_t, fs, ft, ms, mt):
        torch.testing.assert_close(a, b, **TOL[dtype])


@needs_spconv
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_down_and_inverse_up_spconv_matches_torch(dtype):
    torch.manual_seed(2)
    idx = random_sites(1500, SHAPE)
    ds, dt = _pair("DownConv4d", 3, 4, dtype, indice_key="d")
    us, ut = _pair("UpConv4d", 4, 2, dtype, indice_key="d")
    f = torch.randn(idx.shape[0], 3, dtype=dtype)
    fs, ft = f.clone().requires_grad_(), f.clone().requires_grad_()
    cs = ds(E.make_sparse_tensor(fs, idx, SHAPE, 2, "spconv"))
    ct = dt(E.make_sparse_tensor(ft, idx, SHAPE, 2, "torch"))
    assert list(cs.spatial_shape) == ct.spatial_shape == [8, 8, 8, 4]
    # the coarse sites are the same set (row orders differ between engines)
    ks, kt = _site_key(cs.indices), _site_key(ct.indices)
    order_s, order_t = torch.argsort(ks), torch.argsort(kt)
    assert torch.equal(ks[order_s], kt[order_t])
    expected = torch.unique(
        torch.cat([idx[:, :1], idx[:, 1:4] // 2, idx[:, 4:]], dim=1), dim=0
    ).shape[0]
    assert ct.features.shape[0] == expected
    torch.testing.assert_close(cs.features[order_s], ct.features[order_t], **TOL[dtype])
    # feed the coarse outputs to the inverse convs: back to the original sites in the same order
    ups = us(cs)
    upt = ut(ct)
    assert torch.equal(ups.indices.long(), idx) and torch.equal(upt.indices, idx)
    torch.testing.assert_close(ups.features, upt.features, **TOL[dtype])
    g = torch.randn(upt.features.shape, dtype=dtype)
    (ups.features * g).sum().backward()
    (upt.features * g).sum().backward()
    torch.testing.assert_close(fs.grad, ft.grad, **TOL[dtype])
    for a, b in [(ds, dt), (us, ut)]:
        torch.testing.assert_close(a.weight.grad, b.weight.grad, **TOL[dtype])


def _dict_subm(idx, f, w_krsc, kernel):
    """Slow reference: loop over sites and offsets with a Python dict of coordinates."""
    site = {tuple(r): i for i, r in enumerate(idx.tolist())}
    w = w_krsc.reshape(w_krsc.shape[0], -1, w_krsc.shape[-1])  # (O, K, I)
    ranges = [range(-(k // 2), k - k // 2) for k in kernel]
    out = torch.zeros(idx.shape[0], w.shape[0], dtype=f.dtype)
    for o, r in enumerate(idx.tolist()):
        for k, d in enumerate(itertools.product(*ranges)):
            nb = (r[0], *(a + b for a, b in zip(r[1:], d, strict=True)))
            i = site.get(nb)
            if i is not None:
                out[o] += w[:, k, :] @ f[i]
    return out


def _dict_down(idx, f, w_krsc):
    w = w_krsc.reshape(w_krsc.shape[0], -1, w_krsc.shape[-1])
    out: dict[tuple, torch.Tensor] = {}
    for i, r in enumerate(idx.tolist()):
        c = (r[0], r[1] // 2, r[2] // 2, r[3] // 2, r[4])
        k = ((r[1] % 2) * 2 + r[2] % 2) * 2 + r[3] % 2
        out[c] = out.get(c, 0) + w[:, k, :] @ f[i]
    return out


@pytest.mark.parametrize("kernel", [(3, 3, 3, 3), (5, 5, 5, 1)])
def test_torch_subm_matches_dict_reference(kernel):
    torch.manual_seed(3)
    idx = random_sites(250, (6, 6, 6, 3))
    m = E.SubMConv4d(2, 3, kernel, indice_key="a", engine="torch").double()
    f = torch.randn(idx.shape[0], 2, dtype=torch.float64)
    out = m(E.make_sparse_tensor(f, idx, (6, 6, 6, 3), 2, "torch")).features
    ref = _dict_subm(idx, f, m.weight.detach(), kernel)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-12)
    # gradient check of the custom autograd Function
    fx = f[:40].clone().requires_grad_()
    sub = idx[:40]
    w = m.weight.detach().clone().requires_grad_()

    def fn(x, weight):
        from topmos.models.sparse_torch import sparse_conv, subm_kernel_map

        return sparse_conv(x, weight, subm_kernel_map(sub, (6, 6, 6, 3), kernel))

    assert torch.autograd.gradcheck(fn, (fx, w))


def test_torch_down_matches_dict_reference():
    torch.manual_seed(4)
    idx = random_sites(300, (7, 6, 6, 3))
    m = E.DownConv4d(2, 3, indice_key="d", engine="torch").double()
    f = torch.randn(idx.shape[0], 2, dtype=torch.float64)
    out = m(E.make_sparse_tensor(f, idx, (8, 6, 6, 3), 2, "torch"))
    ref = _dict_down(idx, f, m.weight.detach())
    assert out.features.shape[0] == len(ref)
    for row, feat in zip(out.indices.tolist(), out.features, strict=True):
        torch.testing.assert_close(feat, ref[tuple(row)], atol=1e-12, rtol=1e-12)


def test_torch_engine_autocast_runs_in_lower_precision(monkeypatch):
    """On an autocast device (CUDA; CPU stands in here) the conv casts to the autocast dtype."""
    monkeypatch.setattr(sparse_torch, "AUTOCAST_DEVICES", ("cuda", "cpu"))
    idx = random_sites(300, SHAPE)
    m = E.SubMConv4d(3, 4, 3, indice_key="a", engine="torch")
    f = torch.randn(idx.shape[0], 3, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(E.make_sparse_tensor(f, idx, SHAPE, 2, "torch")).features
    assert out.dtype == torch.bfloat16
    out.float().sum().backward()
    assert f.grad is not None and f.grad.dtype == torch.float32
    assert m.weight.grad is not None and m.weight.grad.dtype == torch.float32


@pytest.mark.parametrize("feat_dtype", [torch.float32, torch.bfloat16])
def test_cpu_autocast_keeps_the_conv_in_float32(feat_dtype):
    """CPU autocast leaves sparse convs in float32: the same numbers as without autocast."""
    idx = random_sites(300, SHAPE)
    torch.manual_seed(0)
    m = E.SubMConv4d(3, 4, 3, indice_key="a", engine="torch")
    f = torch.randn(idx.shape[0], 3).to(feat_dtype)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(E.make_sparse_tensor(f, idx, SHAPE, 2, "torch")).features
    ref = m(E.make_sparse_tensor(f.float(), idx, SHAPE, 2, "torch")).features
    assert out.dtype == torch.float32
    assert torch.equal(out, ref)


def test_engine_errors():
    with pytest.raises(ValueError, match="unknown sparse engine"):
        E.resolve_engine("minkowski")
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        E.make_sparse_tensor(
            torch.ones(3, 1), torch.zeros(3, 4, dtype=torch.long), SHAPE, 1, "torch"
        )
    up = E.UpConv4d(2, 2, indice_key="nope", engine="torch")
    x = E.make_sparse_tensor(
        torch.ones(3, 2), torch.zeros(3, 5, dtype=torch.long), SHAPE, 1, "torch"
    )
    with pytest.raises(KeyError, match="nope"):
        up(x)


def test_shared_indice_key_with_different_sites_is_an_error():
    idx = random_sites(200, SHAPE)
    m = E.SubMConv4d(1, 1, 3, indice_key="lvl", engine="torch")
    x = E.make_sparse_tensor(torch.ones(idx.shape[0], 1), idx, SHAPE, 2, "torch")
    m(x)
    y = E.make_sparse_tensor(torch.ones(10, 1), idx[:10], SHAPE, 2, "torch")
    y.maps = x.maps  # same cache, different sites
    with pytest.raises(ValueError, match="one key per level"):
        m(y)


def test_auto_engine_is_torch_on_cpu_and_spconv_on_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert E.resolve_engine("auto") == "torch"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(E.spconv_compat, "SPCONV_AVAILABLE", True)
    assert E.resolve_engine("auto") == "spconv"
    monkeypatch.setattr(E.spconv_compat, "SPCONV_AVAILABLE", False)
    assert E.resolve_engine("auto") == "torch"
