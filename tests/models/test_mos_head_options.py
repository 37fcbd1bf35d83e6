"""``head.on``: the MOS head on the encoder's d features (default) or, as the TOP authors, a fresh
layer on the UNet's last block with the pre-trained final layer bypassed."""

from __future__ import annotations

import torch

from tests.models.test_encoder import _window
from topmos.config import EncoderConfig, MOSHeadConfig
from topmos.models.mos_head import MOSNet


def _net(**head) -> MOSNet:
    torch.manual_seed(0)
    return MOSNet(EncoderConfig(engine="torch", plan="tiny"), MOSHeadConfig(**head)).double()


def test_last_block_head_reads_the_last_block_and_bypasses_the_final_layer():
    pts, t, b = _window(600)
    pts = pts.double()
    cur = torch.nonzero(t == 0).squeeze(1)
    default, authors = _net(), _net(on="last_block", hidden=[])
    p7 = EncoderConfig(plan="tiny").channels()[1][7]
    assert default.head.in_dim == 128 and authors.head.in_dim == p7
    # one fresh linear layer p7 -> 1, as the authors' final
    assert sum(p.numel() for p in authors.head.parameters()) == p7 + 1
    authors.eval()
    with torch.no_grad():
        vox = authors.encoder.voxelize(pts, t, b)
        feats = authors.encoder.forward_voxels(vox, final=False)
        want = authors.head(feats[vox.point_to_voxel[cur]])
        torch.testing.assert_close(authors(pts, t, b, cur), want)
        before = authors(pts, t, b, cur)
        authors.encoder.final.weight.normal_()  # the pre-trained final layer has no say
        torch.testing.assert_close(authors(pts, t, b, cur), before)
    authors.train()
    authors(pts, t, b, cur).sum().backward()
    assert (
        authors.encoder.final.weight.grad is None and not authors.encoder.final.weight.requires_grad
    )
    assert authors.encoder.stem[0].weight.grad is not None and authors.head.mlp is not None
    # the default reads the final layer's d features and trains it
    default(pts, t, b, cur).sum().backward()
    assert default.encoder.final.weight.grad is not None
    # same seed, same encoder initialisation: the option changes the head only
    for (k, v), (k2, v2) in zip(
        _net().encoder.named_parameters(),
        _net(on="last_block").encoder.named_parameters(),
        strict=True,
    ):
        assert k == k2 and torch.equal(v, v2)
