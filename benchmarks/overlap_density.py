"""TOP pre-processing of a dataset's keyframes at full resolution, ONE core: time, size, shares.

    python benchmarks/overlap_density.py DATA [--kind custom] [--stride 5] [--keyframes 30,31,32]
        [--theta 0.002] [--max-samples 800000|none] [--shares] [--profile]

For each keyframe: the 4D sample (6 past + 6 future adjacent scans, the paper profile's crop and
ego box, ``--stride`` scans apart), then the cache entry as ``topmos preprocess`` computes and
encodes it, with its wall, user and system seconds, peak RSS, entry bytes and the class counts
before / after capping. ``--shares`` also computes every sample of the first keyframe
(``temporal_overlap`` per adjacent scan, nothing capped) and prints the share of current rays
with at least one sample (of any class, of each class), the class shares and samples per ray:
what the pretext sees of a dataset. One JSON line per keyframe (and one for the shares);
``--profile`` prints where the first keyframe's time went (cProfile, by own time).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import cProfile  # noqa: E402
import json  # noqa: E402
import pstats  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from topmos.config import build  # noqa: E402
from topmos.data.overlap.compute import compute_entry  # noqa: E402
from topmos.data.overlap.format import encode_entry  # noqa: E402
from topmos.data.registry import open_dataset  # noqa: E402
from topmos.data.sample import SampleBuilder, resolve_window  # noqa: E402
from topmos.geometry.overlap import LABEL_NAMES, temporal_overlap  # noqa: E402


def _shares(sample, theta: float) -> dict:
    cur = sample.current.points
    hit = np.zeros((3, len(cur)), bool)
    counts = np.zeros(3, np.int64)
    t0 = time.process_time()
    for adj in sample.adjacent:
        s = temporal_overlap(cur, adj.points, adj.origin, theta, sort=False)
        counts += np.bincount(s.label, minlength=3)
        for c in range(3):
            hit[c, s.beam_index[s.label == c]] = True
    total = max(int(counts.sum()), 1)
    return {
        "shares_of_keyframe": sample.index,
        "samples": dict(zip(LABEL_NAMES, counts.tolist(), strict=True)),
        "class_share": {n: round(counts[k] / total, 4) for k, n in enumerate(LABEL_NAMES)},
        "rays_with_a_sample": round(float(hit.any(0).mean()), 4),
        "rays_with": {n: round(float(hit[k].mean()), 4) for k, n in enumerate(LABEL_NAMES)},
        "samples_per_ray": round(total / len(cur), 1),
        "cpu_s": round(time.process_time() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--kind", default=None, help="kitti | nuscenes | custom (default: detect)")
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--keyframes", default=None, help="comma-separated (default: first three)")
    ap.add_argument("--theta", type=float, default=None, help="rad (default: the sequence's)")
    ap.add_argument("--max-samples", default=None, help="budget (default: the paper profile's)")
    ap.add_argument("--shares", action="store_true", help="also the shares of the first keyframe")
    ap.add_argument("--profile", action="store_true", help="cProfile the first keyframe's entry")
    args = ap.parse_args()

    seq = open_dataset(args.data, kind=args.kind).sequences()[0]
    over = [("window.stride", args.stride)]
    if args.max_samples is not None:
        none = args.max_samples.lower() == "none"
        over.append(("max_samples", None if none else int(args.max_samples)))
    cfg = build("preprocess", "paper", overrides=over)
    cfg = cfg.model_copy(update={"window": resolve_window(cfg.window, [seq])})
    builder = SampleBuilder.from_window(seq, cfg.window.for_targets())
    ks = cfg.window.keyframes(len(seq))
    if not ks:
        raise SystemExit(f"{args.data}: no keyframe with a full window at stride {args.stride}")
    keys = [int(k) for k in args.keyframes.split(",")] if args.keyframes else ks[:3]
    theta = args.theta or float(seq.beam_divergence)
    for k in keys:
        sample = builder[k]
        prof = cProfile.Profile() if args.profile and k == keys[0] else None
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        if prof is not None:
            prof.enable()
        arrays, stats = compute_entry(sample, theta, cfg)
        if prof is not None:
            prof.disable()
            pstats.Stats(prof).sort_stats("tottime").print_stats(8)
        data = encode_entry({"stats": stats}, arrays)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        row = {
            "keyframe": k,
            "theta": theta,
            "max_samples": getattr(cfg, "max_samples", None),  # (none before the budget)
            "n_current": stats["n_current"],
            "wall_s": round(time.perf_counter() - t0, 2),
            "user_s": round(r1.ru_utime - r0.ru_utime, 2),
            "sys_s": round(r1.ru_stime - r0.ru_stime, 2),
            "peak_rss_mib": round(r1.ru_maxrss / 1024),
            "entry_mib": round(len(data) / 2**20, 3),
            "before": stats["before"],
            "after": stats["after"],
        }
        print(json.dumps(row), flush=True)
    if args.shares:
        print(json.dumps(_shares(builder[keys[0]], theta)), flush=True)


if __name__ == "__main__":
    main()
