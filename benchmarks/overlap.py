"""TOP pre-processing speed on one full-resolution keyframe with 12 adjacent scans, ONE core.

    python benchmarks/overlap.py [--preset nuscenes] [--seed 0] [--keyframe 6] [--skip-brute]

Simulates 13 keyframes (2 Hz) of the synthetic street, builds the 4D sample of keyframe 6
(6 past + 6 future adjacent scans, default crop) and prints:
* points per scan, coplanar pairs found and samples per class (before / after capping);
* seconds per keyframe of the fast path (pencil-window search; the pipeline's compute_entry and
  temporal_overlap with sorted output), run in a child process whose peak RSS is reported;
* the vectorized all-pairs approach (the authors': every current beam against every adjacent
  beam in chunks, then the samples of every coplanar pair), timed on the largest adjacent scan,
  against temporal_overlap on the same pair (best of three), with checks that both find the same
  pairs and the same samples; and the per-keyframe estimate (x12 against the pipeline's entry);
* the cache entry size at the default caps.
Targets: >= 50x faster than the all-pairs approach on the same pair (issue 15), < 5 s per
keyframe, < 2 GB, <= 4 MB/keyframe (issue 4).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from topmos.config import PreprocessConfig as PreprocessSettings  # noqa: E402
from topmos.data.overlap.compute import compute_entry  # noqa: E402
from topmos.data.overlap.format import encode_entry  # noqa: E402
from topmos.data.sample import SampleBuilder  # noqa: E402
from topmos.data.simulator import simulate_keyframes  # noqa: E402
from topmos.geometry.overlap import (  # noqa: E402
    DEGENERATE_M2,
    LABEL_NAMES,
    PARALLEL_EPS,
    coplanar_pairs,
    temporal_overlap,
)


def brute_force_pairs(
    cur: np.ndarray, adj: np.ndarray, a: np.ndarray, theta: float, rows: int = 256
):
    """All-pairs coplanarity search in chunks of current beams (N x M dot products)."""
    cur = cur.astype(np.float64)
    d_i = cur / np.linalg.norm(cur, axis=1, keepdims=True)
    rel = adj.astype(np.float64) - a
    d_j = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    n = np.cross(d_i, a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > PARALLEL_EPS * np.linalg.norm(a)
    n[ok] /= nn[ok, None]
    n[~ok] = np.nan
    s = np.sin(theta / 2)
    out_i, out_j = [], []
    dT = np.ascontiguousarray(d_j.T)
    for r0 in range(0, len(cur), rows):
        m = np.abs(n[r0 : r0 + rows] @ dT) <= s
        i, j = np.nonzero(m)
        out_i.append(i + r0)
        out_j.append(j)
    return np.concatenate(out_i), np.concatenate(out_j)


def all_pairs_samples(
    cur: np.ndarray,
    adj: np.ndarray,
    a: np.ndarray,
    theta: float,
    i: np.ndarray,
    j: np.ndarray,
    lam: float = 0.9,
    rmax: float = 100.0,
    wmin: float = 0.1,
) -> dict[str, np.ndarray]:
    """The samples of every coplanar pair (i, j), vectorized, written from the conventions
    (docs/overlap.md) the way the all-pairs approach computes them: every pair's centre-line
    crossing from the cross products, then the filters (no pre-selection)."""
    p_i, p_j = cur.astype(np.float64)[i], adj.astype(np.float64)[j]
    r_i = np.linalg.norm(p_i, axis=1)
    d_i = p_i / r_i[:, None]
    r_j = np.linalg.norm(p_j - a, axis=1)
    d_j = (p_j - a) / r_j[:, None]
    c = np.einsum("kc,kc->k", d_i, d_j)
    m = np.cross(d_i, d_j)
    m2 = np.einsum("kc,kc->k", m, m)
    ok = m2 > DEGENERATE_M2
    with np.errstate(divide="ignore", invalid="ignore"):
        s_q = np.einsum("kc,kc->k", np.cross(a, d_j), m) / m2
    wide = np.arccos(np.clip(c, -1.0, 1.0)) > theta
    sc1, k2 = np.flatnonzero(ok & wide), np.flatnonzero(ok & ~wide)  # scenario 1 / 2 pairs
    alpha = np.arctan2(np.sqrt(m2[k2]), c[k2])
    S, T = np.sin(alpha / 2.0), np.tan(theta / 2.0)
    sq2 = s_q[k2]
    b = (sq2 * (S + T) - np.linalg.norm(sq2[:, None] * d_i[k2] - a, axis=1) * T) / (S + 2.0 * T)
    s1, s2 = r_i[k2], np.einsum("kc,kc->k", p_j[k2], d_i[k2])
    rows, dist, scen = [sc1], [s_q[sc1]], [np.ones(len(sc1), np.uint8)]
    for x in (s1, s2, 0.5 * (s1 + s2), 0.5 * (s1 + sq2), 0.5 * (s2 + sq2)):
        inside = np.flatnonzero((x >= b) & (x <= sq2))
        rows.append(k2[inside])
        dist.append(x[inside])
        scen.append(np.full(len(inside), 2, np.uint8))
    k, s = np.concatenate(rows), np.concatenate(dist)
    u = np.einsum("kc,kc->k", s[:, None] * d_i[k] - a, d_j[k])
    with np.errstate(over="ignore"):
        w = np.where(u <= r_j[k], 1.0, np.exp(-(u - r_j[k])))
    keep = (s >= 0) & (s <= rmax) & (u >= 0) & (u <= rmax) & (w >= wmin)
    label = np.where(u < r_j[k], 0, np.where(w >= lam, 1, 2)).astype(np.uint8)
    return {
        "beam_index": i[k][keep],
        "adjacent_index": j[k][keep],
        "distance": s[keep].astype(np.float32),
        "label": label[keep],
        "confidence": w[keep].astype(np.float32),
        "scenario": np.concatenate(scen)[keep],
    }


def same_samples(fast, ref: dict[str, np.ndarray]) -> str:
    """Compare as sets ordered by (beam, adjacent, distance): exact indices, labels, scenarios."""
    f = {k: getattr(fast, k) for k in ref}
    fo = np.lexsort((f["distance"], f["adjacent_index"], f["beam_index"]))
    ro = np.lexsort((ref["distance"], ref["adjacent_index"], ref["beam_index"]))
    if len(fo) != len(ro):
        return f"NO ({len(fo):,} vs {len(ro):,} samples)"
    for k in ("beam_index", "adjacent_index", "label", "scenario"):
        if not np.array_equal(f[k][fo], ref[k][ro]):
            return f"NO ({k} differs)"
    dd = float(np.abs(f["distance"][fo] - ref["distance"][ro]).max(initial=0.0))
    dw = float(np.abs(f["confidence"][fo] - ref["confidence"][ro]).max(initial=0.0))
    return f"yes ({len(fo):,} samples; max |distance diff| {dd:.1e} m, |confidence diff| {dw:.1e})"


def _fast_child(sample, theta, settings, q) -> None:
    t_entry = np.inf
    for _ in range(2):  # best of two: the machine may be shared
        t0 = time.perf_counter()
        arrays, stats = compute_entry(sample, theta, settings)
        t_entry = min(t_entry, time.perf_counter() - t0)
    t0 = time.perf_counter()
    n_sorted = sum(
        len(temporal_overlap(sample.current.points, a.points, a.origin, theta))
        for a in sample.adjacent
    )
    t_sorted = time.perf_counter() - t0
    header = {"key": "bench", "sequence": sample.sequence, "index": sample.index, "stats": stats}
    size = len(encode_entry(header, arrays))
    q.put((t_entry, t_sorted, n_sorted, stats, size))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="nuscenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keyframe", type=int, default=6)
    ap.add_argument("--skip-brute", action="store_true")
    args = ap.parse_args()
    print(f"load average (1 min): {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass
    t0 = time.perf_counter()
    seq = simulate_keyframes(args.preset, args.keyframe + 7, args.seed)
    print(f"simulated {len(seq)} keyframes of {args.preset!r} in {time.perf_counter() - t0:.1f} s")
    settings = PreprocessSettings()
    theta = seq.beam_divergence
    sample = SampleBuilder(seq, n_input=1, n_past=6, n_future=6)[args.keyframe]
    cur = sample.current.points
    print(
        f"keyframe {args.keyframe}: {len(cur)} current points (cropped), "
        f"{len(sample.adjacent)} adjacent scans of {np.mean([len(a.points) for a in sample.adjacent]):.0f} "
        f"points, theta {theta} rad"
    )

    # pairs (fast search only)
    t0 = time.perf_counter()
    n_pairs = [
        len(coplanar_pairs(cur, a.points, a.origin, theta, sort=False)[0]) for a in sample.adjacent
    ]
    t_pairs = time.perf_counter() - t0
    print(f"coplanar pairs: {sum(n_pairs):,} in total ({np.mean(n_pairs):,.0f} per adjacent scan)")
    print(f"  pencil-window pair search: {t_pairs:.2f} s for all 12 adjacent scans")

    # fast path in a child process (its peak RSS is the per-worker memory)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    proc = ctx.Process(target=_fast_child, args=(sample, theta, settings, q))
    proc.start()
    t_entry, t_sorted, n_sorted, stats, size = q.get()
    proc.join()
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KiB -> GiB
    b, a_ = stats["before"], stats["after"]
    total = sum(b.values())
    print(
        f"samples: {total:,} before capping; per class (before -> stored at k_free=10, k_unknown=5):"
    )
    for n in LABEL_NAMES:
        print(f"  {n:9s} {b[n]:>11,} ({100 * b[n] / max(total, 1):5.1f} %) -> {a_[n]:>9,}")
    print("fast path, one keyframe (12 adjacent scans), one core:")
    print(f"  pipeline compute_entry (search + samples + capping): {t_entry:.2f} s")
    print(
        f"  temporal_overlap with sorted output, 12 calls:        {t_sorted:.2f} s ({n_sorted:,} samples)"
    )
    print(f"  peak memory of the worker process: {peak:.2f} GiB")
    print(
        f"  cache entry: {size / 2**20:.2f} MiB ({size / max(sum(a_.values()), 1):.2f} bytes/sample)"
    )

    if args.skip_brute:
        return
    adj0 = max(sample.adjacent, key=lambda x: len(x.points))
    t0 = time.perf_counter()
    bi, bj = brute_force_pairs(cur, adj0.points, adj0.origin, theta)
    t_bf_pairs = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = all_pairs_samples(cur, adj0.points, adj0.origin, theta, bi, bj)
    t_bf_samples = time.perf_counter() - t0
    fi, fj = coplanar_pairs(cur, adj0.points, adj0.origin, theta)
    same = np.array_equal(bi, fi) and np.array_equal(bj, fj)
    t_one_pairs = t_one_fast = np.inf
    for _ in range(3):  # best of three: the machine may be shared
        t0 = time.perf_counter()
        coplanar_pairs(cur, adj0.points, adj0.origin, theta, sort=False)
        t_one_pairs = min(t_one_pairs, time.perf_counter() - t0)
        t0 = time.perf_counter()
        fast = temporal_overlap(cur, adj0.points, adj0.origin, theta, sort=False)
        t_one_fast = min(t_one_fast, time.perf_counter() - t0)
    t_bf = t_bf_pairs + t_bf_samples
    print(f"all-pairs approach, one adjacent scan ({len(cur)} x {len(adj0.points)} beam pairs):")
    print(
        f"  search {t_bf_pairs:.2f} s vs pencil window {t_one_pairs:.3f} s "
        f"({t_bf_pairs / max(t_one_pairs, 1e-9):.0f}x); same pairs: {same} ({len(bi):,})"
    )
    print(
        f"  search + samples of every coplanar pair {t_bf:.2f} s ({t_bf_samples:.2f} s samples) "
        f"vs temporal_overlap {t_one_fast:.3f} s -> {t_bf / t_one_fast:.1f}x faster on the same pair"
    )
    print(f"  same samples: {same_samples(fast, ref)}")
    print(
        f"  per keyframe (x12): all-pairs {12 * t_bf:.1f} s, fast {t_entry:.2f} s "
        f"(pipeline, 12 scans + capping) -> {12 * t_bf / t_entry:.1f}x faster"
    )


if __name__ == "__main__":
    main()
