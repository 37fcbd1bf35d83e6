"""Fine-tuning step time, inference throughput and peak memory of the MOS and semantic networks.

Data: one simulated scene (``--preset``, default ``nuscenes-small``) of ``--keyframes`` keyframes,
written to a temporary nuScenes-layout folder and read back with the nuScenes reader (so the
semantic task has its ``nuscenes16`` lidarseg labels; needs ``topmos[nuscenes]``); each sample is
the 4D window of the fine-tuning config (``cpu-small`` profile: crop +-70 m, 0.1 m voxels, the
``--plan`` channel plan). Both tasks get the same samples and encoder; only the head and the loss
differ (MOS: one logit, BCE on the labelled current points; semseg: 16 logits, cross-entropy over
the non-ignored current points).

Protocol, per task, engine and torch thread count, each in its own subprocess (so that its peak
memory is its own: ``ru_maxrss`` of the process on CPU, with its growth over the process before
the model was built; ``torch.cuda.max_memory_allocated`` on CUDA): one warm-up step, then the
median of ``--iters`` training steps (forward, loss, backward, Adam) at batch ``--batch``, and the
median inference time of one sample (no gradient); data loading is excluded. ``--precisions``
times several Lightning precision settings (the forward under autocast, as ``MixedPrecision``).

    python benchmarks/finetune.py                          # tiny plan, CPU, both tasks
    python benchmarks/finetune.py --plan paper --device cuda --engines spconv --threads 4
    python benchmarks/finetune.py --tasks semseg
    python benchmarks/finetune.py --tasks mos --engines torch --threads 1 --precisions 32-true,bf16-mixed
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

TASKS = ("mos", "semseg")


def run_one(args: argparse.Namespace) -> dict[str, Any]:
    """Benchmark one (task, engine, threads) in this process; returns the figures."""
    import torch

    allocator = applied_allocator()
    torch.set_num_threads(args.threads_one)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    from topmos.config import build
    from topmos.data.registry import open_dataset
    from topmos.mos.dataset import MOSCollate
    from topmos.training.finetune import finetune_dataset, finetune_module, resolve_task

    task, engine = args.one, args.engine_one
    sets = [("task", task), f"model.plan={args.plan}", f"model.engine={engine}", *args.set]
    seqs = open_dataset(args.data).sequences(None)
    cfg = resolve_task(build("finetune", "cpu-small", overrides=sets), seqs)
    ds = finetune_dataset(cfg, seqs)
    last = len(ds) - 1
    dev = torch.device(args.device)
    keys = ("points", "time_index", "batch_index", "current_index", "targets")
    batch = MOSCollate()([ds[last - i] for i in range(min(args.batch, len(ds)))])
    one = MOSCollate()([ds[last]])
    for key in keys:
        batch[key], one[key] = batch[key].to(dev), one[key].to(dev)
    torch.manual_seed(0)
    module = finetune_module(cfg).to(dev)
    loss_fn = module.bce if task == "mos" else _semseg_loss
    opt = torch.optim.Adam(module.parameters(), lr=1e-3)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    steps = []
    for i in range(args.iters + 1):
        sync()
        t = time.perf_counter()
        with forward_context(args.precision_one, dev.type):
            loss = loss_fn(module(batch), batch["targets"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        if i:  # the first step is warm-up (allocator, lazy imports)
            steps.append(time.perf_counter() - t)
    module.eval()
    infer = []
    with torch.inference_mode():
        for i in range(args.iters + 1):
            sync()
            t = time.perf_counter()
            with forward_context(args.precision_one, dev.type):
                module(one)
            sync()
            if i:
                infer.append(time.perf_counter() - t)
    head = module.net.head
    out = {
        "allocator": allocator,
        "precision": args.precision_one,
        "task": task,
        "engine": module.net.encoder.engine,
        "threads": args.threads_one,
        "batch": int(len(batch["keys"])),
        "points": int(batch["points"].shape[0]),
        "head_params_k": sum(p.numel() for p in head.parameters()) / 1e3,
        "step_s": statistics.median(steps),
        "samples_per_s": 1.0 / statistics.median(infer),
    }
    if dev.type == "cuda":
        out["peak_MB"] = torch.cuda.max_memory_allocated(dev) / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out["peak_MB"] = peak
        out["growth_MB"] = peak - rss0
    return out


def _semseg_loss(logits: Any, labels: Any) -> Any:
    from topmos.models.semseg_head import semseg_loss

    return semseg_loss(logits, labels)


def prepare(args: argparse.Namespace, tmp: Path) -> Path:
    """Simulate the scene and write it in the nuScenes layout (lidarseg labels included)."""
    from topmos.data.simulator import simulate_keyframes
    from topmos.data.writers.nuscenes import write_nuscenes

    root = tmp / "nus"
    write_nuscenes([simulate_keyframes(args.preset, args.keyframes, seed=0)], root)
    return root


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--preset", default="nuscenes-small")
    p.add_argument("--keyframes", type=int, default=8)
    p.add_argument("--plan", default="tiny")
    p.add_argument("--engines", default="spconv,torch")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--set", action="append", default=[], help="extra KEY=VALUE for every run")
    add_allocators_argument(p)
    add_precisions_argument(p)
    p.add_argument("--one", help=argparse.SUPPRESS)
    p.add_argument("--precision-one", default="32-true", help=argparse.SUPPRESS)
    p.add_argument("--engine-one", help=argparse.SUPPRESS)
    p.add_argument("--threads-one", type=int, help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print("RESULT " + json.dumps(run_one(args)))
        return
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if set(tasks) - set(TASKS):
        p.error(f"unknown tasks {sorted(set(tasks) - set(TASKS))}; choose from {', '.join(TASKS)}")
    allocators = parse_allocators(p, args.allocators)
    precisions = parse_precisions(p, args.precisions)
    rows = []
    with tempfile.TemporaryDirectory(prefix="topmos_bench_ft_") as tmp:
        t0 = time.perf_counter()
        root = prepare(args, Path(tmp))
        print(
            f"data: {args.preset}, {args.keyframes} keyframes (nuScenes layout, "
            f"{time.perf_counter() - t0:.1f} s to prepare); plan {args.plan}, batch {args.batch}, "
            f"device {args.device}"
        )
        for task in tasks:
            for engine in args.engines.split(","):
                for threads, alloc, prec in product(
                    args.threads.split(","), allocators, precisions
                ):
                    cmd = [sys.executable, __file__, "--one", task, "--engine-one", engine]
                    cmd += ["--threads-one", threads, "--data", str(root)]
                    cmd += ["--precision-one", prec, *sys.argv[1:]]
                    proc = subprocess.run(
                        cmd, capture_output=True, text=True, env=allocator_env(alloc)
                    )
                    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
                    if proc.returncode != 0 or not line:
                        print(f"{task} {engine} {threads} {prec}: FAILED (exit {proc.returncode})")
                        print(proc.stderr[-3000:])
                        continue
                    rows.append(json.loads(line[-1][len("RESULT ") :]))
    mem = "peak MB (growth)" if args.device == "cpu" else "peak CUDA MB"
    print(
        f"{'task':<7} {'engine':<7} {'malloc':<6} {'precision':<10} {'threads':>7} {'points':>7} {'head k':>7} {'step s':>8} "
        f"{'infer smp/s':>11} {mem:>17}"
    )
    for r in rows:
        m = f"{r['peak_MB']:.0f}" + (f" ({r['growth_MB']:.0f})" if "growth_MB" in r else "")
        print(
            f"{r['task']:<7} {r['engine']:<7} {r['allocator']:<6} {r['precision']:<10} {r['threads']:>7} {r['points']:>7} "
            f"{r['head_params_k']:>7.1f} {r['step_s']:>8.3f} {r['samples_per_s']:>11.2f} {m:>17}"
        )


if __name__ == "__main__":
    main()
