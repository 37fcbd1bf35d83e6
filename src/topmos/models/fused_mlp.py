"""TOP's decoder MLP on CPU in row blocks: gather + first Linear + ReLU chain, forward and backward.

``out = L_n(relu(... relu(L_2(relu(proj[beam] + pe W1^T))) ...))`` with ``L_i(a) = a W_i^T + b_i``:
the same formula as :class:`topmos.models.heads.OccupancyDecoder`'s plain path, the same saved
activations (the post-ReLU output of every hidden layer, which is also the ReLU's mask), but
computed in blocks of rows so that each layer reads the previous one's output while it is still
in cache, and backward needs only one block-sized gradient buffer per width instead of
autograd's full (K, width) gradient and mask-product tensors (TOP's ``cpu-small`` batch: K =
122,880 samples, 126 MB per 256-wide tensor, each of which the kernel would map and zero-fill
anew). Weight gradients are accumulated block by block (a different summation order than one
K-long product: equal within float rounding); in float32 when the decoder runs in float16 or
bfloat16 (autocast), so that the sum over many blocks neither loses precision nor overflows
where one K-long product would not.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

BLOCK_FLOATS = 1 << 20  # rows per block x widest layer: 4 MB blocks (fp32) stay in L2/L3


def block_rows(widths: list[int]) -> int:
    """Rows per block for layers of these widths."""
    return max(1, BLOCK_FLOATS // max(widths))


class GatherReluMLP(torch.autograd.Function):
    """See the module docstring. Inputs: ``proj`` (N, H1) = ``F W1^T + b1``, ``pe`` (K, D),
    ``beam`` (K,) int32/int64 rows of ``proj``, ``w1`` (H1, D), ``rows`` (block size), then
    ``w2, b2, ..., wn, bn``. Output (K, C) with C = ``wn.shape[0]``."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, proj: Tensor, pe: Tensor, beam: Tensor, w1: Tensor, rows: int, *wb: Tensor
    ) -> Tensor:
        weights, biases = wb[0::2], wb[1::2]
        k = pe.shape[0]
        hidden = [w1.shape[0]] + [w.shape[0] for w in weights[:-1]]
        acts = [pe.new_empty(k, c) for c in hidden]  # post-ReLU output of each hidden layer
        out = pe.new_empty(k, weights[-1].shape[0])
        for r0 in range(0, k, rows):
            r1 = min(k, r0 + rows)
            a = torch.index_select(proj, 0, beam[r0:r1], out=acts[0][r0:r1])
            a.addmm_(pe[r0:r1], w1.t()).relu_()
            for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
                last = i == len(weights) - 1
                a = torch.addmm(b, a, w.t(), out=out[r0:r1] if last else acts[i + 1][r0:r1])
                if not last:
                    a.relu_()
        ctx.save_for_backward(pe, beam, w1, *weights, *acts)
        ctx.n_proj, ctx.rows, ctx.n_layers = proj.shape[0], rows, len(weights)
        return out

    @staticmethod
    def backward(ctx: Any, g_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        n = ctx.n_layers
        saved = ctx.saved_tensors
        pe, beam, w1 = saved[:3]
        weights, acts = saved[3 : 3 + n], saved[3 + n :]
        need = ctx.needs_input_grad
        need_w = [need[5 + 2 * i] for i in range(n)]
        need_b = [need[6 + 2 * i] for i in range(n)]
        g_out = g_out.contiguous()
        k, rows = pe.shape[0], ctx.rows
        acc = torch.float32 if pe.dtype in (torch.float16, torch.bfloat16) else pe.dtype

        def zeros(*shape: int) -> Tensor:
            return pe.new_zeros(shape, dtype=acc)

        g_proj = zeros(ctx.n_proj, w1.shape[0]) if need[0] else None
        g_w1 = zeros(*w1.shape) if need[3] else None
        g_w = [zeros(*w.shape) if nw else None for w, nw in zip(weights, need_w, strict=True)]
        g_b = [zeros(w.shape[0]) if nb else None for w, nb in zip(weights, need_b, strict=True)]
        down = g_proj is not None or g_w1 is not None  # gradients below the last layer needed
        bufs = [pe.new_empty(min(rows, k), a.shape[1]) for a in acts]
        for r0 in range(0, k, rows):
            r1 = min(k, r0 + rows)
            g = g_out[r0:r1]
            for i in range(n - 1, -1, -1):
                a_in = acts[i][r0:r1]
                if g_w[i] is not None:
                    _accumulate(g_w[i], g.t(), a_in)
                if g_b[i] is not None:
                    g_b[i].add_(g.sum(0))
                if i == 0 and not down:
                    break
                # d relu: keep the gradient where the layer's output was positive, in place
                g = torch.mm(g, weights[i], out=bufs[i][: r1 - r0])
                torch.ops.aten.threshold_backward.grad_input(g, a_in, 0, grad_input=g)
            else:
                if g_w1 is not None:
                    _accumulate(g_w1, g.t(), pe[r0:r1])
                if g_proj is not None:
                    g_proj.index_add_(0, beam[r0:r1], g.to(acc))
        grads: list[Tensor | None] = []
        for w, gw, gb in zip(weights, g_w, g_b, strict=True):
            grads += [_cast(gw, w.dtype), _cast(gb, w.dtype)]
        return (_cast(g_proj, pe.dtype), None, None, _cast(g_w1, w1.dtype), None, *grads)


def _accumulate(total: Tensor, a: Tensor, b: Tensor) -> None:
    """``total += a @ b``; ``total`` may be float32 while ``a``, ``b`` are half types."""
    if total.dtype == a.dtype:
        total.addmm_(a, b)
    else:
        total.add_(torch.mm(a, b))


def _cast(t: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    return None if t is None else t.to(dtype)


def gather_relu_mlp(
    proj: Tensor, pe: Tensor, beam: Tensor, w1: Tensor, layers: list[tuple[Tensor, Tensor]]
) -> Tensor:
    """(K, C) ``L_n(relu(... relu(proj[beam] + pe W1^T) ...))``; ``layers``: [(W_i, b_i)] after
    the first. Everything in ``proj``'s dtype (what autocast gave the first product)."""
    dtype = proj.dtype
    widths = [w1.shape[0]] + [w.shape[0] for w, _ in layers]
    wb = [t.to(dtype) for w, b in layers for t in (w, b)]
    with torch.autocast(proj.device.type, enabled=False):
        return GatherReluMLP.apply(proj, pe.to(dtype), beam, w1.to(dtype), block_rows(widths), *wb)
