"""Shared helpers of the model tests."""

from __future__ import annotations

import torch


def random_sites(
    n: int, shape: tuple[int, int, int, int], batch: int = 2, seed: int = 0
) -> torch.Tensor:
    """(N', 5) unique random ``[b, x, y, z, t]`` rows in a shuffled order (N' <= n)."""
    g = torch.Generator().manual_seed(seed)
    cols = [torch.randint(0, batch, (n, 1), generator=g)]
    cols += [torch.randint(0, s, (n, 1), generator=g) for s in shape]
    idx = torch.unique(torch.cat(cols, dim=1), dim=0)
    return idx[torch.randperm(idx.shape[0], generator=g)]
