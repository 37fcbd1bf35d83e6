"""Fixtures shared by every test folder (helpers they build from are in ``tests/helpers``).

The CPU suite never runs on a GPU by accident: on a machine with CUDA, ``python -m pytest`` hides
the GPUs (``CUDA_VISIBLE_DEVICES=""``, set before anything initialises CUDA, inherited by the DDP
subprocesses), so every ``auto`` device and accelerator resolves to the CPU exactly as in CI.
``python -m pytest -m gpu`` selects the CUDA tests (``tests/gpu``) and leaves the GPUs visible;
those skip cleanly without CUDA.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from tests.helpers.pretrain_data import build_tiny_dataset
from tests.helpers.readers_synth import make_sequence
from topmos.data.readers.nuscenes import NuScenesDataset
from topmos.data.scan import InMemorySequence
from topmos.data.writers.nuscenes import write_nuscenes


def _selects_gpu_tests(markexpr: str) -> bool:
    expr = " ".join(markexpr.split())
    return "gpu" in expr and "not gpu" not in expr


def pytest_configure(config: pytest.Config) -> None:
    if not _selects_gpu_tests(config.getoption("markexpr", "") or ""):
        os.environ["CUDA_VISIBLE_DEVICES"] = ""


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Tiny networks run fastest single-threaded (and the CPU is shared); restored afterwards.
    (The engine tests set 2 threads on top of this, see ``tests/models/conftest.py``.)"""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(data root in KITTI layout, overlap cache) of the tiny synthetic set, once per session."""
    return build_tiny_dataset(tmp_path_factory.mktemp("tiny_pretrain"))


@pytest.fixture(scope="session")
def nus(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, InMemorySequence, InMemorySequence, NuScenesDataset]:
    """A hand-built two-scene nuScenes layout (v1.0-mini): (root, driving, parked, reader)."""
    pytest.importorskip("nuscenes")  # the devkit (an extra), not topmos
    root = tmp_path_factory.mktemp("nus")
    driving = make_sequence(n_scans=31, ego_speed=5.0, seed=0)
    parked = make_sequence(n_scans=21, ego_speed=0.0, seed=1)
    write_nuscenes([driving, parked], root, version="v1.0-mini")
    return root, driving, parked, NuScenesDataset(root, version="v1.0-mini")
