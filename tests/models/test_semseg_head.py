from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from topmos.config import EncoderConfig, SemsegHeadConfig
from topmos.models.mos_head import MOSNet
from topmos.models.semseg_head import (
    SemsegHead,
    SemsegNet,
    logits_to_labels,
    semseg_loss,
)


def test_head_shapes_and_errors():
    head = SemsegHead(8, 16, SemsegHeadConfig(hidden=[12]))
    assert head(torch.randn(5, 8)).shape == (5, 16)
    assert [m.out_features for m in head.mlp.net if isinstance(m, torch.nn.Linear)] == [12, 16]
    with pytest.raises(ValueError, match=r"\(N, 8\)"):
        head(torch.randn(5, 7))
    with pytest.raises(ValueError, match="num_classes"):
        SemsegHead(8, 0)
    with pytest.raises(ValueError, match="hidden widths"):
        SemsegHeadConfig(hidden=[0])


def test_logit_column_j_is_train_index_j_plus_1():
    logits = torch.tensor([[5.0, 0.0, 0.0], [0.0, 0.0, 9.0], [-1.0, 2.0, -3.0]])
    assert logits_to_labels(logits).tolist() == [1, 3, 2]
    assert logits_to_labels(torch.zeros(4, 19)).min() >= 1  # never the ignored index


def test_loss_is_hand_computed_cross_entropy_over_labelled_points():
    logits = torch.tensor([[2.0, 0.0], [0.0, 1.0], [3.0, 3.0], [1.0, -1.0]])
    labels = torch.tensor([1, 2, 0, 2])  # third point ignored

    def nll(row, col):
        z = logits[row].tolist()
        return -(z[col] - math.log(math.exp(z[0]) + math.exp(z[1])))

    terms = [nll(0, 0), nll(1, 1), nll(3, 1)]
    assert semseg_loss(logits, labels).item() == pytest.approx(sum(terms) / 3, rel=1e-6)
    w = torch.tensor([1.0, 3.0])  # weights of train indices 1 and 2
    expect = (1 * terms[0] + 3 * terms[1] + 3 * terms[2]) / 7
    assert semseg_loss(logits, labels, w).item() == pytest.approx(expect, rel=1e-6)


def test_loss_of_a_batch_with_no_labelled_point_is_zero_without_nan():
    logits = torch.randn(6, 4, requires_grad=True)
    loss = semseg_loss(logits, torch.zeros(6, dtype=torch.long))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(logits.grad, torch.zeros_like(logits))
    with pytest.raises(ValueError, match=r"0..4"):
        semseg_loss(logits, torch.tensor([0, 1, 2, 3, 4, 5]))
    with pytest.raises(ValueError, match=r"labels \(N,\)"):
        semseg_loss(logits, torch.zeros(5, dtype=torch.long))


def _batch(seed: int = 0, n: int = 600):
    """Two 'scans' of two input times each; the current rows are the time-0 points."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-6, 6, (n, 3)).astype(np.float32)
    pts[:, 2] = rng.uniform(-1, 1, n)
    time = np.where(np.arange(n) % 3 == 0, -1, 0)
    batch = (np.arange(n) >= n // 2).astype(np.int64)
    cur = np.flatnonzero(time == 0)
    # a class per point from its position: three half-spaces (learnable from geometry)
    lab = np.where(pts[cur, 0] > 1.5, 1, np.where(pts[cur, 1] > 0, 2, 3))
    return (
        torch.from_numpy(pts),
        torch.from_numpy(time),
        torch.from_numpy(batch),
        torch.from_numpy(cur),
        torch.from_numpy(lab),
    )


def test_net_classifies_the_current_rows_and_trains_the_encoder():
    torch.manual_seed(0)
    torch.set_num_threads(1)  # a tiny model: a second thread only adds OpenMP overhead
    cfg = EncoderConfig(plan="tiny", engine="spconv", voxel_size=0.5, out_dim=16)
    net = SemsegNet(cfg, num_classes=3)
    # the encoder's keys are MOSNet's: --init files and fine-tuned MOS encoders fit unchanged
    assert net.encoder.state_dict().keys() == MOSNet(cfg).encoder.state_dict().keys()
    net.encoder.load_state_dict(MOSNet(cfg).encoder.state_dict())
    pts, time, batch, cur, lab = _batch()
    logits = net(pts, time, batch, cur)
    assert logits.shape == (len(cur), 3) and torch.isfinite(logits).all()
    # the rows are the encoder features of exactly those points
    feats = net.encoder(pts, time, batch)
    torch.testing.assert_close(logits, net.head(feats[cur]))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = semseg_loss(net(pts, time, batch, cur), lab)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert net.encoder.final.weight.grad.abs().sum() > 0
    assert losses[-1] < 0.5 * losses[0]
    acc = (logits_to_labels(net(pts, time, batch, cur)) == lab).float().mean().item()
    assert acc > 0.8
