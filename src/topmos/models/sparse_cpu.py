"""numba CPU kernels of the torch sparse engine: kernel maps by merge join, race-free scatter-add.

Both are drop-in replacements for torch ops on CPU tensors, chosen by profile (docs/engines.md):

* :func:`subm_pairs` finds, for every kernel offset ``d``, the sites whose key plus ``key(d)`` is
  also a site. The keys are sorted once, so the queries ``sorted_keys + key(d)`` are sorted too and
  one linear merge of the two sorted lists per offset replaces a binary search per query
  (``torch.searchsorted``): sequential memory access instead of ``log2 N`` cache misses.
* :func:`scatter_add_rows` adds ``src`` rows into ``out[index]``: one tight loop, without the
  per-row dispatch of ``index_add_`` (10x faster for 8-wide rows).

No numba ``parallel=True``: numba's OpenMP pool is a second one beside torch's (another libgomp),
and the two pools' spinning threads fight over the cores (measured: a tiny parallel scatter took
0.5-8 ms instead of 2 us at 2 threads). Large scatters at more than one torch thread are instead
split by output row range over Python threads running the GIL-free kernels: every output row is
written by one thread, adding its terms in row order, so results are bit-identical for any thread
count.

Without numba (or for CUDA tensors, other dtypes) the callers use the torch ops instead.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from torch import Tensor

from topmos.jit import lazy_njit

NUMBA_AVAILABLE: bool = importlib.util.find_spec("numba") is not None
SCATTER_DTYPES = (torch.float32, torch.float64)
PARALLEL_MIN_FLOATS = 1 << 17  # smaller scatters stay on the calling thread


@lazy_njit(cache=True, nogil=True)
def _merge_join(
    skeys: np.ndarray,
    perm: np.ndarray,
    dkeys: np.ndarray,
    groups: np.ndarray,
    start: np.ndarray,
    ins: np.ndarray,
    outs: np.ndarray,
    fill: bool,
) -> np.ndarray:
    """Count (``fill=False``) or write the pairs of every offset; see :func:`subm_pairs`."""
    n = skeys.shape[0]
    counts = np.zeros(dkeys.shape[0], np.int64)
    for g in range(groups.shape[0] - 1):
        ja, jb = groups[g], groups[g + 1]
        lo, hi = dkeys[ja], dkeys[jb - 1]
        table = np.full(hi - lo + 1, -1, np.int64)  # key delta -> offset
        for j in range(ja, jb):
            table[dkeys[j] - lo] = j
        p = 0
        for o in range(n):
            q = skeys[o] + lo
            while p < n and skeys[p] < q:
                p += 1
            r = p
            while r < n and skeys[r] - skeys[o] <= hi:
                j = table[skeys[r] - q]
                if j >= 0:
                    if fill:
                        w = start[j] + counts[j]
                        ins[w] = perm[r]
                        outs[w] = perm[o]
                    counts[j] += 1
                r += 1
    return counts


@lazy_njit(cache=True, nogil=True)
def _scatter_rows(out: np.ndarray, src: np.ndarray, index: np.ndarray, lo: int, hi: int) -> None:
    """``out[index[r]] += src[r]`` for the rows whose output is in ``[lo, hi)``."""
    p, c = src.shape
    for r in range(p):
        o = index[r]
        if lo <= o < hi:
            for j in range(c):
                out[o, j] += src[r, j]


_POOL: list[ThreadPoolExecutor] = []


def _split_outputs(kernel: Any, n_out: int, work: int, *args: Any) -> None:
    """Run ``kernel(*args, lo, hi)`` over ``[0, n_out)``; with more than one torch thread and
    enough work, on disjoint output ranges in parallel (each output row is written by one thread,
    in the same row order as serially, so the result is bit-identical)."""
    threads = torch.get_num_threads()
    if threads <= 1 or work < PARALLEL_MIN_FLOATS:
        kernel(*args, 0, n_out)
        return
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(max_workers=max(1, (os.cpu_count() or 2) - 1)))
    bounds = [n_out * k // threads for k in range(threads + 1)]
    futures = [_POOL[0].submit(kernel, *args, bounds[k], bounds[k + 1]) for k in range(1, threads)]
    kernel(*args, bounds[0], bounds[1])
    for f in futures:
        f.result()


def subm_pairs(
    skeys: Tensor, perm: Tensor, dkeys: Tensor, groups: Sequence[int]
) -> tuple[list[int], Tensor, Tensor]:
    """Pairs of a SubM map by merge join (CPU, numba).

    ``skeys``: (N,) sorted unique int64 keys; ``perm``: (N,) row of each sorted key; ``dkeys``:
    (D,) increasing int64 key deltas, split by ``groups`` (G + 1 bounds) into runs of offsets whose
    deltas span a short key range (offsets sharing all but the last two coordinates). One merge
    pass per run visits, for every site ``o``, the sorted keys within the run's delta range of
    ``key[o]`` and keeps those whose delta is one of the run's offsets (the key padding makes a
    delta identify its offset). Returns ``(counts (D,), in_rows (P,), out_rows (P,))``, grouped by
    offset and by output in sorted-key order within an offset: pair ``(i, o)`` of offset ``j``
    has ``key[i] == key[o] + dkeys[j]``.
    """
    sk = skeys.contiguous().numpy()
    dk = dkeys.contiguous().numpy()
    pm = perm.contiguous().numpy()
    gr = np.asarray(groups, dtype=np.int64)
    empty = np.zeros(0, np.int64)
    counts = _merge_join(sk, pm, dk, gr, empty, empty, empty, False)
    start = np.zeros(len(counts), np.int64)
    np.cumsum(counts[:-1], out=start[1:])
    total = int(counts.sum())
    ins = np.empty(total, np.int64)
    outs = np.empty(total, np.int64)
    _merge_join(sk, pm, dk, gr, start, ins, outs, True)
    return counts.tolist(), torch.from_numpy(ins), torch.from_numpy(outs)


def can_scatter(out: Tensor) -> bool:
    """Whether :func:`scatter_add_rows` handles ``out`` (CPU, float32/64, contiguous, numba)."""
    return (
        NUMBA_AVAILABLE
        and out.device.type == "cpu"
        and out.dtype in SCATTER_DTYPES
        and out.is_contiguous()
        and not out.requires_grad
    )


def scatter_add_rows(out: Tensor, index: Tensor, src: Tensor) -> None:
    """``out[index[r]] += src[r]`` for every row r, in row order (``index`` may repeat).

    ``out``: (N, C) contiguous; ``src``: (P, C); ``index``: (P,) int64. Same dtype, CPU.
    """
    if src.shape[0] == 0:
        return
    args = (out.numpy(), src.contiguous().numpy(), index.numpy())
    _split_outputs(_scatter_rows, out.shape[0], src.numel(), *args)
