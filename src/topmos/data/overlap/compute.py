"""The overlap samples of one keyframe: what an overlap-cache entry holds (paper Sec. 3.2).

:func:`compute_entry` runs :func:`topmos.geometry.overlap.temporal_overlap` of the current scan
against each adjacent scan of a 4D sample, keeps **every occupied sample** and seeded random
subsets of the free and unknown ones, capped at ``k_free`` and ``k_unknown`` times the occupied
count (``None`` = all).
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from topmos.config import PreprocessConfig
from topmos.data.sample import Sample4D
from topmos.geometry.occupancy import balanced_subsample
from topmos.geometry.overlap import LABEL_NAMES, temporal_overlap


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
    after = np.bincount(arrays["label"], minlength=3)
    stats = {
        "n_current": len(cur),
        "n_adjacent": len(sample.adjacent),
        "offsets": [int(a.offset) for a in sample.adjacent],
        "before": {n: int(before[k]) for k, n in enumerate(LABEL_NAMES)},
        "after": {n: int(after[k]) for k, n in enumerate(LABEL_NAMES)},
    }
    return arrays, stats
