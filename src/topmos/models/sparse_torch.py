"""Pure-PyTorch sparse 4D convolution: the test oracle for spconv and the ``engine: torch`` fallback.

Design (see docs/engines.md):

* Coordinates are ``[b, x, y, z, t]`` (N, 5) integer rows. They are linearised into int64 keys with
  a padding of ``PAD`` cells per spatial dimension, so the key of ``p + d`` is ``key(p) + key(d)``
  for every kernel offset ``|d| <= PAD`` and neighbour keys never alias across rows or batches.
* SubM kernel maps: sort the keys once, then one ``torch.searchsorted`` for half of the offsets
  (query ``sorted_keys + key(d)``); the other half is mirrored, since pair (i, o) at offset ``d``
  is pair (o, i) at ``-d``.
* Down map for kernel = stride = (2, 2, 2, 1): ``out = floor(c / s)``, kernel index
  ``c - out * s`` in C-order; output rows are the unique coarse keys (sorted).
* The transposed ("inverse") up conv reuses the down map with the roles swapped, so it returns
  exactly the finer level's coordinates in their original order.
* :class:`SparseConvFunction` (custom autograd) does per-offset gather / matmul / ``index_add_``.

Weights use spconv's KRSC layout ``[C_out, k0, k1, k2, k3, C_in]`` with the kernel index running in
C-order over the dims and no kernel flip (cross-correlation), so the same ``state_dict`` loads into
either engine. All ops are plain torch, so this runs unchanged on CPU and CUDA.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

PAD = 2  # max kernel radius supported by the key linearisation (5-wide kernels)
MAP_OFFSET_CHUNK = 8  # kernel offsets per searchsorted call when building SubM maps
NARROW = 8  # matmuls with at most this many output columns are done as the transposed product


def _mm(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` for (P, I) x (I, O). For O <= NARROW the product is computed as ``(b^T a^T)^T``.

    MKL's fp32 GEMM is slow for tall-skinny outputs with few columns (measured on the 2-core AMD
    EPYC VM: (35000, 8) x (8, 8) 0.42 ms, the transposed product 0.13 ms); the result is then a
    transposed view, which ``index_add_`` / ``+=`` accept as is.
    """
    if b.shape[1] <= NARROW and a.shape[0] > b.shape[1]:
        return torch.mm(b.t(), a.t()).t()
    return a @ b


@dataclass
class KernelMap:
    """Pairs of an (input row, output row) per kernel offset.

    ``in_idx[k]`` / ``out_idx[k]``: (P_k,) int64. ``identity``: offset index whose map is the
    identity (SubM centre) or -1. ``n_out``: number of output rows.
    """

    in_idx: list[Tensor]
    out_idx: list[Tensor]
    n_out: int
    identity: int = -1

    def transposed(self, n_in: int) -> KernelMap:
        """The map with inputs and outputs swapped (for the transposed conv); ``n_in`` = new n_out."""
        return KernelMap(self.out_idx, self.in_idx, n_in, self.identity)

    def num_pairs(self) -> int:
        return int(sum(int(i.numel()) for i in self.in_idx))


@dataclass
class TorchSparseTensor:
    """A sparse 4D tensor for the torch engine, with the parts of spconv's interface the net uses.

    ``features``: (N, C). ``indices``: (N, 5) int ``[b, x, y, z, t]``. ``spatial_shape``: extents of
    x, y, z, t. ``maps``: kernel-map cache shared by every tensor derived from the same input (the
    analogue of spconv's ``indice_key`` dict).
    """

    features: Tensor
    indices: Tensor
    spatial_shape: list[int]
    batch_size: int
    maps: dict[str, Any] = field(default_factory=dict)

    def replace_feature(self, features: Tensor) -> TorchSparseTensor:
        if features.shape[0] != self.indices.shape[0]:
            raise ValueError(
                f"replace_feature: {features.shape[0]} feature rows for {self.indices.shape[0]} sites"
            )
        return TorchSparseTensor(
            features, self.indices, self.spatial_shape, self.batch_size, self.maps
        )


def linear_keys(indices: Tensor, spatial_shape: Sequence[int], pad: int = PAD) -> Tensor:
    """int64 keys of (N, 5) ``[b, x, y, z, t]`` rows, padded by ``pad`` per spatial dim -> (N,)."""
    idx = indices.long()
    key = idx[:, 0]
    for d, size in enumerate(spatial_shape):
        key = key * (int(size) + 2 * pad) + (idx[:, d + 1] + pad)
    return key


def offset_keys(offsets: Tensor, spatial_shape: Sequence[int], pad: int = PAD) -> Tensor:
    """Key deltas of (K, 4) integer offsets: key(p + d) - key(p) -> (K,) int64."""
    strides = []
    s = 1
    for size in reversed(spatial_shape):
        strides.append(s)
        s *= int(size) + 2 * pad
    strides_t = torch.tensor(list(reversed(strides)), dtype=torch.int64, device=offsets.device)
    return (offsets.long() * strides_t).sum(dim=1)


def kernel_offsets(kernel_size: Sequence[int], device: torch.device | None = None) -> Tensor:
    """(K, 4) offsets ``k - ksize // 2`` in C-order over the dims (spconv's kernel index order)."""
    ranges = [range(-(k // 2), k - k // 2) for k in kernel_size]
    return torch.tensor(list(itertools.product(*ranges)), dtype=torch.int64, device=device)


def subm_kernel_map(
    indices: Tensor, spatial_shape: Sequence[int], kernel_size: Sequence[int]
) -> KernelMap:
    """Submanifold map: for offset d, pairs (i, o) with ``coord[i] == coord[o] + d``.

    Kernel sizes must be odd and at most ``2 * PAD + 1``. The output rows are the input rows.
    """
    if any(k % 2 == 0 or k > 2 * PAD + 1 for k in kernel_size):
        raise ValueError(f"SubM kernel sizes must be odd and <= {2 * PAD + 1}, got {kernel_size}")
    n = indices.shape[0]
    device = indices.device
    keys = linear_keys(indices, spatial_shape)
    skeys, perm = torch.sort(keys)
    offs = kernel_offsets(kernel_size, device)
    num_k = offs.shape[0]
    center = num_k // 2
    dkeys = offset_keys(offs[:center], spatial_shape)  # first half; the rest is mirrored
    in_idx: list[Tensor] = [torch.empty(0, dtype=torch.int64, device=device)] * num_k
    out_idx: list[Tensor] = [torch.empty(0, dtype=torch.int64, device=device)] * num_k
    # a few offsets per searchsorted call: (chunk, N) temporaries stay small (fewer fresh pages,
    # better cache use) instead of (K/2, N) int64 blocks of ~50-75 MB at 150k sites
    chunk = MAP_OFFSET_CHUNK if n > 0 else center
    for start in range(0, center if n > 0 else 0, chunk):
        stop = min(center, start + chunk)
        queries = skeys.unsqueeze(0) + dkeys[start:stop].unsqueeze(1)  # sorted along each row
        pos = torch.searchsorted(skeys, queries).clamp_(max=n - 1)
        hit_k, hit_col = torch.nonzero(skeys[pos] == queries, as_tuple=True)  # row-major: by k
        o_all = perm[hit_col]  # output row (sorted position -> row)
        i_all = perm[pos[hit_k, hit_col]]  # its neighbour at o + d_k
        counts = torch.bincount(hit_k, minlength=stop - start).tolist()
        for j, (i, o) in enumerate(zip(i_all.split(counts), o_all.split(counts), strict=True)):
            k = start + j
            in_idx[k], out_idx[k] = i, o
            # mirror: offset -d_k has kernel index num_k - 1 - k, pair (o, i)
            in_idx[num_k - 1 - k], out_idx[num_k - 1 - k] = o, i
    ar = torch.arange(n, device=device)
    in_idx[center], out_idx[center] = ar, ar
    return KernelMap(in_idx, out_idx, n, identity=center)


def down_kernel_map(
    indices: Tensor, spatial_shape: Sequence[int], stride: Sequence[int], time_kernel: int = 1
) -> tuple[KernelMap, Tensor, list[int]]:
    """Map of a conv with kernel = stride (e.g. (2, 2, 2, 1)): each input feeds exactly one output.

    Returns the map, the coarse ``[b, x, y, z, t]`` indices (N_out, 5) (same dtype as ``indices``,
    sorted by key) and the coarse spatial shape (dense-conv formula ``floor((S - k) / s) + 1``).

    ``time_kernel=2`` (stride 1 in t): the kernel is (s0, s1, s2, 2) as MinkowskiEngine's even
    kernels, offsets ``[0, 1]`` in t: the output at time t also reads the inputs at t + 1 (kernel
    index ``2 k + 1``); the output sites stay the coarse sites of the inputs.
    """
    device = indices.device
    st = torch.tensor(list(stride), dtype=torch.int64, device=device)
    idx = indices.long()
    coarse = torch.cat([idx[:, :1], torch.div(idx[:, 1:], st, rounding_mode="floor")], dim=1)
    rem = idx[:, 1:] - coarse[:, 1:] * st
    kidx = torch.zeros(idx.shape[0], dtype=torch.int64, device=device)
    for d, s in enumerate(stride):  # C-order kernel index
        kidx = kidx * int(s) + rem[:, d]
    out_shape = [
        (int(s) - int(k)) // int(k) + 1 for s, k in zip(spatial_shape, stride, strict=True)
    ]
    keys = linear_keys(coarse, out_shape, pad=0)
    ukeys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    # first occurrence of each unique key gives its coarse coordinates
    first = torch.full((ukeys.numel(),), idx.shape[0], dtype=torch.int64, device=device)
    first.scatter_reduce_(0, inverse, torch.arange(idx.shape[0], device=device), reduce="amin")
    out_indices = coarse[first].to(indices.dtype)
    num_k = 1
    for s in stride:
        num_k *= int(s)
    order = torch.argsort(kidx, stable=True)
    counts = torch.bincount(kidx, minlength=num_k).tolist()
    in_sorted = order
    out_sorted = inverse[order]
    in_idx = list(torch.split(in_sorted, counts))
    out_idx = list(torch.split(out_sorted, counts))
    if time_kernel == 2:
        if int(stride[-1]) != 1:
            raise ValueError(f"time_kernel 2 needs stride 1 in t, got stride {tuple(stride)}")
        # offset +1 in t: input at t feeds the output site (its coarse xyz, t - 1) if that exists
        prev = coarse.clone()
        prev[:, -1] -= 1
        pkeys = linear_keys(prev, out_shape, pad=0)
        pos = torch.searchsorted(ukeys, pkeys).clamp_(max=max(ukeys.numel() - 1, 0))
        hit = (prev[:, -1] >= 0) & (ukeys[pos] == pkeys)
        inputs = torch.arange(idx.shape[0], device=device)
        in_idx2, out_idx2 = [], []
        for k in range(num_k):  # kernel index (x, y, z, t) in C-order: 2 k + dt
            sel = order[kidx[order] == k]
            in_idx2.append(inputs[sel])
            out_idx2.append(inverse[sel])
            sel1 = sel[hit[sel]]
            in_idx2.append(inputs[sel1])
            out_idx2.append(pos[sel1])
        in_idx, out_idx = in_idx2, out_idx2
    elif time_kernel != 1:
        raise ValueError(f"time_kernel must be 1 or 2, got {time_kernel}")
    return KernelMap(in_idx, out_idx, int(ukeys.numel())), out_indices, out_shape


class SparseConvFunction(torch.autograd.Function):
    """``out[o] = sum_k sum_{(i, o) in map_k} x[i] @ W[k]`` with W as (K, C_in, C_out).

    A custom Function (not plain autograd) so backward does not allocate one (N, C) zero tensor per
    offset: ``gW[k] = x[i_k]^T g[o_k]`` and ``gx.index_add_(0, i_k, g[o_k] @ W[k]^T)``.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, weight)
        ctx.kmap = kmap
        out = x.new_zeros(kmap.n_out, weight.shape[2])
        for k, (i, o) in enumerate(zip(kmap.in_idx, kmap.out_idx, strict=True)):
            if k == kmap.identity:
                out += _mm(x, weight[k])
            elif i.numel() > 0:
                out.index_add_(0, o, _mm(x.index_select(0, i), weight[k]))
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:  # type: ignore[override]
        x, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gx = torch.zeros_like(x) if need_x else None
        gw = torch.zeros_like(weight) if need_w else None
        # the (C_in, P) x (P, C_out) weight-gradient GEMM is faster as (C_out, P) x (P, C_in)
        # when C_out is narrow (same MKL effect as in _mm)
        gw_t = weight.shape[2] <= NARROW
        for k, (i, o) in enumerate(zip(kmap.in_idx, kmap.out_idx, strict=True)):
            if k == kmap.identity:
                if gw is not None:
                    gw[k] = (grad_out.t() @ x).t() if gw_t else x.t() @ grad_out
                if gx is not None:
                    gx += _mm(grad_out, weight[k].t())
            elif i.numel() > 0:
                g = grad_out.index_select(0, o)
                if gw is not None:
                    xi = x.index_select(0, i)
                    gw[k] = (g.t() @ xi).t() if gw_t else xi.t() @ g
                if gx is not None:
                    gx.index_add_(0, i, _mm(g, weight[k].t()))
        return gx, gw, None


def krsc_to_kio(weight: Tensor) -> Tensor:
    """spconv KRSC weight ``[C_out, k0..k3, C_in]`` -> ``[K, C_in, C_out]`` (same kernel order)."""
    c_out, c_in = weight.shape[0], weight.shape[-1]
    # contiguous: per-offset matmuls on a strided view are several times slower
    return weight.reshape(c_out, -1, c_in).permute(1, 2, 0).contiguous()


def sparse_conv(x: Tensor, weight_krsc: Tensor, kmap: KernelMap) -> Tensor:
    """Apply a sparse conv; autocast-aware (casts to the autocast dtype, like ``custom_fwd``)."""
    device_type = x.device.type
    w = krsc_to_kio(weight_krsc)
    if torch.is_autocast_enabled(device_type):
        dtype = torch.get_autocast_dtype(device_type)
        x, w = x.to(dtype), w.to(dtype)
        with torch.autocast(device_type, enabled=False):
            return SparseConvFunction.apply(x, w, kmap)
    if w.dtype != x.dtype:
        raise TypeError(f"sparse conv: features are {x.dtype} but weights are {w.dtype}")
    return SparseConvFunction.apply(x, w, kmap)
