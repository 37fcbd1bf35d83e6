"""The few-shot protocol of fine-tuning (paper Sec. 5): which training sequences are labelled."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from topmos.config import ConfigError
from topmos.data.readers import DatasetError


@dataclass(frozen=True)
class FewShotSplit:
    """The sequences of one few-shot run (names), and how they were drawn."""

    train: list[str]
    val: list[str]
    pool: list[str]  # the training split's sequences the subset was drawn from (val excluded)
    fraction: float
    seed: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def select_fewshot(
    train_names: list[str],
    fraction: float,
    seed: int,
    val_fraction: float = 0.1,
    val_names: list[str] | None = None,
) -> FewShotSplit:
    """Seeded few-shot subset of the training sequences and a disjoint validation set.

    The names are shuffled with ``default_rng([seed, 11])``. Without ``val_names`` the first
    ``max(1, round(val_fraction * n))`` shuffled sequences are the validation set; ``fraction`` of
    the rest (``max(1, round(fraction * n_rest))``, in shuffled order) is the labelled subset. With
    ``val_names`` (another split), the subset is drawn from all of ``train_names`` (minus any name
    also in ``val_names``). Returned lists keep the shuffled order.
    """
    if not 0.0 < fraction <= 1.0:
        raise ConfigError(f"fewshot.fraction must be in (0, 1], got {fraction}")
    names = list(dict.fromkeys(train_names))
    if len(names) != len(train_names):
        raise DatasetError(f"training sequence names are not unique: {sorted(train_names)}")
    order = [names[i] for i in np.random.default_rng([seed, 11]).permutation(len(names))]
    if val_names is None:
        if len(order) < 2:
            raise DatasetError(
                f"the training split has {len(order)} sequence(s); at least 2 are needed to carve "
                "a validation set from it (or give fewshot.val_split)"
            )
        n_val = min(max(1, int(round(val_fraction * len(order)))), len(order) - 1)
        val, pool = order[:n_val], order[n_val:]
    else:
        val = list(val_names)
        pool = [n for n in order if n not in set(val)]
        if not pool:
            raise DatasetError("no training sequences left after removing the validation split")
    n_train = min(max(1, int(math.floor(fraction * len(pool) + 0.5))), len(pool))
    return FewShotSplit(train=pool[:n_train], val=val, pool=pool, fraction=fraction, seed=seed)
