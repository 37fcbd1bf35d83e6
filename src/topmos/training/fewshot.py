"""The few-shot protocol of fine-tuning (paper Sec. 5): which training scans are labelled.

The training split's sequences are shuffled with the seed; the first ``val_fraction`` of them are
the validation set (whole sequences, so no scene is in both), the rest is the **pool**. The
labelled subset is drawn from the pool, either as whole sequences (``unit: sequence``, nuScenes:
700 scenes) or as single scans (``unit: scan``, SemanticKITTI: 10 long sequences, where "10 %" of
the sequences would be one sequence, anything from 4 to 24 % of the scans). Its size is
``fraction`` of the pool or of the whole training split (``fraction_of``), counted in the unit.
Subsets are nested: with the same seed a larger fraction extends a smaller one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

Unit = Literal["sequence", "scan"]
FractionOf = Literal["pool", "train"]


@dataclass(frozen=True)
class FewShotSplit:
    """The sequences (and, for ``unit: scan``, the scans) of one few-shot run, and how they were
    drawn. ``scans`` maps each subset sequence to its labelled scan indices (None: every
    keyframe of the subset sequences). ``shares`` holds the sizes actually obtained: subset and
    reference counts of sequences and scans and their ratios (``sequence_share``,
    ``scan_share``), the reference being the pool or the training split (``fraction_of``)."""

    train: list[str]
    val: list[str]
    pool: list[str]  # the training split's sequences the subset was drawn from (val excluded)
    fraction: float
    seed: int
    unit: str = "sequence"
    fraction_of: str = "train"
    scans: dict[str, list[int]] | None = None
    shares: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def describe(self) -> str:
        """One line: what was asked and the sequence and scan shares obtained."""
        sh = self.shares
        base = "pool" if self.fraction_of == "pool" else "training split"
        text = (
            f"fraction {self.fraction:g} of the {base}'s {self.unit}s (seed {self.seed}) -> "
            f"{len(self.train)} of {sh.get('sequences_of', len(self.pool))} sequences"
        )
        if "sequence_share" in sh:
            text += f" ({100 * sh['sequence_share']:.1f} %)"
        if "scans" in sh:
            text += f", {sh['scans']} of {sh['scans_of']} scans ({100 * sh['scan_share']:.1f} %)"
        return text


def select_fewshot(
    train_names: list[str],
    fraction: float,
    seed: int,
    val_fraction: float = 0.1,
    val_names: list[str] | None = None,
    unit: Unit = "sequence",
    fraction_of: FractionOf = "train",
    keyframes: dict[str, list[int]] | None = None,
) -> FewShotSplit:
    """Seeded few-shot subset of the training split and a disjoint validation set.

    The names are shuffled with ``default_rng([seed, 11])``. Without ``val_names`` the first
    ``max(1, round(val_fraction * n))`` shuffled sequences are the validation set; with
    ``val_names`` (another split) it is those, and the pool is every training sequence not among
    them. The subset holds ``max(1, round(fraction * n_ref))`` units (at most the pool's), where
    ``n_ref`` counts the pool's or the whole training split's units (``fraction_of``):

    * ``unit: sequence``: the first pool sequences in shuffled order;
    * ``unit: scan``: the first scans of a ``default_rng([seed, 12])`` permutation of the pool's
      scans (``keyframes``: the usable scan indices of every training sequence, required).

    ``keyframes`` also lets the split report the scan share a sequence subset obtained. Returned
    lists keep the shuffled order; ``scans`` lists each sequence's scans in increasing order.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if unit not in ("sequence", "scan"):
        raise ValueError(f"fewshot unit must be 'sequence' or 'scan', got {unit!r}")
    if fraction_of not in ("pool", "train"):
        raise ValueError(f"fewshot fraction_of must be 'pool' or 'train', got {fraction_of!r}")
    names = list(dict.fromkeys(train_names))
    if len(names) != len(train_names):
        raise ValueError("training sequence names are not unique")
    order = [names[i] for i in np.random.default_rng([seed, 11]).permutation(len(names))]
    if val_names is None:
        if len(order) < 2:
            raise ValueError(
                f"the training split has {len(order)} sequence(s); at least 2 are needed to carve "
                "a validation set from it (or give fewshot.val_split)"
            )
        n_val = min(max(1, int(round(val_fraction * len(order)))), len(order) - 1)
        val, pool = order[:n_val], order[n_val:]
        reference = order if fraction_of == "train" else pool
    else:
        val = list(val_names)
        pool = [n for n in order if n not in set(val)]
        if not pool:
            raise ValueError("no training sequences left after removing the validation split")
        reference = pool  # the validation sequences are not part of the training split
    if keyframes is not None:
        missing = [n for n in reference if n not in keyframes]
        if missing:
            raise ValueError(f"keyframes missing for training sequences {missing[:5]}")
    if unit == "sequence":
        n = _count(fraction, len(reference), len(pool))
        train, scans = pool[:n], None
    else:
        if keyframes is None:
            raise ValueError("fewshot unit 'scan' needs the keyframes of every training sequence")
        candidates = [(name, int(k)) for name in pool for k in keyframes[name]]
        n_ref = sum(len(keyframes[name]) for name in reference)
        if not candidates:
            raise ValueError("the pool has no usable scans (sequences shorter than the window)")
        n = _count(fraction, n_ref, len(candidates))
        pick = np.random.default_rng([seed, 12]).permutation(len(candidates))[:n]
        chosen: dict[str, list[int]] = {}
        for i in pick:
            name, k = candidates[int(i)]
            chosen.setdefault(name, []).append(k)
        train = [name for name in pool if name in chosen]
        scans = {name: sorted(chosen[name]) for name in train}
    shares: dict[str, Any] = {
        "sequences": len(train),
        "sequences_of": len(reference),
        "sequence_share": len(train) / len(reference),
    }
    if keyframes is not None:
        got = (
            sum(len(v) for v in scans.values())
            if scans is not None
            else sum(len(keyframes[name]) for name in train)
        )
        of = sum(len(keyframes[name]) for name in reference)
        shares.update(scans=got, scans_of=of, scan_share=got / of if of else math.nan)
    return FewShotSplit(
        train=train,
        val=val,
        pool=pool,
        fraction=fraction,
        seed=seed,
        unit=unit,
        fraction_of=fraction_of,
        scans=scans,
        shares=shares,
    )


def _count(fraction: float, n_ref: int, n_max: int) -> int:
    """``max(1, round(fraction * n_ref))`` (halves round up), at most ``n_max``."""
    return min(max(1, int(math.floor(fraction * n_ref + 0.5))), n_max)
