"""Does each pre-training method learn its own pretext task? Held-out synthetic scans, a fixed
short schedule, and trivial predictors computed without any model.

For every method and seed: pre-train the encoder + the method's decoder from scratch for
``--steps`` optimiser steps on simulated training streets (the ``cpu-small`` profile with the
same data, window, encoder and batch for all methods; AdamW with the profile's warm-up cosine over
those steps), then predict the method's own targets on held-out streets (other simulation seeds;
no augmentation, targets drawn with a fixed generator per keyframe, so every method and seed sees
the same ones) and compare with a trivial predictor:

* **4DOcc**: rendered-depth L1 (m) of the future rays against the **last observed depth**: each
  ray cast through the occupied cells of the last observation on the same grid (the current scan,
  or all input scans: the static-world copy of what the model sees), ending at the entry or the
  exit face of the first occupied cell, at the grid exit if none; the bar is the best of those
  four variants on the held-out rays. Lower is better.
* **UnO** and **ALSO**: occupancy accuracy and IoU of the occupied class (UnO per query, ALSO per
  (query, neighbour) pair, as their losses) against the **class prior**: the accuracy of always
  predicting the majority class of the training targets, and the IoU of always predicting
  "occupied" (the best IoU a constant reaches).
* **TOP**: IoU of the occupied state on the temporal-overlap samples (its balanced subsample, as it
  trains) and the 3-class accuracy against the same class prior.

The trivial predictors are numpy on the targets and the current scan only (:func:`class_prior`,
:func:`last_observed_depth`; unit tests in ``tests/benchmarks/test_pretext_quality.py``).

It also prints the **coverage** of the dense baselines' BEV necks: the share of query cells (4DOcc:
the cells of the future returns; UnO: its queries, and its occupied ones) with no input point
within the neck's receptive field (:func:`topmos.models.bev.uncovered_share`, radius
:meth:`BEVNeck.receptive_radius`), before (current scan only, the plain 5-layer stack) and after
(all input time slices, the context stage), at the ``cpu-small`` and the ``paper`` grids.

``--methods also_own``: ALSO with its own encoder inputs for the preset's layout (nuScenes:
intensity; KITTI: xyz + intensity). ``--eval-at 200 --steps 250``: also evaluate the snapshot after
step 200 of the same run (the 250-step schedule's learning rate is not yet 0 there).

    python benchmarks/pretext_quality.py                        # 4 methods x 3 seeds, CPU
    python benchmarks/pretext_quality.py --methods uno --seeds 0 --steps 20
    python benchmarks/pretext_quality.py --methods also,also_own --steps 250 --eval-at 200
    python benchmarks/pretext_quality.py --summarise a.json b.json   # the table of --json files
    python benchmarks/pretext_quality.py --coverage-only
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

METHODS = ("top", "also", "occ4d", "uno")
#: variants: name -> (pre-training method, what differs); ``also_own``: ALSO with its own encoder
#: input for the preset's layout (nuScenes: intensity; KITTI: xyz + intensity)
VARIANTS = {"also_own": "also"}


# -- trivial predictors (numpy; no model, no topmos torch code) --------------------------------
def binary_scores(pred: np.ndarray, label: np.ndarray) -> dict[str, float]:
    """Accuracy and IoU of the positive ("occupied") class of boolean predictions."""
    pred, label = np.asarray(pred, bool), np.asarray(label, bool)
    union = np.sum(pred | label)
    return {
        "accuracy": float(np.mean(pred == label)) if len(label) else float("nan"),
        "iou_occupied": float(np.sum(pred & label) / union) if union else 0.0,
    }


def confusion(pred: np.ndarray, label: np.ndarray, n: int) -> list[list[int]]:
    """(n, n) counts, row = true class, column = predicted class (what a model predicts)."""
    pred, label = np.asarray(pred, np.int64), np.asarray(label, np.int64)
    return np.bincount(label * n + pred, minlength=n * n).reshape(n, n).tolist()


def class_prior(train_labels: np.ndarray, eval_labels: np.ndarray, occupied: int = 1) -> dict:
    """The constant predictors' scores on ``eval_labels`` (integer classes).

    accuracy: always the most frequent class of ``train_labels``; iou_occupied: always
    ``occupied`` (the best IoU a constant reaches: predicting any other class gives 0).
    """
    train_labels = np.asarray(train_labels).astype(np.int64)
    eval_labels = np.asarray(eval_labels).astype(np.int64)
    majority = int(np.bincount(train_labels).argmax())
    return {
        "accuracy": float(np.mean(eval_labels == majority)),
        "iou_occupied": float(np.mean(eval_labels == occupied)),
        "majority": majority,
    }


def slab(
    origin: np.ndarray, direction: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(t_in, t_out) (R,): where the rays ``origin + t direction`` (unit) enter / leave the box
    ``[lower, upper]`` (t_in clipped at 0; t_out < t_in: missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lower - origin) / direction
        t1 = (upper - origin) / direction
    flat = direction == 0
    inside = (origin >= lower) & (origin <= upper)
    tmin = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(t0, t1))
    tmax = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(t0, t1))
    return np.maximum(tmin.max(axis=1), 0.0), tmax.min(axis=1)


def last_observed_depth(
    origin: np.ndarray,
    end: np.ndarray,
    observed: np.ndarray,
    lower: tuple[float, float, float],
    upper: tuple[float, float, float],
    cell: float,
    step_cells: float = 0.05,
) -> dict[str, np.ndarray]:
    """Depth of rays ``origin -> end`` (R, 3) through the cells occupied by ``observed`` (N, 3).

    The grid: ``[lower, upper)`` cut into cubic cells of ``cell`` m. Each ray is sampled every
    ``step_cells`` cells from where it enters the grid to where it leaves it; the first sample in
    an occupied cell gives that cell, and ``entry`` / ``exit`` are the exact distances at which the
    ray enters / leaves it; a ray meeting no occupied cell ends at the grid exit (both). Returns
    ``entry``, ``exit``, ``target`` (the true range clipped at the grid exit) and ``valid`` (the
    ray enters the grid before its return), all (R,) in metres.
    """
    o = np.asarray(origin, np.float64)
    e = np.asarray(end, np.float64)
    lo, up = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    shape = np.round((up - lo) / cell).astype(np.int64)
    rng = np.linalg.norm(e - o, axis=1)
    u = (e - o) / np.maximum(rng, 1e-12)[:, None]
    t_in, t_out = slab(o, u, lo, up)
    valid = (rng > 1e-9) & (t_out > t_in) & (rng > t_in)
    occ = np.zeros(int(np.prod(shape)), bool)
    ijk = np.floor((np.asarray(observed, np.float64) - lo) / cell).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
    occ[np.ravel_multi_index(ijk[inside].T, shape)] = True
    entry, exit_ = t_out.copy(), t_out.copy()
    step = step_cells * cell
    for r in np.flatnonzero(valid):
        ts = np.arange(t_in[r] + 0.5 * step, t_out[r], step)
        c = np.floor((o[r] + ts[:, None] * u[r] - lo) / cell).astype(np.int64)
        c = np.clip(c, 0, shape - 1)
        hit = np.flatnonzero(occ[np.ravel_multi_index(c.T, shape)])
        if len(hit):
            box_lo = lo + c[hit[0]] * cell
            a, b = slab(o[r : r + 1], u[r : r + 1], box_lo, box_lo + cell)
            entry[r], exit_[r] = a[0], b[0]
    target = np.minimum(rng, np.maximum(t_out, 0.0))
    return {"entry": entry, "exit": exit_, "target": target, "valid": valid}


# -- the runs ----------------------------------------------------------------------------------
def layout_of(preset: str) -> str:
    """The dataset layout a simulator preset writes (``nuscenes*``: nuScenes, else KITTI)."""
    return "nuscenes" if preset.startswith("nuscenes") else "kitti"


def method_overrides(args: argparse.Namespace, method: str) -> list[str]:
    """Every method gets the same data, window, encoder and batch; the dense ones their future
    horizon = the window's; a variant its method and its difference."""
    variant, method = method, VARIANTS.get(method, method)
    sets = [f"method={method}"]
    if variant == "also_own":
        from topmos.pretext.also import also_own_inputs

        sets.append(f"model.input_features={also_own_inputs(layout_of(args.preset))}")
    sets += [
        f"data.window.n_input={args.n_input}",
        f"data.window.n_past={args.n_adjacent}",
        f"data.window.n_future={args.n_adjacent}",
        f"data.window.crop=[[-{args.extent}, {args.extent}], [-{args.extent}, {args.extent}], "
        "[-4.5, 4.5]]",
        "data.max_samples=null",
        f"model.engine={args.engine}",
        f"train.batch_size={args.batch}",
    ]
    area = f"[[-{args.extent}, {args.extent}], [-{args.extent}, {args.extent}], [-4.5, 4.5]]"
    if method in ("occ4d", "uno"):
        sets += [f"pretext.n_future={args.n_adjacent}", f"pretext.area={area}"]
    return sets + list(args.set)


def simulate(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Training and held-out streets (other seeds), thinned, and TOP's overlap cache of both."""
    from topmos.config import PreprocessConfig, build
    from topmos.data.overlap.cache import OverlapCache
    from topmos.data.overlap.preprocess import preprocess
    from topmos.data.scan import InMemorySequence
    from topmos.data.simulator import simulate_keyframes

    def street(seed: int, name: str) -> InMemorySequence:
        seq = simulate_keyframes(args.preset, args.keyframes, seed=seed)
        scans = [s.select(np.arange(len(s)) % args.thin == 0) for s in seq.scans]
        return InMemorySequence(scans, name=name, beam_divergence=seq.beam_divergence)

    train = [street(100 + i, f"train{i}") for i in range(args.train_streets)]
    held = [street(900 + i, f"heldout{i}") for i in range(args.eval_streets)]
    window = build("pretrain", "cpu-small", overrides=method_overrides(args, "top")).data.window
    cache = tmp / "cache"
    preprocess(train + held, cache, PreprocessConfig(window=window), progress=False)
    return {"train": train, "held": held, "cache": OverlapCache(cache)}


def labels_of(method: str, targets: dict[str, Any]) -> np.ndarray:
    """The integer class labels of a batch's targets (what the prior is computed from)."""
    key = {"top": "overlap_label", "also": "pair_label", "uno": "label"}[method]
    return np.asarray(targets[key]).astype(np.int64)


def train(
    args: argparse.Namespace,
    method: str,
    seed: int,
    data: dict[str, Any],
    on_step: Any = None,
):
    """Pre-train one method from scratch; returns (module, training labels, seconds per step,
    config). ``on_step(step, module, labels so far, cfg)`` is called after each step of
    ``args.eval_at`` (snapshots of the same run; the module is put back in training mode)."""
    import torch
    from torch.utils.data import DataLoader

    from topmos.config import build
    from topmos.training.datamodule import EpochSampler, PretrainCollate, PretrainDataset
    from topmos.training.module import PretrainModule
    from topmos.training.schedule import warmup_cosine

    cfg = build("pretrain", "cpu-small", overrides=method_overrides(args, method))
    method = VARIANTS.get(method, method)
    torch.manual_seed(seed)
    module = PretrainModule(cfg)
    task = module.task
    cache = data["cache"] if task.needs_overlap_cache else None
    ds = PretrainDataset(data["train"], task, cfg.data, cfg.augment.build(), seed=seed, cache=cache)
    sampler = EpochSampler(len(ds), seed=seed)
    loader = DataLoader(
        ds,
        batch_size=cfg.train.batch_size,
        sampler=sampler,
        drop_last=True,
        collate_fn=PretrainCollate(task),
        num_workers=0,
    )
    o = cfg.optim
    opt = torch.optim.AdamW(
        module.parameters(), lr=o.lr_max, betas=o.betas, weight_decay=o.weight_decay
    )
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda s: (
            warmup_cosine(s, args.steps, o.lr_start, o.lr_max, o.lr_min, o.warmup_fraction)
            / o.lr_max
        ),
    )
    module.train()
    seen: list[np.ndarray] = []
    step, epoch, t0 = 0, 0, time.perf_counter()
    while step < args.steps:
        sampler.set_epoch(epoch)
        for batch in loader:
            loss, _ = module(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if method != "occ4d":
                seen.append(labels_of(method, batch["targets"]))
            step += 1
            if on_step is not None and step in args.eval_at and step < args.steps:
                pause = time.perf_counter()
                on_step(step, module, np.concatenate(seen) if seen else np.zeros(0), cfg)
                module.train()
                t0 += time.perf_counter() - pause  # evaluation is not training time
            if step >= args.steps:
                break
        epoch += 1
    sec = (time.perf_counter() - t0) / max(step, 1)
    labels = np.concatenate(seen) if seen else np.zeros(0, np.int64)
    return module, labels, sec, cfg


def eval_samples(cfg: Any, data: dict[str, Any], per_street: int) -> list[Any]:
    """The held-out keyframes (evenly spread, at most ``per_street`` per street)."""
    from topmos.data.sample import SampleBuilder

    out = []
    for seq in data["held"]:
        keys = cfg.data.window.keyframes(len(seq))
        if not keys:
            raise SystemExit(f"{seq.name}: {len(seq)} keyframes are too few for the window")
        pick = np.unique(np.linspace(0, len(keys) - 1, per_street).round().astype(int))
        builder = SampleBuilder.from_window(seq, cfg.data.window)
        out += [builder[keys[i]] for i in pick]
    return out


def evaluate(method: str, module: Any, cfg: Any, data: dict[str, Any], args: argparse.Namespace):
    """The method's score and its trivial predictor's on the held-out keyframes."""
    method = VARIANTS.get(method, method)
    import torch

    from topmos.geometry.augment import Augmentation
    from topmos.geometry.overlap import OCCUPIED
    from topmos.models.batch import collate_inputs

    task = module.task
    module.eval()
    logits, labels, depth, target, valid, trivial = [], [], [], [], [], []
    for k, sample in enumerate(eval_samples(cfg, data, args.eval_keyframes)):
        rng = np.random.default_rng([4242, k])  # the same targets for every method and seed
        entry = (
            data["cache"].load(sample.sequence, sample.index) if task.needs_overlap_cache else None
        )
        t = task.make_targets(sample, Augmentation.identity(), rng, entry)
        item = {
            "points": sample.input_points.astype(np.float32),
            "time": sample.input_time.astype(np.int64),
            "intensity": getattr(sample, "input_intensity", None),
            "n_current": sample.n_current,
            "key": (sample.sequence, sample.index),
        }
        inputs = collate_inputs([item])
        batch = task.collate([t], [sample.n_current])
        with torch.no_grad():
            feats = _encoder_features(module.encoder, inputs, task)
            if method == "occ4d":
                r = task.render(feats, batch)
                lo, up, cell = task.grid.lower, task.grid.upper, task.grid.cell
                o, e = t["ray_origin"], t["ray_end"]
                trivial.append(
                    {
                        "current": last_observed_depth(o, e, sample.current.points, lo, up, cell),
                        "inputs": last_observed_depth(o, e, sample.input_points, lo, up, cell),
                    }
                )
                depth.append(r.depth.numpy())
                target.append(r.target.numpy())
                valid.append(r.valid.numpy())
            elif method == "top":
                x = batch["overlap_xyzt"]
                logits.append(task.predict(feats, x, batch["overlap_beam"]).argmax(1).numpy())
                labels.append(batch["overlap_label"].numpy().astype(np.int64))
            else:
                out = task(feats, batch)
                logits.append((out[:, 0] if out.ndim == 2 else out).numpy() > 0)
                labels.append(labels_of(method, batch))
    if method == "occ4d":
        v = np.concatenate(valid)
        d, tg = np.concatenate(depth)[v], np.concatenate(target)[v]
        bars = {}
        for src in ("current", "inputs"):
            tv = {key: np.concatenate([x[src][key] for x in trivial]) for key in trivial[0][src]}
            if not np.array_equal(tv["valid"], v) or not np.allclose(
                tv["target"][v], tg, atol=1e-3
            ):
                raise RuntimeError("4DOcc: the numpy rays disagree with the renderer's valid rays")
            for face in ("entry", "exit"):
                bars[f"{src}/{face}"] = float(np.abs(tv[face][v] - tg).mean())
        best = min(bars, key=bars.get)
        score = {"l1": float(np.abs(d - tg).mean())}
        return score, {"l1": bars[best], "predictor": best, "all": bars}, int(v.sum())
    pred, lab = np.concatenate(logits), np.concatenate(labels)
    if method == "top":
        scores = {
            "accuracy": float(np.mean(pred == lab)),
            **{"iou_occupied": binary_scores(pred == OCCUPIED, lab == OCCUPIED)["iou_occupied"]},
        }
        return scores, lab, OCCUPIED, confusion(pred, lab, 3)
    return binary_scores(pred, lab == 1), lab, 1, confusion(pred.astype(np.int64), lab == 1, 2)


def _encoder_features(encoder: Any, inputs: dict[str, Any], task: Any) -> Any:
    """The task's encoder output; on an older topmos (no ``encoder_features``, every
    task reads the current points) the same pass written out, so that the check runs on both."""
    try:
        from topmos.pretext.base import encoder_features
    except ImportError:
        vox = encoder.voxelize(inputs["points"], inputs["time_index"], inputs["batch_index"])
        feats = encoder.forward_voxels(vox)
        return feats.index_select(0, vox.point_to_voxel.index_select(0, inputs["current_index"]))
    return encoder_features(encoder, inputs, getattr(task, "encoder_output", "points"))


def _record(
    rows: list, args: argparse.Namespace, data: dict[str, Any], method: str, seed: int, t0: float
) -> Any:
    """A callback that evaluates ``method`` at a step and appends (and prints) its row."""

    def record(step: int, module: Any, train_labels: Any, cfg: Any, sec: Any = None) -> None:
        res = evaluate(method, module, cfg, data, args)
        if VARIANTS.get(method, method) == "occ4d":
            score, bar, n = res
        else:
            score, lab, occupied, conf = res
            prior = class_prior(train_labels, lab, occupied)
            bar, n = {k: prior[k] for k in score}, len(lab)
        extra = {} if VARIANTS.get(method, method) == "occ4d" else {"confusion": conf}
        row = {
            "method": method,
            "seed": seed,
            "input_features": cfg.model.input_features,
            "step": step,
            "schedule_steps": args.steps,
            "score": score,
            "trivial": bar,
            "n": n,
            "s_per_step": sec,
            "seconds": time.perf_counter() - t0,
            **extra,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    return record


def run_quality(args: argparse.Namespace, data: dict[str, Any]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for method in args.methods:
        for seed in args.seeds:
            record = _record(rows, args, data, method, seed, time.perf_counter())
            module, train_labels, sec, cfg = train(args, method, seed, data, record)
            record(args.steps, module, train_labels, cfg, sec)
    return rows


def _share(qs: list, sites: list, neck: Any, radius: int, occupied_only: bool) -> float:
    """:func:`uncovered_share` of per-sample (xy, sample, occupied) queries and (xy, sample)
    sites on ``neck``'s grid."""
    import torch

    from topmos.models.bev import uncovered_share

    pick = [x[2] if occupied_only else slice(None) for x in qs]
    q = np.concatenate([x[0][m] for x, m in zip(qs, pick, strict=True)])
    qb = np.concatenate([x[1][m] for x, m in zip(qs, pick, strict=True)])
    sx = np.concatenate([x[0] for x in sites])
    sb = np.concatenate([x[1] for x in sites])
    n = len(qs)
    t = torch.tensor
    return uncovered_share(
        t(q), t(qb), t(sx), t(sb), n, neck.lower_xy, neck.cell, neck.shape_yx, radius
    )


def coverage(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Share of query cells with no input point within the neck's receptive field, on
    ``--coverage-streets`` unthinned held-out streets of ``--coverage-preset``, with each
    profile's own window (6 input scans, 6 future sweeps) and grids."""
    from topmos.config import build
    from topmos.data.simulator import simulate_keyframes
    from topmos.geometry.augment import Augmentation
    from topmos.models.bev import receptive_radius
    from topmos.pretext.registry import get_pretext, pretext_settings

    streets = [
        simulate_keyframes(args.coverage_preset, args.coverage_keyframes, seed=900 + i)
        for i in range(args.coverage_streets)
    ]
    rows = []
    for profile in ("cpu-small", "paper"):
        for method in ("occ4d", "uno"):
            cfg = build("pretrain", profile, overrides=[f"method={method}"])
            task = get_pretext(method)(8, pretext_settings(cfg))
            neck = task.neck
            samples = eval_samples(cfg, {"held": streets}, args.eval_keyframes)
            qs, cur, allp = [], [], []
            for b, s in enumerate(samples):
                if method == "occ4d":  # the cells where the future rays must end
                    q = np.concatenate([a.points for a in s.adjacent if a.offset >= 1])
                    qs.append((q[:, :2], np.full(len(q), b), np.ones(len(q), bool)))
                else:
                    rng = np.random.default_rng([7, b])
                    t = task.make_targets(s, Augmentation.identity(), rng)
                    qs.append((t["query"][:, :2], np.full(len(t["query"]), b), t["label"] > 0.5))
                cur.append((s.current.points[:, :2], np.full(len(s.current), b)))
                allp.append((s.input_points[:, :2], np.full(len(s.input_points), b)))

            plain = receptive_radius(neck.n_layers, 0)
            now = neck.receptive_radius()
            for name in ("all", "occupied") if method == "uno" else ("returns",):
                occupied_only = name == "occupied"
                rows.append(
                    {
                        "profile": profile,
                        "method": method,
                        "queries": name,
                        "cell_m": neck.cell,
                        "before_radius": plain,
                        "before": _share(qs, cur, neck, plain, occupied_only),
                        "slices_only": _share(qs, allp, neck, plain, occupied_only),
                        "after_radius": now,
                        "after": _share(qs, allp, neck, now, occupied_only),
                        "context_levels": neck.context_levels,
                        "time_slices": neck.splat.time_slices,
                        "samples": len(samples),
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        f"{'method':<8} {'step':>5} {'metric':<13} {'model (mean +- sd over seeds)':>30} "
        f"{'trivial':>9} {'beats':>6} {'s/step':>7}"
    ]
    for method, step in dict.fromkeys((r["method"], r.get("step")) for r in rows):
        rs = [r for r in rows if r["method"] == method and r.get("step") == step]
        timed = [r["s_per_step"] for r in rows if r["method"] == method and r["s_per_step"]]
        for metric in rs[0]["score"]:
            v = [r["score"][metric] for r in rs]
            bar = [float(r["trivial"][metric]) for r in rs]
            lower = metric == "l1"
            wins = sum((a < b) if lower else (a > b) for a, b in zip(v, bar, strict=True))
            sd = statistics.stdev(v) if len(v) > 1 else 0.0
            lines.append(
                f"{method:<8} {step if step is not None else '':>5} {metric:<13} "
                f"{statistics.mean(v):>21.4f} +- {sd:.4f} "
                f"{statistics.mean(bar):>9.4f} {wins:>3}/{len(v):<2} "
                f"{statistics.mean(timed) if timed else float('nan'):>7.2f}"
            )
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"of {', '.join((*METHODS, *VARIANTS))} (also_own: ALSO with its own inputs)",
    )
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=200, help="optimiser steps (the schedule's length)")
    p.add_argument(
        "--eval-at",
        default="",
        help="also evaluate after these steps of the same run (e.g. 200 with --steps 250: a "
        "snapshot of the longer schedule, its learning rate not yet decayed)",
    )
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--preset", default="nuscenes-small")
    p.add_argument("--keyframes", type=int, default=14, help="keyframes per street")
    p.add_argument("--train-streets", type=int, default=2)
    p.add_argument("--eval-streets", type=int, default=2)
    p.add_argument("--eval-keyframes", type=int, default=3, help="held-out keyframes per street")
    p.add_argument("--thin", type=int, default=3, help="keep every k-th point of each scan")
    p.add_argument("--extent", type=float, default=40.0, help="crop and grids: +-extent m in x, y")
    p.add_argument("--n-input", type=int, default=3)
    p.add_argument("--n-adjacent", type=int, default=3, help="past and future adjacent scans")
    p.add_argument("--engine", default="auto", choices=("auto", "spconv", "torch"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--coverage-only", action="store_true")
    p.add_argument("--no-coverage", action="store_true", help="the quality check only")
    p.add_argument("--coverage-preset", default="nuscenes", help="sensor of the coverage streets")
    p.add_argument("--coverage-streets", type=int, default=2)
    p.add_argument("--coverage-keyframes", type=int, default=14, help="(6 input + 6 future)")
    p.add_argument("--set", action="append", default=[], help="extra KEY=VALUE for every method")
    p.add_argument("--json", help="write all rows here")
    p.add_argument(
        "--summarise",
        nargs="+",
        metavar="JSON",
        help="print the table of rows written with --json (several files: their rows together) "
        "and exit",
    )
    args = p.parse_args()
    if args.summarise:
        rows = [r for f in args.summarise for r in json.loads(Path(f).read_text())["quality"]]
        rows.sort(key=lambda r: (r["method"], r.get("step") or 0, r["seed"]))
        print("\n".join(summarise(rows)))
        return
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    args.seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    args.eval_at = {int(s) for s in args.eval_at.split(",") if s.strip()}
    if any(not 0 < s < args.steps for s in args.eval_at):
        p.error(f"--eval-at {sorted(args.eval_at)}: each step must lie in 1..{args.steps - 1}")
    unknown = set(args.methods) - set(METHODS) - set(VARIANTS)
    if unknown:
        p.error(
            f"unknown methods {sorted(unknown)}; choose from {', '.join((*METHODS, *VARIANTS))}"
        )

    import torch

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="topmos_quality_") as tmp:
        t0 = time.perf_counter()
        data = simulate(args, Path(tmp))
        print(
            f"data: {args.preset} (synthetic), {args.train_streets} training + {args.eval_streets} "
            f"held-out streets of {args.keyframes} keyframes, every {args.thin}. point, "
            f"{args.n_input} input scans, {args.n_adjacent} past/future, +-{args.extent} m "
            f"({time.perf_counter() - t0:.0f} s); {args.steps} steps, batch {args.batch}, "
            f"seeds {args.seeds}, {args.threads} thread(s)",
            flush=True,
        )
        try:
            cov = [] if args.no_coverage else coverage(args)
        except ImportError as e:  # an older topmos has no coverage helpers
            print(f"coverage skipped: {e}", flush=True)
            cov = []
        rows = [] if args.coverage_only else run_quality(args, data)
    print("\ncoverage: share of query cells with no input point within the receptive field")
    print(
        f"{'profile':<10} {'method':<6} {'queries':<9} {'cell m':>6} {'before (r, share)':>20} "
        f"{'all slices, r before':>21} {'after (r, share)':>20}"
    )
    for c in cov:
        print(
            f"{c['profile']:<10} {c['method']:<6} {c['queries']:<9} {c['cell_m']:>6} "
            f"{c['before_radius']:>6} {100 * c['before']:>11.2f} % "
            f"{100 * c['slices_only']:>19.2f} % {c['after_radius']:>6} "
            f"{100 * c['after']:>11.2f} %"
        )
    if rows:
        print()
        print("\n".join(summarise(rows)))
    if args.json:
        Path(args.json).write_text(json.dumps({"coverage": cov, "quality": rows}, indent=1))


if __name__ == "__main__":
    main()
