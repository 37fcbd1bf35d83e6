"""The overlap samples of one keyframe: what an overlap-cache entry holds (paper Sec. 3.2).

:func:`compute_entry` runs :func:`topmos.geometry.overlap.temporal_overlap` of the current scan
against each adjacent scan of a 4D sample, keeps **every occupied sample** and seeded random
subsets of the free and unknown ones, capped at ``k_free`` and ``k_unknown`` times the occupied
count (``None`` = all).

With a sample budget (``max_samples``) at most ``B = floor(max_samples / (1 + k_free +
k_unknown))`` occupied samples are kept, then ``floor(k_free x kept occupied)`` free and
``floor(k_unknown x kept occupied)`` unknown ones (all when fewer exist), each class the samples
of lowest priority (a seeded uniform subset, :mod:`topmos.geometry.bottomk`), selected while they
are computed (:func:`topmos.geometry.overlap.selected_overlap`).
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from topmos.config import PreprocessConfig
from topmos.data.sample import Sample4D
from topmos.geometry.bottomk import keyframe_salt
from topmos.geometry.occupancy import balanced_subsample
from topmos.geometry.overlap import (
    FREE,
    LABEL_NAMES,
    OCCUPIED,
    UNKNOWN,
    selected_overlap,
    temporal_overlap,
)


def keyframe_rng(seed: int, sequence: str, index: int) -> np.random.Generator:
    """The generator of one keyframe's capping: independent of workers, shards and resumes."""
    return np.random.default_rng([seed, zlib.crc32(sequence.encode()), index])


def compute_entry(
    sample: Sample4D, beam_divergence: float, config: PreprocessConfig
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, stats) of one keyframe: overlap samples against every adjacent scan, capped.

    arrays: beam_index, slot, distance, label, confidence (see :class:`CachedOverlap`), ordered by
    (label, beam_index, slot, distance). stats: class counts before / after capping and sizes.
    """
    cur = sample.current.points
    if config.occupied_budget() is not None:
        return _budgeted_entry(sample, beam_divergence, config)
    parts = []
    for slot, adj in enumerate(sample.adjacent):
        s = temporal_overlap(
            cur,
            adj.points,
            adj.origin,
            beam_divergence,
            lambda_occ=config.lambda_occ,
            max_range=config.max_range,
            min_confidence=config.min_confidence,
            sort=False,  # the capped subset is sorted below
            normal=config.coplanarity_normal,
        )
        parts.append((s, np.full(len(s), slot, np.uint8)))
    if parts:
        beam = np.concatenate([p[0].beam_index for p in parts])
        slot_a = np.concatenate([p[1] for p in parts])
        dist = np.concatenate([p[0].distance for p in parts])
        label = np.concatenate([p[0].label for p in parts])
        conf = np.concatenate([p[0].confidence for p in parts])
    else:
        beam, slot_a = np.zeros(0, np.int32), np.zeros(0, np.uint8)
        dist, label, conf = np.zeros(0, np.float32), np.zeros(0, np.uint8), np.zeros(0, np.float32)
    before = np.bincount(label, minlength=3)
    rng = keyframe_rng(config.seed, sample.sequence, sample.index)
    keep = balanced_subsample(label, rng, config.k_free, config.k_unknown)
    order = keep[np.lexsort((dist[keep], slot_a[keep], beam[keep], label[keep]))]
    arrays = {
        "beam_index": beam[order],
        "slot": slot_a[order],
        "distance": dist[order],
        "label": label[order],
        "confidence": conf[order],
    }
    return arrays, _stats(sample, before, arrays)


def _stats(sample: Sample4D, before: np.ndarray, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    after = np.bincount(arrays["label"], minlength=3)
    return {
        "n_current": len(sample.current.points),
        "n_adjacent": len(sample.adjacent),
        "offsets": [int(a.offset) for a in sample.adjacent],
        "before": {n: int(before[k]) for k, n in enumerate(LABEL_NAMES)},
        "after": {n: int(after[k]) for k, n in enumerate(LABEL_NAMES)},
    }


def budget_counts(
    before: tuple[int, int, int] | np.ndarray, config: PreprocessConfig
) -> tuple[int, int, int]:
    """(free, occupied, unknown) samples an entry keeps under the budget, from the counts
    before capping: ``min(n_occ, B)`` occupied, then ``floor(k x kept occupied)`` of the others
    (all when fewer exist)."""
    b_occ = config.occupied_budget()
    if b_occ is None or config.k_free is None or config.k_unknown is None:
        raise ValueError("budget_counts: the config has no sample budget (max_samples)")
    n_free, n_occ, n_unk = (int(x) for x in before)
    occ = min(n_occ, b_occ)
    free = min(n_free, int(np.floor(config.k_free * occ)))
    unk = min(n_unk, int(np.floor(config.k_unknown * occ)))
    return free, occ, unk


def _budgeted_entry(
    sample: Sample4D, beam_divergence: float, config: PreprocessConfig
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    b_occ = config.occupied_budget()
    assert b_occ is not None and config.k_free is not None and config.k_unknown is not None
    caps = (int(np.floor(config.k_free * b_occ)), b_occ, int(np.floor(config.k_unknown * b_occ)))
    sampler = selected_overlap(
        sample.current.points,
        [(adj.points, adj.origin) for adj in sample.adjacent],
        beam_divergence,
        caps,
        keyframe_salt(config.seed, sample.sequence, sample.index),
        lambda_occ=config.lambda_occ,
        max_range=config.max_range,
        min_confidence=config.min_confidence,
        normal=config.coplanarity_normal,
    )
    before = np.array(sampler.seen)
    want = budget_counts(before, config)
    kept = [sampler.take(cls, want[cls]) for cls in (FREE, OCCUPIED, UNKNOWN)]
    label = np.concatenate([np.full(len(k), cls, np.uint8) for cls, k in enumerate(kept)])
    beam = np.concatenate([k.beam_index for k in kept])
    slot = np.concatenate([k.slot for k in kept])
    dist = np.concatenate([k.distance for k in kept])
    conf = np.concatenate([k.confidence for k in kept])
    order = np.lexsort((dist, slot, beam, label))
    arrays = {
        "beam_index": beam[order],
        "slot": slot[order],
        "distance": dist[order],
        "label": label[order],
        "confidence": conf[order],
    }
    return arrays, _stats(sample, before, arrays)
