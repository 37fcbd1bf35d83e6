"""Forward+backward time and peak memory of the sparse 4D UNet encoder on both engines.

Input: a synthetic 6-scan street window (generated inline): a sensor 1.73 m above the ground with
B beams (-24.8 .. +2 deg) and A azimuth steps drives 1 m per scan along a street with two 12 m
facades 18 m apart and 40 parked boxes; range 50 m, 2 cm noise; 0.1 m voxels + time index.
Two sizes: ~50k voxels (12 x 1024) and ~150k voxels (32 x 1200).

Each configuration runs in its own subprocess so the peak memory (``ru_maxrss`` on CPU,
``torch.cuda.max_memory_allocated`` on CUDA) belongs to that configuration only. Protocol: one
warm-up iteration, then the median of ``--iters`` iterations of forward + CE loss + backward;
kernel maps are rebuilt every iteration (as in training) and included.

    python benchmarks/encoder.py                       # CPU, 2 threads, both engines, both plans
    python benchmarks/encoder.py --device cuda --amp   # on a GPU
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

SIZES = {"50k": (12, 1024), "150k": (32, 1200)}


def street_window(
    beams: int, azimuths: int, scans: int = 6, seed: int = 0
) -> tuple[np.ndarray, ...]:
    """Points (M, 3) in the current frame, time index (M,) (0 = current, -k = k scans ago)."""
    rng = np.random.default_rng(seed)
    boxes_lo = np.stack(
        [rng.uniform(-40, 40, 40), rng.choice([-7.5, 5.5], 40), np.zeros(40)], axis=1
    )
    boxes_hi = boxes_lo + np.stack(
        [rng.uniform(3.5, 5, 40), np.full(40, 2.0), rng.uniform(1.4, 2, 40)], 1
    )
    elev = np.deg2rad(np.linspace(-24.8, 2.0, beams))
    azim = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    el, az = np.meshgrid(elev, azim, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(
        -1, 3
    )
    pts, times = [], []
    for k in range(scans):
        origin = np.array([-float(k), 0.0, 1.73])  # ego moves +1 m per scan
        t = np.full(dirs.shape[0], 50.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = -origin[2] / dirs[:, 2]  # ground z = 0
            t = np.where((tg > 0) & (tg < t), tg, t)
            for wall in (-9.0, 9.0):  # facades y = +-9, 12 m high
                tw = (wall - origin[1]) / dirs[:, 1]
                zw = origin[2] + tw * dirs[:, 2]
                t = np.where((tw > 0) & (tw < t) & (zw < 12.0), tw, t)
            inv = 1.0 / dirs
            t1 = (boxes_lo[None] - origin) * inv[:, None]  # (R, 40, 3) slab test
            t2 = (boxes_hi[None] - origin) * inv[:, None]
            tnear = np.nanmax(np.minimum(t1, t2), axis=2)
            tfar = np.nanmin(np.maximum(t1, t2), axis=2)
            hit = (tnear <= tfar) & (tnear > 0)
            tb = np.where(hit, tnear, np.inf).min(axis=1)
            t = np.minimum(t, tb)
        keep = t < 50.0
        p = origin + dirs[keep] * (t[keep, None] + rng.normal(0, 0.02, (int(keep.sum()), 1)))
        pts.append(p)
        times.append(np.full(p.shape[0], -k))
    return np.concatenate(pts).astype(np.float32), np.concatenate(times)


def run_one(engine: str, plan: str, size: str, iters: int, device: str, amp: bool) -> dict:
    from topmos.models.encoder import EncoderConfig, SparseUNet4D, num_parameters

    pts_np, t_np = street_window(*SIZES[size])
    dev = torch.device(device)
    pts = torch.from_numpy(pts_np).to(dev)
    t = torch.from_numpy(t_np).to(dev)
    b = torch.zeros_like(t)
    model = SparseUNet4D(EncoderConfig(engine=engine, plan=plan, out_dim=128)).to(dev).train()
    head = torch.nn.Linear(128, 3).to(dev)
    n_vox = model.voxelize(pts, t, b).num_voxels
    labels = torch.randint(0, 3, (pts.shape[0],), device=dev)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step() -> tuple[float, float]:
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(dev.type, enabled=amp):
            loss = torch.nn.functional.cross_entropy(head(model(pts, t, b)), labels)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t1 = time.perf_counter()
        loss.backward()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        model.zero_grad(set_to_none=True)
        return t1 - t0, time.perf_counter() - t1

    step()
    runs = [step() for _ in range(iters)]
    fwd = statistics.median(r[0] for r in runs)
    bwd = statistics.median(r[1] for r in runs)
    tot = statistics.median(r[0] + r[1] for r in runs)
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "engine": model.engine,
        "plan": plan,
        "size": size,
        "voxels": n_vox,
        "params": num_parameters(model),
        "fwd_s": fwd,
        "bwd_s": bwd,
        "total_s": tot,
        "peak_mb": peak,
        "rss_before_mb": rss_before,
        "threads": torch.get_num_threads(),
        "device": device,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--engines", default="spconv,torch")
    ap.add_argument("--plans", default="4dmos,paper")
    ap.add_argument("--sizes", default="50k,150k")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--amp", action="store_true", help="autocast (fp16 on CUDA, bf16 on CPU)")
    ap.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.single:
        res = run_one(args.engines, args.plans, args.sizes, args.iters, args.device, args.amp)
        print(json.dumps(res))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"encoder fwd+bwd, device={args.device}, threads={args.threads}")
    for col in ("engine", "plan", "voxels", "params", "fwd s", "bwd s", "total s", "peak MB"):
        table.add_column(col, justify="right")
    for size in args.sizes.split(","):
        for plan in args.plans.split(","):
            for engine in args.engines.split(","):
                cmd = [sys.executable, __file__, "--single", "--engines", engine, "--plans", plan]
                cmd += ["--sizes", size, "--iters", str(args.iters), "--threads", str(args.threads)]
                cmd += ["--device", args.device] + (["--amp"] if args.amp else [])
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    print(f"{engine}/{plan}/{size} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                    continue
                r = json.loads(proc.stdout.strip().splitlines()[-1])
                print(json.dumps(r), flush=True)
                table.add_row(
                    r["engine"],
                    plan,
                    str(r["voxels"]),
                    f"{r['params']:,}",
                    f"{r['fwd_s']:.2f}",
                    f"{r['bwd_s']:.2f}",
                    f"{r['total_s']:.2f}",
                    f"{r['peak_mb']:.0f}",
                )
    Console().print(table)


if __name__ == "__main__":
    main()
