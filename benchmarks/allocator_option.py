"""``--allocators`` of the step benchmarks: which ``TOPMOS_ALLOCATOR`` settings to run side by side
(topmos.allocator), and the environment of one benchmark process."""

from __future__ import annotations

import argparse
import os

CHOICES = ("system", "tuned")


def parse_allocators(p: argparse.ArgumentParser, text: str) -> list[str]:
    """``"system,tuned"`` -> ``["system", "tuned"]``; a parser error for anything else."""
    names = [a.strip() for a in text.split(",") if a.strip()]
    if not names or set(names) - set(CHOICES):
        p.error(f"--allocators: expected {' and/or '.join(CHOICES)}, got {text!r}")
    return names


def allocator_env(allocator: str) -> dict[str, str]:
    """This process's environment with TOPMOS_ALLOCATOR set."""
    return {**os.environ, "TOPMOS_ALLOCATOR": allocator}
