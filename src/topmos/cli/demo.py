"""`topmos demo`: the whole method end to end on a small synthetic world.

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
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import typer

from topmos.cli.app import app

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
    fraction: float = 0.2  # labelled fraction of the pool (at least one scene)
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
    overrides_pretrain: tuple[str, ...] = ()
    overrides_finetune: tuple[str, ...] = ()


#: a shrunken run for tests and a first look (about a minute)
QUICK = DemoSettings(
    train_scenes=3,
    test_scenes=1,
    keyframes=13,  # the smallest scene with one full pre-training window (6 past + 6 future)
    fraction=0.5,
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


def simulate_dataset(s: DemoSettings, root: Path, console: Any) -> tuple[list[str], list[str]]:
    """Simulate and write the scenes; returns (train scene names, test scene names)."""
    from rich.progress import Progress

    from topmos.data.simulator import simulate_keyframes
    from topmos.data.writers.nuscenes import scene_names, write_nuscenes

    version = "v1.0-trainval"
    n = s.train_scenes + s.test_scenes
    names = scene_names(version, n)
    seqs = []
    with Progress(console=console, disable=not s.progress) as bar:
        task = bar.add_task("simulating scenes", total=n * s.keyframes)
        for i in range(n):
            seqs.append(
                simulate_keyframes(
                    s.preset,
                    s.keyframes,
                    seed=s.seed * 1000 + i,
                    name=names[i],
                    progress=lambda k, i=i: bar.update(task, completed=i * s.keyframes + k),
                )
            )
        bar.update(task, description="writing the nuScenes tables")
        write_nuscenes(seqs, root, version=version)
    train, test = names[: s.train_scenes], names[s.train_scenes :]
    splits = root / version / "splits.json"
    tmp = splits.with_name(f".splits.json.tmp{os.getpid()}")
    tmp.write_text(json.dumps({"train": train, "val": test}, indent=2))
    os.replace(tmp, splits)
    return train, test


def run_demo(out: Path, settings: DemoSettings = DemoSettings(), console: Any = None) -> DemoResult:
    """Run the five stages into ``out`` (which must not hold a previous demo); see the module doc."""
    from rich.console import Console

    from topmos.cli.finetune import comparison_table
    from topmos.data.overlap_cache import PreprocessSettings, preprocess
    from topmos.training.config import PretrainConfig
    from topmos.training.datamodule import open_sequences
    from topmos.training.export import export_encoder
    from topmos.training.finetune import run_finetune
    from topmos.training.finetune_config import FinetuneConfig
    from topmos.training.pretrain import run_pretrain

    console = console or Console()
    s = settings
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: not empty; choose another --out (or delete it)")
    out.mkdir(parents=True, exist_ok=True)
    data, cache = out / "data", out / "cache"
    times: dict[str, float] = {}
    t_all = time.perf_counter()
    threads = ["train.cpu_threads=1", f"train.num_workers={s.workers}"]
    quiet = [] if s.progress else ["train.progress_bar=false"]

    # 1. data --------------------------------------------------------------------------------
    _stage(console, 1, "simulate a small nuScenes-like dataset")
    t = time.perf_counter()
    train, test = simulate_dataset(s, data, console)
    times["simulate"] = time.perf_counter() - t
    console.print(
        f"{len(train)} training + {len(test)} test scenes x {s.keyframes} keyframes "
        f"({s.preset} sensor) -> {data}"
    )

    # 2. overlap cache -----------------------------------------------------------------------
    _stage(console, 2, "pre-process: temporal overlapping points (topmos preprocess)")
    t = time.perf_counter()
    pcfg = PretrainConfig.build(
        method="top",
        profile="cpu-small",
        overrides=[
            f"train.epochs={s.pretrain_epochs}",
            f"data.max_samples={s.pretrain_samples}",
            f"train.batch_size={s.batch_size}",
            f"train.seed={s.seed}",
            *threads,
            *quiet,
            *s.overrides_pretrain,
        ],
    )
    d = pcfg.data
    prep = PreprocessSettings(
        n_past=d.n_past,
        n_future=d.n_future,
        stride=d.stride,
        crop=d.crop,
        min_range=d.min_range,
        n_input=d.n_input,
        full_window=d.full_window,
        seed=s.seed,
    )
    rep = preprocess(
        open_sequences(data, d), cache, prep, workers=max(1, s.workers), progress=s.progress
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
    fcfg = FinetuneConfig.build(
        "cpu-small",
        overrides=[
            f"fewshot.fraction={s.fraction}",
            f"fewshot.seed={s.seed}",
            f"fewshot.val_max_scans={s.val_max_scans if s.val_max_scans else 'null'}",
            f"fewshot.test_max_scans={s.test_max_scans if s.test_max_scans else 'null'}",
            "fewshot.test_split=val",
            f"train.epochs={s.finetune_epochs}",
            f"optim.lr={s.finetune_lr}",
            f"loss.pos_weight={s.pos_weight if s.pos_weight else 'null'}",
            f"train.batch_size={s.batch_size}",
            f"train.seed={s.seed}",
            *threads,
            *quiet,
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
            f"({s.fraction:g} of the pool)",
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
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    return DemoResult(out, reports, picture, times, labelled)


def _picture(runs: dict[str, Any], data: Path, cfg: Any, path: Path) -> Path | None:
    """One test scan (the one with the most moving non-ego points) under both IoU_w/o-selected
    models."""
    import numpy as np

    from topmos.data.registry import open_dataset
    from topmos.evaluation.evaluate import evaluate_model
    from topmos.evaluation.metrics import point_outcomes
    from topmos.training.mos_module import load_mos_checkpoint
    from topmos.viz.mos import plot_mos_side_by_side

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


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("topmos-demo"), "--out", help="folder for everything it makes"),
    quick: bool = typer.Option(
        False, "--quick", help="a shrunken run (about a minute) that only checks the pipeline"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the world, the subset and the training"),
) -> None:
    """Simulate -> preprocess -> pre-train TOP -> fine-tune (TOP vs scratch) -> evaluate.

    Runs on a fresh install in <= 15 minutes on 2 CPU cores and prints the side-by-side table of
    the paper's metrics plus the path of a picture. A smoke test, not the paper's numbers.
    """
    import sys

    from rich.console import Console

    settings = replace(QUICK if quick else DemoSettings(), seed=seed)
    # a log file or pipe gets a console wide enough for the 5-column table
    console = Console() if sys.stdout.isatty() else Console(width=120)
    try:
        run_demo(out, settings, console=console)
    except (FileExistsError, RuntimeError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from exc
