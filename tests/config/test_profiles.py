"""Profiles (YAML package data) and :func:`topmos.config.build`: the paper's settings, the CPU
profile, files and overrides, and the errors that name the problem."""

from __future__ import annotations

import pytest

from topmos.config import ConfigError, PreprocessConfig, build, method_names, profile_names
from topmos.pretext.registry import PRETEXT, pretext_settings


def test_paper_profile_is_the_papers_settings():
    cfg = build("pretrain", "paper")
    o, t, w = cfg.optim, cfg.train, cfg.data.window
    assert cfg.method == "top" and cfg.profile == "paper"
    assert (o.lr_start, o.lr_max, o.warmup_fraction, o.weight_decay) == (5e-6, 5e-5, 0.02, 1e-4)
    assert (t.epochs, t.batch_size) == (50, 8)
    assert (w.n_input, w.n_past, w.n_future) == (6, 6, 6)
    assert w.crop is not None and w.crop.pairs == ((-70, 70), (-70, 70), (-4.5, 4.5))
    assert cfg.model.plan == "paper" and cfg.model.out_dim == 128 and cfg.model.voxel_size == 0.1
    assert pretext_settings(cfg).class_weights == (1.0, 5.0, 1.0)
    assert cfg.global_batch(devices=4, num_nodes=2) == 64


@pytest.mark.parametrize(
    ("method", "schedule", "past", "future"),
    [
        ("top", (50, 8, 5e-6, 5e-5), 6, 6),
        ("also", (200, 4, 1e-4, 1e-3), 0, 0),
        ("occ4d", (50, 2, 8e-5, 8e-4), 0, 6),
        ("uno", (50, 16, 8e-5, 8e-4), 0, 6),
    ],
)
def test_each_method_has_its_authors_schedule(method, schedule, past, future):
    cfg = build("pretrain", "paper", overrides=[("method", method)])
    got = (cfg.train.epochs, cfg.train.batch_size, cfg.optim.lr_start, cfg.optim.lr_max)
    assert got == schedule
    assert (cfg.data.window.n_past, cfg.data.window.n_future) == (past, future)
    small = build("pretrain", "cpu-small", overrides=[("method", method)])
    assert small.model.plan == "tiny" and small.optim.lr_start == 1e-4
    assert small.data.window.n_past == past  # the method's needs hold in every profile


def test_every_registered_method_has_a_section_in_every_profile():
    for profile in profile_names("pretrain"):
        assert method_names(profile) == sorted(PRETEXT)
    assert profile_names("pretrain") == ["cpu-small", "paper"]
    assert profile_names("finetune") == ["cpu-small", "kitti", "paper"]
    assert profile_names("preprocess") == ["paper"]


def test_cpu_small_profile_and_overrides(tmp_path):
    cfg = build("pretrain", "cpu-small")
    assert cfg.model.plan == "tiny" and cfg.train.epochs <= 5 and cfg.data.max_samples
    assert pretext_settings(cfg).max_recon_beams is not None  # the method's own profile entry
    f = tmp_path / "run.yaml"
    f.write_text("train:\n  epochs: 7\npretext:\n  use_recon: false\n")
    cfg = build("pretrain", "cpu-small", f, ["train.batch_size=3", "optim.lr_max=0.01"])
    assert (cfg.train.epochs, cfg.train.batch_size, cfg.optim.lr_max) == (7, 3, 0.01)
    assert cfg.train.num_workers == 1  # the rest of the profile's section stays
    assert pretext_settings(cfg).use_recon is False
    assert cfg.global_batch(2, 1) == 6


def test_typed_overrides_apply_in_order_after_the_text_ones():
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=["fewshot.fraction=0.5", ("fewshot.fraction", 0.2), ("loss.pos_weight", None)],
    )
    assert cfg.fewshot.fraction == 0.2 and cfg.loss.pos_weight is None
    assert cfg.data.window.n_past == 0 and cfg.data.window.full_window
    cfg = build("preprocess", overrides=[("window.crop", None), ("k_free", None)])
    assert (
        cfg.window.crop is None
        and cfg.k_free is None
        and cfg == PreprocessConfig(window={"crop": None, "ego_box": "auto"}, k_free=None)
    )


def test_bad_settings_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="pretext"):
        pretext_settings(build("pretrain", "paper", overrides=["pretext.use_recn=false"]))
    with pytest.raises(ConfigError, match="invalid config"):
        build("pretrain", "paper", overrides=["train.batch_size=0"])
    with pytest.raises(ConfigError, match="unknown profile"):
        build("pretrain", "gpu-huge")
    with pytest.raises(ConfigError, match="unknown config kind"):
        build("evaluate")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown pre-training method"):
        build("pretrain", "paper", overrides=["method=nope"])
    f = tmp_path / "x.yaml"
    f.write_text("method: also\n")
    with pytest.raises(ConfigError, match="x.yaml"):
        build("pretrain", "paper", f, [("method", "top")])
    assert build("pretrain", "paper", f).method == "also"  # no method asked: the file's
    f.write_text("profile: cpu-small\n")
    with pytest.raises(ConfigError, match="x.yaml.*profile"):
        build("finetune", "paper", f)


def test_finetune_tasks_have_a_section_in_every_profile_and_the_papers_schedule(tmp_path):
    from topmos.config import TASK_SELECTION_METRICS
    from topmos.config.profiles import task_names

    for profile in profile_names("finetune"):
        assert task_names(profile) == sorted(TASK_SELECTION_METRICS)
    mos, seg = (
        build("finetune", "paper"),
        build("finetune", "paper", overrides=[("task", "semseg")]),
    )
    assert mos.task == "mos" and (mos.train.epochs, mos.train.batch_size) == (400, 4)
    # appendix D: semantic segmentation 300 epochs at batch 4, the same optimiser as MOS
    assert seg.task == "semseg" and (seg.train.epochs, seg.train.batch_size) == (300, 4)
    assert seg.optim == mos.optim and seg.selection_metrics == ("miou",)
    assert seg.semseg.label_space is None and seg.semseg.head.hidden == [64]
    f = tmp_path / "seg.yaml"
    f.write_text("task: semseg\nsemseg: {label_space: kitti19}\n")
    assert build("finetune", "paper", f).train.epochs == 300  # the file's task picks its section
    with pytest.raises(ConfigError, match="task is 'semseg' but the command asked for 'mos'"):
        build("finetune", "paper", f, [("task", "mos")])
    with pytest.raises(ConfigError, match="unknown fine-tuning task 'seg'"):
        build("finetune", "paper", overrides=["task=seg"])
    with pytest.raises(ConfigError, match="label_space"):
        build("finetune", "paper", overrides=["task=semseg", "semseg.label_space=kitti20"])


def test_config_label_spaces_are_the_registered_ones():
    from typing import get_args

    from topmos.config.finetune import LabelSpaceName
    from topmos.data.label_spaces import LABEL_SPACES

    assert set(get_args(LabelSpaceName)) == set(LABEL_SPACES)
