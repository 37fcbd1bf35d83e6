"""Where the real recordings are: ``shared/realdata`` beside the repository (the checkout's
parent folder, as in CI), or the folder the ``TOPMOS_REALDATA`` environment variable names.
Tests that need them skip, naming the path they looked at, when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def realdata_root() -> Path:
    """The real-recordings folder (it may not exist)."""
    env = os.environ.get("TOPMOS_REALDATA")
    return Path(env) if env else REPO.parent / "shared" / "realdata"


def realdata(sub: str) -> Path:
    """``<realdata>/<sub>``; skips the test, naming the path, when it is absent."""
    path = realdata_root() / sub
    if not path.exists():
        pytest.skip(f"real recordings not found: {path} is absent (set TOPMOS_REALDATA)")
    return path
