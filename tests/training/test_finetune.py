"""Few-shot MOS fine-tuning: subset selection, config, loss, lr schedule, init, and overfitting."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tests.helpers.mos_scene import make_sequence, small_config
from topmos.config import ConfigError, build
from topmos.mos.checkpoint import load_mos_checkpoint
from topmos.mos.dataset import sample_keyframes
from topmos.training.fewshot import select_fewshot
from topmos.training.mos_module import MOSModule

# --- few-shot split ---------------------------------------------------------------------------


def test_fewshot_split_is_seeded_disjoint_and_sized():
    names = [f"scene-{i:04d}" for i in range(40)]
    a = select_fewshot(names, 0.1, seed=3, val_fraction=0.1)
    b = select_fewshot(names, 0.1, seed=3, val_fraction=0.1)
    c = select_fewshot(names, 0.1, seed=4, val_fraction=0.1)
    assert a == b
    assert a.train != c.train
    assert len(a.val) == 4 and len(a.pool) == 36
    assert len(a.train) == 4  # round(0.1 * 40) = 4 (of the training split, the default)
    assert not set(a.train) & set(a.val)
    assert set(a.train) <= set(a.pool) and set(a.pool) | set(a.val) == set(names)
    full = select_fewshot(names, 1.0, seed=3, val_fraction=0.1)
    assert sorted(full.train) == sorted(full.pool) and full.val == a.val
    # larger fractions extend the smaller subsets (same shuffled order)
    half = select_fewshot(names, 0.5, seed=3, val_fraction=0.1)
    assert half.train[: len(a.train)] == a.train
    # at least one sequence each, even for tiny splits
    tiny = select_fewshot(["x", "y"], 0.05, seed=0, val_fraction=0.1)
    assert len(tiny.train) == 1 and len(tiny.val) == 1 and tiny.train != tiny.val


def test_fewshot_split_errors_and_val_split():
    with pytest.raises(ValueError, match="at least 2"):
        select_fewshot(["only"], 0.5, seed=0)
    with pytest.raises(ValueError, match="fraction"):
        select_fewshot(["a", "b"], 0.0, seed=0)
    s = select_fewshot(["a", "b", "c"], 1.0, seed=0, val_names=["v1", "b"])
    assert s.val == ["v1", "b"] and sorted(s.train) == ["a", "c"]


def _kitti_like(seed: int = 0) -> tuple[list[str], dict[str, list[int]]]:
    """10 sequences of very different lengths (as SemanticKITTI's training split), 5 scans of
    history each dropped (the full-window keyframes)."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(30, 500, size=10)
    names = [f"{i:02d}" for i in range(10)]
    return names, {n: list(range(5, int(length))) for n, length in zip(names, lengths, strict=True)}


@pytest.mark.parametrize("fraction_of", ["train", "pool"])
def test_scan_subsets_hit_the_share_are_nested_seeded_and_leave_validation_whole(fraction_of):
    names, keys = _kitti_like()
    splits = {
        f: select_fewshot(names, f, 3, 0.1, unit="scan", fraction_of=fraction_of, keyframes=keys)
        for f in (0.1, 0.2, 0.5)
    }
    for f, sp in splits.items():
        ref = names if fraction_of == "train" else sp.pool
        n_ref = sum(len(keys[n]) for n in ref)
        got = sum(len(v) for v in sp.scans.values())
        assert abs(got - f * n_ref) <= 0.5  # within one scan of the requested share
        assert sp.shares["scans"] == got and sp.shares["scans_of"] == n_ref
        assert sp.shares["scan_share"] == pytest.approx(got / n_ref)
        assert len(sp.val) == 1 and not set(sp.val) & set(sp.train)  # validation: whole sequences
        assert set(sp.scans) == set(sp.train) <= set(sp.pool)
        for name, ks in sp.scans.items():
            assert ks == sorted(set(ks)) and set(ks) <= set(keys[name])
        assert sp.unit == "scan" and sp.fraction_of == fraction_of
    # nested: a larger fraction keeps every scan of a smaller one (same seed)
    small, mid, big = (splits[f].scans for f in (0.1, 0.2, 0.5))
    for a, b in ((small, mid), (mid, big)):
        assert all(set(a[n]) <= set(b.get(n, [])) for n in a)
    kw = {"unit": "scan", "fraction_of": fraction_of, "keyframes": keys}
    again = select_fewshot(names, 0.2, 3, 0.1, **kw)
    other = select_fewshot(names, 0.2, 4, 0.1, **kw)
    assert again == splits[0.2] and other.scans != splits[0.2].scans


def test_sequence_subsets_report_the_scan_share_they_get():
    names, keys = _kitti_like()
    sp = select_fewshot(names, 0.1, 0, 0.1, keyframes=keys)  # unit sequence, of the train split
    assert sp.unit == "sequence" and sp.scans is None and len(sp.train) == 1  # round(0.1 * 10)
    n_all = sum(len(v) for v in keys.values())
    assert sp.shares["scans"] == len(keys[sp.train[0]]) and sp.shares["scans_of"] == n_all
    assert sp.shares["sequence_share"] == pytest.approx(0.1)
    text = sp.describe()
    assert "1 of 10 sequences (10.0 %)" in text and f"of {n_all} scans" in text
    # the reference changes the count: 25 % of the 10 training sequences is 3 (2.5 rounds up),
    # 25 % of the 9 pool sequences 2
    assert len(select_fewshot(names, 0.25, 0, 0.1, fraction_of="train").train) == 3
    assert len(select_fewshot(names, 0.25, 0, 0.1, fraction_of="pool").train) == 2
    with pytest.raises(ValueError, match="needs the keyframes"):
        select_fewshot(names, 0.1, 0, unit="scan")


# --- config, loss, schedule --------------------------------------------------------------------


def test_config_profiles_and_errors():
    paper = build("finetune", "paper")
    assert paper.optim.lr == 1e-4 and paper.optim.lr_decay == 0.99
    assert paper.optim.lr_decay_unit == "epoch"
    assert paper.train.batch_size == 4 and paper.train.epochs == 400
    assert paper.model.plan == "paper" and paper.data.window.n_input == 6
    assert build("finetune", "cpu-small").model.plan == "tiny"
    with pytest.raises(ConfigError, match="n_past"):
        build("finetune", "paper", overrides=["data.window.n_past=6"])
    with pytest.raises(ConfigError):
        build("finetune", "paper", overrides=["optim.lr_decay_unit=iteration"])
    with pytest.raises(ConfigError):
        build("finetune", "paper", overrides=["optim.typo=1"])
    with pytest.raises(ConfigError, match="profile"):
        build("finetune", "gpu-huge")
    # the protocol defaults: full windows, fractions of the training split's sequences, no ego box
    w, fs = paper.data.window, paper.fewshot
    assert (
        w.full_window and w.ego_box is None and (fs.unit, fs.fraction_of) == ("sequence", "train")
    )
    # the options of the TOP authors' code all default to topmos' (= 4DMOS's) choice
    assert paper.head.on == "features" and paper.optim.weight_decay == 0.0
    assert (paper.model.stem_time_kernel, paper.model.updown_time_kernel) == (1, 1)
    assert paper.augment.perturb_sigma == 0.0 and paper.augment.shift == 0.0


def test_kitti_profile_is_the_papers_transfer_setting():
    """Sec. 5.3 / appendix D: SemanticKITTI at 2 Hz (every 5th 10 Hz scan), batch 2, 300 epochs,
    Adam 1e-4 x 0.99, random subsets of the training set's scans."""
    kitti, paper = build("finetune", "kitti"), build("finetune", "paper")
    assert kitti.profile == "kitti"
    w = kitti.data.window
    assert (w.stride, w.n_input, w.full_window, w.n_past, w.n_future) == (5, 6, True, 0, 0)
    assert (kitti.train.epochs, kitti.train.batch_size) == (300, 2)
    assert (kitti.optim.lr, kitti.optim.lr_decay) == (1e-4, 0.99)
    assert (kitti.fewshot.unit, kitti.fewshot.fraction_of) == ("scan", "train")
    # everything else is the paper profile's
    same = {"data", "fewshot", "train", "profile"}
    assert {k: v for k, v in kitti if k not in same} == {k: v for k, v in paper if k not in same}


def test_weight_decay_reaches_adam_and_only_adam():
    plain = MOSModule(small_config()).configure_optimizers()["optimizer"]
    decayed = MOSModule(small_config("optim.weight_decay=1e-4")).configure_optimizers()["optimizer"]
    assert plain.param_groups[0]["weight_decay"] == 0.0
    assert decayed.param_groups[0]["weight_decay"] == 1e-4
    assert isinstance(decayed, torch.optim.Adam)  # L2 in Adam, as torch's Adam (not AdamW)
    assert {
        k: v for k, v in plain.param_groups[0].items() if k not in ("params", "weight_decay")
    } == {k: v for k, v in decayed.param_groups[0].items() if k not in ("params", "weight_decay")}


@pytest.mark.parametrize("unit", ["epoch", "step"])
def test_lr_decays_by_099_per_unit(unit):
    module = MOSModule(small_config(f"optim.lr_decay_unit={unit}", "optim.lr=0.001"))
    cfg = module.configure_optimizers()
    opt, sched = cfg["optimizer"], cfg["lr_scheduler"]
    assert isinstance(opt, torch.optim.Adam)
    assert sched["interval"] == unit
    lrs = []
    for _ in range(5):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched["scheduler"].step()
    np.testing.assert_allclose(lrs, [1e-3 * 0.99**k for k in range(5)], rtol=1e-12)


def test_bce_ignores_unknown_labels():
    module = MOSModule(small_config("loss.pos_weight=3.0"))
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(50, generator=g, requires_grad=True)
    labels = torch.randint(-1, 2, (50,), generator=g)
    keep = labels >= 0
    expected = F.binary_cross_entropy_with_logits(
        logits[keep], labels[keep].float(), pos_weight=torch.tensor(3.0)
    )
    # hand-written reference: -(w y log s + (1 - y) log(1 - s)) averaged over labelled points
    s = torch.sigmoid(logits[keep].detach())
    y = labels[keep].float()
    ref = -(3.0 * y * torch.log(s) + (1 - y) * torch.log(1 - s)).mean()
    got = module.bce(logits, labels)
    assert torch.allclose(got, expected) and torch.allclose(got.detach(), ref, atol=1e-6)
    # changing the logits of unknown points changes nothing
    logits2 = logits.detach().clone()
    logits2[~keep] += 100.0
    assert torch.allclose(module.bce(logits2, labels), got.detach())
    none = module.bce(logits, torch.full((50,), -1))
    none.backward()
    assert none.item() == 0.0 and torch.all(logits.grad == 0)


# --- the acceptance test: fine-tuning overfits a tiny synthetic set ----------------------------


def test_finetune_overfits_tiny_set_and_selects_checkpoints(tmp_path):
    from topmos.mos.evaluate import evaluate_model
    from topmos.training.finetune import fit_mos

    cfg = small_config(
        "train.epochs=10",
        "optim.lr=0.003",
        "augment.enabled=false",
        "fewshot.val_max_scans=3",
        "data.window.full_window=false",  # every scan of the short sequences
    )
    train = [make_sequence(5, seed=1, name="a"), make_sequence(5, seed=2, name="b")]
    val = [make_sequence(4, seed=3, name="v")]
    res = fit_mos(cfg, train, val, tmp_path / "run")
    iou = res.train_iou
    assert len(iou) == 10
    assert iou[0] < 0.2 and max(iou[-3:]) > iou[0] + 0.5, iou
    assert set(res.best) == {"recall_obj", "iou_wo"}
    # it learned the moving cars, not only the (trivial) ego points: IoU_w/o leaves those out
    assert res.selection["iou_wo"]["value"] > 0.5 and res.selection["recall_obj"]["value"] > 0.5
    for metric, path in res.best.items():
        assert path.is_file()
        info = res.selection[metric]
        values = [h[metric] for h in res.history if h[metric] is not None]
        assert info["value"] == pytest.approx(max(values))
        # the stored checkpoint reproduces its validation number
        net, loaded = load_mos_checkpoint(path)
        assert loaded.model.plan == "tiny"
        keys = sample_keyframes(val, 3, cfg.train.seed, 1, cfg.data.window)  # what fit_mos used
        report, _, n = evaluate_model(net, val, loaded.data, keyframes=keys, progress=False)
        assert n == 3
        assert getattr(report, metric) == pytest.approx(info["value"], abs=1e-9)
    sel = json.loads((tmp_path / "run" / "ckpt" / "selection.json").read_text())
    assert sel["best"]["iou_wo"]["epoch"] == res.selection["iou_wo"]["epoch"]
    fs = json.loads((tmp_path / "run" / "fewshot.json").read_text())
    assert fs["train"] == ["a", "b"] and fs["val"] == ["v"] and fs["val_scans"] == 3
    assert (tmp_path / "run" / "ckpt" / "last.ckpt").is_file()
    with pytest.raises(FileExistsError, match="--resume"):
        fit_mos(cfg, train, val, tmp_path / "run")


def test_fit_uses_full_windows_and_the_drawn_scans_and_counts_the_rest(tmp_path):
    from topmos.training.fewshot import FewShotSplit
    from topmos.training.finetune import fit_mos

    cfg = small_config("train.epochs=1", "train.max_steps=1", "augment.enabled=false")
    assert cfg.data.window.full_window and cfg.data.window.n_input == 3  # the default: on
    train = [make_sequence(6, seed=1, name="a"), make_sequence(5, seed=2, name="b")]
    val = [make_sequence(5, seed=3, name="v")]
    split = FewShotSplit(["a", "b"], ["v"], ["a", "b"], 0.5, 0, unit="scan", scans={"a": [2, 4]})
    fit_mos(cfg, train, val, tmp_path / "run", split=split)
    fs = json.loads((tmp_path / "run" / "fewshot.json").read_text())
    # training: the drawn scans only; validation: the 3 of 5 scans with 2 scans of history
    assert fs["train_scans"] == 2 and fs["val_scans"] == 3
    assert (
        fs["excluded_scans"] == {"train": 4, "val": 2} and "fewer than 3" in fs["excluded_reason"]
    )
    assert fs["scans"] == {"a": [2, 4]} and fs["unit"] == "scan"
    # full_window off: every scan
    off = cfg.model_copy(
        update={"data": cfg.data.model_copy(update={"window": cfg.data.window.model_copy(
            update={"full_window": False})})}
    )  # fmt: skip
    fit_mos(off, train, val, tmp_path / "off")
    fs = json.loads((tmp_path / "off" / "fewshot.json").read_text())
    assert fs["train_scans"] == 11 and fs["val_scans"] == 5
    assert fs["excluded_scans"] == {"train": 0, "val": 0}


class _FakeTrainer:
    """What BestCheckpoints uses of a Lightning trainer."""

    sanity_checking = False
    is_global_zero = True

    def __init__(self):
        self.current_epoch = 0
        self.global_step = 0
        self.saved: list[str] = []

    def save_checkpoint(self, path, weights_only=False):
        Path(path).write_text(f"step {self.global_step}")
        self.saved.append(Path(path).name)


def test_best_checkpoints_per_metric_and_nan(tmp_path):
    from types import SimpleNamespace

    from topmos.training.finetune import BestCheckpoints

    cb = BestCheckpoints(tmp_path)
    tr = _FakeTrainer()
    module = SimpleNamespace(val_report=None)
    # (recall_obj, iou_wo) after each validation; NaN must never be selected
    for step, (r, i) in enumerate([(math.nan, 0.2), (0.5, 0.1), (0.4, 0.3), (0.5, math.nan)]):
        tr.global_step = tr.current_epoch = step
        module.val_report = SimpleNamespace(recall_obj=r, iou_wo=i, iou=i)
        cb.on_validation_end(tr, module)
    assert cb.best["recall_obj"]["step"] == 1 and cb.best["recall_obj"]["value"] == 0.5
    assert cb.best["iou_wo"]["step"] == 2 and cb.best["iou_wo"]["value"] == 0.3
    assert (tmp_path / "best_recall_obj.ckpt").read_text() == "step 1"  # 0.5 again is no gain
    assert (tmp_path / "best_iou_wo.ckpt").read_text() == "step 2"
    assert (tmp_path / "last.ckpt").read_text() == "step 3"
    assert not list(tmp_path.glob(".*tmp"))  # temp files were renamed into place
    assert [h["recall_obj"] for h in cb.history] == [None, 0.5, 0.4, 0.5]
    restored = BestCheckpoints(tmp_path)
    restored.load_state_dict(cb.state_dict())
    assert restored.best == cb.best


def test_resume_continues_steps_and_selection(tmp_path):
    from topmos.training.finetune import fit_mos

    train = [make_sequence(4, seed=1, name="a")]
    val = [make_sequence(3, seed=3, name="v")]
    base = ("augment.enabled=false", "data.max_samples=2", "fewshot.val_max_scans=2")
    first = fit_mos(small_config("train.epochs=1", *base), train, val, tmp_path / "r")
    assert first.global_step == 1 and len(first.history) == 1
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        fit_mos(small_config("train.epochs=2", *base), train, val, tmp_path / "new", resume=True)
    again = fit_mos(small_config("train.epochs=2", *base), train, val, tmp_path / "r", resume=True)
    assert again.global_step == 2
    # the validation history and best values came back from the checkpoint's callback state
    assert [h["step"] for h in again.history] == [1, 2]
    assert again.selection["iou_wo"]["value"] >= first.selection["iou_wo"]["value"]
