"""`topmos` commands: overlap."""

from __future__ import annotations

from topmos.cli.app import app  # noqa: F401
