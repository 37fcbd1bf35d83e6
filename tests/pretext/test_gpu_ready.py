"""What a first CUDA / DDP run needs from every pre-training method, checked on CPU.

* The metrics of a normal and of an empty batch have the same names (``log_keys()``) and are
  0-d float32 tensors on the features' device. Losses run with ``meta`` as torch's default
  device, so a tensor made without a device (``torch.tensor(...)``, a CPU tensor under NCCL)
  lands on ``meta`` and shows up as a device mismatch or an error.
* An empty batch still back-propagates into every parameter (DDP's reducer needs it).
* Under (CPU bf16) autocast the metric coordinates reach the BEV splat, the bilinear reads and
  the positional encodings in float32 (the float32 accumulation of the splat and reads is tested
  in ``tests/models/test_bev.py``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import topmos.models.bev as bev_mod
import topmos.pretext.uno as uno_mod
from tests.helpers.baseline_scene import make_sample
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.pretext.also import AlsoConfig, AlsoTask
from topmos.pretext.occ4d import Occ4DConfig, Occ4DTask
from topmos.pretext.top import TOPConfig, TOPTask
from topmos.pretext.uno import UnoConfig, UnoTask

D = 16
AREA = ((-12.0, 12.0), (-12.0, 12.0), (-2.0, 2.0))  # x, y, z (m)


def _aug(seed: int) -> Augmentation:
    return Augmentation.sample(np.random.default_rng(seed), AugmentConfig(jitter_sigma=0.0))


def _top_batch(n: int, k: int, r: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(k + r)
    return {
        "overlap_xyzt": torch.randn(k, 4, generator=g) * 10,
        "overlap_beam": torch.randint(0, n, (k,), generator=g, dtype=torch.int32),
        "overlap_label": torch.randint(0, 3, (k,), generator=g).to(torch.int8),
        "overlap_conf": torch.rand(k, generator=g),
        "recon_xyzt": torch.randn(r, 4, generator=g) * 10,
        "recon_beam": torch.randint(0, n, (r,), generator=g, dtype=torch.int32),
        "recon_label": torch.randint(0, 2, (r,), generator=g).to(torch.int8),
    }


def _cases():
    """(name, task, features (N, D), normal batch, empty batch) per method."""
    torch.manual_seed(0)
    sample = make_sample(n_future=2)
    n = len(sample.current)
    rng = np.random.default_rng(0)
    out = []

    top = TOPTask(D, TOPConfig(decoder_hidden=[16]))
    out.append(("top", top, n, _top_batch(n, 40, 60), _top_batch(n, 0, 0)))

    for cfg in (
        AlsoConfig(n_queries=60, hidden=16),
        AlsoConfig(n_queries=60, intensity_weight=1.0),
    ):
        also = AlsoTask(D, cfg)
        t = also.make_targets(sample, _aug(1), rng)
        empty = dict(t)
        for key in ("pair_query", "pair_point", "pair_offset", "pair_label", "pair_intensity"):
            if key in empty:
                empty[key] = empty[key][:0]
        name = "also+intensity" if cfg.intensity_weight else "also"
        out.append((name, also, n, also.collate([t], [n]), also.collate([empty], [n])))

    occ = Occ4DTask(D, Occ4DConfig(area=AREA, cell=1.0, n_future=2, rays_per_sweep=30))
    t = occ.make_targets(sample, _aug(2), rng)
    empty = dict(t, ray_end=t["ray_origin"].copy())  # zero-length rays: none is valid
    out.append(("occ4d", occ, n, occ.collate([t], [n]), occ.collate([empty], [n])))

    uno_cfg = UnoConfig(area=AREA, bev_cell=1.0, n_future=2, rays_per_sweep=20, bev_channels=8)
    uno = UnoTask(D, uno_cfg.model_copy(update={"neck_layers": 2, "pos_dim": 16}))
    t = uno.make_targets(sample, _aug(3), rng)
    empty = dict(t, query=t["query"][:0], label=t["label"][:0], step=t["step"][:0])
    out.append(("uno", uno, n, uno.collate([t], [n]), uno.collate([empty], [n])))
    return out


CASES = _cases()


@pytest.mark.parametrize(("name", "task", "n", "batch", "empty"), CASES, ids=[c[0] for c in CASES])
def test_same_metric_names_and_devices_for_normal_and_empty_batches(name, task, n, batch, empty):
    feats = torch.randn(n, D, requires_grad=True)
    results = {}
    for kind, b in (("normal", batch), ("empty", empty)):
        task.zero_grad()
        with torch.device("meta"):  # a tensor made without a device would land here
            loss, logs = task.loss(feats, b)
        assert set(logs) == set(task.log_keys()), (kind, sorted(logs))
        for key, v in logs.items():
            assert v.device == feats.device and v.dtype == torch.float32 and v.dim() == 0, key
            assert not v.requires_grad, key
        assert loss.device == feats.device and loss.dim() == 0 and torch.isfinite(loss)
        loss.backward()
        # every parameter gets a gradient, also from an empty batch (DDP needs all of them)
        missing = [k for k, p in task.named_parameters() if p.grad is None]
        assert not missing, (kind, missing[:5])
        results[kind] = (loss.item(), logs)
    assert results["normal"][0] > 0.0
    assert results["empty"][0] == 0.0
    assert all(v.item() == 0.0 for v in results["empty"][1].values())


def test_log_keys_follow_the_settings():
    assert "loss_recon" not in TOPTask(D, TOPConfig(use_recon=False)).log_keys()
    assert "overlap/acc_unknown" in TOPTask(D, TOPConfig()).log_keys()
    assert "recon/acc_unknown" not in TOPTask(D, TOPConfig()).log_keys()
    assert "intensity_l1" in AlsoTask(D, AlsoConfig(intensity_weight=0.5)).log_keys()
    assert "intensity_l1" not in AlsoTask(D, AlsoConfig()).log_keys()


def _record(monkeypatch, module, name, seen, arg_index):
    orig = getattr(module, name)

    def spy(*args, **kwargs):
        seen.append((name, args[arg_index].dtype))
        return orig(*args, **kwargs)

    monkeypatch.setattr(module, name, spy)


def test_coordinates_stay_float32_under_autocast(monkeypatch):
    """bf16 autocast on CPU stands in for CUDA fp16: features arrive in half precision."""
    seen: list[tuple[str, torch.dtype]] = []
    _record(monkeypatch, bev_mod, "splat_bev", seen, 1)  # xy
    _record(monkeypatch, uno_mod, "bilinear_lookup", seen, 1)  # xy
    _record(monkeypatch, uno_mod, "positional_encoding_4d", seen, 0)  # xyzt
    for name in ("occ4d", "uno"):
        _, task, n, batch, _ = next(c for c in CASES if c[0] == name)
        feats = torch.randn(n, D).to(torch.bfloat16)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss, logs = task.loss(feats, batch)
        assert torch.isfinite(loss) and logs["loss"].dtype == torch.float32
    names = {s[0] for s in seen}
    assert names == {"splat_bev", "bilinear_lookup", "positional_encoding_4d"}
    assert all(dt == torch.float32 for _, dt in seen), seen
