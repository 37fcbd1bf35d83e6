"""A folder with fewer scans than one window needs: preprocess and fine-tuning stop with a line
saying how many scans there are and how many one window needs (not an empty cache in silence)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.pretrain_data import tiny_sequence
from topmos.config import PreprocessConfig, SampleWindow, build
from topmos.data.readers import DatasetError
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.pipelines.finetune import fewshot_sequences
from topmos.pipelines.preprocess import DatasetSelection, run_preprocess


@pytest.fixture(scope="module")
def ten_scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ten")
    write_kitti_sequence(tiny_sequence(n=10), root, 0)
    return root


def test_preprocess_with_too_few_scans_says_both_numbers(ten_scans: Path, tmp_path: Path) -> None:
    cfg = PreprocessConfig(window=SampleWindow(stride=5))
    with pytest.raises(DatasetError, match=r"sequence 00 has 10 scans, one window needs 61"):
        run_preprocess(DatasetSelection(ten_scans), tmp_path / "cache", cfg, progress=False)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def test_finetune_with_too_few_scans_says_both_numbers(ten_scans: Path) -> None:
    cfg = build(
        "finetune", "cpu-small", overrides=["data.window.n_input=12", "data.window.stride=1"]
    )
    with pytest.raises(DatasetError, match=r"has 10 scans, one window needs 12"):
        fewshot_sequences(ten_scans, cfg)
