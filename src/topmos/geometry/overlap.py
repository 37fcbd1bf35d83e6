"""Temporal overlapping points (TOP, Sec. 3.2 and appendix A): exact and sub-quadratic.

Conventions
-----------
Everything is in the **current scan's sensor frame**: the current origin is 0, the adjacent scan's
origin is ``a`` (both scans' points already transformed into this frame).

* Current beam ``i``: ``d_i = p_i / |p_i|``, ``r_i = |p_i|``.
  Adjacent beam ``j``: ``d_j = (p_j - a) / |p_j - a|``, ``r_j = |p_j - a|``.
  ``theta`` is the beam divergence (rad), ``lambda_occ`` the occupied-confidence cut-off (0.9).
* **Coplanarity**: a pair is coplanar iff ``|n_i . d_j| <= sin(theta/2)`` with
  ``n_i = normalize(d_i x a)`` (the paper's ``|theta_ij| <= theta_dvg/2``). ``normal=
  "unnormalised"`` takes the paper's formula literally, ``n_i = d_i x a/|a|`` (length
  ``rho_i = |d_i x a/|a||``, as the TOP authors' code): the test then admits ``1/rho_i`` times
  wider tilts; the search below runs per group of current beams with ``rho_i`` within a factor 2.
* ``alpha = arccos(d_i . d_j)``. **Scenario 1** iff ``alpha > theta``, else **scenario 2**.
* With ``m = d_i x d_j``: the distance along the current beam of the centre-line intersection
  is ``s_q = ((a x d_j) . m) / |m|^2``.
* Scenario 1: one sample at ``s = s_q``.
* Scenario 2: ``|b_i| = (s_q (S + T) - |q - a| T) / (S + 2 T)`` (appendix A) with
  ``S = sin(alpha/2)``, ``T = tan(theta/2)``, ``q = s_q d_i``; here ``alpha`` is evaluated as
  ``atan2(|m|, d_i . d_j)`` (the same angle; ``arccos`` loses all precision below ~1e-7 rad). Candidate samples:
  ``s1 = r_i`` (the hit point), ``s2 = p_j . d_i`` (projection of the adjacent hit),
  ``s3 = (s1+s2)/2``, ``s4 = (s1+s_q)/2``, ``s5 = (s2+s_q)/2``; those in ``[|b_i|, s_q]`` are kept.
* Each sample's distance along the adjacent beam is ``u = (s d_i - a) . d_j``. It is kept only if
  ``0 <= s <= max_range``, ``0 <= u <= max_range`` and its confidence ``>= min_confidence``.
* Confidence ``w = 1`` if ``u <= r_j`` else ``exp(-(u - r_j))``. Label: free (0) if ``u < r_j``;
  occupied (1) if ``u >= r_j`` and ``w >= lambda_occ``; unknown (2) otherwise.

Degenerate cases
----------------
* **Static sensor**: if ``|a| < STATIC_BASELINE`` (1 mm) the plane through the baseline is
  undefined. Pairs are then those with ``alpha <= theta``, only ``s1, s2, s3`` are sampled (no
  ``[|b_i|, s_q]`` interval, since ``q`` is undefined) and every sample is scenario 2.
* Otherwise, pairs with ``|m|^2 <= DEGENERATE_M2`` (parallel centre lines, ``q`` at infinity) are
  skipped, and current beams with ``|d_i x a| <= PARALLEL_EPS |a|`` (exactly along the baseline,
  no reference plane) get no pairs.
* Points closer than ``MIN_BEAM_RANGE`` to their own origin are not beams and get no samples.

Algorithm (why it is exact)
---------------------------
Let ``e1, e2`` be an orthonormal basis of the plane perpendicular to ``â = a/|a|``. Every plane
through the baseline ``(0, a)`` is a member of a pencil, given by the angle of its normal in
``(e1, e2)``. For any unit ``d`` define ``phi(d)`` = angle of ``normalize(d x a)`` and
``rho(d) = |d x â|`` (the sine of the angle between ``d`` and the baseline). Then, exactly,
``n_i . d_j = rho_j sin(phi_i - phi_j)``: the coplanarity test only depends on the pencil angles and
on ``rho_j``, and is a window ``|sin(phi_i - phi_j)| <= sin(theta/2) / rho_j``, i.e. ``phi_i`` must lie
within ``w_j = arcsin(min(1, sin(theta/2) / rho_j))`` of ``phi_j`` modulo ``pi``. Adjacent beams with
``rho_j <= sin(theta/2)`` (within ``theta/2`` of the baseline) are coplanar with every current beam
and take the whole range. Current beams are sorted by ``psi = phi mod pi``; each adjacent beam's
window is found by binary search in the sorted angles (extended by ``+-pi`` for the wrap-around).
The window is widened by ``WINDOW_SLACK`` (and the bound by ``BOUND_SLACK``), far above the
float64 rounding of the angles, so it is a *superset* of the coplanar pairs; the exact test above
is then applied to every candidate (evaluated in the rotated basis ``(â, e1, e2)`` as
``|v_i u_j - u_i v_j| <= sin(theta/2) rho_i``, the same quantity times ``rho_i``), so the result
equals the all-pairs search. The cost is the
number of candidates (~ the number of coplanar pairs) plus ``O((N + M) log N)``, in chunks of at most
``chunk_size`` candidates. The static case uses a hash grid on the unit directions with cells at
least the chord ``2 sin(theta/2)`` wide (27 neighbour cells), then the exact ``alpha <= theta`` test.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from topmos.geometry.bottomk import BottomK, Kept, priorities, slot_salt
from topmos.jit import lazy_njit

FREE, OCCUPIED, UNKNOWN = 0, 1, 2
LABEL_NAMES = ("free", "occupied", "unknown")

STATIC_BASELINE = 1e-3  # m: below this the sensor is treated as static
DEGENERATE_M2 = 1e-18  # |d_i x d_j|^2 at or below this: parallel centre lines, pair skipped
PARALLEL_EPS = 1e-12  # |d_i x a| <= PARALLEL_EPS |a|: current beam along the baseline
MIN_BEAM_RANGE = 1e-6  # m: shorter "beams" carry no direction
WINDOW_SLACK = 1e-9  # rad added to every pencil-angle window (>> float64 angle rounding)
BOUND_SLACK = 1e-12  # added to sin(theta/2) when deriving the window (>> dot-product rounding)
_ARCCOS_BAND = 1e-9  # |c - cos(theta)| below which alpha is computed with arccos itself
_ANTIPARALLEL_M2 = 1e-6  # 1 - c^2 below this: |m|^2 and s_q from the cross product instead
# splitmix64 constants of the free samples' priorities in the numba pass (bottomk.mix64)
_GOLDEN, _MIX1, _MIX2 = (
    np.uint64(c) for c in (0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB)
)
_U27, _U30, _U31, _U32 = (np.uint64(c) for c in (27, 30, 31, 32))


@dataclass
class OverlapSamples:
    """K temporal overlapping samples (struct of arrays, all of length K).

    beam_index: (K,) int32, index into the current points.
    adjacent_index: (K,) int32, index into the adjacent points.
    distance: (K,) float32, ``s``: distance along the current beam (m, current frame).
    label: (K,) uint8, 0 free / 1 occupied / 2 unknown.
    confidence: (K,) float32, ``w`` in [min_confidence, 1].
    scenario: (K,) uint8, 1 or 2.
    """

    beam_index: np.ndarray
    adjacent_index: np.ndarray
    distance: np.ndarray
    label: np.ndarray
    confidence: np.ndarray
    scenario: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.beam_index)
        for f in fields(self):
            if len(getattr(self, f.name)) != k:
                raise ValueError(
                    f"OverlapSamples.{f.name} has {len(getattr(self, f.name))} rows, expected {k}"
                )

    def __len__(self) -> int:
        return len(self.beam_index)

    @staticmethod
    def empty() -> OverlapSamples:
        return OverlapSamples(
            beam_index=np.zeros(0, np.int32),
            adjacent_index=np.zeros(0, np.int32),
            distance=np.zeros(0, np.float32),
            label=np.zeros(0, np.uint8),
            confidence=np.zeros(0, np.float32),
            scenario=np.zeros(0, np.uint8),
        )

    def select(self, index: np.ndarray) -> OverlapSamples:
        """The samples at ``index`` (bool mask or integer index array)."""
        return OverlapSamples(*(getattr(self, f.name)[index] for f in fields(self)))

    def positions(self, current_points: np.ndarray) -> np.ndarray:
        """(K, 3) float32 sample positions ``s d_i`` in the current frame."""
        p = np.asarray(current_points, dtype=np.float64)[self.beam_index]
        d = p / np.linalg.norm(p, axis=1, keepdims=True)
        return (d * self.distance[:, None]).astype(np.float32)

    def counts(self) -> dict[str, int]:
        """Number of samples per label name."""
        c = np.bincount(self.label, minlength=3)
        return {name: int(c[k]) for k, name in enumerate(LABEL_NAMES)}


def _check_points(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"temporal_overlap: {what} must be (N, 3), got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"temporal_overlap: {what} contain non-finite values")
    return x


def _baseline_basis(a_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (e1, e2) with e1 x e2 = a_hat."""
    helper = np.eye(3)[int(np.argmin(np.abs(a_hat)))]
    e1 = np.cross(helper, a_hat)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a_hat, e1)
    return e1, e2


class _Labeller:
    """Applies the common filters and the occupancy measurement to samples."""

    def __init__(self, lambda_occ: float, max_range: float, min_confidence: float):
        self.lam, self.rmax, self.wmin = lambda_occ, max_range, min_confidence

    def __call__(
        self, s: np.ndarray, u: np.ndarray, r_j: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keep mask, label uint8, confidence w) of samples at s (current) / u (adjacent)."""
        excess = u - r_j
        w = np.ones(len(u))
        behind = np.flatnonzero(excess > 0.0)  # exp only where needed: most samples are free
        w[behind] = np.exp(-excess[behind])
        keep = (s >= 0.0) & (s <= self.rmax) & (u >= 0.0) & (u <= self.rmax) & (w >= self.wmin)
        # free if u < r_j, else occupied if w >= lambda_occ, else unknown
        label = (excess >= 0.0).astype(np.uint8) * (1 + (w < self.lam)).astype(np.uint8)
        return keep, label, w


def temporal_overlap(
    current_points: np.ndarray,
    adjacent_points: np.ndarray,
    adjacent_origin: np.ndarray,
    beam_divergence: float,
    lambda_occ: float = 0.9,
    max_range: float = 100.0,
    min_confidence: float = 0.1,
    chunk_size: int = 1 << 20,
    sort: bool = True,
    normal: str = "unit",
) -> OverlapSamples:
    """Temporal overlapping samples of one current scan against one adjacent scan.

    current_points: (N, 3), current sensor frame (origin 0).
    adjacent_points: (M, 3), adjacent scan's points transformed into the current sensor frame.
    adjacent_origin: (3,), the adjacent sensor's position in the current sensor frame.
    beam_divergence: ``theta`` in rad (0 < theta < pi/2).
    chunk_size: candidate pairs processed at once (bounds the memory; not the result).
    sort: sort the output (the default, and the documented order). ``False`` skips the sort
        (a deterministic but unspecified order), for callers that subsample first.
    normal: ``"unit"`` (``n_i`` normalised) or ``"unnormalised"`` (the paper's literal formula).

    Returns the samples (see the module docstring for every convention), sorted by
    (beam_index, adjacent_index, distance).
    """
    b, theta = _prepare(current_points, adjacent_points, adjacent_origin, beam_divergence)
    _check_normal(normal)
    if not 0.0 < lambda_occ <= 1.0 or not 0.0 < min_confidence <= 1.0:
        raise ValueError(
            f"temporal_overlap: lambda_occ ({lambda_occ}) and min_confidence ({min_confidence}) "
            "must be in (0, 1]"
        )
    if not max_range > 0:
        raise ValueError(f"temporal_overlap: max_range must be > 0, got {max_range}")
    if chunk_size < 1:
        raise ValueError(f"temporal_overlap: chunk_size must be >= 1, got {chunk_size}")

    if b is None:
        return OverlapSamples.empty()
    labeller = _Labeller(lambda_occ, max_range, min_confidence)
    if np.linalg.norm(b.a) < STATIC_BASELINE:
        parts = _static_samples(b, theta, labeller, chunk_size)
    else:
        parts = _moving_samples(b, theta, labeller, chunk_size, normal=normal)
    return _assemble(parts, len(np.asarray(adjacent_points)), sort)


def coplanar_pairs(
    current_points: np.ndarray,
    adjacent_points: np.ndarray,
    adjacent_origin: np.ndarray,
    beam_divergence: float,
    chunk_size: int = 1 << 20,
    sort: bool = True,
    normal: str = "unit",
) -> tuple[np.ndarray, np.ndarray]:
    """The beam pairs that :func:`temporal_overlap` samples, before any sample filter.

    Moving sensor: coplanar pairs (``|n_i . d_j| <= sin(theta/2)``, all scenarios, including
    pairs later skipped as parallel); static sensor: pairs with ``alpha <= theta``.
    Returns (beam_index, adjacent_index) int64 arrays of equal length, sorted by
    (beam_index, adjacent_index) (unless ``sort=False``). Same inputs as :func:`temporal_overlap`.
    """
    b, theta = _prepare(current_points, adjacent_points, adjacent_origin, beam_divergence)
    _check_normal(normal)
    if b is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    labeller = _Labeller(0.9, 1.0, 0.1)  # unused for pairs
    if np.linalg.norm(b.a) < STATIC_BASELINE:
        parts = _static_samples(b, theta, labeller, chunk_size, pairs_only=True)
    else:
        parts = _moving_samples(b, theta, labeller, chunk_size, pairs_only=True, normal=normal)
    if not parts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i = np.concatenate([p[0] for p in parts]).astype(np.int64)
    j = np.concatenate([p[1] for p in parts]).astype(np.int64)
    if not sort:
        return i, j
    order = np.argsort(i * max(len(np.asarray(adjacent_points)), 1) + j)
    return i[order], j[order]


def selected_overlap(
    current_points: np.ndarray,
    adjacent: list[tuple[np.ndarray, np.ndarray]],
    beam_divergence: float,
    caps: tuple[int | None, int | None, int | None],
    salt: int,
    lambda_occ: float = 0.9,
    max_range: float = 100.0,
    min_confidence: float = 0.1,
    chunk_size: int = 1 << 20,
    normal: str = "unit",
) -> BottomK:
    """The overlap samples of one current scan against several adjacent scans, each class
    reduced on the fly to its samples of lowest priority (:mod:`topmos.geometry.bottomk`).

    adjacent: ``(points (M, 3), origin (3,))`` per slot, in the current frame (as
    :func:`temporal_overlap`). caps: the most free / occupied / unknown samples that will be
    taken (``None``: all). salt: the priorities' salt (:func:`~topmos.geometry.bottomk.keyframe_salt`).
    Returns the :class:`~topmos.geometry.bottomk.BottomK`: ``seen`` holds the class counts of
    every sample (those of :func:`temporal_overlap` over all slots), ``take(cls, k)`` the ``k``
    of lowest priority, whose values are those :func:`temporal_overlap` gives (same arithmetic).
    Free scenario-1 samples, the bulk of them, are never all held: the numba pass compares
    their priorities with the sampler's threshold.
    """
    _check_normal(normal)
    if not 0.0 < lambda_occ <= 1.0 or not 0.0 < min_confidence <= 1.0 or not max_range > 0:
        raise ValueError(
            f"selected_overlap: lambda_occ ({lambda_occ}) and min_confidence ({min_confidence}) "
            f"must be in (0, 1], max_range ({max_range}) > 0"
        )
    if chunk_size < 1:
        raise ValueError(f"selected_overlap: chunk_size must be >= 1, got {chunk_size}")
    sampler = BottomK(caps)
    labeller = _Labeller(lambda_occ, max_range, min_confidence)
    for slot, (points, origin) in enumerate(adjacent):
        b, theta = _prepare(current_points, points, origin, beam_divergence)
        if b is None:
            continue
        select = _Selection(sampler, salt, slot)
        if np.linalg.norm(b.a) < STATIC_BASELINE:
            select.offer(_static_samples(b, theta, labeller, chunk_size))
        else:
            _moving_samples(b, theta, labeller, chunk_size, normal=normal, select=select)
    return sampler


def _prepare(
    current_points: np.ndarray,
    adjacent_points: np.ndarray,
    adjacent_origin: np.ndarray,
    beam_divergence: float,
) -> tuple[_Beams | None, float]:
    """Validated inputs as beams (None when either scan has no beam) and theta."""
    cur = _check_points(current_points, "current_points")
    adj = _check_points(adjacent_points, "adjacent_points")
    a = np.asarray(adjacent_origin, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"temporal_overlap: adjacent_origin must be 3 finite numbers, got {a}")
    theta = float(beam_divergence)
    if not 0.0 < theta < np.pi / 2:
        raise ValueError(f"temporal_overlap: beam_divergence must be in (0, pi/2) rad, got {theta}")
    r_i = np.linalg.norm(cur, axis=1)
    rel = adj - a
    r_j = np.linalg.norm(rel, axis=1)
    cur_ok = np.flatnonzero(r_i >= MIN_BEAM_RANGE)
    adj_ok = np.flatnonzero(r_j >= MIN_BEAM_RANGE)
    if len(cur_ok) == 0 or len(adj_ok) == 0:
        return None, theta
    d_i = cur[cur_ok] / r_i[cur_ok, None]
    d_j = rel[adj_ok] / r_j[adj_ok, None]
    return _Beams(d_i, r_i[cur_ok], cur_ok, d_j, r_j[adj_ok], adj[adj_ok], adj_ok, a), theta


@dataclass
class _Beams:
    d_i: np.ndarray  # (N', 3) current directions
    r_i: np.ndarray  # (N',)
    idx_i: np.ndarray  # (N',) original current indices
    d_j: np.ndarray  # (M', 3) adjacent directions
    r_j: np.ndarray  # (M',)
    p_j: np.ndarray  # (M', 3) adjacent hits (current frame)
    idx_j: np.ndarray  # (M',) original adjacent indices
    a: np.ndarray  # (3,)


# One part = (beam_index, adjacent_index, rank within the pair, s, label, w, scenario).
_Part = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]


def _assemble(parts: list[_Part], n_adjacent: int, sort: bool) -> OverlapSamples:
    parts = [p for p in parts if len(p[0])]
    if not parts:
        return OverlapSamples.empty()
    bi = np.concatenate([p[0] for p in parts]).astype(np.int32)
    aj = np.concatenate([p[1] for p in parts]).astype(np.int32)
    out = OverlapSamples(
        beam_index=bi,
        adjacent_index=aj,
        distance=np.concatenate([p[3] for p in parts]).astype(np.float32),
        label=np.concatenate([p[4] for p in parts]),
        confidence=np.concatenate([p[5] for p in parts]).astype(np.float32),
        scenario=np.concatenate([np.full(len(p[0]), p[6], np.uint8) for p in parts]),
    )
    if not sort:
        return out
    # Unique key per sample: (beam, adjacent, rank of its distance within the pair).
    rank = np.concatenate([p[2] for p in parts])
    key = (bi.astype(np.int64) * n_adjacent + aj) * 8 + rank
    return out.select(np.argsort(key))


def _expand(lo: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges [lo_k, lo_k + counts_k): (owner k, position) of every element."""
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts)), counts)
    start = np.cumsum(counts) - counts
    pos = np.arange(total) + np.repeat(lo - start, counts)
    return owner, pos


def _chunks(counts: np.ndarray, chunk_size: int) -> list[tuple[int, int]]:
    """Split consecutive owners so that each chunk has about chunk_size candidates at most."""
    cum = np.cumsum(counts)
    bounds = [0]
    while bounds[-1] < len(counts):
        base = cum[bounds[-1] - 1] if bounds[-1] > 0 else 0
        nxt = int(np.searchsorted(cum, base + chunk_size, side="right"))
        bounds.append(max(nxt, bounds[-1] + 1))
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def _scenario2_samples(
    b: _Beams,
    i2: np.ndarray,
    j2: np.ndarray,
    c2: np.ndarray,
    theta: float,
    labeller: _Labeller,
    static: bool,
) -> list[_Part]:
    """Samples of scenario-2 pairs (i2, j2) (indices into b's arrays) with c2 = d_i . d_j."""
    parts: list[_Part] = []
    if len(i2) == 0:
        return parts
    a = b.a
    A_j = b.d_j @ a
    di, dj = b.d_i[i2], b.d_j[j2]
    s1 = b.r_i[i2]
    s2 = np.einsum("kc,kc->k", b.p_j[j2], di)
    if static:
        cand = np.stack([s1, s2, 0.5 * (s1 + s2)], axis=1)
    else:
        m = np.cross(di, dj)
        m2 = np.einsum("kc,kc->k", m, m)
        ok = m2 > DEGENERATE_M2
        i2, j2, c2, di, dj, s1, s2, m, m2 = (x[ok] for x in (i2, j2, c2, di, dj, s1, s2, m, m2))
        s_q = np.einsum("kc,kc->k", np.cross(a, dj), m) / m2
        alpha = np.arctan2(np.sqrt(m2), c2)  # = arccos(c), but accurate when tiny
        S, T = np.sin(alpha / 2.0), np.tan(theta / 2.0)
        dist_qa = np.linalg.norm(s_q[:, None] * di - a, axis=1)
        b_i = (s_q * (S + T) - dist_qa * T) / (S + 2.0 * T)
        cand = np.stack([s1, s2, 0.5 * (s1 + s2), 0.5 * (s1 + s_q), 0.5 * (s2 + s_q)], axis=1)
        inside = (cand >= b_i[:, None]) & (cand <= s_q[:, None])
        cand = np.where(inside, cand, np.nan)
    cand = np.sort(cand, axis=1)  # NaN last: the rank is the distance order within the pair
    rows, cols = np.nonzero(~np.isnan(cand))
    s = cand[rows, cols]
    i2r, j2r = i2[rows], j2[rows]
    u = s * c2[rows] - A_j[j2r]
    keep, label, w = labeller(s, u, b.r_j[j2r])
    # rank: the sample's place in distance order among the pair's samples that are kept
    kept = np.zeros(cand.shape, np.int8)
    kept[rows[keep], cols[keep]] = 1
    rank = np.cumsum(kept, axis=1, dtype=np.int8)[rows[keep], cols[keep]] - 1
    parts.append(
        (
            b.idx_i[i2r[keep]],
            b.idx_j[j2r[keep]],
            rank.astype(np.int8),
            s[keep],
            label[keep],
            w[keep],
            2,
        )
    )
    return parts


def _check_normal(normal: str) -> None:
    if normal not in ("unit", "unnormalised"):
        raise ValueError(
            f"temporal_overlap: normal must be 'unit' or 'unnormalised', got {normal!r}"
        )


def _unnormalised_groups(
    b: _Beams,
    theta: float,
    labeller: _Labeller,
    chunk_size: int,
    pairs_only: bool,
    select: _Selection | None = None,
) -> list[_Part]:
    """The literal normal ``d_i x a/|a|`` (length ``rho_i``): the pencil window widens by
    ``1/rho_i``, so current beams with ``rho_i`` in ``(2^-(g+1), 2^-g]`` are searched together
    with the group's floor in the window (candidates stay within ~2x the pairs)."""
    rho = np.linalg.norm(np.cross(b.d_i, b.a / np.linalg.norm(b.a)), axis=1)
    level = np.floor(-np.log2(np.maximum(rho, 1e-300)))
    parts: list[_Part] = []
    for g in np.unique(level):
        sel = np.flatnonzero(level == g)
        sub = _Beams(b.d_i[sel], b.r_i[sel], b.idx_i[sel], b.d_j, b.r_j, b.p_j, b.idx_j, b.a)
        floor = 0.5 ** (g + 1) * (1.0 - 1e-9)  # below every rho of the group, with slack
        parts += _moving_samples(
            sub, theta, labeller, chunk_size, pairs_only, "unnormalised", floor, select
        )
    return parts


def _moving_samples(
    b: _Beams,
    theta: float,
    labeller: _Labeller,
    chunk_size: int,
    pairs_only: bool = False,
    normal: str = "unit",
    rho_floor: float | None = None,
    select: _Selection | None = None,
) -> list[_Part]:
    """The samples (parts) of a moving sensor's scan pair; ``select``: offered to its sampler
    chunk by chunk instead (nothing returned)."""
    if normal == "unnormalised" and rho_floor is None:
        return _unnormalised_groups(b, theta, labeller, chunk_size, pairs_only, select)
    a = b.a
    a_norm = float(np.linalg.norm(a))
    a_hat = a / a_norm
    e1, e2 = _baseline_basis(a_hat)
    sin_half = np.sin(theta / 2.0)

    # Directions in the orthonormal basis (a_hat, e1, e2): d = al a_hat + u e1 + v e2. Then
    # d x a = |a| (v e1 - u e2), so n_i = (v_i, -u_i) / rho_i in (e1, e2), rho = |d x a_hat|,
    # and n_i . d_j = (v_i x_j - u_i y_j) / rho_i with (x_j, y_j) = (u_j, v_j).
    al_i, u_i, v_i = b.d_i @ a_hat, b.d_i @ e1, b.d_i @ e2
    rho_i = np.hypot(u_i, v_i)
    has_plane = np.flatnonzero(rho_i > PARALLEL_EPS)  # |d_i x a| > PARALLEL_EPS |a|
    if len(has_plane) == 0:
        return []
    psi_i = np.mod(np.arctan2(-u_i[has_plane], v_i[has_plane]), np.pi)  # pencil angle of n_i
    order = np.argsort(psi_i)
    cur_sorted = has_plane[order]  # index into b's current arrays, in pencil order
    N = len(order)
    psi_ext = np.concatenate([psi_i[order] - np.pi, psi_i[order], psi_i[order] + np.pi])

    # Adjacent beams: pencil angle of their plane and the (conservative) window half-width.
    al_j, x_j, y_j = b.d_j @ a_hat, b.d_j @ e1, b.d_j @ e2
    rho_j = np.hypot(x_j, y_j)
    psi_j = np.mod(np.arctan2(y_j, x_j) - np.pi / 2.0, np.pi)
    if select is not None:
        # adjacent beams in pencil order: consecutive windows overlap and stay in cache. Only
        # when selecting, whose result does not depend on the order the samples are found in.
        by = np.argsort(psi_j, kind="stable")
        al_j, x_j, y_j, rho_j, psi_j = (v[by] for v in (al_j, x_j, y_j, rho_j, psi_j))
        b = _Beams(b.d_i, b.r_i, b.idx_i, b.d_j[by], b.r_j[by], b.p_j[by], b.idx_j[by], b.a)
    with np.errstate(divide="ignore"):
        # unnormalised normal: |n_i . d_j| = rho_i rho_j |sin|, rho_i >= rho_floor in the group
        ratio = np.minimum(1.0, (sin_half + BOUND_SLACK) / (rho_j * (rho_floor or 1.0)))
    half = np.arcsin(ratio) + WINDOW_SLACK
    full = half >= np.pi / 2.0
    lo = np.searchsorted(psi_ext, psi_j - half, side="left")
    hi = np.searchsorted(psi_ext, psi_j + half, side="right")
    lo[full], hi[full] = N, 2 * N  # every current beam is a candidate
    counts = hi - lo

    # Per-beam quantities as contiguous 1-D arrays (fast takes); current ones in pencil order,
    # tiled three times to match psi_ext.
    cur_ext = np.tile(cur_sorted, 3)
    # |n_i . d_j| <= sin(theta/2), times rho_i for the unit normal; the literal one has |n_i| = rho_i
    tol_i = sin_half * rho_i[cur_sorted] if normal == "unit" else np.full(N, sin_half)
    # one row per extended current beam (u, v, tolerance, al): a candidate reads one cache line
    cur = np.tile(np.stack([u_i[cur_sorted], v_i[cur_sorted], tol_i, al_i[cur_sorted]], 1), (3, 1))
    cos_t = np.cos(theta)
    rmax = labeller.rmax
    w_cut = -np.log(labeller.wmin) + 1e-9  # w >= wmin <=> u - r_j <= -ln(wmin), with slack

    chunks = _chunks(counts, chunk_size)
    cap = max(int(counts[j0:j1].sum()) for j0, j1 in chunks)
    bufs = _ChunkBuffers(cap, free=select is not None)
    d_i, d_j = np.ascontiguousarray(b.d_i), np.ascontiguousarray(b.d_j)
    idx_j = np.ascontiguousarray(b.idx_j, np.int64)
    # the current row index of each extended beam, shifted into the priority key's high half
    key_e = (
        b.idx_i[cur_ext].astype(np.uint64) << np.uint64(32) if select else np.zeros(1, np.uint64)
    )
    salt0 = np.uint64(0) if select is None else select.salt0
    parts: list[_Part] = []
    for j0, j1 in chunks:
        free_thr = np.uint64(0) if select is None else select.sampler.threshold[FREE]
        n1, n2, nf, n_free = _moving_chunk(
            lo, hi, j0, j1, x_j, y_j, al_j, b.r_j, cur, cur_ext, d_i, d_j,
            a, a_norm, cos_t, theta, rmax, w_cut, pairs_only, *bufs.arrays,
            select is not None, free_thr, salt0, key_e, idx_j, *bufs.free_arrays,
        )  # fmt: skip
        if select is not None:  # the free scenario-1 samples, counted and pre-selected
            select.sampler.count(FREE, n_free)
            fi = bufs.fi[:nf]
            select.sampler.offer(
                FREE,
                Kept(
                    bufs.fp[:nf].copy(),
                    np.full(nf, select.slot, np.uint8),
                    b.idx_i.take(fi).astype(np.int32),
                    b.idx_j.take(bufs.fj[:nf]).astype(np.int32),
                    bufs.fs[:nf].astype(np.float32),
                    np.ones(nf, np.float32),
                ),
                counted=True,
            )
        if pairs_only:
            parts.append((b.idx_i[bufs.i[:n1]], b.idx_j[bufs.j[:n1]]))  # type: ignore[arg-type]
            continue
        # scenario 1: the pre-selected candidates, exact filters and labels as before
        s1 = bufs.s[:n1]
        keep, label, w = labeller(s1, bufs.u[:n1], bufs.r[:n1])
        kk = np.flatnonzero(keep)
        parts.append(
            (
                b.idx_i.take(bufs.i.take(kk)),
                b.idx_j.take(bufs.j.take(kk)),
                np.zeros(len(kk), np.int8),
                s1.take(kk),
                label.take(kk),
                w.take(kk),
                1,
            )
        )
        # scenario 2 pairs were written from the end of the buffers: reverse to candidate order
        i2, j2, c2 = (x[n2:][::-1].copy() for x in (bufs.i, bufs.j, bufs.s))
        parts += _scenario2_samples(b, i2, j2, c2, theta, labeller, static=False)
        if select is not None:
            select.offer(parts)
            parts = []
    return parts


class _ChunkBuffers:
    """Output buffers of :func:`_moving_chunk`, reused by every chunk of one scan pair."""

    def __init__(self, cap: int, free: bool = False) -> None:
        self.i = np.empty(cap, np.int64)  # current beam (index into the _Beams arrays)
        self.j = np.empty(cap, np.int64)  # adjacent beam
        self.s = np.empty(cap)  # scenario 1: distance s; scenario 2: d_i . d_j
        self.u = np.empty(cap)  # scenario 1: distance along the adjacent beam
        self.r = np.empty(cap)  # scenario 1: r_j
        nf = cap if free else 1  # selection: free scenario-1 samples below the threshold
        self.fi, self.fj = np.empty(nf, np.int64), np.empty(nf, np.int64)
        self.fs, self.fp = np.empty(nf), np.empty(nf, np.uint64)

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.i, self.j, self.s, self.u, self.r

    @property
    def free_arrays(self) -> tuple[np.ndarray, ...]:
        return self.fi, self.fj, self.fs, self.fp


@dataclass
class _Selection:
    """Where the samples of one adjacent scan go when they are selected on the fly."""

    sampler: BottomK
    salt: int
    slot: int

    def __post_init__(self) -> None:
        self.salt0 = np.uint64(slot_salt(self.salt, self.slot, 0))

    def offer(self, parts: list[_Part]) -> None:
        """Offer finished samples (any class, scenario) to the sampler, by class."""
        for bi, aj, rank, s, label, w, _ in parts:
            if not len(bi):
                continue
            prio = priorities(self.salt, self.slot, bi, aj, rank.astype(np.uint64))
            for cls in (FREE, OCCUPIED, UNKNOWN):
                k = np.flatnonzero(label == cls)
                if len(k):
                    self.sampler.offer(
                        cls,
                        Kept(
                            prio[k],
                            np.full(len(k), self.slot, np.uint8),
                            bi[k].astype(np.int32),
                            aj[k].astype(np.int32),
                            s[k].astype(np.float32),
                            w[k].astype(np.float32),
                        ),
                    )


@lazy_njit(cache=True, nogil=True, error_model="numpy")
def _moving_chunk(
    lo, hi, j0, j1, x_j, y_j, al_j, r_j, cur, cur_ext, d_i, d_j,
    a, a_norm, cos_t, theta, rmax, w_cut, pairs_only, out_i, out_j, out_s, out_u, out_r,
    select, free_thr, salt0, key_e, idx_j, out_fi, out_fj, out_fs, out_fp,
):  # fmt: skip
    """Candidates of adjacent beams ``j0 .. j1 - 1``: exact coplanarity test, then scenario 1
    arithmetic and the pre-selection (in the same floating-point operations as the formulas in
    :func:`_moving_samples`' docstring), one pass without temporaries.

    Writes the pre-selected scenario-1 samples (current beam, adjacent beam, s, u, r_j) to the
    front of the buffers and the scenario-2 pairs (current beam, adjacent beam, d_i . d_j) to the
    back, both in candidate order (the back one reversed); ``pairs_only``: the coplanar pairs to
    the front. ``select``: the scenario-1 samples that are kept and free (the exact filters and
    label of :class:`_Labeller`, which for ``u < r_j`` need no ``exp``: ``w = 1``) are counted
    and not written to the front; those whose priority (:mod:`topmos.geometry.bottomk`, from
    ``salt0``, the current rows ``key_e`` (shifted left 32 bits) and the adjacent ones ``idx_j``) is below ``free_thr`` go to the
    free buffers (current beam, adjacent beam, s, priority).
    Returns (number at the front, first index used at the back, number in the free buffers,
    free samples counted).
    """
    n1 = 0
    n2 = out_i.shape[0]
    nf = 0
    n_free = 0
    for j in range(j0, j1):
        gx, gy, ga, rj = x_j[j], y_j[j], al_j[j], r_j[j]
        aj = a_norm * ga  # a . d_j
        kj = np.uint64(idx_j[j])
        for pos in range(lo[j], hi[j]):
            ui, vi = cur[pos, 0], cur[pos, 1]
            if not abs(vi * gx - ui * gy) <= cur[pos, 2]:  # the exact test, every candidate
                continue
            ci = cur_ext[pos]
            if pairs_only:
                out_i[n1], out_j[n1] = ci, j
                n1 += 1
                continue
            ai = cur[pos, 3]
            c = ai * ga + ui * gx + vi * gy  # d_i . d_j
            sc1 = c < cos_t  # alpha > theta, with arccos itself near the boundary
            if abs(c - cos_t) < _ARCCOS_BAND:
                sc1 = np.arccos(min(max(c, -1.0), 1.0)) > theta
            if not sc1:
                n2 -= 1
                out_i[n2], out_j[n2], out_s[n2] = ci, j, c
                continue
            # (a x d_j).(d_i x d_j) = a.d_i - (a.d_j)(d_i.d_j) and |m|^2 = 1 - c^2, well
            # conditioned since alpha > theta
            m2 = 1.0 - c * c
            s = (a_norm * ai - aj * c) / m2
            u = s * c - aj
            # cheap, conservative pre-selection (most coplanar pairs cross behind one of the
            # sensors); the labeller applies the exact filters again. Nearly antiparallel pairs
            # always go on: their s is recomputed from the cross products.
            anti = m2 < _ANTIPARALLEL_M2
            # without branches (about half the pairs fail, unpredictably): always written, kept
            # by advancing n1
            keep = anti | ((s >= 0.0) & (s <= rmax) & (u >= 0.0) & (u <= rmax) & (u - rj <= w_cut))
            if anti:
                m_0 = d_i[ci, 1] * d_j[j, 2] - d_i[ci, 2] * d_j[j, 1]
                m_1 = d_i[ci, 2] * d_j[j, 0] - d_i[ci, 0] * d_j[j, 2]
                m_2 = d_i[ci, 0] * d_j[j, 1] - d_i[ci, 1] * d_j[j, 0]
                q_0 = a[1] * d_j[j, 2] - a[2] * d_j[j, 1]  # a x d_j
                q_1 = a[2] * d_j[j, 0] - a[0] * d_j[j, 2]
                q_2 = a[0] * d_j[j, 1] - a[1] * d_j[j, 0]
                m2a = (m_0 * m_0 + m_2 * m_2) + m_1 * m_1  # numpy einsum's summation order
                s = ((q_0 * m_0 + q_2 * m_2) + q_1 * m_1) / m2a
                if m2a <= DEGENERATE_M2:
                    s = np.nan  # parallel centre lines: skipped
                u = s * c - aj
            if not select:
                out_i[n1], out_j[n1], out_s[n1], out_u[n1], out_r[n1] = ci, j, s, u, rj
                n1 += keep
                continue
            # selection: the kept free samples (most of what is kept) are counted, and written
            # only when their priority is below the threshold (rare once it has fallen); the
            # other kept ones (a few per cent of the pairs) go to the front. No unpredictable
            # branch and no store for the pairs that are not kept.
            isfree = keep & (s >= 0.0) & (s <= rmax) & (u >= 0.0) & (u <= rmax) & (u - rj < 0.0)
            z = salt0 ^ (key_e[pos] | kj)
            z = z + _GOLDEN  # splitmix64, as bottomk.mix64
            z = (z ^ (z >> _U30)) * _MIX1
            z = (z ^ (z >> _U27)) * _MIX2
            z = z ^ (z >> _U31)
            n_free += isfree
            if isfree and z < free_thr:
                out_fi[nf], out_fj[nf], out_fs[nf], out_fp[nf] = ci, j, s, z
                nf += 1
            if keep and not isfree:
                out_i[n1], out_j[n1], out_s[n1], out_u[n1], out_r[n1] = ci, j, s, u, rj
                n1 += 1
    return n1, n2, nf, n_free


def _static_samples(
    b: _Beams, theta: float, labeller: _Labeller, chunk_size: int, pairs_only: bool = False
) -> list[_Part]:
    # Cells at least as wide as the largest chord 2 sin(alpha/2) of a pair (alpha <= theta plus
    # the rounding of arccos near 1), so both directions of a pair are in neighbouring cells.
    h = 2.0 * np.sin(theta / 2.0) + 1e-7
    base = int(np.ceil(2.0 / h)) + 4
    off = base // 2

    def cell(d: np.ndarray) -> np.ndarray:
        return np.floor(d / h).astype(np.int64) + off

    def key(c: np.ndarray) -> np.ndarray:
        return (c[:, 0] * base + c[:, 1]) * base + c[:, 2]

    kj = key(cell(b.d_j))
    order_j = np.argsort(kj)
    kj_sorted = kj[order_j]
    ci = cell(b.d_i)
    shifts = (
        np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    )
    qk = key((ci[:, None, :] + shifts[None]).reshape(-1, 3))  # (N*27,)
    lo = np.searchsorted(kj_sorted, qk, side="left")
    counts = np.searchsorted(kj_sorted, qk, side="right") - lo
    owner_i = np.repeat(np.arange(len(b.d_i)), len(shifts))
    parts: list[_Part] = []
    for q0, q1 in _chunks(counts, chunk_size):
        owner, pos = _expand(lo[q0:q1], counts[q0:q1])
        ii = owner_i[q0 + owner]
        jj = order_j[pos]
        di, dj = b.d_i[ii], b.d_j[jj]
        c = di[:, 0] * dj[:, 0] + di[:, 1] * dj[:, 1] + di[:, 2] * dj[:, 2]
        near = np.flatnonzero(c > np.cos(theta) - 1e-6)
        pair = near[np.arccos(np.clip(c[near], -1.0, 1.0)) <= theta]
        if pairs_only:
            parts.append((b.idx_i[ii[pair]], b.idx_j[jj[pair]]))  # type: ignore[arg-type]
            continue
        parts += _scenario2_samples(b, ii[pair], jj[pair], c[pair], theta, labeller, static=True)
    return parts
