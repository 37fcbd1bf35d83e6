"""Pre-training config: profiles, overrides, the warm-up cosine schedule."""

from __future__ import annotations

import math

import pytest

from topmos.config import ConfigError
from topmos.training.config import PretrainConfig, warmup_cosine


def test_paper_profile_is_the_papers_settings():
    cfg = PretrainConfig.build("top", "paper")
    o, t, d = cfg.optim, cfg.train, cfg.data
    assert (o.lr_start, o.lr_max, o.warmup_fraction, o.weight_decay) == (5e-6, 5e-5, 0.02, 1e-4)
    assert (t.epochs, t.batch_size) == (50, 8)
    assert (d.n_input, d.n_past, d.n_future) == (6, 6, 6)
    assert cfg.model.plan == "paper" and cfg.model.out_dim == 128 and cfg.model.voxel_size == 0.1
    assert cfg.pretext_config().class_weights == (1.0, 5.0, 1.0)
    assert cfg.global_batch(devices=4, num_nodes=2) == 64


def test_cpu_small_profile_and_overrides(tmp_path):
    cfg = PretrainConfig.build("top", "cpu-small")
    assert cfg.model.plan == "tiny" and cfg.train.epochs <= 5 and cfg.data.max_samples
    assert cfg.pretext_config().max_recon_beams is not None  # the method's own profile entry
    f = tmp_path / "run.yaml"
    f.write_text("train:\n  epochs: 7\npretext:\n  use_recon: false\n")
    cfg = PretrainConfig.build("top", "cpu-small", f, ["train.batch_size=3", "optim.lr_max=0.01"])
    assert (cfg.train.epochs, cfg.train.batch_size, cfg.optim.lr_max) == (7, 3, 0.01)
    assert cfg.pretext_config().use_recon is False
    assert cfg.global_batch(2, 1) == 6


def test_bad_settings_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="pretext"):
        PretrainConfig.build("top", "paper", overrides=["pretext.use_recn=false"])
    with pytest.raises(ConfigError, match="invalid config"):
        PretrainConfig.build("top", "paper", overrides=["train.batch_size=0"])
    with pytest.raises(ConfigError, match="unknown profile"):
        PretrainConfig.build("top", "gpu-huge")
    with pytest.raises(ValueError, match="unknown pre-training method"):
        PretrainConfig.build("nope", "paper")
    f = tmp_path / "x.yaml"
    f.write_text("method: also\n")
    with pytest.raises(ConfigError, match="x.yaml"):
        PretrainConfig.build("top", "paper", f)


def test_warmup_cosine_by_hand():
    total, a, b = 1000, 5e-6, 5e-5
    assert warmup_cosine(0, total, a, b) == pytest.approx(a)
    assert warmup_cosine(10, total, a, b) == pytest.approx((a + b) / 2)  # half of 2 % warm-up
    assert warmup_cosine(20, total, a, b) == pytest.approx(b)
    mid = 20 + (total - 20) / 2
    assert warmup_cosine(mid, total, a, b) == pytest.approx(b / 2)
    assert warmup_cosine(total, total, a, b) == pytest.approx(0.0, abs=1e-15)
    q = 20 + (total - 20) / 4
    want = 1e-6 + (b - 1e-6) * 0.5 * (1 + math.cos(math.pi / 4))
    assert warmup_cosine(q, total, a, b, lr_min=1e-6) == pytest.approx(want)
    lrs = [warmup_cosine(s, total, a, b) for s in range(total + 1)]
    assert max(lrs) == pytest.approx(b) and lrs.index(max(lrs)) == 20
    assert all(x >= y for x, y in zip(lrs[20:], lrs[21:], strict=False))  # monotone decay
