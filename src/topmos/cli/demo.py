"""`topmos demo`: the whole method end to end on a small synthetic world."""

from __future__ import annotations

from topmos.cli.app import app  # noqa: F401
