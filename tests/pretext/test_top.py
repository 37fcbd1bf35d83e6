"""TOP targets, augmentation alignment, collate, loss and metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from topmos.config import PreprocessConfig, SampleWindow
from topmos.data.overlap.compute import compute_entry
from topmos.data.sample import SampleBuilder
from topmos.data.scan import InMemorySequence
from topmos.data.simulator import simulate_keyframes
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.pretext.registry import get_pretext
from topmos.pretext.top import FREE, OCCUPIED, UNKNOWN, TOPConfig, TOPTask, occupancy_metrics

CROP = ((-25.0, 25.0), (-25.0, 25.0), (-4.5, 4.5))


@pytest.fixture(scope="module")
def sample_and_entry():
    seq = simulate_keyframes("nuscenes-small", 5, seed=1)
    scans = [s.select(np.arange(len(s)) % 3 == 0) for s in seq.scans]
    seq = InMemorySequence(scans, name="s", beam_divergence=seq.beam_divergence)
    sample = SampleBuilder(seq, n_input=2, n_past=2, n_future=2, crop=CROP)[2]
    window = SampleWindow(n_past=2, n_future=2, crop=CROP)
    settings = PreprocessConfig(window=window, k_free=None, k_unknown=None)
    arrays, stats = compute_entry(sample, seq.beam_divergence, settings)
    return sample, arrays


def task(**kw) -> TOPTask:
    return TOPTask(feature_dim=16, config=TOPConfig(decoder_hidden=[16], **kw))


def random_aug(seed: int) -> Augmentation:
    return Augmentation.sample(np.random.default_rng(seed), AugmentConfig(scale=(0.8, 1.2)))


def test_registered_with_its_defaults():
    cls = get_pretext("top")
    assert cls is TOPTask and cls.needs_overlap_cache
    cfg = TOPConfig()
    assert cfg.class_weights == (1.0, 5.0, 1.0) and (cfg.n_recon_occupied, cfg.n_recon_free) == (
        5,
        25,
    )
    assert (cfg.free_ratio, cfg.unknown_ratio) == (5.0, 1.0)


def test_identity_targets_are_beam_positions_with_adjacent_times(sample_and_entry):
    sample, entry = sample_and_entry
    t = task().make_targets(sample, Augmentation.identity(), np.random.default_rng(0), entry)
    p = sample.current.points.astype(np.float64)
    xyz, beam = t["overlap_xyzt"][:, :3], t["overlap_beam"]
    d = p[beam] / np.linalg.norm(p[beam], axis=1, keepdims=True)
    # every position lies on its current beam
    np.testing.assert_allclose(np.cross(xyz, d), 0.0, atol=1e-4)
    assert (np.einsum("ij,ij->i", xyz, d) > 0).all()
    # time = the scan offset of the adjacent scan; overlap samples come from both sides
    assert set(np.unique(t["overlap_xyzt"][:, 3])) <= {-2.0, -1.0, 1.0, 2.0}
    assert {-1.0, 1.0} <= set(np.unique(t["overlap_xyzt"][:, 3]))
    # reconstruction: 30 per beam, occupied within 0.105 m behind the hit, free before it
    r = np.linalg.norm(p, axis=1)
    rb = r[t["recon_beam"]]
    s = np.linalg.norm(t["recon_xyzt"][:, :3], axis=1)
    occ = t["recon_label"] == OCCUPIED
    assert np.bincount(t["recon_beam"]).max() == 30 and occ.sum() * 6 == len(occ)
    assert (s[occ] > rb[occ] - 1e-4).all() and (s[occ] <= rb[occ] - math.log(0.9) + 1e-4).all()
    assert (s[~occ] < rb[~occ] + 1e-4).all() and (t["recon_xyzt"][:, 3] == 0).all()


def test_balanced_subsample_each_iteration(sample_and_entry):
    sample, entry = sample_and_entry
    lab = entry["label"]
    n_occ = int((lab == OCCUPIED).sum())
    assert 0 < n_occ and (lab == FREE).sum() > 5 * n_occ  # the fixture has enough free samples
    tk = task()
    a = tk.make_targets(sample, Augmentation.identity(), np.random.default_rng(0), entry)
    b = tk.make_targets(sample, Augmentation.identity(), np.random.default_rng(1), entry)
    for t in (a, b):
        c = np.bincount(t["overlap_label"], minlength=3)
        assert c[OCCUPIED] == n_occ and c[FREE] == 5 * n_occ
        assert c[UNKNOWN] == min(n_occ, int((lab == UNKNOWN).sum()))
    # a new draw per iteration: the free subsets differ
    fa = a["overlap_xyzt"][a["overlap_label"] == FREE]
    fb = b["overlap_xyzt"][b["overlap_label"] == FREE]
    assert not np.array_equal(fa, fb)


def test_targets_follow_the_augmentation(sample_and_entry):
    """Same draws, one transform: augmented targets = aug applied to the identity targets."""
    sample, entry = sample_and_entry
    tk = task()
    for seed in range(3):
        aug = random_aug(seed)
        ident = tk.make_targets(sample, Augmentation.identity(), np.random.default_rng(5), entry)
        moved = tk.make_targets(sample, aug, np.random.default_rng(5), entry)
        for key in ("overlap", "recon"):
            np.testing.assert_array_equal(ident[f"{key}_beam"], moved[f"{key}_beam"])
            np.testing.assert_array_equal(ident[f"{key}_label"], moved[f"{key}_label"])
            np.testing.assert_allclose(
                moved[f"{key}_xyzt"][:, :3], aug.positions(ident[f"{key}_xyzt"][:, :3]), atol=2e-4
            )
            np.testing.assert_array_equal(moved[f"{key}_xyzt"][:, 3], ident[f"{key}_xyzt"][:, 3])


def test_occupied_recon_samples_stay_on_the_augmented_hit_points(sample_and_entry):
    sample, entry = sample_and_entry
    tk = task()
    rng = np.random.default_rng(0)
    aug = Augmentation.sample(
        np.random.default_rng(9), AugmentConfig(scale=(1.1, 1.2), jitter_sigma=0)
    )
    inputs = aug.input_points(sample.input_points, rng)
    t = tk.make_targets(sample, aug, rng, entry)
    n = sample.n_current
    hit = inputs[:n][t["recon_beam"]]  # the augmented current points the network sees
    d_aug = hit / np.linalg.norm(hit, axis=1, keepdims=True)
    o = t["recon_xyzt"][:, :3]
    behind = np.einsum("ij,ij->i", o - hit, d_aug)
    occ = t["recon_label"] == OCCUPIED
    np.testing.assert_allclose(np.cross(o - hit, d_aug), 0.0, atol=1e-4)  # on the augmented beam
    band = aug.scale * -math.log(0.9)
    assert (behind[occ] > -1e-4).all() and (behind[occ] <= band + 1e-4).all()
    assert (behind[~occ] < 1e-4).all()
    # an un-augmented target would be off by metres: the check has teeth
    ident = tk.make_targets(sample, Augmentation.identity(), np.random.default_rng(0), entry)
    assert np.abs(ident["recon_xyzt"][occ, :3] - hit[occ]).max() > 1.0


def test_collate_shifts_beam_rows(sample_and_entry):
    sample, entry = sample_and_entry
    tk = task()
    a = tk.make_targets(sample, Augmentation.identity(), np.random.default_rng(0), entry)
    b = tk.make_targets(sample, Augmentation.identity(), np.random.default_rng(1), entry)
    n = sample.n_current
    batch = tk.collate([a, b], [n, n])
    k = len(a["overlap_beam"])
    assert torch.equal(batch["overlap_beam"][:k], torch.from_numpy(a["overlap_beam"]))
    assert torch.equal(batch["overlap_beam"][k:], torch.from_numpy(b["overlap_beam"] + n))
    assert batch["recon_beam"].max() < 2 * n and batch["recon_beam"][len(a["recon_beam"])] >= n


def _batch(labels, conf):
    k = len(labels)
    return {
        "overlap_xyzt": torch.randn(k, 4),
        "overlap_beam": torch.arange(k) % 2,
        "overlap_label": torch.tensor(labels),
        "overlap_conf": torch.tensor(conf, dtype=torch.float32),
        "recon_xyzt": torch.randn(3, 4),
        "recon_beam": torch.tensor([0, 1, 1]),
        "recon_label": torch.tensor([1, 0, 0]),
    }


def test_loss_by_hand_with_constant_logits():
    """Zero logits -> CE = ln 3 per sample; the loss is ln 3 * mean(w_conf * w_s[label])."""
    tk = task()
    last = tk.decoder.mlp.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
    labels, conf = [0, 1, 2, 1], [1.0, 0.95, 0.3, 0.9]
    feats = torch.randn(2, 16)
    loss, logs = tk.loss(feats, _batch(labels, conf))
    ws = {0: 1.0, 1: 5.0, 2: 1.0}
    want_ov = math.log(3) * np.mean([c * ws[lab] for lab, c in zip(labels, conf, strict=True)])
    want_rc = math.log(3) * (5 + 1 + 1) / 3
    assert logs["loss_overlap"].item() == pytest.approx(want_ov, rel=1e-6)
    assert logs["loss_recon"].item() == pytest.approx(want_rc, rel=1e-6)
    assert loss.item() == pytest.approx(want_ov + want_rc, rel=1e-6)


def test_loss_matches_weighted_cross_entropy_and_backpropagates():
    torch.manual_seed(0)
    tk = task()
    feats = torch.randn(2, 16, requires_grad=True)
    batch = _batch([0, 1, 2, 1, 0], [1.0, 1.0, 0.2, 0.95, 1.0])
    loss, logs = tk.loss(feats, batch)
    logits = tk.predict(feats, batch["overlap_xyzt"], batch["overlap_beam"])
    logp = torch.log_softmax(logits, 1)[torch.arange(5), batch["overlap_label"]]
    w = torch.tensor([1.0, 5.0, 1.0])[batch["overlap_label"]] * batch["overlap_conf"]
    assert logs["loss_overlap"].item() == pytest.approx((-(w * logp)).mean().item(), rel=1e-5)
    loss.backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_ablation_switches(sample_and_entry):
    sample, entry = sample_and_entry
    only = task(use_recon=False)
    t = only.make_targets(sample, Augmentation.identity(), np.random.default_rng(0), entry)
    assert "recon_xyzt" not in t
    batch = only.collate([t], [sample.n_current])
    loss, logs = only.loss(torch.randn(sample.n_current, 16), batch)
    assert "loss_recon" not in logs and loss.item() == pytest.approx(logs["loss_overlap"].item())
    rec = task(use_overlap=False)
    t = rec.make_targets(sample, Augmentation.identity(), np.random.default_rng(0), None)
    assert "overlap_xyzt" not in t and len(t["recon_beam"]) > 0
    with pytest.raises(ValueError, match="at least one"):
        task(use_overlap=False, use_recon=False)


def test_empty_overlap_set_keeps_the_graph():
    tk = task(use_recon=False)
    feats = torch.randn(2, 16, requires_grad=True)
    batch = _batch([], [])
    batch["overlap_xyzt"] = torch.zeros(0, 4)
    batch["overlap_beam"] = torch.zeros(0, dtype=torch.long)
    batch["overlap_label"] = torch.zeros(0, dtype=torch.long)
    loss, _ = tk.loss(feats, batch)
    loss.backward()
    assert loss.item() == 0.0 and loss.requires_grad


def test_metrics_by_hand():
    # true: free, free, occ, occ, unk ; predicted: free, occ, occ, occ, free
    logits = torch.tensor(
        [[5.0, 0, 0], [0, 5, 0], [0, 5, 0], [0, 5, 0], [5, 0, 0]], dtype=torch.float32
    )
    label = torch.tensor([0, 0, 1, 1, 2])
    m = occupancy_metrics(logits, label, "o")
    assert m["o/acc_free"].item() == pytest.approx(0.5)
    assert m["o/acc_occupied"].item() == pytest.approx(1.0)
    assert m["o/acc_unknown"].item() == 0.0
    assert m["o/iou_free"].item() == pytest.approx(1 / 3)  # tp 1, fn 1, fp 1
    assert m["o/iou_occupied"].item() == pytest.approx(2 / 3)  # tp 2, fp 1
    assert m["o/frac_occupied"].item() == pytest.approx(0.4) and m["o/acc"].item() == pytest.approx(
        0.6
    )


def test_cache_from_other_settings_is_an_error(sample_and_entry):
    sample, entry = sample_and_entry
    bad = dict(entry, beam_index=entry["beam_index"] + sample.n_current)
    with pytest.raises(ValueError, match="rebuild"):
        task().make_targets(sample, Augmentation.identity(), np.random.default_rng(0), bad)
    with pytest.raises(ValueError, match="no overlap cache entry"):
        task().make_targets(sample, Augmentation.identity(), np.random.default_rng(0), None)


def test_cache_entry_for_another_crop_is_an_error(sample_and_entry):
    from types import SimpleNamespace

    sample, entry = sample_and_entry
    obj = SimpleNamespace(**entry, stats={"n_current": sample.n_current + 7})
    with pytest.raises(ValueError, match="current points"):
        task().make_targets(sample, Augmentation.identity(), np.random.default_rng(0), obj)
    obj = SimpleNamespace(**entry, offsets=np.array([-2, -1, 1, 3]), stats={})
    with pytest.raises(ValueError, match="offsets"):
        task().make_targets(sample, Augmentation.identity(), np.random.default_rng(0), obj)
