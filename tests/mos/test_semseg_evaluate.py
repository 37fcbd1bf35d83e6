"""The semantic evaluation runner: it equals scoring the module's own logits, and a failing
writer leaves no inference mode and no eval mode behind."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers.mos_scene import make_sequence
from topmos.config import build
from topmos.data.classes import Cls
from topmos.data.label_spaces import NUSCENES_16
from topmos.data.sample import current_mask
from topmos.evaluation.semseg import SemsegConfusion
from topmos.mos.semseg_evaluate import evaluate_semseg_model
from topmos.training.semseg_module import SemsegModule


def _setup():
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=["task=semseg", "model.voxel_size=0.2", "data.window.n_input=2",
                   "data.window.crop=[[-10,10],[-10,10],[-3,3]]"],
    )  # fmt: skip
    seq = make_sequence(3, seed=1)
    for s in seq.scans:
        s.extras["semantic16"] = np.where(s.semantic == Cls.CAR, 4, 11).astype(np.uint8)
    torch.manual_seed(0)
    return cfg, seq, SemsegModule(cfg, "nuscenes16")


def test_runner_scores_the_full_scans():
    cfg, seq, module = _setup()
    conf, kept, n = evaluate_semseg_model(
        module.net, [seq], cfg.data, NUSCENES_16, batch_size=2, keep={(seq.name, 1)},
        progress=False,
    )  # fmt: skip
    assert n == 3 and list(kept) == [(seq.name, 1)]
    # the reference: the network on each scan alone, mapped by hand onto the full scan
    ref = SemsegConfusion.for_space(NUSCENES_16)
    for k in range(3):
        _, kk, _ = evaluate_semseg_model(
            module.net, [seq], cfg.data, NUSCENES_16, keyframes=[(0, k)], keep={(seq.name, k)},
            progress=False,
        )  # fmt: skip
        pred = kk[(seq.name, k)]
        mask = current_mask(seq[k].points, cfg.data.window)
        assert (pred[~mask] == 0).all() and (pred[mask] > 0).all()
        ref.update(seq[k].extras["semantic16"], pred)
    assert np.array_equal(conf.conf, ref.conf)


def test_a_failing_writer_leaves_no_mode_behind():
    cfg, seq, module = _setup()

    class Boom:
        def write(self, *args):
            raise OSError("disk full")

    module.net.train()
    with pytest.raises(OSError, match="disk full"):
        evaluate_semseg_model(module.net, [seq], cfg.data, NUSCENES_16, writer=Boom(),
                              progress=False)  # fmt: skip
    assert not torch.is_inference_mode_enabled() and torch.is_grad_enabled()
    assert module.net.training
