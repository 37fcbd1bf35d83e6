"""How much the literal coplanarity normal changes the TOP pre-processing (counts, not speed).

    python benchmarks/coplanarity_normal.py [--preset nuscenes] [--seed 0] [--keyframe 6]

Simulates 13 keyframes (2 Hz) of the synthetic street, builds the 4D sample of one keyframe
(6 past + 6 future adjacent scans, default crop, the preset's ego box removed) and prints, per
normal (``unit``: topmos' default; ``unnormalised``: the paper's formula as written, the TOP
authors' code), the coplanar pairs and the overlap samples per class before capping, summed over
the 12 adjacent scans, and the ratio.
"""

from __future__ import annotations

import argparse

from topmos.config import PreprocessConfig, SampleWindow
from topmos.data.overlap.compute import compute_entry
from topmos.data.sample import SampleBuilder
from topmos.data.simulator import simulate_keyframes
from topmos.geometry.overlap import LABEL_NAMES, coplanar_pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="nuscenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keyframe", type=int, default=6)
    args = ap.parse_args()
    seq = simulate_keyframes(args.preset, 13, seed=args.seed)
    window = SampleWindow(n_input=1, ego_box="auto")
    sample = SampleBuilder.from_window(seq, window)[args.keyframe]
    theta = seq.beam_divergence
    print(
        f"{args.preset} seed {args.seed}, keyframe {args.keyframe}: {len(sample.current)} current "
        f"points, {len(sample.adjacent)} adjacent scans, theta {theta} rad"
    )
    got = {}
    for normal in ("unit", "unnormalised"):
        pairs = sum(
            len(coplanar_pairs(sample.current.points, a.points, a.origin, theta, normal=normal)[0])
            for a in sample.adjacent
        )
        cfg = PreprocessConfig(coplanarity_normal=normal, k_free=None, k_unknown=None)
        _, stats = compute_entry(sample, theta, cfg)
        got[normal] = (pairs, stats["before"])
        counts = ", ".join(f"{n} {stats['before'][n]:,}" for n in LABEL_NAMES)
        print(f"  {normal:>12}: {pairs:,} coplanar pairs; samples {counts}")
    (p0, s0), (p1, s1) = got["unit"], got["unnormalised"]
    print(
        f"  unnormalised / unit: pairs x{p1 / p0:.3f}, samples x"
        f"{sum(s1.values()) / sum(s0.values()):.3f}, occupied x{s1['occupied'] / s0['occupied']:.3f}"
    )


if __name__ == "__main__":
    main()
