"""The row-block decoder MLP (topmos.models.fused_mlp) equals the plain autograd formula."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional

from topmos.models.fused_mlp import GatherReluMLP, block_rows, gather_relu_mlp
from topmos.models.heads import OccupancyDecoder

WIDTHS = (12, 20, 9, 4, 3)  # D, H1, H2, H3, C


def _params(seed: int = 0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d, h1 = WIDTHS[0], WIDTHS[1]
    w1 = torch.randn(h1, d, generator=g, dtype=dtype) * 0.5
    layers = []
    for a, b in zip(WIDTHS[1:-1], WIDTHS[2:], strict=True):
        w = torch.randn(b, a, generator=g, dtype=dtype) * 0.5
        layers.append((w, torch.randn(b, generator=g, dtype=dtype) * 0.1))
    return w1, layers


def _inputs(n: int, k: int, index_dtype=torch.int64, seed: int = 1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    proj = torch.randn(n, WIDTHS[1], generator=g, dtype=dtype)
    pe = torch.randn(k, WIDTHS[0], generator=g, dtype=dtype)
    beam = torch.randint(0, n, (k,), generator=g).to(index_dtype)
    return proj, pe, beam


def _plain(proj, pe, beam, w1, layers):
    """The literal formula with autograd's own ops."""
    a = functional.relu(proj[beam.long()] + pe @ w1.t())
    for i, (w, b) in enumerate(layers):
        a = functional.linear(a, w, b)
        if i < len(layers) - 1:
            a = functional.relu(a)
    return a


def _grads(fn, proj, pe, beam, w1, layers, seed=2):
    leaves = [proj, w1, *[t for wb in layers for t in wb]]
    leaves = [t.detach().clone().requires_grad_() for t in leaves]
    p, w, rest = leaves[0], leaves[1], leaves[2:]
    lay = list(zip(rest[0::2], rest[1::2], strict=True))
    out = fn(p, pe, beam, w, lay)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    g = g.to(out.dtype)  # the same upstream gradient whatever the output's dtype
    (out * g).sum().backward()
    return out.detach(), [t.grad for t in leaves]


def _matches_plain(fn, proj, pe, beam, w1, layers):
    """``fn``'s output and every gradient equal the plain formula's (float64, 1e-12)."""
    out_ref, g_ref = _grads(_plain, proj, pe, beam, w1, layers)
    out, grads = _grads(fn, proj, pe, beam, w1, layers)
    torch.testing.assert_close(out, out_ref, atol=1e-12, rtol=1e-12)
    for a, b in zip(grads, g_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
    return out


@pytest.mark.parametrize("rows", [1, 7, 100, 101, 5000])
@pytest.mark.parametrize("index_dtype", [torch.int32, torch.int64])
def test_blocks_equal_the_plain_formula_forward_and_every_gradient(rows, index_dtype):
    proj, pe, beam = _inputs(30, 101, index_dtype)
    w1, layers = _params()

    def fused(p, e, b, w, lay):
        wb = [t for pair in lay for t in pair]
        return GatherReluMLP.apply(p, e, b, w, rows, *wb)

    out = _matches_plain(fused, proj, pe, beam, w1, layers)
    assert out.shape == (101, WIDTHS[-1])


def test_relu_masks_hold_with_many_dead_units():
    """A large negative bias kills most units: the masks (not just the products) matter."""
    proj, pe, beam = _inputs(20, 64)
    w1, layers = _params()
    layers[0] = (layers[0][0], layers[0][1] - 1.5)
    _matches_plain(gather_relu_mlp, proj, pe, beam, w1, layers)


def test_no_samples_gives_empty_logits_and_zero_gradients():
    proj, pe, beam = _inputs(5, 0)
    w1, layers = _params()
    out, grads = _grads(gather_relu_mlp, proj, pe, beam, w1, layers)
    assert out.shape == (0, WIDTHS[-1])
    assert all(float(g.abs().sum()) == 0.0 for g in grads)


def test_frozen_parameters_get_no_gradient_and_the_rest_is_right():
    proj, pe, beam = _inputs(10, 40)
    w1, layers = _params()
    p = proj.clone().requires_grad_()
    out = gather_relu_mlp(p, pe, beam, w1, layers)  # no parameter requires grad
    out.sum().backward()
    p_ref = proj.clone().requires_grad_()
    _plain(p_ref, pe, beam, w1, layers).sum().backward()
    torch.testing.assert_close(p.grad, p_ref.grad, atol=1e-12, rtol=1e-12)
    assert all(t.grad is None for t in (w1, *[x for wb in layers for x in wb]))


def test_saved_activations_survive_a_second_backward():
    """Backward writes only its own buffers: retain_graph and a second backward agree."""
    proj, pe, beam = _inputs(10, 50)
    w1, layers = _params()
    p = proj.clone().requires_grad_()
    out = gather_relu_mlp(p, pe, beam, w1, layers)
    out.square().sum().backward(retain_graph=True)
    first = p.grad.clone()
    p.grad = None
    out.square().sum().backward()
    torch.testing.assert_close(p.grad, first, atol=0, rtol=0)


def test_block_rows_keeps_blocks_small_and_positive():
    assert block_rows([256, 128, 3]) * 256 <= 1 << 20
    assert block_rows([1 << 22]) == 1


def test_the_default_decoder_takes_this_path_on_cpu_and_layer_norm_does_not():
    feats = torch.randn(6, 16, dtype=torch.float64, requires_grad=True)
    pos, times = torch.randn(20, 3, dtype=torch.float64), torch.zeros(20, dtype=torch.float64)
    beam = torch.randint(0, 6, (20,))
    plain = OccupancyDecoder(16, [8, 4]).double()
    assert type(plain(feats, pos, times, beam).grad_fn).__name__ == "GatherReluMLPBackward"
    normed = OccupancyDecoder(16, [8, 4], norm="layer").double()
    assert type(normed(feats, pos, times, beam).grad_fn).__name__ != "GatherReluMLPBackward"


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_sums_blocks_in_float32(dtype):
    """Many small blocks in a half type: the block sums are taken in float32 (as one long product
    accumulates internally), so every gradient is as close to float64 as autograd's own in that
    dtype (summed in the half type, the last layers' were 5-8x further off)."""
    proj, pe, beam = _inputs(40, 20000)
    w1, layers = _params()
    _, ref = _grads(_plain, proj, pe, beam, w1, layers)

    def half(t):
        return t.to(dtype)

    def plain(p, e, b, w, lay):
        return _plain(half(p), half(e), b, half(w), [(half(x), half(y)) for x, y in lay])

    def fused(p, e, b, w, lay):
        cast = [half(t) for pair in lay for t in pair]
        return GatherReluMLP.apply(half(p), half(e), b, half(w), 25, *cast)

    _, g_plain = _grads(plain, proj, pe, beam, w1, layers)
    _, g_fused = _grads(fused, proj, pe, beam, w1, layers)
    for f, a, r in zip(g_fused, g_plain, ref, strict=True):
        assert f.dtype == torch.float64  # through the cast back to the parameters' dtype
        assert torch.isfinite(f).all()
        err_fused, err_plain = float((f - r).norm() / r.norm()), float((a - r).norm() / r.norm())
        assert err_fused <= 1.25 * err_plain + 1e-3


def test_a_decoder_without_hidden_layers_keeps_the_plain_path_and_has_no_relu():
    """Linear(dim, 3) alone: logits = F W1^T + b1 + pe W1^T, never clipped at zero."""
    feats = torch.randn(6, 16, dtype=torch.float64)
    pos, times = torch.randn(30, 3, dtype=torch.float64), torch.zeros(30, dtype=torch.float64)
    beam = torch.randint(0, 6, (30,))
    dec = OccupancyDecoder(16, []).double()
    out = dec(feats, pos, times, beam)
    assert type(out.grad_fn).__name__ != "GatherReluMLPBackward"
    assert (out < 0).any()
