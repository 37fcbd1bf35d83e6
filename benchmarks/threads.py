"""OpenMP oversubscription of `topmos predict`: CPU threads x OMP_WAIT_POLICY x a CPU hog.

Builds a folder of simulated scans (custom layout: ``.npy`` + ``poses.txt``) and a fine-tuning
checkpoint of the chosen profile's network (random weights: the speed does not depend on them),
then times ``topmos predict --device cpu --threads T`` in a fresh process for every combination
of T (1, 2), ``OMP_WAIT_POLICY`` (unset = the OpenMP runtime's default, PASSIVE, ACTIVE) and each
number of busy-looping processes in ``--hogs`` beside it. The figure is predict's own "N scans in X s" (model + I/O, after loading), per scan;
the median of ``--repeats`` runs. The 1- and 5-minute load averages are recorded before and
after every run: on a shared machine they say how much else was running.

    python benchmarks/threads.py /tmp/thr --json threads.json
    python benchmarks/threads.py /tmp/thr --profile paper --preset kitti-small --scans 4
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HOG = "while True: pass"


def build_inputs(out: Path, profile: str, preset: str, n_scans: int) -> tuple[Path, Path]:
    """(checkpoint, scans folder) under ``out``."""
    from topmos.config import build
    from topmos.data.simulator import simulate_keyframes
    from topmos.mos.torchfile import save
    from topmos.training.mos_module import MOSModule

    scans = out / "scans"
    if not (scans / "poses.txt").is_file():
        scans.mkdir(parents=True, exist_ok=True)
        seq = simulate_keyframes(preset, n_scans, seed=0)
        rows = []
        for i, scan in enumerate(seq):
            np.save(scans / f"{i:06d}.npy", scan.points)
            rows.append(" ".join(f"{v:.17g}" for v in scan.pose[:3].ravel()))
        (scans / "poses.txt").write_text("\n".join(rows) + "\n")
    ckpt = out / f"{profile}.ckpt"
    if not ckpt.is_file():
        module = MOSModule(build("finetune", profile))
        save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    return ckpt, scans


def predict_seconds(ckpt: Path, scans: Path, threads: int, policy: str) -> float:
    """Seconds per scan of one `topmos predict` run (its own timing, model loading excluded);
    ``policy`` "unset" runs without OMP_WAIT_POLICY in the environment."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy != "unset":
        env["OMP_WAIT_POLICY"] = policy
    cmd = [sys.executable, "-c", "from topmos.cli import main; main()", "predict", str(ckpt)]
    cmd += [str(scans), "--device", "cpu", "--threads", str(threads)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    m = re.search(r"(\d+) scans in ([\d.]+) s", r.stdout)
    if m is None:
        raise RuntimeError(f"unexpected predict output:\n{r.stdout}\n{r.stderr}")
    return float(m.group(2)) / int(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("out", type=Path, help="work folder (scans, checkpoint)")
    ap.add_argument("--profile", default="cpu-small", help="fine-tuning profile of the network")
    ap.add_argument("--preset", default="nuscenes-small", help="simulated sensor")
    ap.add_argument("--scans", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument(
        "--hogs", type=int, nargs="+", default=[0, 1], help="busy processes beside predict"
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    ckpt, scans = build_inputs(args.out, args.profile, args.preset, args.scans)
    rows = []
    for hogs in args.hogs:
        procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
        try:
            time.sleep(1.0 if hogs else 0.0)
            for threads in (1, 2):
                for policy in ("unset", "PASSIVE", "ACTIVE"):
                    times, loads = [], []
                    for _ in range(args.repeats):
                        before = os.getloadavg()
                        times.append(predict_seconds(ckpt, scans, threads, policy))
                        loads.append((before, os.getloadavg()))
                    row = {
                        "hogs": hogs,
                        "threads": threads,
                        "omp_wait_policy": policy,
                        "s_per_scan": statistics.median(times),
                        "runs": times,
                        "load_1m_5m": [[round(a[0], 2), round(a[1], 2)] for a, _ in loads],
                    }
                    rows.append(row)
                    print(
                        f"hogs {hogs}  threads {threads}  {policy:7s}  "
                        f"{row['s_per_scan']:.3f} s/scan  (runs {', '.join(f'{t:.3f}' for t in times)}; "
                        f"load before {', '.join(f'{a[0]:.1f}' for a, _ in loads)})",
                        flush=True,
                    )
        finally:
            for p in procs:  # our own hogs, by pid
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
    info = {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "profile": args.profile,
        "preset": args.preset,
        "scans": args.scans,
        "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
        "rows": rows,
    }
    if args.json is not None:
        args.json.write_text(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
