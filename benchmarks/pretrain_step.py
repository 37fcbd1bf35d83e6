"""Seconds per pre-training step and peak memory of every method (TOP, ALSO, 4DOcc, UnO).

Same data, same batch, same encoder for all methods: one simulated street (``--preset``,
``--keyframes``) written to a temporary KITTI-layout folder, TOP's overlap cache pre-processed
once, and for every method the run config of ``--profile`` with identical data/model/batch
overrides (every method builds the same 4D samples; each uses what it needs). Only the method's
targets and decoder differ.

Each method runs in its own subprocess so that its peak memory is its own: ``ru_maxrss`` of the
process on CPU (reported as the peak resident set and its growth over the process before the
model was built), ``torch.cuda.max_memory_allocated`` on CUDA. Protocol: the batch's targets are
built once (timed per sample: sample building + augmentation + ``make_targets``), then one
warm-up step and ``--steps`` timed steps of encoder + task loss + backward + AdamW on that batch;
the median is reported ("step s"). "task s" is the method's own part alone: its decoder, loss
and backward on fixed encoder features (the encoder's cost is common to all methods).
``--precisions`` runs each method under several Lightning precision settings, each in its own
process: the forward (and the task part's forward) under autocast, as ``MixedPrecision`` does.

    python benchmarks/pretrain_step.py                       # CPU, cpu-small profile, batch 2
    python benchmarks/pretrain_step.py --device cuda --profile paper --batch 2
    python benchmarks/pretrain_step.py --methods occ4d --set pretext.cell=0.1   # 4DOcc at 0.1 m
    python benchmarks/pretrain_step.py --methods top --threads 1 --precisions 32-true,bf16-mixed
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from itertools import product
from pathlib import Path
from typing import Any

from allocator_option import (
    add_allocators_argument,
    allocator_env,
    applied_allocator,
    parse_allocators,
)
from precision_option import add_precisions_argument, forward_context, parse_precisions

METHODS = ("top", "also", "occ4d", "uno")


def _to(x: Any, device: Any) -> Any:
    import torch

    if isinstance(x, torch.Tensor):
        return x.to(device)
    if isinstance(x, dict):
        return {k: _to(v, device) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(_to(v, device) for v in x)
    return x


def run_one(args: argparse.Namespace) -> dict[str, Any]:
    """Benchmark ``args.one`` in this process; returns the figures."""
    import torch

    allocator = applied_allocator()
    torch.set_num_threads(args.threads)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    from topmos.config import build
    from topmos.data.overlap.cache import OverlapCache
    from topmos.data.registry import open_dataset
    from topmos.training.datamodule import PretrainCollate, PretrainDataset
    from topmos.training.module import PretrainModule

    method = args.one
    cfg = build("pretrain", args.profile, overrides=[*common_sets(args), ("method", method)])
    dev = torch.device(args.device)
    torch.manual_seed(0)
    module = PretrainModule(cfg).to(dev)
    seqs = open_dataset(args.data).sequences(None)
    cache = OverlapCache(args.cache) if module.task.needs_overlap_cache else None
    ds = PretrainDataset(seqs, module.task, cfg.data, cfg.augment.build(), seed=0, cache=cache)
    n = min(args.batch, len(ds))
    t0 = time.perf_counter()
    items = [ds[(i, 0)] for i in range(n)]
    data_s = (time.perf_counter() - t0) / n
    batch = _to(PretrainCollate(module.task)(items), dev)
    opt = torch.optim.AdamW(module.parameters(), lr=1e-4)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    times, losses = [], []
    for k in range(args.steps + 1):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t = time.perf_counter()
        with forward_context(args.precision_one, dev.type):
            loss, _ = module(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        if k > 0:  # the first step is warm-up (allocator, lazy imports)
            times.append(time.perf_counter() - t)
        losses.append(float(loss.detach()))
    # the method's own part: decoder + loss + backward on fixed encoder features (the current
    # points' or, for the dense baselines, the voxels of every time slice)
    with torch.no_grad():
        feats = module.task_features(batch)
    task_times = []
    for k in range(args.steps + 1):
        if isinstance(feats, torch.Tensor):
            f = feats.clone().requires_grad_(True)
        else:
            f = feats.with_features(feats.features.clone().requires_grad_(True))
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t = time.perf_counter()
        with forward_context(args.precision_one, dev.type):
            tl, _ = module.task.loss(f, batch["targets"])
        tl.backward()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        if k > 0:
            task_times.append(time.perf_counter() - t)
    out = {
        "allocator": allocator,
        "precision": args.precision_one,
        "method": method,
        "batch": n,
        "points": int(batch["points"].shape[0]),
        "params_M": sum(p.numel() for p in module.parameters()) / 1e6,
        "decoder_params_M": sum(p.numel() for p in module.task.parameters()) / 1e6,
        "data_s_per_sample": data_s,
        "step_s": statistics.median(times),
        "task_s": statistics.median(task_times),
        "loss_first": losses[0],
        "loss_last": losses[-1],
    }
    if dev.type == "cuda":
        out["peak_MB"] = torch.cuda.max_memory_allocated(dev) / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out["peak_MB"] = peak
        out["growth_MB"] = peak - rss0
    return out


def common_sets(args: argparse.Namespace) -> list[str]:
    """Overrides every method gets: the same samples, encoder and batch."""
    sets = [
        f"data.n_input={args.n_input}",
        f"data.n_past={args.n_adjacent}",
        f"data.n_future={args.n_adjacent}",
        "data.max_samples=null",
        f"model.engine={args.engine}",
        f"train.batch_size={args.batch}",
    ]
    return sets + list(args.set)


def prepare(args: argparse.Namespace, tmp: Path) -> tuple[Path, Path]:
    """Simulate the street, write it (KITTI layout) and pre-process TOP's overlap cache."""
    import numpy as np

    from topmos.config import PAPER_CROP
    from topmos.config import PreprocessConfig as PreprocessSettings
    from topmos.data.overlap.preprocess import preprocess
    from topmos.data.registry import open_dataset
    from topmos.data.scan import InMemorySequence
    from topmos.data.simulator import simulate_keyframes
    from topmos.data.writers.kitti import write_kitti_sequence

    root, cache = tmp / "data", tmp / "cache"
    seq = simulate_keyframes(args.preset, args.keyframes, seed=0)
    if args.thin > 1:  # keep every k-th point of every scan (smaller, faster runs)
        seq = InMemorySequence(
            [s.select(np.arange(len(s)) % args.thin == 0) for s in seq.scans], name=seq.name
        )
    write_kitti_sequence(seq, root, 0)
    settings = PreprocessSettings(
        n_past=args.n_adjacent,
        n_future=args.n_adjacent,
        n_input=args.n_input,
        crop=PAPER_CROP,
        min_range=0.0,
        ego_box="auto",  # as the pretrain profiles: the dataset's ego box
    )
    preprocess(open_dataset(root).sequences(None), cache, settings, progress=False)
    return root, cache


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--profile", default="cpu-small", choices=("paper", "cpu-small"))
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--engine", default="auto", choices=("auto", "spconv", "torch"))
    p.add_argument("--amp", action="store_true", help="shorthand for --precisions 16-mixed")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--preset", default="nuscenes-small")
    p.add_argument("--keyframes", type=int, default=8)
    p.add_argument("--thin", type=int, default=1, help="keep every k-th point of each scan")
    p.add_argument("--n-input", type=int, default=2)
    p.add_argument("--n-adjacent", type=int, default=2, help="past and future adjacent scans")
    p.add_argument("--set", action="append", default=[], help="extra KEY=VALUE for every method")
    add_allocators_argument(p)
    add_precisions_argument(p)
    p.add_argument("--one", help=argparse.SUPPRESS)
    p.add_argument("--precision-one", default="32-true", help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--cache", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print("RESULT " + json.dumps(run_one(args)))
        return

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = set(methods) - set(METHODS)
    if unknown:
        p.error(f"unknown methods {sorted(unknown)}; choose from {', '.join(METHODS)}")
    allocators = parse_allocators(p, args.allocators)  # a bad value fails before the data is built
    precisions = ["16-mixed"] if args.amp else parse_precisions(p, args.precisions)
    with tempfile.TemporaryDirectory(prefix="topmos_bench_") as tmp:
        t0 = time.perf_counter()
        root, cache = prepare(args, Path(tmp))
        print(
            f"data: {args.preset}, {args.keyframes} keyframes, {args.n_input} input scans, "
            f"{args.n_adjacent} past/future adjacent ({time.perf_counter() - t0:.1f} s to prepare); "
            f"profile {args.profile}, batch {args.batch}, device {args.device}, "
            f"{args.threads} threads"
        )
        rows = []
        for m in methods:
            for alloc, prec in product(allocators, precisions):
                cmd = [sys.executable, __file__, "--one", m, "--data", str(root)]
                cmd += ["--cache", str(cache), "--precision-one", prec, *sys.argv[1:]]
                proc = subprocess.run(cmd, capture_output=True, text=True, env=allocator_env(alloc))
                line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
                if proc.returncode != 0 or not line:
                    print(f"{m}: FAILED (exit {proc.returncode})\n{proc.stderr[-3000:]}")
                    continue
                rows.append(json.loads(line[-1][len("RESULT ") :]))
    mem = "peak MB (growth)" if args.device == "cpu" else "peak CUDA MB"
    print(
        f"{'method':<7} {'malloc':<6} {'precision':<10} {'points':>7} {'params M':>9} {'decoder M':>9} {'data s/smp':>10} "
        f"{'step s':>8} {'task s':>8} {mem:>17} {'loss first->last':>18}"
    )
    for r in rows:
        m = f"{r['peak_MB']:.0f}" + (f" ({r['growth_MB']:.0f})" if "growth_MB" in r else "")
        print(
            f"{r['method']:<7} {r['allocator']:<6} {r['precision']:<10} {r['points']:>7} {r['params_M']:>9.3f} {r['decoder_params_M']:>9.3f} "
            f"{r['data_s_per_sample']:>10.3f} {r['step_s']:>8.3f} {r['task_s']:>8.3f} {m:>17} "
            f"{r['loss_first']:>8.4f}->{r['loss_last']:.4f}"
        )


if __name__ == "__main__":
    main()
