"""Unit costs of `topmos reproduce` stages (the cost table its plan and ETA are estimated from).

Runs real stages through the reproduce runner at two sizes and fits ``cost = overhead + unit x
count`` per kind from the stages' CPU time (``--device cpu``: seconds of one core, what an idle
machine's wall time is for a single-threaded stage) or wall time (``--device cuda``):

* simulate: a nuScenes-like world (``--preset``) of ``--scenes`` scenes, seconds per scan;
* preprocess: the TOP overlap cache of those scenes, seconds per keyframe;
* pretrain: every method for ``--steps`` A and B optimiser steps, seconds per step;
* finetune: MOS, the linear probe and semantic segmentation from scratch for A and B steps,
  seconds per step after the validation scans are accounted at the evaluation's rate;
* evaluate: the test scans of those runs, seconds per scan;
* cdf: seconds per scan read and scored without a network.

    python benchmarks/reproduce_costs.py --json costs.json               # CPU, cpu-small profile
    python benchmarks/reproduce_costs.py --device cuda --profile paper --preset nuscenes \\
        --json gpu_costs.json                                             # then: topmos reproduce
    topmos reproduce all --scale paper --nuscenes ... --kitti ... --dry-run --step-times gpu_costs.json

The printed table also says how the machine was loaded (load average before and after): CPU time
is robust to other jobs sharing the cores, wall time is not.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--profile", default="cpu-small", choices=("cpu-small", "paper"))
    p.add_argument("--preset", default="nuscenes-small")
    p.add_argument("--scenes", type=int, default=6, help="training scenes (1 more for the test)")
    p.add_argument("--keyframes", type=int, default=20)
    p.add_argument("--steps", default="4,16", help="the two step counts A,B")
    p.add_argument("--scans", default="4,16", help="the two test-scan counts A,B")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="keep the stages here (default: a temporary folder)")
    p.add_argument("--json", help="write the cost table (UnitCosts) here")
    args = p.parse_args()

    from topmos.reproduce.dag import DONE, read_json
    from topmos.reproduce.plan import Planner, ReproduceOptions
    from topmos.reproduce.runner import run_plan
    from topmos.reproduce.scales import CPU, METHODS, DataScale, FinetuneScale
    from topmos.reproduce.stages import StepSchedule

    steps = [int(x) for x in args.steps.split(",")]
    scans = [int(x) for x in args.scans.split(",")]
    load0 = os.getloadavg()
    tmp = None if args.out else tempfile.TemporaryDirectory(prefix="topmos_costs_")
    out = Path(args.out or tmp.name)  # type: ignore[union-attr]
    accelerator = "gpu" if args.device == "cuda" else "cpu"
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for n, n_scans in zip(steps, scans, strict=True):
        schedule = StepSchedule(epochs=1, min_steps=n, max_steps=n, validations=1, decay_to=0.5)
        fs = FinetuneScale(
            args.profile, schedule, batch=2, lr=2e-3, val_max_scans=2, test_max_scans=n_scans
        )
        scale = replace(
            CPU,
            name="calibrate",
            source=DataScale("nuscenes", args.preset, args.scenes, 1, args.keyframes),
            pretrain_profile=args.profile,
            pretrain_steps=n,
            pretrain_batch=2,
            mos=fs,
            semseg=fs,
            probe=replace(fs, lr=1e-2),
        )
        planner = Planner(ReproduceOptions(("table1",), scale, out))
        for m in METHODS:
            planner.export(m)
        for task in ("mos", "probe", "semseg"):
            planner.evaluate("nus", task, "scratch", 0.5, 0)
        planner.add("cdf")
        summary = run_plan(planner.plan, threads=args.threads, accelerator=accelerator, echo=print)
        if not summary.ok:
            raise SystemExit(f"stages failed: {summary.failed}")
        for stage in planner.plan:
            rec = read_json(planner.plan.folder(stage.name) / DONE) or {}
            records.append(
                {"name": stage.name, "kind": stage.kind, "n": n, "scans": n_scans, "record": rec}
            )
    seconds = time.perf_counter() - t0
    use = "cpu_s" if args.device == "cpu" else "wall_s"

    def cost(name: str, n: int) -> dict[str, Any]:
        return next(r["record"] for r in records if r["name"] == name and r["n"] == n)

    a, b = steps
    table: dict[str, Any] = {}
    # simulate / preprocess / cdf ran once (shared by both sizes): per unit from that run
    sim = cost("data/nus", a)
    n_sim = (args.scenes + 1) * args.keyframes
    table["simulate_scan"] = sim[use] / n_sim
    pre = cost("preprocess/nus", a)
    table["preprocess_keyframe"] = pre[use] / max(pre["info"]["computed"], 1)
    cdf = cost("cdf/nus", a)
    table["read_scan"] = cdf[use] / max(cdf["info"]["scans"], 1)
    # evaluation: two sizes of the MOS test
    ev = {n: cost("evaluate/nus/mos/scratch/f50/s0", n) for n in steps}

    def evaluated(rec: dict[str, Any]) -> int:
        return sum(e["num_scans"] for e in rec["info"].values() if e and "same_as" not in e)

    sa, sb = evaluated(ev[a]), evaluated(ev[b])
    table["eval_scan"] = (ev[b][use] - ev[a][use]) / max(sb - sa, 1)
    table["eval_overhead"] = max(0.0, ev[a][use] - table["eval_scan"] * sa)
    steps_s: dict[str, float] = {}
    overhead: list[float] = []
    for m in METHODS:
        ra, rb = cost(f"pretrain/nus/{m}", a), cost(f"pretrain/nus/{m}", b)
        steps_s[m] = (rb[use] - ra[use]) / (b - a)
        overhead.append(ra[use] - steps_s[m] * a)
    table["pretrain_step"] = steps_s
    table["pretrain_overhead"] = max(0.0, min(overhead))
    ft_over = []
    for task, key in (("mos", "finetune_step"), ("probe", "probe_step"), ("semseg", "semseg_step")):
        ra = cost(f"finetune/nus/{task}/scratch/f50/s0", a)
        rb = cost(f"finetune/nus/{task}/scratch/f50/s0", b)
        table[key] = (rb[use] - ra[use]) / (b - a)
        vals = len(ra["info"]["history"]) * ra["info"]["fewshot"]["val_scans"]
        ft_over.append(ra[use] - table[key] * a - vals * table["eval_scan"])
    table["finetune_overhead"] = max(0.0, min(ft_over))
    from topmos.data.sensors import get_sensor

    s = get_sensor(args.preset)
    table["reference_rays"] = s.n_beams * s.azimuth_steps
    table["reference_batch"] = 2
    load1 = os.getloadavg()
    table["source"] = (
        f"benchmarks/reproduce_costs.py on {_cpu()} ({args.device}, {use}, profile "
        f"{args.profile}, preset {args.preset}, {args.threads} thread(s); load "
        f"{load0[0]:.1f} -> {load1[0]:.1f}; {time.strftime('%Y-%m-%d')})"
    )
    table["report"] = 30.0
    print(json.dumps(table, indent=1))
    print(f"measured in {seconds / 60:.1f} min of wall time")
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1))
    if tmp is not None:
        tmp.cleanup()


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{os.cpu_count()}-core {line.split(':', 1)[1].strip()}"
    except OSError:
        pass
    return f"{os.cpu_count()}-core CPU"


if __name__ == "__main__":
    main()
