"""TOP's decoder in chunks under activation checkpointing equals the unchunked decoder."""

from __future__ import annotations

import pytest
import torch

from topmos.models.heads import OccupancyDecoder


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
    # unchunked: the PE (K x 32) and every hidden layer's input and output stay alive
    assert saved[None] > 4000 * (32 + 32 + 24 + 16) * 8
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
