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
    python benchmarks/encoder.py --compare-me          # side by side with MinkowskiEngine

``--compare-me`` reads the shared voxel file (``--voxels``, int32 (N, 5) ``[b, x, y, z, t]``), and
for every thread count, plan and repeat runs MinkowskiEngine's bench (``me_unet_bench.py`` of the
shared bench folder, in the venv that ``me_venv.sh`` builds, when it is present) and then topmos's
engines back to back on the same voxels (centres ``(xyz + 0.5) * voxel`` with time index ``-t``),
with the same protocol: loss ``mean(out^2)`` of the 128-d per-voxel output, one warm-up, median
of 3 forward + backward (topmos's timer also includes the voxelization of the centres, ME's
excludes building its coordinate map). Every process gets OMP_NUM_THREADS / OPENBLAS_NUM_THREADS /
MKL_NUM_THREADS = the thread count (ME's kernels have their own OpenMP runtime; ``--me-unpinned``
runs ME as the shared script does). ``--before-src DIR`` also runs the engines from another src
folder (before / after in one run). It prints every run with the 1-minute load average and the
ratio ME / topmos of each pair, then the medians over the repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

SIZES = {"50k": (12, 1024), "150k": (32, 1200)}
_ROOT = Path(__file__).resolve().parents[1]
# the shared bench folder beside the checkout (../shared/bench; a worktree one level deeper)
BENCH_DIR = next(
    (p for p in (_ROOT.parent / "shared/bench", _ROOT.parents[1] / "shared/bench") if p.is_dir()),
    _ROOT.parent / "shared/bench",
)
ME_PLAN = {"4dmos": "narrow", "paper": "paper"}  # topmos plan -> me_unet_bench.py plan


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


def run_shared(engine: str, plan: str, voxels_path: str, iters: int) -> dict:
    """topmos on the shared voxels with me_unet_bench.py's protocol (loss mean(out^2))."""
    from topmos.models.encoder import EncoderConfig, SparseUNet4D

    vox = np.load(voxels_path)
    if vox.ndim != 2 or vox.shape[1] != 5:
        raise SystemExit(f"{voxels_path}: expected int (N, 5) [b, x, y, z, t], got {vox.shape}")
    torch.manual_seed(0)
    model = SparseUNet4D(EncoderConfig(engine=engine, plan=plan, out_dim=128)).train()
    pts = torch.from_numpy(((vox[:, 1:4] + 0.5) * model.config.voxel_size).astype(np.float32))
    t = torch.from_numpy(-vox[:, 4].astype(np.int64))
    b = torch.from_numpy(vox[:, 0].astype(np.int64))
    n_vox = model.voxelize(pts, t, b).num_voxels
    if n_vox != len(vox):
        raise SystemExit(f"voxelization gave {n_vox} voxels for {len(vox)} input voxels")
    times = []
    for _ in range(iters + 1):
        t0 = time.perf_counter()
        # per-voxel output as ME's; voxelization (ME's is outside its timer) and maps included
        model.forward_voxels(model.voxelize(pts, t, b)).square().mean().backward()
        times.append(time.perf_counter() - t0)
        model.zero_grad(set_to_none=True)
    return {
        "engine": model.engine,
        "plan": plan,
        "voxels": n_vox,
        "total_s": statistics.median(times[1:]),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "threads": torch.get_num_threads(),
    }


def _me_python(me_venv: str | None, build: bool, bench_dir: str) -> str | None:
    """The ME venv's python (``--me-venv``, else where me_venv.sh puts it), or None; ``build``
    runs ``me_venv.sh`` first (about 5 minutes of both cores, once: it reuses a working venv)."""
    if build:
        proc = subprocess.run(
            ["bash", str(Path(bench_dir) / "me_venv.sh")], capture_output=True, text=True
        )
        if proc.returncode != 0:
            print(f"me_venv.sh failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
        elif proc.stdout.strip():
            me_venv = proc.stdout.strip().splitlines()[-1]
    cands = [Path(me_venv)] if me_venv else []
    cands.append(Path(os.environ.get("TMPDIR", "/tmp")) / "me-venv")
    for v in cands:
        py = v / "bin" / "python"
        if py.exists():
            return str(py)
    return None


OMP_ENV: dict[str, str] = {}  # extra OpenMP settings for every process (--omp-passive)


def me_env(threads: int, pinned: bool = True) -> dict[str, str]:
    """Environment of an ME run. ME's CPU kernels use their own OpenMP runtime (and OpenBLAS its
    own threads), which ``torch.set_num_threads`` in me_unet_bench.py does not reach: at
    "1 thread" ME ran on both cores (user time twice the wall time). ``pinned`` sets
    OMP_NUM_THREADS / OPENBLAS_NUM_THREADS / MKL_NUM_THREADS to ``threads``, so both engines get
    the same cores; ``pinned=False`` runs ME as the shared script does."""
    env = dict(os.environ) | OMP_ENV
    if pinned:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(threads)
    return env


def compare_me(args: argparse.Namespace) -> None:
    """ME and topmos back to back on the shared voxels; prints each pair's ratio and medians."""
    me_py = _me_python(args.me_venv, args.build_me, args.bench_dir)
    me_script = Path(args.bench_dir) / "me_unet_bench.py"
    if me_py is None:
        print("no MinkowskiEngine venv (--build-me or shared/bench/me_venv.sh): topmos only")
    engines = args.engines.split(",")
    rows: dict[tuple[int, str, str], list[float]] = {}
    for rep in range(args.repeats):
        for threads in (int(x) for x in args.threads_list.split(",")):
            for plan in args.plans.split(","):
                runs = []
                if me_py is not None:
                    cmd = [me_py, str(me_script), args.voxels, ME_PLAN[plan], str(threads)]
                    load = os.getloadavg()[0]
                    proc = subprocess.run(
                        cmd,
                        capture_output=True,
                        text=True,
                        env=me_env(threads, not args.me_unpinned),
                    )
                    m = re.search(r"median ([0-9.]+)s peak_rss ([0-9]+)MB", proc.stdout)
                    if proc.returncode != 0 or m is None:
                        print(f"ME {plan} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                    else:
                        runs.append(("ME", float(m.group(1)), float(m.group(2)), load))
                variants = [(e, e, None, "system") for e in engines]
                if args.tuned_malloc:
                    variants += [(f"{e}-tunedmalloc", e, None, "tuned") for e in engines]
                if args.before_src:
                    variants += [(f"{e}-before", e, args.before_src, "system") for e in engines]
                for name, engine, src, alloc in variants:
                    cmd = [sys.executable, __file__, "--single-shared", "--engines", engine]
                    cmd += ["--plans", plan, "--voxels", args.voxels, "--threads", str(threads)]
                    cmd += ["--iters", str(args.iters)]
                    env = me_env(threads)  # the same pinning for topmos (torch threads are set too)
                    env["TOPMOS_ALLOCATOR"] = alloc  # topmos.allocator, as the CLI
                    if src:
                        env["PYTHONPATH"] = str(Path(src).resolve())
                    load = os.getloadavg()[0]
                    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
                    if proc.returncode != 0:
                        print(f"{name}/{plan} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                        continue
                    r = json.loads(proc.stdout.strip().splitlines()[-1])
                    runs.append((name, r["total_s"], r["peak_mb"], load))
                me = next((x[1] for x in runs if x[0] == "ME"), None)
                for name, sec, mb, load in runs:
                    rows.setdefault((threads, plan, name), []).append(sec)
                    ratio = f"  ME/this {me / sec:.2f}x" if me and name != "ME" else ""
                    print(
                        f"rep {rep} threads {threads} {plan:6s} {name:14s} {sec:6.2f} s "
                        f"{mb:6.0f} MB  load {load:.2f}{ratio}",
                        flush=True,
                    )
    print("medians over repeats (ratio = median ME / median topmos engine):")
    for (threads, plan, name), secs in rows.items():
        med = statistics.median(secs)
        me = rows.get((threads, plan, "ME"))
        ratio = f"  {statistics.median(me) / med:.2f}x" if me and name != "ME" else ""
        print(f"threads {threads} {plan:6s} {name:14s} {med:6.2f} s (n={len(secs)}){ratio}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--engines", default="spconv,torch")
    ap.add_argument("--plans", default="4dmos,paper")
    ap.add_argument("--sizes", default="50k,150k")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--amp", action="store_true", help="autocast (fp16 on CUDA, bf16 on CPU)")
    ap.add_argument("--compare-me", action="store_true", help="side by side with ME (see above)")
    ap.add_argument("--voxels", default=str(BENCH_DIR / "street_voxels_107k.npy"))
    ap.add_argument("--bench-dir", default=str(BENCH_DIR), help="folder of me_unet_bench.py")
    ap.add_argument("--me-venv", default=None, help="ME venv (default: $TMPDIR/me-venv)")
    ap.add_argument("--build-me", action="store_true", help="build the ME venv (me_venv.sh) first")
    ap.add_argument(
        "--threads-list", default="2,1", help="thread counts for --compare-me (e.g. 2,1)"
    )
    ap.add_argument("--repeats", type=int, default=1, help="--compare-me rounds")
    ap.add_argument(
        "--omp-passive",
        action="store_true",
        help="--compare-me: OMP_WAIT_POLICY=PASSIVE for every process (ME and topmos)",
    )
    ap.add_argument(
        "--me-unpinned",
        action="store_true",
        help="run ME without OMP/OPENBLAS_NUM_THREADS (as the shared script; see me_env)",
    )
    ap.add_argument(
        "--before-src",
        default=None,
        help="--compare-me: also run the engines from this src folder (e.g. a checkout of main)",
    )
    ap.add_argument(
        "--tuned-malloc",
        action="store_true",
        help="--compare-me: also run the engines with TOPMOS_ALLOCATOR=tuned (topmos.allocator)",
    )
    ap.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--single-shared", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.single or args.single_shared:
        from topmos.allocator import tune_cpu_allocator

        tune_cpu_allocator()  # what the CLI's processes do (only with TOPMOS_ALLOCATOR=tuned)
    if args.compare_me:
        if args.omp_passive:
            OMP_ENV["OMP_WAIT_POLICY"] = "PASSIVE"
        compare_me(args)
        return
    if args.single_shared:
        print(json.dumps(run_shared(args.engines, args.plans, args.voxels, args.iters)))
        return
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
