"""numba CPU kernels of the torch engine against the torch ops they replace; determinism."""

from __future__ import annotations

import pytest
import torch

from tests.helpers.sparse_sites import random_sites
from topmos.models import engine as E
from topmos.models import sparse_cpu
from topmos.models import sparse_torch as st
from topmos.models.encoder import EncoderConfig, SparseUNet4D

needs_numba = pytest.mark.skipif(not sparse_cpu.NUMBA_AVAILABLE, reason="numba not installed")


def _searchsorted_map(monkeypatch, idx, shape, kernel):
    with monkeypatch.context() as m:
        m.setattr(sparse_cpu, "NUMBA_AVAILABLE", False)
        return st.subm_kernel_map(idx, shape, kernel)


@needs_numba
@pytest.mark.parametrize(
    "kernel,shape,n",
    [
        ((3, 3, 3, 3), (9, 9, 9, 4), 1500),  # dense: many neighbours per site
        ((5, 5, 5, 1), (20, 20, 20, 3), 1500),
        ((3, 5, 1, 3), (12, 12, 12, 5), 900),
        ((3, 3, 3, 3), (40, 40, 40, 6), 300),  # sparse: most offsets empty
        ((3, 3, 3, 3), (4, 4, 4, 2), 1),
    ],
)
def test_merge_join_map_equals_searchsorted_map(monkeypatch, kernel, shape, n):
    idx = random_sites(n, shape, seed=n)
    fast = st.subm_kernel_map(idx, shape, kernel)
    ref = _searchsorted_map(monkeypatch, idx, shape, kernel)
    assert fast.num_pairs() == ref.num_pairs() and fast.identity == ref.identity
    for k in range(len(ref.in_idx)):  # same pairs in the same order
        assert torch.equal(fast.in_idx[k], ref.in_idx[k]), k
        assert torch.equal(fast.out_idx[k], ref.out_idx[k]), k
    if n >= 900:  # the dense cases: neighbours were found, not just centres
        assert fast.num_pairs() > 2 * idx.shape[0]


@needs_numba
def test_merge_join_pairs_are_true_neighbours():
    """Independent check: every pair differs by its offset, and every neighbour is found."""
    shape, kernel = (7, 7, 7, 3), (3, 3, 3, 3)
    idx = random_sites(600, shape, seed=5)
    kmap = st.subm_kernel_map(idx, shape, kernel)
    offs = st.kernel_offsets(kernel)
    sites = {tuple(r): i for i, r in enumerate(idx.tolist())}
    for k, d in enumerate(offs.tolist()):
        expected = set()
        for o, r in enumerate(idx.tolist()):
            nb = (r[0], *(a + b for a, b in zip(r[1:], d, strict=True)))
            if nb in sites:
                expected.add((sites[nb], o))
        got = set(zip(kmap.in_idx[k].tolist(), kmap.out_idx[k].tolist(), strict=True))
        assert got == expected, k


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("split", [False, True])
def test_scatter_add_equals_index_add(monkeypatch, dtype, split):
    """Repeated output rows, serial and split over threads: the serial row-order sum exactly."""
    if split:  # every call above the threshold: split over the threads by output range
        monkeypatch.setattr(sparse_cpu, "PARALLEL_MIN_FLOATS", 1)
    g = torch.Generator().manual_seed(0)
    out = torch.randn(50, 6, generator=g, dtype=dtype)
    index = torch.randint(0, 50, (90,), generator=g)
    src = torch.randn(90, 6, generator=g, dtype=dtype)
    ref = out.clone()
    for r in range(90):  # serial reference, row order
        ref[index[r]] += src[r]
    assert sparse_cpu.can_scatter(out)
    rows = out.clone()
    sparse_cpu.scatter_add_rows(rows, index, src)
    assert torch.equal(rows, ref)


def test_torch_engine_is_bit_identical_across_repeats_at_two_threads():
    """No scatter race: the same input gives the same output and gradients, every time."""
    assert torch.get_num_threads() == 2
    torch.manual_seed(0)
    model = SparseUNet4D(EncoderConfig(engine="torch", plan="4dmos")).train()
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(6000, 3, generator=g) * torch.tensor([8.0, 8.0, 2.0])
    t = torch.randint(-2, 1, (6000,), generator=g)
    b = torch.randint(0, 2, (6000,), generator=g)
    runs = []
    for _ in range(3):
        out = model(pts, t, b)
        out.square().mean().backward()
        runs.append([out.detach()] + [p.grad.clone() for p in model.parameters()])
        model.zero_grad(set_to_none=True)
    for run in runs[1:]:
        for a, ref in zip(run, runs[0], strict=True):
            assert torch.equal(a, ref)


def test_conv_weight_is_used_in_place():
    """The KRSC parameter is read through views: no per-call copy of the weight."""
    idx = random_sites(400, (8, 8, 8, 3))
    m = E.SubMConv4d(4, 5, 3, indice_key="w", engine="torch").double()
    f = torch.randn(idx.shape[0], 4, dtype=torch.float64, requires_grad=True)
    out = m(E.make_sparse_tensor(f, idx, (8, 8, 8, 3), 2, "torch")).features
    assert out.grad_fn.saved_tensors[1].data_ptr() == m.weight.data_ptr()
    out.square().sum().backward()
    assert m.weight.grad.shape == m.weight.shape and m.weight.grad.is_contiguous()
