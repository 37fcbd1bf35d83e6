"""The demo: the whole method end to end on a small synthetic world (``topmos demo``).

Stages (each calls the component's Python API, never a subprocess):

1. simulate a small street dataset with the reduced nuScenes sensor (``nuscenes-small``: 32 beams,
   272 azimuth steps, ego-body returns) and write it in the nuScenes layout, with a
   ``splits.json`` naming the ``train`` and ``val`` scenes (``val`` is the test split, as the
   official nuScenes val is in the paper);
2. pre-process the training scenes (the temporal overlapping points cache of ``topmos preprocess``);
3. pre-train the encoder with TOP (``cpu-small`` profile) and export it;
4. fine-tune twice with identical settings and seed on the same small labelled fraction: from the
   TOP encoder and from scratch (validation carved from the training scenes, a best checkpoint per
   metric);
5. evaluate all four selected checkpoints on the test scenes, print the side-by-side table and
   draw one test scan under both models (TP / FP / FN / TN).

The numbers of a run this short on synthetic data are a smoke test of the pipeline, not the
paper's result.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from topmos.config import FinetuneConfig, PreprocessConfig, PretrainConfig, build
from topmos.data.overlap.preprocess import preprocess
from topmos.data.registry import open_dataset, open_sequences
from topmos.data.writers.nuscenes import scene_names
from topmos.evaluation.metrics import comparison_table, point_outcomes
from topmos.io import atomic_write
from topmos.mos.checkpoint import load_mos_checkpoint
from topmos.mos.evaluate import evaluate_model
from topmos.pipelines.finetune import run_finetune
from topmos.pipelines.pretrain import run_pretrain
from topmos.pipelines.simulate import SimulateConfig, simulate_dataset
from topmos.training.export import export_encoder
from topmos.viz.mos import plot_mos_side_by_side

DISCLAIMER = (
    "These numbers come from a few minutes of CPU training on a tiny synthetic world: they are a "
    "smoke test showing that the pipeline runs end to end, NOT the paper's result (the paper "
    "pre-trains on all of nuScenes for 50 epochs and fine-tunes for 400+ epochs on GPUs)."
)


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run (the defaults are sized for <= 15 minutes on 2 CPU cores)."""

    preset: str = "nuscenes-small"
    train_scenes: int = 6  # one is carved off for validation, the rest is the few-shot pool
    test_scenes: int = 2
    keyframes: int = 16  # 2 Hz keyframes per scene (8 s)
    seed: int = 0
    fraction: float = 0.2  # labelled fraction of the training scenes (at least one scene)
    pretrain_epochs: int = 3
    pretrain_samples: int = 16  # keyframes per pre-training epoch (seeded subset)
    finetune_epochs: int = 15
    # a few hundred steps: 2x the cpu-small lr, and moving points (about 3 % of the labelled
    # ones) weighted 10x in the BCE; without it the first ~100 steps predict everything static
    finetune_lr: float = 2e-3
    pos_weight: float | None = 10.0
    val_max_scans: int | None = 6
    test_max_scans: int | None = 12
    batch_size: int = 2
    workers: int = 1  # data-loader / pre-processing worker processes
    progress: bool = True
    # extra overrides of the two configs ("key=value" text or (key, value) pairs)
    overrides_pretrain: tuple[str | tuple[str, Any], ...] = ()
    overrides_finetune: tuple[str | tuple[str, Any], ...] = ()


#: a shrunken run for tests and a first look (about a minute)
QUICK = DemoSettings(
    train_scenes=3,
    test_scenes=1,
    keyframes=13,  # the smallest scene with one full pre-training window (6 past + 6 future)
    fraction=0.3,  # one of the 3 training scenes
    pretrain_epochs=1,
    pretrain_samples=2,
    finetune_epochs=2,
    val_max_scans=3,
    test_max_scans=3,
    workers=0,
)


@dataclass
class DemoResult:
    out: Path
    reports: dict[str, Any]  # column name -> MOSReport
    picture: Path | None
    seconds: dict[str, float] = field(default_factory=dict)
    labelled: list[str] = field(default_factory=list)


def _stage(console: Any, n: int, text: str) -> None:
    console.rule(f"[bold]{n}/5  {text}")


def simulate_demo_data(s: DemoSettings, root: Path, console: Any) -> tuple[list[str], list[str]]:
    """Simulate and write the scenes; returns (train scene names, test scene names)."""
    version = "v1.0-trainval"
    n = s.train_scenes + s.test_scenes
    names = scene_names(version, n)
    train, test = names[: s.train_scenes], names[s.train_scenes :]
    config = SimulateConfig(
        preset=s.preset,
        sequences=n,
        scans=s.keyframes,
        seed=s.seed,
        format="nuscenes",
        keyframes_only=True,
        names=names,
        version=version,
        splits={"train": train, "val": test},  # "val" is the test split, as nuScenes val
    )
    simulate_dataset(config, root, progress=s.progress, console=console)
    return train, test


def run_demo(out: Path, settings: DemoSettings = DemoSettings(), console: Any = None) -> DemoResult:
    """Run the five stages into ``out`` (which must not hold a previous demo); see the module doc."""
    console = console or Console()
    s = settings
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: not empty; choose another --out (or delete it)")
    out.mkdir(parents=True, exist_ok=True)
    data, cache = out / "data", out / "cache"
    times: dict[str, float] = {}
    t_all = time.perf_counter()
    common = [
        ("train.cpu_threads", 1),
        ("train.num_workers", s.workers),
        ("train.batch_size", s.batch_size),
        ("train.seed", s.seed),
        *([] if s.progress else [("train.progress_bar", False)]),
    ]

    # 1. data --------------------------------------------------------------------------------
    _stage(console, 1, "simulate a small nuScenes-like dataset")
    t = time.perf_counter()
    train, test = simulate_demo_data(s, data, console)
    times["simulate"] = time.perf_counter() - t
    console.print(
        f"{len(train)} training + {len(test)} test scenes x {s.keyframes} keyframes "
        f"({s.preset} sensor) -> {data}"
    )

    # 2. overlap cache -----------------------------------------------------------------------
    _stage(console, 2, "pre-process: temporal overlapping points (topmos preprocess)")
    t = time.perf_counter()
    pcfg: PretrainConfig = build(
        "pretrain",
        "cpu-small",
        overrides=[
            ("method", "top"),
            ("train.epochs", s.pretrain_epochs),
            ("data.max_samples", s.pretrain_samples),
            *common,
            *s.overrides_pretrain,
        ],
    )
    # the cache is built with the pre-training run's sample window
    prep = PreprocessConfig(window=pcfg.data.window, seed=s.seed)
    rep = preprocess(
        open_sequences(data, pcfg.data),
        cache,
        prep,
        workers=max(1, s.workers),
        progress=s.progress,
    )
    times["preprocess"] = time.perf_counter() - t
    console.print(f"{rep.computed} keyframes pre-processed in {rep.seconds:.1f} s -> {cache}")

    # 3. pre-training -------------------------------------------------------------------------
    _stage(console, 3, "pre-train the 4D encoder with TOP (cpu-small)")
    t = time.perf_counter()
    pre = run_pretrain(pcfg, data, cache, out / "pretrain")
    if pre.last_checkpoint is None:
        raise RuntimeError(f"{out / 'pretrain'}: pre-training wrote no checkpoint")
    encoder = export_encoder(pre.last_checkpoint, out / "encoder_top.pt")
    times["pretrain"] = time.perf_counter() - t
    console.print(f"{pre.global_step} steps; encoder exported to {encoder}")

    # 4. fine-tuning --------------------------------------------------------------------------
    _stage(console, 4, "few-shot MOS fine-tuning: from TOP and from scratch, same settings/seed")
    fcfg: FinetuneConfig = build(
        "finetune",
        "cpu-small",
        overrides=[
            ("fewshot.fraction", s.fraction),
            ("fewshot.seed", s.seed),
            ("fewshot.val_max_scans", s.val_max_scans or None),
            ("fewshot.test_max_scans", s.test_max_scans or None),
            ("fewshot.test_split", "val"),
            ("train.epochs", s.finetune_epochs),
            ("optim.lr", s.finetune_lr),
            ("loss.pos_weight", s.pos_weight or None),
            *common,
            *s.overrides_finetune,
        ],
    )
    runs = {}
    for name, init in (("TOP", encoder), ("scratch", None)):
        t = time.perf_counter()
        console.print(f"[bold]fine-tune {name}[/bold]")
        runs[name] = run_finetune(
            fcfg, data, out / f"finetune_{name.lower()}", init=init, console=console
        )
        times[f"finetune_{name.lower()}"] = time.perf_counter() - t

    # 5. results ------------------------------------------------------------------------------
    _stage(console, 5, "test-split results")
    t = time.perf_counter()
    reports = {}
    for metric, label in (("recall_obj", "Recall_obj"), ("iou_wo", "IoU_w/o")):
        for name in ("scratch", "TOP"):
            if metric in runs[name].test:
                reports[f"{name}\n(sel. {label})"] = runs[name].test[metric]
    picture = _picture(runs, data, fcfg, out / "demo_mos_bev.png")
    times["results"] = time.perf_counter() - t
    times["total"] = time.perf_counter() - t_all
    labelled = runs["TOP"].split.train
    console.print(
        comparison_table(
            reports,
            title=f"test split ({', '.join(test)}) [%]; labelled: {', '.join(labelled)} "
            f"({s.fraction:g} of the training scenes)",
        )
    )
    if picture is not None:
        console.print(f"picture (one test scan, scratch vs TOP): {picture}")
    console.print(
        "wall time: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in times.items() if k != "total")
        + f"; total {times['total'] / 60:.1f} min"
    )
    console.print(f"[bold yellow]{DISCLAIMER}[/bold yellow]")
    summary = {
        "settings": asdict(s),
        "seconds": times,
        "labelled_scenes": labelled,
        "validation_scenes": runs["TOP"].split.val,
        "test_scenes": test,
        "results": {k.replace("\n", " "): r.to_dict() for k, r in reports.items()},
        "picture": str(picture) if picture else None,
        "note": DISCLAIMER,
    }
    atomic_write(out / "demo_summary.json", json.dumps(summary, indent=2))
    return DemoResult(out, reports, picture, times, labelled)


def _picture(runs: dict[str, Any], data: Path, cfg: Any, path: Path) -> Path | None:
    """One test scan (the one with the most moving non-ego points) under both IoU_w/o-selected
    models."""
    ckpts = {n: r.best.get("iou_wo") for n, r in runs.items()}
    if any(c is None for c in ckpts.values()):
        return None
    seq = open_dataset(data).sequences("val")[0]

    def moving_points(scan: Any) -> int:
        if scan.mos is None:
            return 0
        ego = scan.ego_mask if scan.ego_mask is not None else np.zeros(len(scan), bool)
        return int(((scan.mos == 1) & ~ego).sum())

    counts = [moving_points(seq[k]) for k in range(len(seq))]
    k = int(np.argmax(counts))
    scan = seq[k]
    outcomes, titles = [], []
    for name in ("scratch", "TOP"):
        net, c = load_mos_checkpoint(ckpts[name])
        _, kept, _ = evaluate_model(
            net, [seq], c.data, keyframes=[(0, k)], keep={(seq.name, k)}, progress=False
        )
        state = kept[(seq.name, k)]
        outcomes.append(point_outcomes(state == 1, scan.mos, scan.ego_mask))
        titles.append(f"{name} (selected by IoU_w/o)")
    return plot_mos_side_by_side(
        scan.points,
        outcomes,
        titles,
        path,
        boxes=scan.boxes,
        extent=40.0,
        suptitle=f"{seq.name} keyframe {k}: green TP, red FP, blue FN (ego / unknown: tan)",
    )
