"""Last-epoch training metrics of two groups of runs, paired by seed: each group's values, mean
and s.d., and the paired differences (B - A) with their mean and s.d.

    python benchmarks/paired_runs.py --a runs/p32-s{seed} --b runs/bf16-s{seed} --seeds 0,1,2

``{seed}`` in a pattern is replaced by each seed; a pattern names a run folder holding Lightning's
CSV log (``csv/version_*/metrics.csv``, as ``topmos pretrain`` writes it) or such a CSV file.
Metrics default to TOP's losses and occupied IoUs.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

METRICS = (
    "train/loss_epoch",
    "train/loss_overlap_epoch",
    "train/loss_recon_epoch",
    "train/overlap/iou_occupied_epoch",
    "train/recon/iou_occupied_epoch",
)


def epoch_rows(run: Path) -> list[dict[str, str]]:
    """The rows of the run's (newest) CSV log that hold epoch-level values."""
    logs = [run] if run.is_file() else sorted(run.glob("csv/version_*/metrics.csv"))
    if not logs:
        sys.exit(f"{run}: no csv/version_*/metrics.csv (not a finished topmos run folder?)")
    with logs[-1].open() as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("train/loss_epoch")]
    if not rows:
        sys.exit(f"{logs[-1]}: no epoch-level rows (train/loss_epoch is empty everywhere)")
    return rows


def _spread(v: list[float], sign: str = "") -> str:
    if len(v) < 2:
        return ""
    return f"mean {statistics.mean(v):{sign}.4f} s.d. {statistics.stdev(v):.4f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--a", required=True, help="run folder pattern of group A, with {seed}")
    p.add_argument("--b", required=True, help="run folder pattern of group B, with {seed}")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--metrics", default=",".join(METRICS))
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
    last = {
        (g, s): epoch_rows(Path(pattern.format(seed=s)))[-1]
        for g, pattern in (("A", args.a), ("B", args.b))
        for s in seeds
    }
    for m in metrics:
        if any(not last[k].get(m) for k in last):
            print(f"{m}: missing in some runs, skipped")
            continue
        a = [float(last["A", s][m]) for s in seeds]
        b = [float(last["B", s][m]) for s in seeds]
        d = [y - x for x, y in zip(a, b, strict=True)]
        print(m)
        print(f"  A {' '.join(f'{x:.4f}' for x in a)}  {_spread(a)}")
        print(f"  B {' '.join(f'{x:.4f}' for x in b)}  {_spread(b)}")
        print(f"  B - A {' '.join(f'{x:+.4f}' for x in d)}  {_spread(d, '+')}")
    for s in seeds:  # every epoch's loss, and the largest gap between the pair
        ca, cb = (
            [float(r["train/loss_epoch"]) for r in epoch_rows(Path(pat.format(seed=s)))]
            for pat in (args.a, args.b)
        )
        gap = max(abs(x - y) for x, y in zip(ca, cb, strict=False))
        fmt = " ".join
        print(f"seed {s}: loss per epoch A {fmt(f'{x:.4f}' for x in ca)}")
        print(f"        loss per epoch B {fmt(f'{x:.4f}' for x in cb)}  largest gap {gap:.4f}")


if __name__ == "__main__":
    main()
