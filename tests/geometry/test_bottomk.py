"""Selection while computing (bottom-k by priority) against selection after computing."""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers.overlap_reference import reference_overlap
from topmos.geometry.bottomk import BottomK, Kept, keyframe_salt, mix64, priorities
from topmos.geometry.overlap import FREE, OCCUPIED, UNKNOWN, selected_overlap, temporal_overlap


def test_mix64_is_splitmix64():
    # splitmix64 of the seed 0 and 1 (first outputs of the reference generator)
    out = mix64(np.array([0, 0x9E3779B97F4A7C15], np.uint64))
    assert out.tolist() == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4]


def _kept(prio: np.ndarray) -> Kept:
    n = len(prio)
    z = np.zeros(n)
    return Kept(prio.astype(np.uint64), z.astype(np.uint8), np.arange(n, dtype=np.int32),
                z.astype(np.int32), z.astype(np.float32), z.astype(np.float32))  # fmt: skip


def test_streaming_bottom_k_is_the_k_lowest_in_any_order():
    rng = np.random.default_rng(3)
    prio = rng.integers(0, 2**63, 50_000, dtype=np.uint64)
    expect = np.sort(prio)[:700]
    for order in (np.arange(len(prio)), rng.permutation(len(prio))):
        s = BottomK((700, None, 0))
        for chunk in np.array_split(prio[order], 37):
            s.offer(FREE, _kept(chunk))
            s.offer(UNKNOWN, _kept(chunk))
        assert s.seen == [50_000, 0, 50_000]
        np.testing.assert_array_equal(s.take(FREE, 700).priority, expect)
        np.testing.assert_array_equal(s.take(FREE, 5).priority, expect[:5])
        assert len(s.take(UNKNOWN, 0)) == 0
        assert expect[-1] <= s.threshold[FREE] < prio.max()  # pruned on the way, never too low
        assert s._size[FREE] <= 2 * 700  # bounded memory
    with pytest.raises(ValueError, match="cap"):
        s.take(FREE, 701)


def _scene(seed: int, shift):
    """A ground plane and two boxes seen from 0 (current) and from ``shift`` (adjacent)."""
    rng = np.random.default_rng(seed)

    def cast(o):
        el = np.deg2rad(rng.uniform(-24, 2, 1500))
        az = rng.uniform(-np.pi, np.pi, 1500)
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
        with np.errstate(divide="ignore"):
            t = np.where(d[:, 2] < 0, (-1.7 - o[2]) / d[:, 2], np.inf)
        wall = np.where(np.abs(d[:, 0]) > 1e-9, (12.0 - o[0]) / d[:, 0], np.inf)
        t = np.minimum(t, np.where(wall > 0, wall, np.inf))
        ok = t < 40
        return o + d[ok] * t[ok, None]

    cur = cast(np.zeros(3))
    adj = [(cast(np.asarray(a, float)), np.asarray(a, float)) for a in shift]
    return cur, adj


def _reference_selection(cur, adj, theta, caps_k, salt, normal="unit"):
    """Every sample by temporal_overlap, its priority, then the k lowest of each class."""
    rows = []
    for slot, (pts, origin) in enumerate(adj):
        # sorted by (beam, adjacent, distance)
        s = temporal_overlap(cur, pts, origin, theta, normal=normal)
        pair = s.beam_index.astype(np.int64) * len(pts) + s.adjacent_index
        start = np.r_[0, np.flatnonzero(np.diff(pair)) + 1]
        rank = np.arange(len(pair)) - np.repeat(start, np.diff(np.r_[start, len(pair)]))
        prio = priorities(salt, slot, s.beam_index, s.adjacent_index, rank)
        rows.append((np.full(len(s), slot), s, prio))
    out = {}
    for cls in (FREE, OCCUPIED, UNKNOWN):
        parts = [(r[0], r[1].select(r[1].label == cls), r[2][r[1].label == cls]) for r in rows]
        prio = np.concatenate([p[2] for p in parts])
        beam = np.concatenate([p[1].beam_index for p in parts])
        sl = np.concatenate([p[0][: len(p[1])] for p in parts])
        dist = np.concatenate([p[1].distance for p in parts])
        conf = np.concatenate([p[1].confidence for p in parts])
        take = np.argsort(prio, kind="stable")[: caps_k[cls]]
        out[cls] = (len(prio), prio[take], beam[take], sl[take], dist[take], conf[take])
    return out


@pytest.mark.parametrize(
    "static, normal", [(False, "unit"), (True, "unit"), (False, "unnormalised")]
)
def test_selected_overlap_equals_selecting_after_the_full_computation(static, normal):
    shift = [(1e-4, 0, 0), (0, 2e-4, 0)] if static else [(-1.2, 0.1, 0.0), (1.1, -0.2, 0.02)]
    cur, adj = _scene(5, shift)
    theta, salt = 0.01, keyframe_salt(0, "seq", 7)
    caps = (100, 20, 40) if static else (300, 40, 90)
    got = selected_overlap(cur, adj, theta, caps, salt, chunk_size=5000, normal=normal)
    ref = _reference_selection(cur, adj, theta, caps, salt, normal)
    for cls in (FREE, OCCUPIED, UNKNOWN):
        n, prio, beam, sl, dist, conf = ref[cls]
        assert got.seen[cls] == n
        k = got.take(cls, caps[cls])
        np.testing.assert_array_equal(k.priority, prio)
        np.testing.assert_array_equal(k.beam_index, beam)
        np.testing.assert_array_equal(k.slot, sl)
        np.testing.assert_array_equal(k.distance, dist)  # bit-identical values
        np.testing.assert_array_equal(k.confidence, conf)
    assert got.seen[FREE] > 3 * caps[FREE]  # the selection was exercised, with a threshold
    assert got.threshold[FREE] < np.uint64(2**64 - 1)


def test_selected_samples_are_brute_force_samples():
    cur, adj = _scene(2, [(1.0, 0.3, 0.0)])
    theta = 0.01
    got = selected_overlap(cur, adj, theta, (200, 30, 60), keyframe_salt(1, "s", 0))
    ref = reference_overlap(cur, adj[0][0], adj[0][1], theta)
    assert sum(got.seen) == len(ref["beam_index"])
    for cls in (FREE, OCCUPIED, UNKNOWN):
        assert got.seen[cls] == int((ref["label"] == cls).sum())
        k = got.take(cls, None if cls == OCCUPIED else (200, 30, 60)[cls])
        m = ref["label"] == cls
        for b, a, d in zip(k.beam_index, k.adjacent_index, k.distance, strict=True):
            hit = m & (ref["beam_index"] == b) & (ref["adjacent_index"] == a)
            assert np.abs(ref["distance"][hit] - d).min() <= 1e-4
