"""Fixtures of the pre-training tests (helpers in ``pretrain_data.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pretrain_data import build_tiny_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> tuple[Path, Path]:
    """(data root in KITTI layout, overlap cache) of the tiny synthetic set, once per session."""
    return build_tiny_dataset(tmp_path_factory.mktemp("tiny_pretrain"))


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny networks run fastest single-threaded (and the CPU is shared); restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
