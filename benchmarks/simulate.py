"""Simulator speed: full-resolution sweeps per second on ONE core.

    python benchmarks/simulate.py [--preset nuscenes] [--scans 40] [--seed 0]

Prints world-generation time, scans/s of the ray casting (all sweeps of one sequence), points per
sweep and a per-stage profile. Target (issue 2): >= 10 full-resolution nuScenes sweeps/s/core.
"""

from __future__ import annotations

import os

# one core: set before numpy is imported (BLAS/OpenMP pools read these at import time)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from topmos.data.sensors import get_sensor  # noqa: E402
from topmos.data.simulator import WorldConfig, build_world  # noqa: E402
from topmos.data.simulator.caster import Caster as _Caster  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="nuscenes")
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # pin to one core where possible
    except (AttributeError, OSError):
        pass
    sensor = get_sensor(args.preset)
    t0 = time.perf_counter()
    world = build_world(sensor, args.scans, args.seed, WorldConfig())
    caster = _Caster(world)
    t_world = time.perf_counter() - t0
    caster.scan(0, 0.0, "warmup")
    best = np.inf
    n_pts: list[int] = []
    for _ in range(args.repeats):
        n_pts = []
        t1 = time.perf_counter()
        for i in range(args.scans):
            n_pts.append(len(caster.scan(i, i * sensor.scan_period, f"bench/{i}")))
        best = min(best, time.perf_counter() - t1)
    grid = sensor.azimuth_steps * sensor.n_beams
    print(
        f"preset                 {sensor.name} ({sensor.n_beams} beams x {sensor.azimuth_steps} columns = {grid} rays)"
    )
    print(f"world generation       {t_world * 1e3:.1f} ms ({len(world.agents)} agents, "
          f"{len(world.static.box_cls) + len(world.static.cyl_cls)} static primitives)")  # fmt: skip
    print(f"points per sweep       {np.mean(n_pts):.0f} (min {min(n_pts)}, max {max(n_pts)})")
    print(
        f"ray casting            {best / args.scans * 1e3:.1f} ms per sweep (best of {args.repeats})"
    )
    target = "   (target >= 10)" if sensor.name == "nuscenes" else ""
    print(f"scans/s (one core)     {args.scans / best:.1f}{target}")


if __name__ == "__main__":
    main()
