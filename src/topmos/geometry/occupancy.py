"""Current occupancy reconstruction samples and class-balanced subsampling (TOP, Sec. 3.3, 4.1).

Frames: everything is along the current scan's beams, in the current sensor frame (origin 0).
A sample is (beam index ``i``, distance ``s`` along ``d_i = p_i/|p_i|``, label); its position is
``s d_i``. Labels follow :mod:`topmos.geometry.overlap`: 0 free, 1 occupied, 2 unknown.

* :func:`reconstruction_samples`: for every current beam, ``n_occupied`` distances uniform in
  ``(r_i, r_i - ln(lambda_occ)]`` (just behind the hit, where the LiDAR occupancy confidence
  ``exp(-(s - r_i))`` is still ``>= lambda_occ``) labelled occupied, and ``n_free`` uniform in
  ``(0, r_i)`` labelled free.
* :func:`balanced_subsample`: all occupied samples, ``free_ratio`` times as many free and
  ``unknown_ratio`` times as many unknown ones, drawn without replacement (paper: 5 and 1). The
  same function with ratios 10 and 5 caps the pool stored in the pre-processing cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topmos.geometry.overlap import FREE, MIN_BEAM_RANGE, OCCUPIED, UNKNOWN


@dataclass
class ReconstructionSamples:
    """K samples along current beams: beam_index (K,) int32, distance (K,) float32 (m along the
    beam), label (K,) uint8 (0 free, 1 occupied). Rows of one beam are contiguous: its
    ``n_occupied`` occupied samples first, then its ``n_free`` free ones."""

    beam_index: np.ndarray
    distance: np.ndarray
    label: np.ndarray

    def __len__(self) -> int:
        return len(self.beam_index)

    def positions(self, current_points: np.ndarray) -> np.ndarray:
        """(K, 3) float32 positions ``s d_i`` in the current frame."""
        return beam_points(current_points, self.beam_index, self.distance)


def beam_points(
    current_points: np.ndarray, beam_index: np.ndarray, distance: np.ndarray
) -> np.ndarray:
    """(K, 3) float32 points at ``distance`` (K,) m along the beams ``beam_index`` (K,) of the
    current scan (N, 3) (sensor at the origin): ``distance * d_i`` with ``d_i`` the unit beam."""
    p = np.asarray(current_points, dtype=np.float64)[beam_index]
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    return (d * distance[:, None]).astype(np.float32)


def reconstruction_samples(
    current_points: np.ndarray,
    rng: np.random.Generator,
    n_occupied: int = 5,
    n_free: int = 25,
    lambda_occ: float = 0.9,
) -> ReconstructionSamples:
    """Occupied and free samples on every current beam (see the module docstring).

    current_points: (N, 3), current sensor frame. Beams shorter than ``MIN_BEAM_RANGE`` get none.
    rng: the generator the distances are drawn with (the result is a function of its state).
    """
    p = np.asarray(current_points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"reconstruction_samples: current_points must be (N, 3), got {p.shape}")
    if n_occupied < 0 or n_free < 0:
        raise ValueError(f"reconstruction_samples: counts must be >= 0, got {n_occupied}, {n_free}")
    if not 0.0 < lambda_occ < 1.0:
        raise ValueError(f"reconstruction_samples: lambda_occ must be in (0, 1), got {lambda_occ}")
    r = np.linalg.norm(p, axis=1)
    beams = np.flatnonzero(r >= MIN_BEAM_RANGE)
    r = r[beams]
    per = n_occupied + n_free
    depth = -np.log(lambda_occ)
    # occupied: r + (1 - U) depth with U in [0, 1) -> (r, r + depth]
    occ = r[:, None] + (1.0 - rng.random((len(r), n_occupied))) * depth
    # free: U r with U in (0, 1) (a drawn 0 is moved to the middle: probability 2^-53)
    u = rng.random((len(r), n_free))
    u[u == 0.0] = 0.5
    free = u * r[:, None]
    dist = np.concatenate([occ, free], axis=1).astype(np.float32)
    # float32 rounding must not put a free sample on the hit or an occupied one in front of it
    r32 = r.astype(np.float32)[:, None]
    below = np.nextafter(r32, np.float32(0))
    above = np.nextafter(r32, np.float32(np.inf))
    dist[:, n_occupied:] = np.minimum(dist[:, n_occupied:], below)
    dist[:, :n_occupied] = np.maximum(dist[:, :n_occupied], above)
    label = np.concatenate(
        [np.full(n_occupied, OCCUPIED, np.uint8), np.full(n_free, FREE, np.uint8)]
    )
    return ReconstructionSamples(
        beam_index=np.repeat(beams, per).astype(np.int32),
        distance=dist.reshape(-1),
        label=np.tile(label, len(r)),
    )


def balanced_subsample(
    label: np.ndarray,
    rng: np.random.Generator,
    free_ratio: float | None = 5.0,
    unknown_ratio: float | None = 1.0,
    occupied_ratio: float | None = None,
) -> np.ndarray:
    """Indices (sorted, int64) of a class-balanced subset of samples with these labels.

    label: (K,) uint8, 0 free / 1 occupied / 2 unknown.
    free_ratio / unknown_ratio: keep ``floor(ratio * n_occupied)`` free / unknown samples, drawn
        uniformly without replacement (all of them if fewer exist); ``None`` keeps all.
    occupied_ratio: likewise for the occupied ones, relative to their own count (``None`` or 1:
        all; the paper keeps all).
    With no occupied sample nothing of a capped class is kept (the paper's rule).
    """
    label = np.asarray(label)
    n_occ = int((label == OCCUPIED).sum())
    keep = []
    for cls, ratio in ((FREE, free_ratio), (OCCUPIED, occupied_ratio), (UNKNOWN, unknown_ratio)):
        idx = np.flatnonzero(label == cls)
        if ratio is not None:
            if ratio < 0:
                raise ValueError(f"balanced_subsample: ratios must be >= 0, got {ratio}")
            want = int(np.floor(ratio * n_occ))
            if want < len(idx):
                idx = rng.choice(idx, size=want, replace=False)
        keep.append(idx)
    return np.sort(np.concatenate(keep))
