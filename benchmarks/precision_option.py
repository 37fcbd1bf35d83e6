"""``--precisions`` of the step benchmarks: which Lightning precision settings to time side by
side, and the autocast context each one means for a step (as Lightning's ``MixedPrecision``
plugin applies it: the forward under autocast, backward and the optimiser outside)."""

from __future__ import annotations

import argparse
import contextlib
from typing import Any

AUTOCAST_DTYPES = {"32-true": None, "16-mixed": "float16", "bf16-mixed": "bfloat16"}


def add_precisions_argument(p: argparse.ArgumentParser) -> None:
    """The ``--precisions`` option (default ``32-true``, what CPU runs use unless told)."""
    p.add_argument(
        "--precisions",
        default="32-true",
        help="32-true, 16-mixed, bf16-mixed or several side by side (32-true,bf16-mixed); "
        "bf16-mixed on CPU keeps the sparse convs in float32 (docs/engines.md)",
    )


def parse_precisions(p: argparse.ArgumentParser, text: str) -> list[str]:
    """``"32-true,bf16-mixed"`` -> ``["32-true", "bf16-mixed"]``; a parser error otherwise."""
    names = [a.strip() for a in text.split(",") if a.strip()]
    if not names or set(names) - set(AUTOCAST_DTYPES):
        p.error(f"--precisions: expected some of {', '.join(AUTOCAST_DTYPES)}, got {text!r}")
    return names


def forward_context(precision: str, device_type: str) -> Any:
    """The context a step's forward runs in: autocast to the precision's dtype, or nothing."""
    import torch

    name = AUTOCAST_DTYPES[precision]
    if name is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type, dtype=getattr(torch, name))
