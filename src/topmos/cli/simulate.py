"""`topmos simulate`: write a synthetic dataset in a real on-disk layout."""

from __future__ import annotations

from topmos.cli.app import app  # noqa: F401
