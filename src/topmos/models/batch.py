"""The batched 4D input every network of topmos takes (encoder, pre-training, MOS).

:func:`collate_inputs` stacks data-loader items (``points`` (M_b, 3) float32, ``time`` (M_b,)
int, ``n_current`` = N_b, ``key``, optionally ``intensity`` (M_b,) float32 in [0, 1]) into one
batch: ``points`` (M, 3) float32, ``intensity`` (M,) float32 (when every item has it),
``time_index`` (M,) int64, ``batch_index`` (M,) int64, ``current_index`` (sum N_b,) int64 rows of every
sample's current points (sample 0's first: the order the pre-training targets and the MOS labels
assume; each item's first N_b rows are its current scan), ``n_current`` (B,) int64 and ``keys``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def collate_inputs(items: list[dict[str, Any]]) -> dict[str, Any]:
    """The batched 4D input of ``items`` (see the module docstring)."""
    sizes = [len(it["points"]) for it in items]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    n_cur = [it["n_current"] for it in items]
    current = np.concatenate(
        [s + np.arange(n, dtype=np.int64) for s, n in zip(starts, n_cur, strict=True)]
    )
    out = {
        "points": torch.from_numpy(np.concatenate([it["points"] for it in items])),
        "time_index": torch.from_numpy(np.concatenate([it["time"] for it in items])),
        "batch_index": torch.repeat_interleave(
            torch.arange(len(items)), torch.tensor(sizes, dtype=torch.long)
        ),
        "current_index": torch.from_numpy(current),
        "n_current": torch.tensor(n_cur, dtype=torch.long),
        "keys": [it["key"] for it in items],
    }
    if all(it.get("intensity") is not None for it in items):
        inten = [np.asarray(it["intensity"], np.float32) for it in items]
        if any(len(a) != n for a, n in zip(inten, sizes, strict=True)):
            raise ValueError("collate_inputs: an item's intensity and points differ in length")
        out["intensity"] = torch.from_numpy(np.concatenate(inten))
    return out
