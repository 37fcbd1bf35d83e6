"""CUDA tests: the checks of ``benchmarks/gpu_smoke.py`` at its ``--quick`` sizes.

Run with ``python -m pytest -m gpu`` on a GPU machine (the plain CPU suite hides CUDA, so these
skip there). One source of truth: the smoke script's checks, each a test here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parents[2] / "benchmarks"))
import gpu_smoke  # noqa: E402

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(
        not torch.cuda.is_available(),
        reason="no CUDA device visible (plain `pytest` hides CUDA; on a GPU machine run `pytest -m gpu`)",
    ),
]


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> gpu_smoke.Context:
    args = gpu_smoke.parse_args(["--quick"])
    assert isinstance(args, argparse.Namespace)
    return gpu_smoke.Context(
        args, tmp_path_factory.mktemp("gpu_smoke"), torch.device("cuda", 0), quick=True, dry=False
    )


@pytest.mark.parametrize("name", [n for n, _ in gpu_smoke.CHECKS])
def test_smoke_check(ctx, name):
    fn = dict(gpu_smoke.CHECKS)[name]
    try:
        detail, _ = fn(ctx)
    except gpu_smoke.Skip as exc:
        pytest.skip(str(exc))
    print(f"{name}: {detail}")
