"""The spconv algorithm each conv uses per input device and mode (GPU readiness, on CPU).

spconv picks MaskImplicitGemm for the (2, 2, 2, 1) convs on a CUDA build, which fails on CPU
inputs and, in eval mode under autocast, on fp16 features; the engine switches those cases to
Native just before each forward. The CUDA branch is checked with a stand-in input that only
reports a CUDA device (the hook reads nothing else).
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from tests.helpers.sparse_sites import random_sites
from topmos.models import engine as E
from topmos.models.spconv_compat import SPCONV_AVAILABLE

needs_spconv = pytest.mark.skipif(not SPCONV_AVAILABLE, reason="spconv not installed")
SHAPE = (16, 16, 16, 4)


@pytest.mark.parametrize(
    ("kv", "device", "training", "want"),
    [
        (8, "cpu", True, "native"),  # CUDA wheel on CPU: implicit GEMM asserts indices.is_cuda
        (8, "cpu", False, "native"),
        (8, "cuda", True, "implicit_gemm"),  # spconv's default for kv <= 32 stays for training
        (8, "cuda:1", True, "implicit_gemm"),
        (8, "cuda", False, "native"),  # eval skips spconv's fp16 cast: fp16 features, fp32 weights
        (32, "cuda", True, "implicit_gemm"),
        (81, "cuda", True, "native"),  # 3^4 and (5, 5, 5, 1): spconv's own default is Native
        (125, "cuda", True, "native"),
        (125, "cpu", False, "native"),
    ],
)
def test_algorithm_per_device_and_mode(kv, device, training, want):
    assert E.spconv_algo(kv, torch.device(device), training) == want
    assert E.spconv_algo(kv, device, training) == want


def _run_pre_hooks(layer: torch.nn.Module, device: str) -> None:
    stand_in = SimpleNamespace(features=SimpleNamespace(device=torch.device(device)))
    assert layer._forward_pre_hooks, "the engine registers the algorithm hook"
    for hook in layer._forward_pre_hooks.values():
        hook(layer, (stand_in,))


@needs_spconv
def test_every_spconv_layer_switches_its_algorithm_before_forward():
    from spconv.core import ConvAlgo

    layers = {
        "down": E.DownConv4d(2, 3, indice_key="d", engine="spconv"),
        "up": E.UpConv4d(3, 2, indice_key="d", engine="spconv"),
        "subm3": E.SubMConv4d(2, 2, 3, indice_key="s", engine="spconv"),
        "subm5": E.SubMConv4d(2, 2, (5, 5, 5, 1), indice_key="t", engine="spconv"),
        "small": E.SubMConv4d(2, 2, (3, 3, 3, 1), indice_key="u", engine="spconv"),
    }
    implicit_on_cuda_training = {"down", "up", "small"}  # kernel volumes 8, 8, 27
    for name, layer in layers.items():
        assert layer.algo == ConvAlgo.Native  # built Native: valid on a CPU-only build too
        for device, training in [("cuda", True), ("cuda", False), ("cpu", True), ("cpu", False)]:
            layer.train(training)
            _run_pre_hooks(layer, device)
            implicit = device == "cuda" and training and name in implicit_on_cuda_training
            want = ConvAlgo.MaskImplicitGemm if implicit else ConvAlgo.Native
            assert layer.algo == want, (name, device, training)


@needs_spconv
@pytest.mark.parametrize("training", [True, False])
def test_cpu_forward_uses_native_in_both_modes_and_matches_torch(training):
    """A real CPU forward after a (simulated) CUDA training step: back to Native, same output."""
    from spconv.core import ConvAlgo

    torch.manual_seed(3)
    idx = random_sites(800, SHAPE)
    down_s = E.DownConv4d(3, 4, indice_key="d", engine="spconv")
    up_s = E.UpConv4d(4, 2, indice_key="d", engine="spconv")
    down_t = E.DownConv4d(3, 4, indice_key="d", engine="torch")
    up_t = E.UpConv4d(4, 2, indice_key="d", engine="torch")
    down_t.load_state_dict(down_s.state_dict())
    up_t.load_state_dict(up_s.state_dict())
    for m in (down_s, up_s):
        m.train(True)
        _run_pre_hooks(m, "cuda")
        assert m.algo == ConvAlgo.MaskImplicitGemm
        m.train(training)
    f = torch.randn(idx.shape[0], 3)
    out_s = up_s(down_s(E.make_sparse_tensor(f, idx, SHAPE, 2, "spconv")))
    out_t = up_t(down_t(E.make_sparse_tensor(f, idx, SHAPE, 2, "torch")))
    assert down_s.algo == up_s.algo == ConvAlgo.Native
    assert torch.equal(out_s.indices.long(), idx)  # the up conv restores the fine sites in order
    torch.testing.assert_close(out_s.features, out_t.features, atol=2e-5, rtol=1e-4)
