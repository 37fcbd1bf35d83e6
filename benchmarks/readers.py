"""4D sample building speed on the nuScenes preset (6 input + 6 past + 6 future scans).

Prints samples/s on one core for: the builder over scans in memory (the builder alone), and the
builder over the on-disk KITTI and nuScenes layouts (reader + builder, LRU-cached scans, nuScenes
with the label cache written by ``topmos labels nuscenes``). Target: >= 20 samples/s per core.

    python benchmarks/readers.py [--keyframes 24] [--preset nuscenes]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from topmos.data.registry import open_dataset  # noqa: E402
from topmos.data.sample import SampleBuilder  # noqa: E402
from topmos.data.simulator import simulate_keyframes  # noqa: E402
from topmos.data.writers.kitti import write_kitti_sequence  # noqa: E402
from topmos.data.writers.nuscenes import write_nuscenes  # noqa: E402


def _rate(seq, label: str) -> None:
    b = SampleBuilder(seq, n_input=6, n_past=6, n_future=6, stride=1)
    t = time.perf_counter()
    pts = 0
    for k in range(len(b)):
        s = b[k]
        pts += len(s.input_points) + sum(len(a.points) for a in s.adjacent)
    dt = time.perf_counter() - t
    print(
        f"{label:<34} {len(b) / dt:8.1f} samples/s   ({len(b)} samples, "
        f"{pts / len(b) / 1e3:.0f}k points per sample, {b.loads} scan loads)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=24)
    ap.add_argument("--preset", default="nuscenes")
    args = ap.parse_args()
    t = time.perf_counter()
    # keyframes only (2 Hz for nuScenes): what the nuScenes reader yields and the builder uses
    kf = simulate_keyframes(args.preset, args.keyframes, seed=0)
    seq = kf
    print(
        f"simulated {len(kf)} keyframes (~{len(kf[0]) / 1e3:.0f}k points each) "
        f"in {time.perf_counter() - t:.1f} s"
    )
    _rate(kf, "builder, scans in memory")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_kitti_sequence(seq, root / "kitti", 0)
        _rate(open_dataset(root / "kitti").sequence("00"), "KITTI layout on disk + builder")
        try:
            from topmos.pipelines.labels import build_label_cache

            write_nuscenes([seq], root / "nus")
            build_label_cache(root / "nus", "v1.0-mini", progress=False)
            ds = open_dataset(root / "nus")
            _rate(ds.sequence(ds.sequence_names()[0]), "nuScenes layout (devkit) + builder")
        except ImportError:
            print("nuscenes-devkit not installed: nuScenes layout skipped")


if __name__ == "__main__":
    main()
