"""TOP's decoder in chunks under activation checkpointing equals the unchunked decoder."""

from __future__ import annotations

import pytest
import torch

from topmos.models.encoding import positional_encoding_4d
from topmos.models.heads import MLP, OccupancyDecoder


def _inputs(n: int = 50, k: int = 1003, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(n, 32, generator=g, dtype=torch.float64)
    pos = torch.randn(k, 3, generator=g, dtype=torch.float64) * 30.0
    times = torch.randint(-3, 4, (k,), generator=g).to(torch.float64)
    beam = torch.randint(0, n, (k,), generator=g, dtype=torch.int32)
    return feats, pos, times, beam


def _pair(chunk: int) -> tuple[OccupancyDecoder, OccupancyDecoder]:
    torch.manual_seed(1)
    whole = OccupancyDecoder(32, [24, 16]).double()
    chunked = OccupancyDecoder(32, [24, 16], chunk_size=chunk).double()
    chunked.load_state_dict(whole.state_dict())
    return whole, chunked


@pytest.mark.parametrize("chunk", [1, 100, 1002, 1003, 5000])
def test_chunked_equals_unchunked_forward_and_gradients(chunk):
    whole, chunked = _pair(chunk)
    feats, pos, times, beam = _inputs()
    outs, grads = [], []
    for dec in (whole, chunked):
        f = feats.clone().requires_grad_()
        out = dec(f, pos, times, beam)
        w = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
        (out * w).sum().backward()
        outs.append(out.detach())
        grads.append([f.grad] + [p.grad for p in dec.parameters()])
    assert outs[0].shape == (1003, 3)
    torch.testing.assert_close(outs[1], outs[0], atol=1e-12, rtol=1e-12)
    for a, b in zip(grads[0], grads[1], strict=True):
        torch.testing.assert_close(b, a, atol=1e-12, rtol=1e-12)


def test_chunks_keep_only_their_inputs_for_backward():
    """The saved activations shrink from ~K x (PE + MLP widths) to the inputs and the logits."""
    feats, pos, times, beam = _inputs(k=4000)
    feats.requires_grad_()
    saved = {}
    for chunk in (None, 500):
        _, dec = _pair(500)
        dec.chunk_size = chunk
        sizes: list[int] = []

        def pack(t: torch.Tensor, sizes=sizes) -> torch.Tensor:
            sizes.append(t.numel() * t.element_size())
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = dec(feats, pos, times, beam)
        saved[chunk] = sum(sizes)
        out.sum().backward()  # the recomputation in backward works
    # unchunked: the PE (K x 32) and every hidden layer's output (24, 16) stay alive
    assert saved[None] > 4000 * (32 + 24 + 16) * 8
    assert saved[500] < saved[None] / 4


def test_no_grad_and_eval_paths_do_not_checkpoint_and_agree():
    whole, chunked = _pair(64)
    feats, pos, times, beam = _inputs()
    with torch.no_grad():
        torch.testing.assert_close(chunked(feats, pos, times, beam), whole(feats, pos, times, beam))


def test_bad_chunk_settings():
    with pytest.raises(ValueError, match="chunk_size"):
        OccupancyDecoder(32, [16], chunk_size=0)
    with pytest.raises(ValueError, match="batch"):
        OccupancyDecoder(32, [16], norm="batch", chunk_size=10)


# -- the factorised first layer equals the literal formula h(pe + F[i]) ---------------------------


def _reference(dec: OccupancyDecoder, feats, pos, times, beam) -> torch.Tensor:
    """``mlp(pe(o, t) + F[beam])`` written out, as in the paper (no factorisation)."""
    xyzt = torch.cat([pos, times.to(pos.dtype)[:, None]], dim=1)
    pe = positional_encoding_4d(xyzt, dec.dim, scale_xyz=dec.scale_xyz, scale_t=dec.scale_t)
    return dec.mlp(pe.to(feats.dtype) + feats[beam.long()])


def _forward_and_grads(fn, dec: OccupancyDecoder, feats: torch.Tensor, *args):
    """Output and the gradients w.r.t. F and every parameter of a fixed weighted sum of it."""
    dec.zero_grad(set_to_none=True)
    f = feats.clone().requires_grad_()
    out = fn(f, *args)
    # uneven weights so a permuted or mis-gathered row cannot cancel out
    w = torch.linspace(-1.0, 2.0, out.numel(), dtype=out.dtype).view_as(out)
    (out * w).sum().backward()
    zero = torch.zeros(())
    grads = [f.grad] + [zero if p.grad is None else p.grad.clone() for p in dec.parameters()]
    return out.detach(), grads


def _decoder(norm, chunk) -> OccupancyDecoder:
    torch.manual_seed(3)
    dec = OccupancyDecoder(32, [24, 16], norm=norm, chunk_size=chunk).double()
    with torch.no_grad():  # non-trivial biases and norm affines so wrong bias handling shows
        for p in dec.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return dec


@pytest.mark.parametrize("beam_dtype", [torch.int32, torch.int64])
@pytest.mark.parametrize(
    ("norm", "chunk"),
    [(None, None), (None, 97), (None, 1000), ("layer", None), ("layer", 97), ("batch", None)],
)
@pytest.mark.parametrize("k", [0, 2, 1003])
def test_factorised_first_layer_equals_formula(norm, chunk, beam_dtype, k):
    dec = _decoder(norm, chunk)
    feats, pos, times, beam = _inputs(k=k, seed=5)
    beam = beam.to(beam_dtype)
    got, got_grads = _forward_and_grads(dec, dec, feats, pos, times, beam)
    ref, ref_grads = _forward_and_grads(
        lambda f, *a: _reference(dec, f, *a), dec, feats, pos, times, beam
    )
    assert got.shape == ref.shape == (k, 3) and got.dtype == torch.float64
    torch.testing.assert_close(got, ref, atol=1e-10, rtol=1e-10)
    names = ["F"] + [n for n, _ in dec.named_parameters()]
    for name, a, b in zip(names, got_grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10, msg=lambda m, n=name: f"{n}: {m}")
    if k:
        assert float(got_grads[0].abs().sum()) > 0 and float(got_grads[1].abs().sum()) > 0


def test_factorised_first_layer_state_dict_unchanged():
    """Same parameters and keys as the plain MLP: checkpoints written before load unchanged."""
    dec = OccupancyDecoder(32, [24, 16], norm="layer")
    keys = [f"mlp.{k}" for k in MLP([32, 24, 16, 3], norm="layer").state_dict()]
    assert list(dec.state_dict()) == keys


@pytest.mark.parametrize("feat_dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("chunk", [None, 300])
def test_factorised_first_layer_under_autocast(feat_dtype, chunk):
    """CPU bf16 autocast: logits in bf16, F's gradient in F's dtype, close to the formula."""
    torch.manual_seed(2)
    dec = OccupancyDecoder(32, [24, 16], chunk_size=chunk)
    feats, pos, times, beam = _inputs(k=1003, seed=7)
    feats, pos, times = feats.to(feat_dtype), pos.float(), times.float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got, got_grads = _forward_and_grads(dec, dec, feats, pos, times, beam)
        ref, ref_grads = _forward_and_grads(
            lambda f, *a: _reference(dec, f, *a), dec, feats, pos, times, beam
        )
    assert got.dtype == ref.dtype == torch.bfloat16
    assert got_grads[0].dtype == feat_dtype
    # bf16 rounding differs in order (the sum pe + F is now taken after the GEMM): loose bounds
    torch.testing.assert_close(got.float(), ref.float(), atol=0.1, rtol=0.05)
    for a, b in zip(got_grads, ref_grads, strict=True):
        scale = float(b.float().abs().max()) + 1e-6
        assert float((a.float() - b.float()).abs().max()) < 0.1 * scale
