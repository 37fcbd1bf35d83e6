"""One test per spconv workaround, plus the scatter-add race regression test."""

from __future__ import annotations

import pytest
import torch

from tests.helpers.sparse_sites import random_sites
from topmos.models import engine as E
from topmos.models import spconv_compat as C

pytestmark = pytest.mark.skipif(not C.SPCONV_AVAILABLE, reason="spconv not installed")
SHAPE = (12, 12, 12, 4)


def _layer_pair(cin: int = 16, cout: int = 16):
    ms = E.SubMConv4d(cin, cout, 3, indice_key="r", engine="spconv")
    mt = E.SubMConv4d(cin, cout, 3, indice_key="r", engine="torch")
    mt.load_state_dict(ms.state_dict())
    return ms, mt


def _count_wrong(ms, mt, idx, feats, calls: int) -> tuple[int, float]:
    """Run the spconv layer `calls` times (fresh maps each time) against the torch oracle."""
    with torch.no_grad():
        ref = mt(E.make_sparse_tensor(feats, idx, SHAPE, 2, "torch")).features
        wrong, worst = 0, 0.0
        for _ in range(calls):
            out = ms(E.make_sparse_tensor(feats, idx, SHAPE, 2, "spconv")).features
            err = float((out - ref).abs().max())
            worst = max(worst, err)
            wrong += err > 1e-4
    return wrong, worst


def test_patches_are_applied_to_the_path_the_engine_uses():
    import spconv.pytorch.conv as conv_mod
    import spconv.pytorch.ops as ops

    assert C.is_applied()
    assert ops.SpconvOps.scatter_add_cpu is C._scatter_add_serial
    # every spconv module that imported the stream lookup by name got the patched one
    for mod in C._spconv_modules_with_stream():
        assert mod.get_current_stream is C._stream_or_zero, mod.__name__
    # the conv module calls ops.* at run time (not a private copy of SpconvOps)
    assert conv_mod.ops is ops


@pytest.mark.skipif(torch.cuda.is_available(), reason="CPU-only torch behaviour")
def test_stream_lookup_on_cpu_torch_lets_backward_run():
    with pytest.raises((AssertionError, RuntimeError)):
        C._STATE["orig_stream"]()  # what spconv's backward called before the patch
    assert C._stream_or_zero() == 0
    idx = random_sites(400, SHAPE)
    m = E.SubMConv4d(2, 3, 3, indice_key="s", engine="spconv")
    f = torch.randn(idx.shape[0], 2, requires_grad=True)
    m(E.make_sparse_tensor(f, idx, SHAPE, 2, "spconv")).features.square().sum().backward()
    assert f.grad is not None and float(f.grad.abs().sum()) > 0
    assert m.weight.grad is not None and float(m.weight.grad.abs().sum()) > 0


def test_scatter_add_race_regression_patched():
    """One 3^4 layer many times at 2 threads; every output must equal the oracle."""
    assert torch.get_num_threads() == 2
    torch.manual_seed(0)
    idx = random_sites(1200, SHAPE)
    ms, mt = _layer_pair()
    feats = torch.randn(idx.shape[0], 16)
    wrong, worst = _count_wrong(ms, mt, idx, feats, calls=60)
    assert wrong == 0, f"{wrong}/60 calls wrong (max err {worst})"
    # the backward (dX) also goes through the scatter-add: compare it too, several times
    g = torch.randn(idx.shape[0], 16)
    ft = feats.clone().requires_grad_()
    (mt(E.make_sparse_tensor(ft, idx, SHAPE, 2, "torch")).features * g).sum().backward()
    for _ in range(10):
        fs = feats.clone().requires_grad_()
        (ms(E.make_sparse_tensor(fs, idx, SHAPE, 2, "spconv")).features * g).sum().backward()
        torch.testing.assert_close(fs.grad, ft.grad, atol=1e-4, rtol=1e-4)


def test_scatter_add_race_is_detected_without_the_patch():
    """The same check on spconv's original scatter-add shows the race the patch removes."""
    torch.manual_seed(0)
    idx = random_sites(1200, SHAPE)
    ms, mt = _layer_pair()
    feats = torch.randn(idx.shape[0], 16)
    with C.unpatched_scatter_add():
        wrong, worst = _count_wrong(ms, mt, idx, feats, calls=100)
    assert C.is_applied()
    if wrong == 0:  # the race is timing dependent; report rather than fail on a quiet CPU
        pytest.skip("race did not show in 100 unpatched calls under the current load")
    assert worst > 1e-4


def test_1x1_conv_is_a_linear_and_spconv_k1_is_rejected():
    idx = random_sites(300, SHAPE)
    lin = E.Linear1x1(4, 6, bias=False)
    f = torch.randn(idx.shape[0], 4)
    x = E.make_sparse_tensor(f, idx, SHAPE, 2, "spconv")
    out = lin(x)
    torch.testing.assert_close(out.features, f @ lin.weight.T)
    assert torch.equal(out.indices, x.indices)
    with pytest.raises(ValueError, match="Linear1x1"):
        E.SubMConv4d(4, 6, 1, indice_key="k1", engine="spconv")
    # the trap itself: spconv's k=1 path reads the KRSC weight with a (C_in, C_out) view
    import spconv.pytorch as spconv

    k1 = spconv.SubMConv4d(4, 6, 1, bias=False, indice_key="k1")
    with torch.no_grad():
        got = k1(spconv.SparseConvTensor(f, idx.int(), list(SHAPE), 2)).features
        standard = f @ k1.weight.reshape(6, 4).T
    if float((got - standard).abs().max()) < 1e-5:
        pytest.fail("spconv's k=1 path now uses the standard layout; the workaround can go")


def test_odd_spatial_shape_is_rounded_so_no_border_voxel_is_dropped():
    assert C.round_spatial_shape([13, 7, 16, 3], levels=4) == [16, 16, 16, 3]
    assert C.round_spatial_shape([13, 7, 1, 3], levels=1) == [14, 8, 2, 3]
    with pytest.raises(ValueError):
        C.round_spatial_shape([0, 4, 4, 1], levels=2)
    # a voxel at x = 12 with shape 13: spconv's k=2/s=2 conv drops it, the rounded shape keeps it
    idx = torch.tensor([[0, 0, 0, 0, 0], [0, 12, 0, 0, 0]])
    f = torch.ones(2, 1)
    for shape, kept in [([13, 2, 2, 1], 1), (C.round_spatial_shape([13, 2, 2, 1], 1), 2)]:
        down = E.DownConv4d(1, 1, indice_key="o", engine="spconv")
        out = down(E.make_sparse_tensor(f, idx, shape, 1, "spconv"))
        assert out.features.shape[0] == kept, shape
