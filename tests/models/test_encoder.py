from __future__ import annotations

import pytest
import torch

from topmos.config import CHANNEL_PLANS, ConfigError, EncoderConfig
from topmos.models.encoder import SparseUNet4D, num_parameters
from topmos.models.spconv_compat import SPCONV_AVAILABLE

needs_spconv = pytest.mark.skipif(not SPCONV_AVAILABLE, reason="spconv not installed")


def _window(m: int = 2500, seed: int = 0):
    """A small random 3-scan, 2-sample window: points (M, 3), time (M,), batch (M,)."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(m, 3, generator=g) * torch.tensor([6.0, 6.0, 1.5]) - torch.tensor([3, 3, 0.5])
    return pts, torch.randint(-2, 1, (m,), generator=g), torch.randint(0, 2, (m,), generator=g)


@needs_spconv
@pytest.mark.parametrize(
    "dtype,atol,grad_rtol",
    [(torch.float64, 1e-10, 1e-9), (torch.float32, 1e-3, 2e-2)],
)
def test_encoder_same_output_and_gradients_on_both_engines(dtype, atol, grad_rtol):
    torch.manual_seed(0)
    ms = SparseUNet4D(EncoderConfig(engine="spconv", plan="tiny")).to(dtype)
    mt = SparseUNet4D(EncoderConfig(engine="torch", plan="tiny")).to(dtype)
    mt.load_state_dict(ms.state_dict())  # same keys and shapes on both engines
    pts, t, b = _window()
    pts = pts.to(dtype)
    out_s, out_t = ms(pts, t, b), mt(pts, t, b)
    assert out_s.shape == (pts.shape[0], 128) and out_s.dtype == dtype
    assert float(out_s.detach().abs().max()) > 0.1
    torch.testing.assert_close(out_s, out_t, atol=atol, rtol=atol)
    g = torch.randn_like(out_s)
    (out_s * g).sum().backward()
    (out_t * g).sum().backward()
    ps = dict(ms.named_parameters())
    for name, p in mt.named_parameters():
        ref = ps[name].grad
        rel = float((p.grad - ref).norm() / ref.norm().clamp_min(1e-30))
        assert rel < grad_rtol, (name, rel)


def test_forward_current_selects_current_scan_points():
    torch.manual_seed(0)
    m = SparseUNet4D(EncoderConfig(engine="torch", plan="tiny")).double().eval()
    pts, t, b = _window(1200)
    pts = pts.double()
    with torch.no_grad():
        full = m(pts, t, b)
        cur, ids = m.forward_current(pts, t, b)
    assert torch.equal(ids, torch.nonzero(t == 0).squeeze(1))
    # the head runs on fewer rows: a BLAS may block that GEMM differently (last bits differ on
    # AVX-512 machines), so equal to float64 rounding, not bit for bit
    torch.testing.assert_close(cur, full[ids], rtol=1e-12, atol=1e-12)
    # points in one voxel share features; points in different voxels generally do not
    vox = m.voxelize(pts, t, b)
    same = vox.point_to_voxel == vox.point_to_voxel[0]
    assert torch.allclose(full[same], full[0].expand(int(same.sum()), -1))
    assert vox.point_to_voxel.unique().numel() > 100


def test_encoder_output_depends_on_the_past_scans():
    """4D convs mix time: changing only older scans changes current-scan features."""
    torch.manual_seed(0)
    m = SparseUNet4D(EncoderConfig(engine="torch", plan="tiny")).double().eval()
    pts, t, b = _window(1500)
    pts = pts.double()
    moved = pts.clone()
    moved[t == -1] += torch.tensor([0.35, 0.0, 0.0], dtype=torch.float64)
    with torch.no_grad():
        a, _ = m.forward_current(pts, t, b)
        c, _ = m.forward_current(moved, t, b)
    assert float((a - c).abs().max()) > 1e-6


def test_channel_plans_and_config():
    assert CHANNEL_PLANS["paper"][1] == (8, 32, 128, 256, 256, 128, 32, 8)
    assert EncoderConfig().channels() == CHANNEL_PLANS["paper"]
    assert EncoderConfig(plan="4dmos").channels() == (8, (8, 16, 32, 64, 64, 32, 16, 8))
    custom = EncoderConfig(plan="tiny", stem_channels=6, planes=[6, 6, 6, 6, 6, 6, 6, 6])
    assert custom.channels() == (6, (6,) * 8)
    with pytest.raises(ValueError):
        EncoderConfig(planes=[8, 8])
    with pytest.raises(ConfigError):
        EncoderConfig.load(overrides=["voxel_size=-1"])
    # the 4DMOS narrow net: 1,846,995 parameters with 3 outputs (4DMOS), here 128 outputs
    narrow = SparseUNet4D(EncoderConfig(engine="torch", plan="4dmos"))
    assert num_parameters(narrow) == 1_846_995 - (8 * 3 + 3) + (8 * 128 + 128)


def test_export_roundtrip_across_engines(tmp_path):
    torch.manual_seed(0)
    m = SparseUNet4D(EncoderConfig(engine="torch", plan="tiny", out_dim=16)).double().eval()
    obj = m.export()
    assert obj["format"] == "topmos.encoder" and obj["config"]["out_dim"] == 16
    path = tmp_path / "enc.pt"
    torch.save(obj, path)
    engine = "spconv" if SPCONV_AVAILABLE else "torch"
    m2 = SparseUNet4D.from_export(torch.load(path), engine=engine).double().eval()
    assert m2.engine == engine
    pts, t, b = _window(800)
    with torch.no_grad():
        torch.testing.assert_close(m(pts.double(), t, b), m2(pts.double(), t, b))
    with pytest.raises(ValueError, match="not a topmos encoder"):
        SparseUNet4D.from_export({"format": "other"})


def test_forward_voxels_rows_equals_gathering_all_rows():
    torch.manual_seed(0)
    m = SparseUNet4D(EncoderConfig(engine="torch", plan="tiny")).double().eval()
    pts, t, b = _window(1500)
    vox = m.voxelize(pts.double(), t, b)
    rows = torch.tensor([5, 0, 5, vox.num_voxels - 1])
    with torch.no_grad():
        full = m.forward_voxels(vox)
        part = m.forward_voxels(vox, rows)
    torch.testing.assert_close(part, full[rows], atol=1e-12, rtol=1e-12)


def test_final_layer_is_the_linear_formula_with_its_gradients():
    """forward_voxels applies ``final`` as addmm(b, x, W^T): nn.Linear's output and gradients."""
    torch.manual_seed(0)
    m = SparseUNet4D(EncoderConfig(engine="torch", plan="tiny")).double()
    pts, t, b = _window(800)
    vox = m.voxelize(pts.double(), t, b)
    runs = []
    for through_module in (False, True):
        m.zero_grad(set_to_none=True)
        if through_module:  # nn.Linear itself on the last block's features
            out = m.final(m.forward_voxels(vox, final=False))
        else:
            out = m.forward_voxels(vox)
        g = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
        (out * g).sum().backward()
        runs.append((out.detach(), {n: p.grad.clone() for n, p in m.named_parameters()}))
    (out_a, grads_a), (out_b, grads_b) = runs
    torch.testing.assert_close(out_a, out_b, rtol=1e-12, atol=1e-12)
    assert grads_a.keys() == grads_b.keys()
    for name in grads_a:  # float64 rounding of a different summation order, per tensor
        a, b = grads_a[name], grads_b[name]
        assert float((a - b).norm()) <= 1e-10 * float(b.norm()), name
