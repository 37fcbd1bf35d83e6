from __future__ import annotations

import math

import pytest
import torch

from topmos.models.encoding import positional_encoding_4d
from topmos.models.heads import MLP, TOP_DECODER_DIMS, OccupancyDecoder


def test_positional_encoding_hand_computed():
    xyzt = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.1, -0.2, 1.0, 3.0]])
    pe = positional_encoding_4d(xyzt, 16)  # 4 channels per coordinate: 2 sin, 2 cos
    assert pe.shape == (2, 16)
    assert torch.equal(pe[0], torch.tensor([0.0, 0, 1, 1] * 4))
    # omega = 10000 ** (-2j / 4) = [1, 0.01]; x scaled by 10 (0.1 m voxels), t by 1
    x, y, z, t = 1.0, -2.0, 10.0, 3.0
    exp = []
    for c in (x, y, z, t):
        exp += [math.sin(c), math.sin(c * 0.01), math.cos(c), math.cos(c * 0.01)]
    torch.testing.assert_close(pe[1], torch.tensor(exp), atol=1e-6, rtol=1e-6)


def test_positional_encoding_properties_and_errors():
    xyzt = torch.randn(50, 4, dtype=torch.float64) * 20
    pe = positional_encoding_4d(xyzt, 128)
    assert pe.dtype == torch.float64
    # sin^2 + cos^2 = 1 per frequency: 4 coords x 16 frequencies
    sq = pe.reshape(50, 4, 2, 16).square().sum(dim=2)
    torch.testing.assert_close(sq, torch.ones_like(sq))
    assert positional_encoding_4d(xyzt.half(), 64).dtype == torch.float32
    with pytest.raises(ValueError, match="multiple of 8"):
        positional_encoding_4d(xyzt, 12)
    with pytest.raises(ValueError, match=r"\(K, 4\)"):
        positional_encoding_4d(xyzt[:, :3], 16)


def test_mlp_layers():
    mlp = MLP(TOP_DECODER_DIMS)
    linears = [m for m in mlp.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == list(
        zip(TOP_DECODER_DIMS[:-1], TOP_DECODER_DIMS[1:], strict=True)
    )
    assert isinstance(mlp.net[-1], torch.nn.Linear)  # logits, no final activation
    assert MLP([4, 8, 2], norm="layer").net[1].__class__ is torch.nn.LayerNorm
    assert mlp(torch.randn(5, 128)).shape == (5, 3)
    with pytest.raises(ValueError):
        MLP([4])


def test_occupancy_decoder_matches_manual_formula():
    torch.manual_seed(0)
    dec = OccupancyDecoder(dim=32, hidden=(16, 8))
    feats = torch.randn(5, 32, requires_grad=True)
    pos = torch.randn(12, 3) * 10
    times = torch.randint(-6, 7, (12,))
    beam = torch.randint(0, 5, (12,))
    out = dec(feats, pos, times, beam)
    assert out.shape == (12, 3)
    xyzt = torch.cat([pos, times.float()[:, None]], dim=1)
    manual = dec.mlp(positional_encoding_4d(xyzt, 32) + feats[beam])
    torch.testing.assert_close(out, manual)
    out.sum().backward()
    unused = torch.ones(5, dtype=torch.bool)
    unused[beam] = False
    assert torch.all(feats.grad[unused] == 0) and float(feats.grad[beam].abs().sum()) > 0
    with pytest.raises(ValueError, match="beam_features"):
        dec(torch.randn(5, 16), pos, times, beam)
    with pytest.raises(ValueError, match="times"):
        dec(feats, pos, times[:3], beam)
