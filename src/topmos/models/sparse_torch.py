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

from topmos.models import sparse_cpu

PAD = 2  # max kernel radius supported by the key linearisation (5-wide kernels)
MAP_OFFSET_CHUNK = 8  # kernel offsets per searchsorted call when building SubM maps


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
    _flat: FlatMap | None = field(default=None, repr=False, compare=False)

    def transposed(self, n_in: int) -> KernelMap:
        """The map with inputs and outputs swapped (for the transposed conv); ``n_in`` = new n_out."""
        t = KernelMap(self.out_idx, self.in_idx, n_in, self.identity)
        if self._flat is not None:
            f = self._flat
            t._flat = FlatMap(f.out_all, f.in_all, f.starts, f.active)
        return t

    def num_pairs(self) -> int:
        return int(sum(int(i.numel()) for i in self.in_idx))

    @classmethod
    def from_flat(
        cls, in_all: Tensor, out_all: Tensor, sizes: list[int], n_out: int, identity: int = -1
    ) -> KernelMap:
        """A map whose per-offset pairs are views of ``in_all`` / ``out_all`` (offset order, the
        identity offset with 0 rows there and ``arange(n_out)`` as its pairs)."""
        ins, outs = list(in_all.split(sizes)), list(out_all.split(sizes))
        if identity >= 0:
            ar = torch.arange(n_out, device=in_all.device)
            ins[identity], outs[identity] = ar, ar
        kmap = cls(ins, outs, n_out, identity)
        starts = [0]
        for n in sizes:
            starts.append(starts[-1] + n)
        active = [k for k, n in enumerate(sizes) if n > 0 and k != identity]
        kmap._flat = FlatMap(in_all, out_all, starts, active)
        return kmap

    def flat(self) -> FlatMap:
        """The non-identity pairs concatenated in offset order (built once, cached)."""
        if self._flat is None:
            ks = [k for k in range(len(self.in_idx)) if k != self.identity]
            sizes = [
                int(self.in_idx[k].numel()) if k != self.identity else 0
                for k in range(len(self.in_idx))
            ]
            starts = [0]
            for n in sizes:
                starts.append(starts[-1] + n)
            empty = torch.empty(0, dtype=torch.int64, device=self.in_idx[0].device)
            ins = [self.in_idx[k] for k in ks]
            outs = [self.out_idx[k] for k in ks]
            self._flat = FlatMap(
                torch.cat(ins) if ins else empty,
                torch.cat(outs) if outs else empty,
                starts,
                [k for k in ks if sizes[k] > 0],
            )
        return self._flat


@dataclass
class FlatMap:
    """``in_all`` / ``out_all``: (P,) pairs of the non-identity offsets in offset order; offset k's
    pairs are rows ``starts[k] : starts[k + 1]``; ``active``: the offsets with pairs."""

    in_all: Tensor
    out_all: Tensor
    starts: list[int]
    active: list[int]

    def groups(self, max_rows: int) -> list[list[tuple[int, int, int]]]:
        """Runs of ``(offset, row start, row stop)`` segments of at most ``max_rows`` rows in all:
        consecutive active offsets, an offset with more rows split into several runs."""
        out: list[list[tuple[int, int, int]]] = []
        rows = max_rows
        for k in self.active:
            a, b = self.starts[k], self.starts[k + 1]
            while a < b:
                if rows >= max_rows:
                    out.append([])
                    rows = 0
                n = min(b - a, max_rows - rows)
                out[-1].append((k, a, a + n))
                rows += n
                a += n
        return out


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
    if n > 0 and device.type == "cpu" and sparse_cpu.NUMBA_AVAILABLE:
        # runs of offsets that differ only in the last two coordinates (z, t)
        lead = offs[:center, :-2].tolist()
        groups = [j for j in range(center) if j == 0 or lead[j] != lead[j - 1]] + [center]
        counts, i_all, o_all = sparse_cpu.subm_pairs(skeys, perm, dkeys, groups)
    else:
        counts, i_parts, o_parts = [], [], []
        # a few offsets per searchsorted call: (chunk, N) temporaries stay small (fewer fresh
        # pages, better cache use) instead of (K/2, N) int64 blocks of ~50-75 MB at 150k sites
        for start in range(0, center if n > 0 else 0, MAP_OFFSET_CHUNK):
            stop = min(center, start + MAP_OFFSET_CHUNK)
            queries = skeys.unsqueeze(0) + dkeys[start:stop].unsqueeze(1)  # sorted along rows
            pos = torch.searchsorted(skeys, queries).clamp_(max=n - 1)
            hit_k, hit_col = torch.nonzero(skeys[pos] == queries, as_tuple=True)  # by k
            o_parts.append(perm[hit_col])  # output row (sorted position -> row)
            i_parts.append(perm[pos[hit_k, hit_col]])  # its neighbour at o + d_k
            counts += torch.bincount(hit_k, minlength=stop - start).tolist()
        if n == 0:
            counts = [0] * center
        empty = torch.empty(0, dtype=torch.int64, device=device)
        i_all = torch.cat(i_parts) if i_parts else empty
        o_all = torch.cat(o_parts) if o_parts else empty
    # mirror: offset -d_k (kernel index K - 1 - k) has the pairs (o, i) of offset k
    in_all = torch.cat([i_all, *reversed(o_all.split(counts))])
    out_all = torch.cat([o_all, *reversed(i_all.split(counts))])
    return KernelMap.from_flat(in_all, out_all, [*counts, 0, *reversed(counts)], n, center)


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
    if time_kernel not in (1, 2):
        raise ValueError(f"time_kernel must be 1 or 2, got {time_kernel}")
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
        return KernelMap(in_idx2, out_idx2, int(ukeys.numel())), out_indices, out_shape
    kmap = KernelMap.from_flat(order, inverse[order], counts, int(ukeys.numel()))
    return kmap, out_indices, out_shape


GROUP_FLOATS = 1 << 18  # rows per group: gather / GEMM-output buffers of 1 MB (fp32) stay in L2


def _scatter_add(out: Tensor, index: Tensor, src: Tensor) -> None:
    """``out[index] += src`` in row order (repeats allowed)."""
    if sparse_cpu.can_scatter(out) and src.dtype == out.dtype:
        sparse_cpu.scatter_add_rows(out, index, src)
    else:
        out.index_add_(0, index, src)


def _grouped(
    x: Tensor,
    rows: Tensor,
    flat: FlatMap,
    mats: list[Tensor],
    c_out: int,
    out: Tensor | None,
    scatter_rows: Tensor,
    gather_extra: Tensor | None = None,
    extra_rows: Tensor | None = None,
    each: Any = None,
) -> None:
    """For every group of offsets: gather ``x[rows]``, ``y_k = x_k @ mats[k]`` per offset,
    ``out[scatter_rows] += y`` (skipped when ``out`` is None).

    ``mats[k]``: (C_in, C_out) views. ``each(k, xg_k, extra_k)`` is called per offset with the
    gathered rows and, if ``gather_extra`` is given, ``gather_extra[extra_rows]`` (the weight
    gradient's second operand).
    """
    c_in = x.shape[1]
    width = max(c_in, c_out, gather_extra.shape[1] if gather_extra is not None else 1)
    max_rows = max(1, GROUP_FLOATS // width)
    groups = flat.groups(max_rows)
    if not groups:
        return
    cap = max(g[-1][2] - g[0][1] for g in groups)
    bx = x.new_empty(cap, c_in)
    by = x.new_empty(cap, c_out)
    be = gather_extra.new_empty(cap, gather_extra.shape[1]) if gather_extra is not None else None
    for g in groups:
        r0, r1 = g[0][1], g[-1][2]
        n = r1 - r0
        xg = torch.index_select(x, 0, rows[r0:r1], out=bx[:n])
        eg = None
        if gather_extra is not None and extra_rows is not None and be is not None:
            eg = torch.index_select(gather_extra, 0, extra_rows[r0:r1], out=be[:n])
        for k, a, b in g:
            a, b = a - r0, b - r0
            if each is not None:
                each(k, xg[a:b], None if eg is None else eg[a:b])
            if out is None:
                continue
            torch.mm(xg[a:b], mats[k], out=by[a:b])
        if out is not None:
            _scatter_add(out, scatter_rows[r0:r1], by[:n])


class SparseConvFunction(torch.autograd.Function):
    """``out[o] = sum_k sum_{(i, o) in map_k} W[:, k] x[i]`` with W as (C_out, K, C_in) (KRSC).

    A custom Function (not plain autograd) so backward does not allocate one (N, C) zero tensor per
    offset: ``gW[:, k] = g[o_k]^T x[i_k]`` and ``gx[i_k] += g[o_k] W[:, k]``. Offsets are processed
    in groups of a few MB: one gather of all their input rows into a reused buffer, one GEMM per
    offset into a reused buffer, one scatter-add (see :mod:`topmos.models.sparse_cpu`); the SubM
    centre is a plain GEMM. The weight is used in the parameter's own KRSC layout (BLAS reads the
    strided per-offset slices), so no copy of it is made.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, weight)
        ctx.kmap = kmap
        c_out = weight.shape[0]
        mats = weight.permute(1, 2, 0).unbind(0)  # (C_in, C_out) views
        if kmap.identity >= 0:
            out = x @ mats[kmap.identity]
        else:
            out = x.new_zeros(kmap.n_out, c_out)
        flat = kmap.flat()
        _grouped(x, flat.in_all, flat, mats, c_out, out, flat.out_all)
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:  # type: ignore[override]
        x, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        c_in = weight.shape[2]
        mats = weight.unbind(1)  # (C_out, C_in) views: g @ W[:, k]
        c = kmap.identity
        gx = None
        if need_x:
            gx = grad_out @ mats[c] if c >= 0 else x.new_zeros(x.shape)
        gw = torch.zeros_like(weight) if need_w else None
        if gw is not None and c >= 0:
            torch.mm(grad_out.t(), x, out=gw[:, c])
        flat = kmap.flat()
        each = None
        if gw is not None:

            def each(k: int, g_k: Tensor, x_k: Tensor | None) -> None:
                gw[:, k].addmm_(g_k.t(), x_k)  # an offset may come in several segments

        if gx is not None or gw is not None:
            _grouped(
                grad_out, flat.out_all, flat, mats, c_in, gx,
                flat.in_all, x if gw is not None else None, flat.in_all, each,
            )  # fmt: skip
        return gx, gw, None


# Devices whose sparse convs follow autocast into its lower precision. On CPU they stay float32:
# under bf16 autocast the paper plan's encoder ran 1.3x slower on an AVX-512-BF16 CPU (no bf16
# scatter kernel, every level casts; docs/benchmarks.md), so ``bf16-mixed`` on CPU speeds up the
# dense layers (the pretext decoders, the heads) and keeps the encoder in float32.
AUTOCAST_DEVICES: tuple[str, ...] = ("cuda",)


def sparse_conv(x: Tensor, weight_krsc: Tensor, kmap: KernelMap) -> Tensor:
    """Apply a sparse conv; autocast-aware: on an :data:`AUTOCAST_DEVICES` device it casts to the
    autocast dtype (like ``custom_fwd``), elsewhere it runs in the weight's dtype."""
    device_type = x.device.type
    c_out, c_in = weight_krsc.shape[0], weight_krsc.shape[-1]
    w = weight_krsc.reshape(c_out, -1, c_in)  # (C_out, K, C_in): a view of the parameter
    if torch.is_autocast_enabled(device_type):
        dtype = (
            torch.get_autocast_dtype(device_type) if device_type in AUTOCAST_DEVICES else w.dtype
        )
        x, w = x.to(dtype), w.to(dtype)
        with torch.autocast(device_type, enabled=False):
            return SparseConvFunction.apply(x, w, kmap)
    if w.dtype != x.dtype:
        raise TypeError(f"sparse conv: features are {x.dtype} but weights are {w.dtype}")
    return SparseConvFunction.apply(x, w, kmap)
