"""Seeded uniform subsets of overlap samples, chosen while they are computed (bottom-k sampling).

A keyframe at 64-beam density has ~2e8 free overlap samples, of which a cache entry keeps a few
hundred thousand. Drawing that subset after computing every sample (``rng.choice``) holds
gigabytes; here every sample gets a **priority**, a 64-bit hash of its identity,

    priority = mix(mix(salt ^ (8 slot + rank)) ^ (beam_index << 32 | adjacent_index))

(``mix``: splitmix64; ``salt``: 64 bits from the seed, sequence and keyframe; ``slot``: the
adjacent scan; ``rank``: the sample's place in distance order among the samples of its beam pair,
0 in scenario 1; indices: rows of the current / adjacent scans), and a class keeps its ``k`` samples of
lowest priority. A good hash makes that a uniform random subset of size ``k`` without replacement;
it depends only on the samples, never on the order they are found in, so it is selected on the
fly: :class:`BottomK` keeps at most ``2 cap`` candidates per class and a falling threshold below
which a new sample can still enter (the numba pass of :mod:`topmos.geometry.overlap` compares the
free samples with it before writing them anywhere).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

U64_MAX = np.uint64(0xFFFFFFFFFFFFFFFF)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64 of every element of a uint64 array (wrapping arithmetic)."""
    with np.errstate(over="ignore"):  # modular arithmetic is the point
        z = np.asarray(z, dtype=np.uint64) + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def keyframe_salt(seed: int, sequence: str, index: int) -> int:
    """64 bits of the seed, sequence name and keyframe index (the priorities' salt)."""
    digest = hashlib.sha256(f"{int(seed)}\x00{sequence}\x00{int(index)}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def slot_salt(salt: int, slot: int, rank: np.ndarray | int = 0) -> np.ndarray:
    """``mix(salt ^ (8 slot + rank))`` as uint64 (an array when ``rank`` is one)."""
    r = np.asarray(rank, dtype=np.uint64)
    return mix64(np.uint64(salt) ^ (np.uint64(8 * slot) + r))


def priorities(
    salt: int, slot: int, beam_index: np.ndarray, adjacent_index: np.ndarray, rank: np.ndarray
) -> np.ndarray:
    """(K,) uint64 priorities of samples (see the module docstring)."""
    key = (np.asarray(beam_index, dtype=np.uint64) << np.uint64(32)) | np.asarray(
        adjacent_index, dtype=np.uint64
    )
    return mix64(slot_salt(salt, slot, rank) ^ key)


@dataclass
class Kept:
    """Candidate samples of one class (struct of arrays, all (K,))."""

    priority: np.ndarray  # uint64
    slot: np.ndarray  # uint8
    beam_index: np.ndarray  # int32
    adjacent_index: np.ndarray  # int32
    distance: np.ndarray  # float32
    confidence: np.ndarray  # float32

    @staticmethod
    def concat(parts: list[Kept]) -> Kept:
        return Kept(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def take(self, index: np.ndarray) -> Kept:
        return Kept(*(getattr(self, f)[index] for f in _FIELDS))

    def __len__(self) -> int:
        return len(self.priority)


_FIELDS = ("priority", "slot", "beam_index", "adjacent_index", "distance", "confidence")


class BottomK:
    """Streaming bottom-k selection per class (free, occupied, unknown).

    caps: the most samples each class can end up keeping (``None``: all). ``seen`` counts every
    sample offered (the class counts before capping), whether it is kept or not.
    """

    def __init__(self, caps: tuple[int | None, int | None, int | None]):
        self.caps = caps
        self.seen = [0, 0, 0]
        self.threshold = [U64_MAX] * 3  # a sample enters if priority < threshold
        self._parts: list[list[Kept]] = [[], [], []]
        self._size = [0, 0, 0]

    def count(self, cls: int, n: int) -> None:
        """Count ``n`` samples of class ``cls`` that were offered and filtered elsewhere."""
        self.seen[cls] += int(n)

    def offer(self, cls: int, kept: Kept, counted: bool = False) -> None:
        """Offer samples of one class (``counted``: already in :meth:`count`)."""
        if not counted:
            self.seen[cls] += len(kept)
        cap = self.caps[cls]
        if cap is not None:
            kept = kept.take(np.flatnonzero(kept.priority < self.threshold[cls]))
        if not len(kept):
            return
        self._parts[cls].append(kept)
        self._size[cls] += len(kept)
        if cap is not None and self._size[cls] > 2 * cap:
            self._compact(cls)

    def _compact(self, cls: int) -> None:
        cap = self.caps[cls]
        assert cap is not None
        pool = Kept.concat(self._parts[cls])
        if len(pool) > cap:
            if cap == 0:
                pool, self.threshold[cls] = pool.take(np.zeros(0, np.int64)), np.uint64(0)
            else:
                idx = np.argpartition(pool.priority, cap - 1)[:cap]
                pool = pool.take(idx)
                self.threshold[cls] = pool.priority.max()  # only lower priorities can enter
        self._parts[cls], self._size[cls] = [pool], len(pool)

    def take(self, cls: int, k: int | None) -> Kept:
        """The ``k`` samples of class ``cls`` of lowest priority (all when ``None`` or fewer),
        in priority order. ``k`` must not exceed the class's cap."""
        cap = self.caps[cls]
        if k is not None and cap is not None and k > cap:
            raise ValueError(f"BottomK.take: {k} samples of class {cls} > its cap {cap}")
        parts = self._parts[cls]
        pool = Kept.concat(parts) if parts else _empty()
        order = np.argsort(pool.priority, kind="stable")
        if k is not None:
            order = order[:k]
        return pool.take(order)


def _empty() -> Kept:
    return Kept(
        np.zeros(0, np.uint64),
        np.zeros(0, np.uint8),
        np.zeros(0, np.int32),
        np.zeros(0, np.int32),
        np.zeros(0, np.float32),
        np.zeros(0, np.float32),
    )
