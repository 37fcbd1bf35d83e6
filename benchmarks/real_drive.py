"""TOP's self-supervised path on a real 64-beam drive: poses, temporal overlap, pre-training,
predictions, on the 80 KITTI raw scans of ``shared/realdata/kitti-raw-hdl64-pcd`` (no labels, no
poses). Writes its numbers (``numbers.json``) and pictures (PNG) to ``--out``.

Stages (``--stages``, default all):

* ``poses``: KISS-ICP (``topmos poses``) on the scans in order and in reversed order; checks what
  can be checked without ground truth: every scan a pose, the speed and acceleration of a car on a
  city street, the scan-to-map residual (nearest-neighbour distance of each scan's points to the
  previous scans' points, against the same without poses), and the reversed run's path against
  the forward one (anchored at scan 0). Picture: ``trajectory.png``, the path over the map.
* ``overlap``: the drive cut into a first part (training keyframes) and a last part (held-out
  keyframes) whose windows share no scan; the TOP pre-processing of both (``preprocess`` with the
  poses); time and size per keyframe and the shares of occupied / free / unknown samples.
* ``pretrain``: TOP pre-training (``cpu-small``, ``--steps`` steps) on the first part, its pretext
  quality (3-class accuracy, IoU of the occupied state) on the held-out keyframes beside the
  trivial predictor of ``benchmarks/pretext_quality.py`` (the class prior) and beside an encoder
  pre-trained the same way on synthetic streets of the ``kitti-small`` sensor only.
* ``compare``: a real scan (and the labelled SemanticKITTI scan beside the drive) against one
  scan of the synthetic ``kitti`` and ``kitti-small`` presets: density by range, ground share
  and roughness, intensity, class shares.
* ``predict``: ``topmos predict`` on the drive with a model fine-tuned on synthetic KITTI-like
  data (``--checkpoint``, or fine-tuned here: simulated streets, ``cpu-small``), a picture of
  its predictions on one scan (no moving labels exist for these scans: a picture, not a score).

The window (``--stride 5``: the paper's 2 Hz windows from 10 Hz scans; ``--n-input``,
``--n-adjacent``) and the number of keyframes (``--train-keyframes``, ``--held-keyframes``) set
the size: at the defaults the overlap stage dominates.

    python benchmarks/real_drive.py --out /tmp/real_drive
    python benchmarks/real_drive.py --out /tmp/rd --stages poses
    python benchmarks/real_drive.py --out /tmp/rd --train-keyframes 4 --held-keyframes 2 --steps 50
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
DEFAULT_SCANS = HERE.parent.parent / "shared" / "realdata" / "kitti-raw-hdl64-pcd"
STAGES = ("poses", "overlap", "pretrain", "predict", "compare")


# -- machine and load ----------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
    except OSError:
        commit = ""
    import topmos

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_start": os.getloadavg(),
        "topmos": topmos.__version__,
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


# -- a part of a sequence ------------------------------------------------------------------------
def part(base: Any, start: int, stop: int, name: str) -> Any:
    """Scans ``[start, stop)`` of ``base`` as a sequence of their own named ``name``."""
    from topmos.data.scan import Sequence

    class Part(Sequence):
        def __init__(self) -> None:
            self.name = name
            self.beam_divergence = base.beam_divergence
            self.ego_box = base.ego_box
            self.start, self.stop = start, stop

        def __len__(self) -> int:
            return stop - start

        def load(self, index: int) -> Any:
            return base.load(start + index)

        def poses(self) -> np.ndarray:
            return base.poses()[start:stop]

        def timestamps(self) -> np.ndarray:
            return base.timestamps()[start:stop]

    return Part()


# -- poses ---------------------------------------------------------------------------------------
def _rotation_angle(R: np.ndarray) -> np.ndarray:
    """(S,) rotation angles (deg) of (S, 3, 3) rotations."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(c))


def residuals(files: list[Path], poses: np.ndarray, every: int, history: int = 3) -> np.ndarray:
    """(S-1, 2) median and 90th-percentile distance (m) of scan i's points (5-60 m range, 4000
    sampled) to the points of the ``history`` scans before it, all in the world frame by
    ``poses``."""
    from scipy.spatial import cKDTree

    from topmos.data.readers.custom import read_points

    rng = np.random.default_rng(0)
    clouds: dict[int, np.ndarray] = {}

    def world(i: int, n: int | None) -> np.ndarray:
        if i not in clouds:
            p, _ = read_points(files[i])
            r = np.linalg.norm(p[:, :2], axis=1)
            clouds[i] = p[(r > 5.0) & (r < 60.0)].astype(np.float64)
        p = clouds[i]
        if n is not None and len(p) > n:
            p = p[rng.choice(len(p), n, replace=False)]
        return p @ poses[i, :3, :3].T + poses[i, :3, 3]

    out = []
    for i in range(history, len(files), every):
        tree = cKDTree(np.concatenate([world(j, 30000) for j in range(i - history, i)]))
        d, _ = tree.query(world(i, 4000), k=1)
        out.append((np.median(d), np.percentile(d, 90)))
    return np.asarray(out)


def stage_poses(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    from topmos.data.odometry import OdometrySettings, estimate_folder_poses, write_folder_poses
    from topmos.data.readers.custom import scan_files

    files = scan_files(args.scans)
    fwd = estimate_folder_poses(args.scans, OdometrySettings())
    write_folder_poses(fwd, out / "poses.txt")
    rev_dir = out / "reversed_scans"
    rev_dir.mkdir(exist_ok=True)
    for j, f in enumerate(reversed(files)):
        link = rev_dir / f"{j:06d}{f.suffix}"
        if not link.exists():
            link.symlink_to(f.resolve())
    rev = estimate_folder_poses(rev_dir, OdometrySettings())
    P, R = fwd.poses, rev.poses[::-1]  # R[i]: scan i in the frame of the last scan
    R0 = np.linalg.inv(R[0]) @ R  # anchored at scan 0, as the forward run
    dpos = np.linalg.norm(P[:, :3, 3] - R0[:, :3, 3], axis=1)
    drot = _rotation_angle(np.transpose(P[:, :3, :3], (0, 2, 1)) @ R0[:, :3, :3])
    t = np.arange(len(P)) * 0.1
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    speed = step / np.diff(t)
    accel = np.abs(np.diff(speed)) / np.diff(t)[1:]
    yaw = np.degrees(np.arctan2(P[:, 1, 0], P[:, 0, 0]))
    yaw_rate = np.abs(np.diff(np.unwrap(np.radians(yaw)))) / np.diff(t)
    res = residuals(files, P, args.residual_every)
    none = residuals(files, np.tile(np.eye(4), (len(P), 1, 1)), args.residual_every)
    rot_ok = np.abs(np.transpose(P[:, :3, :3], (0, 2, 1)) @ P[:, :3, :3] - np.eye(3)).max()
    numbers = {
        "scans": len(files),
        "poses": len(P),
        "all_finite": bool(np.isfinite(P).all()),
        "rotation_orthonormal_err": float(rot_ok),
        "length_m": fwd.length,
        "ms_per_scan": 1000 * fwd.seconds_per_scan,
        "max_range_m": fwd.settings.max_range,
        "voxel_m": fwd.settings.voxel_size,
        "speed_mps": {
            "mean": float(speed.mean()),
            "min": float(speed.min()),
            "max": float(speed.max()),
        },
        "accel_mps2_max": float(accel.max()),
        "accel_mps2_p90": float(np.percentile(accel, 90)),
        "yaw_rate_degps_max": float(np.degrees(yaw_rate.max())),
        "heading_change_deg": float(yaw[-1] - yaw[0]),
        "z_range_m": float(np.ptp(P[:, 2, 3])),
        "overlap_check_min": float(fwd.overlap[1:].min()),
        "residual_m": {
            "median_of_medians": float(np.median(res[:, 0])),
            "max_median": float(res[:, 0].max()),
            "max_p90": float(res[:, 1].max()),
            "without_poses_median_of_medians": float(np.median(none[:, 0])),
            "without_poses_max_p90": float(none[:, 1].max()),
        },
        "reversed": {
            "length_m": rev.length,
            "max_position_diff_m": float(dpos.max()),
            "final_position_diff_m": float(dpos[-1]),
            "max_rotation_diff_deg": float(drot.max()),
        },
    }
    plot_trajectory(files, P, R0, out / "trajectory.png")
    return numbers


def plot_trajectory(files: list[Path], P: np.ndarray, R0: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from topmos.data.readers.custom import read_points

    rng = np.random.default_rng(0)
    pts = []
    for i in range(0, len(files), 4):
        p, _ = read_points(files[i])
        p = p[rng.choice(len(p), min(len(p), 12000), replace=False)].astype(np.float64)
        r = np.linalg.norm(p[:, :2], axis=1)
        pts.append((p[r < 45.0]) @ P[i, :3, :3].T + P[i, :3, 3])
    m = np.concatenate(pts)
    fig, ax = plt.subplots(figsize=(7.5, 6.0))
    sc = ax.scatter(
        m[:, 0],
        m[:, 1],
        c=np.clip(m[:, 2], -2.5, 2.0),
        s=0.15,
        cmap="viridis",
        linewidths=0,
        rasterized=True,
    )
    ax.plot(P[:, 0, 3], P[:, 1, 3], "r-", lw=2.0, label="KISS-ICP, scans in order")
    ax.plot(R0[:, 0, 3], R0[:, 1, 3], "k--", lw=1.2, label="reversed order (anchored at scan 0)")
    ax.plot(P[0, 0, 3], P[0, 1, 3], "ro", ms=6)
    ax.annotate("scan 0", (P[0, 0, 3], P[0, 1, 3]), textcoords="offset points", xytext=(6, -12))
    ax.annotate("scan 79", (P[-1, 0, 3], P[-1, 1, 3]), textcoords="offset points", xytext=(6, 6))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, frame of scan 0)")
    ax.set_ylabel("y (m)")
    ax.set_title("Real KITTI raw drive (80 scans, HDL-64E): trajectory over the map")
    fig.colorbar(sc, ax=ax, label="z (m)", shrink=0.7)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# -- overlap -------------------------------------------------------------------------------------
def paper_budget() -> int | None:
    """The ``paper`` pre-processing profile's sample budget per keyframe (``max_samples``)."""
    from topmos.config import build

    return build("preprocess", "paper").max_samples


def quality_args(args: argparse.Namespace) -> argparse.Namespace:
    """The namespace benchmarks/pretext_quality.py's train / evaluate read."""
    return argparse.Namespace(
        n_input=args.n_input,
        n_adjacent=args.n_adjacent,
        extent=args.extent,
        engine="auto",
        batch=args.batch,
        steps=args.steps,
        eval_keyframes=args.held_keyframes,
        set=[f"data.window.stride={args.stride}", "data.window.ego_box=auto", *args.set],
    )


def window_of(args: argparse.Namespace) -> Any:
    from pretext_quality import method_overrides

    from topmos.config import build

    return build(
        "pretrain", "cpu-small", overrides=method_overrides(quality_args(args), "top")
    ).data.window


def real_parts(args: argparse.Namespace, out: Path) -> tuple[Any, Any, Any]:
    """(drive, first part, last part): the drive with the poses of the poses stage."""
    from topmos.data.readers.custom import CustomDataset

    ds = CustomDataset(
        args.scans, poses=out / "poses.txt", ego_box="kitti", beam_divergence=args.beam_divergence
    )
    seq = ds.sequence(args.scans.name)
    window = window_of(args)
    need = window.scans_needed
    n_first = need - 1 + args.train_keyframes
    n_last = need - 1 + args.held_keyframes
    if n_first > len(seq) - n_last:
        raise SystemExit(
            f"{args.scans}: {len(seq)} scans are too few for {args.train_keyframes} training and "
            f"{args.held_keyframes} held-out keyframes with windows of {need} scans that share "
            f"no scan (needs {n_first + n_last}); use fewer keyframes or a shorter window"
        )
    first = part(seq, 0, n_first, "first")
    last = part(seq, len(seq) - n_last, len(seq), "last")
    return seq, first, last


def cache_shares(cache: Any) -> dict[str, Any]:
    from topmos.geometry.overlap import FREE, OCCUPIED, UNKNOWN

    counts = {"occupied": 0, "free": 0, "unknown": 0}
    current = rays = 0
    for name, k in cache.keyframes():
        e = cache.load(name, k)
        lab = np.asarray(e.label)
        counts["occupied"] += int((lab == OCCUPIED).sum())
        counts["free"] += int((lab == FREE).sum())
        counts["unknown"] += int((lab == UNKNOWN).sum())
        current += int(getattr(e, "n_current", 0) or 0)
        rays += 1
    total = max(sum(counts.values()), 1)
    return {"samples": counts, "shares": {k: v / total for k, v in counts.items()}, "entries": rays}


def stage_overlap(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    from topmos.config import PreprocessConfig
    from topmos.data.overlap.cache import OverlapCache
    from topmos.data.overlap.preprocess import preprocess

    _, first, last = real_parts(args, out)
    window = window_of(args)
    cache = out / "cache_real"
    t0 = time.perf_counter()
    rep = preprocess(
        [first, last],
        cache,
        PreprocessConfig(window=window, max_samples=args.max_samples),
        workers=args.workers,
        progress=False,
    )
    sec = time.perf_counter() - t0
    c = OverlapCache(cache)
    n = len(c.keyframes())
    size = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file())
    res = {
        "first_scans": [first.start, first.stop],
        "last_scans": [last.start, last.stop],
        "window": window.describe(),
        "scans_per_window": window.scans_needed,
        "keyframes": n,
        "seconds": sec,
        "seconds_per_keyframe": sec / max(n, 1),
        "workers": args.workers,
        "cache_mib": size / 2**20,
        "mib_per_keyframe": size / 2**20 / max(n, 1),
        "report": str(rep),
    }
    try:
        res.update(cache_shares(c))
    except Exception as exc:  # noqa: BLE001 - the shares are a report, not the stage's result
        res["shares_error"] = repr(exc)
    return res


# -- pre-training --------------------------------------------------------------------------------
def synthetic_streets(args: argparse.Namespace, window: Any, tmp: Path) -> dict[str, Any]:
    """Synthetic kitti-small streets at 10 Hz, as long as the real first part, and their cache."""
    from topmos.config import PreprocessConfig
    from topmos.data.overlap.cache import OverlapCache
    from topmos.data.overlap.preprocess import preprocess
    from topmos.data.simulator.simulate import simulate_sequence

    n = window.scans_needed - 1 + args.train_keyframes
    seqs = [
        simulate_sequence(args.synthetic_preset, n, seed=100 + i, name=f"syn{i}")
        for i in range(args.synthetic_streets)
    ]
    cache = tmp / "cache_synthetic"
    preprocess(
        seqs,
        cache,
        PreprocessConfig(window=window, max_samples=args.max_samples),
        workers=args.workers,
        progress=False,
    )
    return {"train": seqs, "cache": OverlapCache(cache)}


def stage_pretrain(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    import torch
    from pretext_quality import class_prior, evaluate, train

    from topmos.data.overlap.cache import OverlapCache

    torch.set_num_threads(args.threads)
    _, first, last = real_parts(args, out)
    real = {"train": [first], "held": [last], "cache": OverlapCache(out / "cache_real")}
    qa = quality_args(args)
    rows: dict[str, Any] = {}
    t0 = time.perf_counter()
    module, labels, sec, cfg = train(qa, "top", args.seed, real)
    score, lab, occ = evaluate("top", module, cfg, real, qa)[:3]  # (+ confusion counts)
    prior = class_prior(labels, lab, occ)
    rows["real"] = {"score": score, "s_per_step": sec, "seconds": time.perf_counter() - t0}
    rows["trivial"] = {k: prior[k] for k in score}
    rows["held_out_samples"] = len(lab)
    rows["held_out_shares"] = {str(c): float(np.mean(lab == c)) for c in np.unique(lab).tolist()}
    t0 = time.perf_counter()
    syn = synthetic_streets(args, cfg.data.window, out)
    syn_sec = time.perf_counter() - t0
    module_s, labels_s, sec_s, cfg_s = train(qa, "top", args.seed, syn)
    score_s, lab_s = evaluate("top", module_s, cfg_s, real, qa)[:2]
    assert np.array_equal(lab_s, lab)  # the same held-out targets for both encoders
    rows["synthetic"] = {
        "score": score_s,
        "s_per_step": sec_s,
        "seconds": time.perf_counter() - t0,
        "simulate_and_preprocess_s": syn_sec,
        "preset": args.synthetic_preset,
        "streets": args.synthetic_streets,
        "train_prior_majority": int(np.bincount(labels_s.astype(int)).argmax()),
    }
    rows["steps"], rows["batch"], rows["seed"] = args.steps, args.batch, args.seed
    return rows


# -- predictions ---------------------------------------------------------------------------------
def finetuned_checkpoint(args: argparse.Namespace, out: Path) -> Path:
    """A MOS model fine-tuned on simulated KITTI-like streets (labels from the simulator) at the
    stride of the drive's windows, ``cpu-small``."""
    from topmos.config import build
    from topmos.data.simulator.simulate import simulate_sequence
    from topmos.data.writers.kitti import write_kitti_sequence
    from topmos.pipelines.finetune import run_finetune

    root = out / "synthetic_kitti"
    for i in range(args.finetune_streets):
        seq = simulate_sequence(args.synthetic_preset, args.finetune_scans, seed=200 + i)
        write_kitti_sequence(seq, root, i)
    splits = {"train": list(range(args.finetune_streets))}
    cfg = build(
        "finetune",
        "cpu-small",
        overrides=[
            f"data.window.stride={args.stride}",
            f"data.window.n_input={args.n_input_mos}",
            f"data.window.crop=[[-{args.extent}, {args.extent}], [-{args.extent}, "
            f"{args.extent}], [-4.5, 4.5]]",
            f"train.epochs={args.finetune_epochs}",
            "train.progress_bar=false",
            "fewshot.fraction=1.0",
        ],
    )
    cfg = cfg.model_copy(
        update={"data": cfg.data.model_copy(update={"options": {"splits": splits}})}
    )
    res = run_finetune(cfg, root, out / "finetune", test=False)
    return Path(next(iter(res.best.values())))


def stage_predict(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    from topmos.data.readers.custom import CustomDataset
    from topmos.pipelines.evaluate import predict_folder

    ckpt = Path(args.checkpoint) if args.checkpoint else finetuned_checkpoint(args, out)
    from topmos.data.readers.custom import scan_files
    from topmos.data.readers.kitti import parse_kitti_poses
    from topmos.data.writers.custom import write_poses_file

    # the last --predict-scans scans (all by default), with their poses, as a folder of links
    files = scan_files(args.scans)
    keep = files[-args.predict_scans :] if args.predict_scans else files
    scans = out / "predict_scans" / "drive"
    scans.mkdir(parents=True, exist_ok=True)
    for f in keep:
        if not (scans / f.name).exists():
            (scans / f.name).symlink_to(f.resolve())
    write_poses_file(scans / "poses.txt", parse_kitti_poses(out / "poses.txt")[-len(keep) :])
    t0 = time.perf_counter()
    predict_folder(ckpt, scans, progress=False, out_dir=out / "predictions", threads=args.threads)
    sec = time.perf_counter() - t0
    seq = CustomDataset(scans).sequence("drive")
    pred_dir = out / "predictions" / "drive" / "predictions"
    shares = []
    for f in seq.files:
        p = np.load(pred_dir / f"{f.stem}.npy")
        shares.append((np.mean(p == 1), np.mean(p == -1)))
    shares = np.asarray(shares)
    k = min(args.picture_scan, len(seq) - 1) if args.picture_scan >= 0 else len(seq) - 1
    plot_predictions(
        seq.load(k),
        np.load(pred_dir / f"{seq.files[k].stem}.npy"),
        out / "predictions.png",
        files.index(keep[k]),
    )
    return {
        "checkpoint": str(ckpt),
        "seconds": sec,
        "seconds_per_scan": sec / len(seq),
        "moving_share_mean": float(shares[:, 0].mean()),
        "moving_share_max": float(shares[:, 0].max()),
        "not_predicted_share_mean": float(shares[:, 1].mean()),
        "predicted_scans": [files.index(keep[0]), len(files)],
        "picture_scan": files.index(keep[k]),
    }


def plot_predictions(scan: Any, pred: np.ndarray, path: Path, k: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = scan.points
    fig, ax = plt.subplots(figsize=(7.0, 6.0))
    for state, colour, size, name in (
        (-1, "#d0d0d0", 0.1, "not predicted (outside the crop)"),
        (0, "#606060", 0.15, "static"),
        (1, "#e41a1c", 1.5, "moving"),
    ):
        m = pred == state
        ax.scatter(
            p[m, 0],
            p[m, 1],
            s=size,
            c=colour,
            linewidths=0,
            label=f"{name} ({m.sum()})",
            rasterized=True,
        )
    ax.set_xlim(-45, 45)
    ax.set_ylim(-45, 45)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(
        f"Real scan {k}: predictions of a model fine-tuned on synthetic data only\n"
        "(no moving labels exist: a picture, not a score)",
        fontsize=9,
    )
    ax.legend(loc="lower left", fontsize=7, markerscale=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# -- real against synthetic ----------------------------------------------------------------------
def scan_stats(points: np.ndarray, intensity: np.ndarray) -> dict[str, Any]:
    """Density, ground and intensity figures of one scan (sensor frame)."""
    from topmos.geometry.ground import fit_ground_plane, ground_mask

    r = np.linalg.norm(points[:, :2], axis=1)
    g = ground_mask(points)
    coef = fit_ground_plane(np.asarray(points, np.float64))
    gp = points[g]
    # ground roughness: spread of the ground points' heights about the plane (a z = ax + by + c
    # fit over the ground points within 20 m)
    near = np.linalg.norm(gp[:, :2], axis=1) < 20.0
    A = np.column_stack([gp[near, 0], gp[near, 1], np.ones(int(near.sum()))])
    z = gp[near, 2]
    resid = z - A @ np.linalg.lstsq(A, z, rcond=None)[0] if len(z) > 3 else np.zeros(1)
    return {
        "points": len(points),
        "share_within_m": {str(d): float(np.mean(r < d)) for d in (10, 20, 40, 70)},
        "points_per_m2_at_10_20m": float(np.sum((r >= 10) & (r < 20)) / (np.pi * (400 - 100))),
        "ground_share": float(g.mean()),
        "ground_plane_found": coef is not None,
        "ground_height_spread_m": float(np.std(resid)),
        "intensity": {
            "min": float(intensity.min()),
            "median": float(np.median(intensity)),
            "p95": float(np.percentile(intensity, 95)),
            "max": float(intensity.max()),
            "share_zero": float(np.mean(intensity == 0)),
            "distinct": int(len(np.unique(intensity))),
        },
    }


def class_shares(semantic: np.ndarray) -> dict[str, float]:
    from topmos.data.classes import CLASS_NAMES

    u, c = np.unique(np.asarray(semantic), return_counts=True)
    return {CLASS_NAMES[int(k)]: float(v / c.sum()) for k, v in zip(u, c, strict=True)}


def stage_compare(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """One real scan of the drive and the real SemanticKITTI scan (its labels) against one scan
    of the synthetic ``kitti`` (full HDL-64E) and ``kitti-small`` presets."""
    from topmos.data.readers.custom import read_points
    from topmos.data.readers.kitti import decode_kitti_labels
    from topmos.data.simulator.simulate import simulate_sequence

    res: dict[str, Any] = {}
    files = sorted(args.scans.glob("*.pcd"))
    pts, inten = read_points(files[len(files) // 2])
    res["real_drive_scan"] = scan_stats(pts, inten)
    sk = args.scans.parent / "semantickitti-single" / "sequences" / "00"
    if sk.is_dir():
        cloud = np.fromfile(sk / "velodyne" / "000000.bin", "<f4").reshape(-1, 4)
        sem, _, _ = decode_kitti_labels(np.fromfile(sk / "labels" / "000000.label", "<u4"))
        res["real_semantickitti_scan"] = {
            **scan_stats(cloud[:, :3], cloud[:, 3]),
            "classes": class_shares(sem),
        }
    for preset in ("kitti", "kitti-small"):
        seq = simulate_sequence(preset, 1, seed=0)
        scan = seq.load(0)
        res[f"synthetic_{preset}"] = {
            **scan_stats(scan.points, scan.intensity),
            "classes": class_shares(scan.semantic),
        }
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--scans", type=Path, default=DEFAULT_SCANS)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--n-input", type=int, default=2, help="input scans of pre-training")
    p.add_argument("--n-adjacent", type=int, default=2, help="past and future adjacent scans")
    p.add_argument("--extent", type=float, default=40.0, help="crop: +-extent m in x, y")
    p.add_argument("--beam-divergence", type=float, default=0.002, help="rad (HDL-64E: 0.002)")
    p.add_argument(
        "--max-samples",
        type=lambda v: None if v == "none" else int(v),
        default=paper_budget(),
        help="stored overlap samples per keyframe (default: the paper profile's; none: all)",
    )
    p.add_argument("--train-keyframes", type=int, default=8, help="keyframes of the first part")
    p.add_argument("--held-keyframes", type=int, default=4, help="keyframes of the last part")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="pre-processing processes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--synthetic-preset", default="kitti-small")
    p.add_argument("--synthetic-streets", type=int, default=2)
    p.add_argument("--checkpoint", help="a fine-tuned MOS checkpoint (default: fine-tune here)")
    p.add_argument("--n-input-mos", type=int, default=6, help="input scans of the MOS model")
    p.add_argument("--finetune-streets", type=int, default=3)
    p.add_argument("--finetune-scans", type=int, default=60)
    p.add_argument("--finetune-epochs", type=int, default=4)
    p.add_argument("--picture-scan", type=int, default=-1, help="of the predicted (-1: last)")
    p.add_argument("--predict-scans", type=int, default=0, help="predict the last N (0: all)")
    p.add_argument("--residual-every", type=int, default=1, help="scan step of the residuals")
    p.add_argument("--set", action="append", default=[], help="extra pre-training KEY=VALUE")
    args = p.parse_args()
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = set(stages) - set(STAGES)
    if bad:
        p.error(f"unknown stages {sorted(bad)}; choose from {', '.join(STAGES)}")
    if not args.scans.is_dir():
        p.error(f"{args.scans}: no such folder (the real drive; see shared/realdata/README.md)")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, str(args.threads))
    args.out.mkdir(parents=True, exist_ok=True)
    numbers_file = args.out / "numbers.json"
    numbers = json.loads(numbers_file.read_text()) if numbers_file.is_file() else {}
    numbers["machine"] = machine()
    numbers["args"] = {k: str(v) for k, v in vars(args).items()}
    run = {
        "poses": stage_poses,
        "overlap": stage_overlap,
        "pretrain": stage_pretrain,
        "predict": stage_predict,
        "compare": stage_compare,
    }
    for stage in stages:
        t0 = time.perf_counter()
        print(f"[{stage}] ...", flush=True)
        numbers[stage] = run[stage](args, args.out)
        numbers[stage]["stage_seconds"] = time.perf_counter() - t0
        numbers[stage]["load_after"] = os.getloadavg()
        numbers_file.write_text(json.dumps(numbers, indent=1, default=str) + "\n")
        print(json.dumps({stage: numbers[stage]}, default=str), flush=True)
    print(f"wrote {numbers_file}")


if __name__ == "__main__":
    main()
