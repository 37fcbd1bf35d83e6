"""Own scans end to end on synthetic data: KISS-ICP trajectory error, predict's mask agreement
(estimated vs true poses) and the time per scan of `poses`, `predict` and `view`.

1. Simulates ``--sequences`` test drives (``--preset``, default kitti-small at 10 Hz) and writes
   each as a plain folder of scans without poses (``topmos simulate --format custom --no-poses``).
2. Runs the odometry (``topmos poses``: :func:`topmos.pipelines.poses.estimate_scan_poses`) on
   each and scores it against the simulator's poses (``--ground-truth``): the
   KITTI relative error over segments that fit the short drives (% = m per 100 m, deg per 100 m)
   and the position RMSE.
3. Predicts the moving masks of every scan twice, with the true and with the estimated poses, and
   prints the share of points whose state agrees and the IoU of the two moving sets. The
   checkpoint is ``--checkpoint`` or, by default, one fine-tuned here in a few minutes on other
   synthetic drives of the same sensor (KITTI layout, ``data.window.stride=5``: 10 Hz scans at
   2 Hz).
4. Writes the Rerun recording of the first drive (``topmos view``) when the viewer extra is there.

Prints the CPU, the ``uptime`` load before and after (the machine may be shared) and the times.

    python benchmarks/odometry.py [--sequences 3] [--scans 100] [--checkpoint CKPT] [--work DIR]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from topmos.config import build
from topmos.data.odometry import OdometrySettings
from topmos.data.simulator import sequence_seed, simulate_sequence
from topmos.data.writers.custom import GROUND_TRUTH_POSES, write_custom_sequence
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.evaluation.predictions import prediction_agreement, read_npy_prediction
from topmos.geometry.trajectory import trajectory_length
from topmos.pipelines.evaluate import predict_folder
from topmos.pipelines.poses import estimate_scan_poses


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def load() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "uptime unavailable"


def train_checkpoint(work: Path, preset: str, seed: int, epochs: int) -> Path:
    """A small MOS model fine-tuned from scratch on 4 synthetic drives (KITTI layout)."""
    from topmos.pipelines.finetune import run_finetune

    data = work / "train_data"
    for i in range(4):  # KITTI split: 00-03 train, the validation is carved from them
        write_kitti_sequence(simulate_sequence(preset, 80, sequence_seed(seed, 500 + i)), data, i)
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=[
            "data.window.stride=5",
            "data.window.n_input=4",
            "data.max_samples=48",
            "fewshot.fraction=1.0",
            "fewshot.val_fraction=0.25",
            "fewshot.val_max_scans=8",
            f"train.epochs={epochs}",
            "optim.lr=2e-3",
            "loss.pos_weight=10",
            f"train.seed={seed}",
            "train.progress_bar=false",
        ],
    )
    res = run_finetune(cfg, data, work / "finetune", test=False)
    ckpt = res.best.get("iou_wo") or res.best.get("recall_obj")
    if ckpt is None:
        raise RuntimeError(f"{work / 'finetune'}: fine-tuning wrote no best checkpoint")
    return Path(ckpt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="kitti-small")
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--scans", type=int, default=100, help="scans per test drive")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--epochs", type=int, default=6, help="fine-tuning epochs (no --checkpoint)")
    ap.add_argument("--work", type=Path, default=None, help="keep everything here")
    args = ap.parse_args()
    # one torch thread: with two, predict on a busy 2-core machine was 10x slower (OpenMP waits)
    torch.set_num_threads(1)
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; torch threads {torch.get_num_threads()}")
    print(f"load before: {load()}")
    tmp = None if args.work else tempfile.TemporaryDirectory()
    work = args.work or Path(tmp.name)  # type: ignore[union-attr]
    work.mkdir(parents=True, exist_ok=True)

    # 1-2: drives, odometry, trajectory error ---------------------------------------------------
    settings = OdometrySettings.from_sensor(args.preset)
    folders, rows = [], []
    for i in range(args.sequences):
        seed = sequence_seed(args.seed, i)
        seq = simulate_sequence(args.preset, args.scans, seed, name=f"drive-{i}")
        folder = write_custom_sequence(seq, work / "own", poses=False)
        poses = estimate_scan_poses(
            folder, settings, force=True, ground_truth=folder / GROUND_TRUTH_POSES, progress=False
        )
        res, score = poses.results[0], poses.score
        assert score is not None
        gt, seg, ab = seq.poses(), score.segments, score.absolute
        lengths = seg.lengths
        rows.append((trajectory_length(gt), seg, ab, res.seconds_per_scan))
        folders.append(folder)
        print(
            f"{folder.name}: {len(gt)} scans, {trajectory_length(gt):.1f} m driven "
            f"(estimate {res.length:.1f} m); translation {seg.translation_pct:.2f} %, rotation "
            f"{seg.rotation_deg_per_100m:.2f} deg/100 m over {', '.join(f'{v:g}' for v in lengths)}"
            f" m segments; position RMSE {ab.translation_rmse:.3f} m, final "
            f"{ab.final_translation:.3f} m; {1000 * res.seconds_per_scan:.1f} ms/scan"
        )
    t_pct = np.array([r[1].translation_pct for r in rows])
    r_deg = np.array([r[1].rotation_deg_per_100m for r in rows])
    ms = np.array([1000 * r[3] for r in rows])
    print(
        f"odometry over {len(rows)} drives: translation {t_pct.mean():.2f} % "
        f"(min {t_pct.min():.2f}, max {t_pct.max():.2f}), rotation {r_deg.mean():.2f} deg/100 m "
        f"(min {r_deg.min():.2f}, max {r_deg.max():.2f}); {ms.mean():.1f} ms per scan"
    )

    # 3: masks from estimated vs true poses -----------------------------------------------------
    t = time.perf_counter()
    ckpt = args.checkpoint or train_checkpoint(work, args.preset, args.seed, args.epochs)
    if args.checkpoint is None:
        print(f"fine-tuned {ckpt} in {time.perf_counter() - t:.0f} s")
    true_masks, est_masks, n_scans, t_pred = [], [], 0, 0.0
    for folder in folders:
        res = predict_folder(
            ckpt, folder, progress=False, device="cpu", poses=folder / GROUND_TRUTH_POSES
        )
        true_masks += [read_npy_prediction(p) for p in res.paths]
        res = predict_folder(ckpt, folder, progress=False, device="cpu")  # poses.txt: estimated
        est_masks += [read_npy_prediction(p) for p in res.paths]
        n_scans += res.num_scans
        t_pred += res.seconds
    ag = prediction_agreement(true_masks, est_masks)
    print(
        f"predict masks, estimated vs true poses: {100 * ag.share:.2f} % of {ag.points} points "
        f"agree; moving: {ag.moving_a} (true poses) vs {ag.moving_b} (estimated), IoU "
        f"{100 * ag.moving_iou:.1f} %; predict {t_pred / n_scans:.2f} s per scan"
    )

    # 4: the recording ----------------------------------------------------------------------------
    if importlib.util.find_spec("rerun") is not None:
        from topmos.pipelines.view import record_sequence

        out = work / f"{folders[0].name}.rrd"
        rec = record_sequence(folders[0], out, spawn=False, progress=False).recording
        size = rec.path.stat().st_size / 2**20
        print(
            f"view: {rec.frames} frames in {rec.seconds:.1f} s "
            f"({1000 * rec.seconds / rec.frames:.0f} ms per scan), {size:.1f} MiB -> {rec.path}"
        )
    else:
        print("view: skipped (pip install 'topmos[viewer]')")
    print(f"load after: {load()}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
