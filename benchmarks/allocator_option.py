"""``--allocators`` of the step benchmarks: which ``TOPMOS_ALLOCATOR`` settings to run side by side
(topmos.allocator), the environment of one benchmark process, and the setting it applied."""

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


def add_allocators_argument(p: argparse.ArgumentParser) -> None:
    """The ``--allocators`` option (default: glibc's, what the CLI does unless asked)."""
    p.add_argument(
        "--allocators",
        default="system",
        help="system (glibc defaults, what the CLI does unless TOPMOS_ALLOCATOR=tuned), tuned "
        "(topmos.allocator) or both: system,tuned (side by side in one run)",
    )


def applied_allocator() -> str:
    """Apply this process's TOPMOS_ALLOCATOR as the CLI does; its name for the result row."""
    from topmos.allocator import tune_cpu_allocator

    return "tuned" if tune_cpu_allocator() else "system"
