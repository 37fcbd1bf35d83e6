"""`topmos finetune`, `topmos evaluate` and `topmos predict`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import typer

from topmos.cli.app import (
    alias,
    app,
    console,
    data_options,
    device_of,
    reader_options,
    typed,
    usage,
    warn_paper_on_cpu,
)
from topmos.config import PAPER_FRACTIONS, FinetuneConfig, build

#: help of --threads (the measurement behind the default: docs/reliability.md)
THREADS_HELP = (
    "CPU threads for the network (default: the checkpoint's train.cpu_threads, else 1: the "
    "robust choice on a loaded machine, docs/reliability.md)"
)


def _passive_openmp() -> None:
    """OpenMP threads that sleep instead of spinning while they wait (unless the user chose):
    beside other CPU load, 2 threads with OpenMP's default waiting were 9-16x slower than 1
    thread, 2 passive ones within 1.6x of the best choice (docs/reliability.md). Only effective
    before torch is imported, which the commands do after this."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@app.command("finetune")
def finetune(
    data: Path = typer.Argument(..., help="labelled dataset folder (KITTI / nuScenes layout)"),
    out: Path = typer.Option(..., "--out", help="run folder: checkpoints, logs, test reports"),
    init: Path | None = typer.Option(
        None,
        "--init",
        help="encoder weights: an `export-encoder` file or a pre-training checkpoint "
        "(only the encoder is taken); omit to train from scratch",
    ),
    fraction: float | None = typer.Option(
        None,
        "--fraction",
        help="labelled fraction of the training split (its sequences, or scans with "
        "fewshot.unit=scan): 0.05|0.1|0.2|0.5|1.0",
    ),
    seed: int | None = typer.Option(None, "--seed", help="seed of the subset and the run"),
    task: str | None = typer.Option(
        None,
        "--task",
        help="mos (default) | semseg: semantic segmentation over the dataset's classes "
        "(nuScenes 16, SemanticKITTI 19), selected by validation mIoU",
    ),
    profile: str = typer.Option(
        "paper", "--profile", help="paper (nuScenes) | kitti (SemanticKITTI transfer) | cpu-small"
    ),
    config: Path | None = typer.Option(None, "--config", help="YAML file with overrides"),
    set_: list[str] = typer.Option(
        [], "--set", help="override a setting, e.g. --set train.epochs=50 (repeatable)"
    ),
    option: list[str] | None = typer.Option(
        None, "--option", "-o", help="reader KEY=VALUE (= --set data.options.KEY=VALUE)"
    ),
    devices: int = typer.Option(1, "--devices", help="devices (processes) per node"),
    num_nodes: int = typer.Option(1, "--num-nodes", help="nodes (multi-node DDP)"),
    accelerator: str = typer.Option("auto", "--accelerator", help="cpu | gpu | auto"),
    resume: bool = typer.Option(False, "--resume", help="continue from RUN_DIR/ckpt/last.ckpt"),
    resume_from: Path | None = typer.Option(
        None,
        "--resume-from",
        help="continue from this checkpoint of the run (e.g. RUN_DIR/ckpt/best_iou_wo.ckpt)",
    ),
    no_test: bool = typer.Option(False, "--no-test", help="skip the test-split evaluation"),
    print_config: bool = typer.Option(
        False, "--print-config", help="print the resolved config and exit"
    ),
) -> None:
    """Few-shot MOS fine-tuning with model selection by Recall_obj and by IoU_w/o (--task semseg:
    semantic segmentation, selected by mIoU).

    A seeded subset (--fraction) of the training sequences is labelled; a disjoint validation set
    is carved from the training split; the best checkpoint for each metric is tested at the end.

        topmos finetune DATA --init encoder.pt --fraction 0.1 --out runs/ft_top_10
        topmos finetune DATA --task semseg --init encoder.pt --fraction 0.1 --out runs/seg_top_10
    """
    from topmos.evaluation.metrics import comparison_table, format_percent
    from topmos.pipelines.finetune import run_finetune

    items = [
        *set_,
        *data_options(option),
        *typed(task=task, fewshot__fraction=fraction, fewshot__seed=seed, train__seed=seed),
    ]
    cfg: FinetuneConfig = build("finetune", profile, config, items)
    if print_config:
        typer.echo(cfg.to_yaml())
        raise typer.Exit()
    warn_paper_on_cpu(profile, accelerator)
    out_console = console()
    if cfg.fewshot.fraction not in PAPER_FRACTIONS:
        out_console.print(
            f"[yellow]note: fraction {cfg.fewshot.fraction:g} is not one of the paper's "
            f"{', '.join(f'{f:g}' for f in PAPER_FRACTIONS)}[/yellow]"
        )
    result = run_finetune(
        cfg,
        data,
        out,
        init=init,
        resume=resume_from if resume_from is not None else resume,
        test=not no_test,
        devices=devices,
        num_nodes=num_nodes,
        accelerator=accelerator,
        console=out_console,
    )
    if not result.is_global_zero:
        return
    for m, info in result.selection.items():
        out_console.print(
            f"best {m}: {format_percent(info['value'])} % (validation) at epoch {info['epoch']}, "
            f"step {info['step']} -> {info['path']}"
        )
    if result.test and result.task == "semseg":
        for m, r in result.test.items():
            out_console.print(r.table(title=f"best {m}, test split {result.test_split!r}"))
    elif result.test:
        names = {m: f"best {m}" for m in result.test}
        out_console.print(
            comparison_table(
                {names[m]: r for m, r in result.test.items()},
                title=f"test split {result.test_split!r} [%]",
            )
        )
    out_console.print(f"run folder: {result.run_dir} (summary.json)")
    best = next(iter(result.best.values()), None) if result.best else None
    if best is not None:
        typer.echo(f"next: topmos evaluate {best} {data} --out eval/ --pictures 4")


@app.command("evaluate")
def evaluate(
    checkpoint: Path = typer.Argument(..., help="a `topmos finetune` checkpoint (.ckpt)"),
    data: Path = typer.Argument(..., help="labelled dataset folder"),
    split: str | None = typer.Option(
        None, "--split", help="split to evaluate (default: the dataset's labelled test/val split)"
    ),
    out: Path | None = typer.Option(
        None, "--out", help="folder for metrics.json, predictions/ and pictures/"
    ),
    write_predictions: bool = typer.Option(
        False,
        "--write-predictions",
        help="write per-scan predictions (.label for KITTI layout, .npy otherwise; semseg: "
        "the nuScenes-lidarseg submission folder or SemanticKITTI .label files)",
    ),
    pictures: int = typer.Option(
        0,
        "--pictures",
        help="BEV pictures (TP/FP/FN/TN; semseg: ground truth beside prediction) of this many "
        "scans, evenly spread",
    ),
    batch_size: int = typer.Option(1, "--batch-size"),
    num_workers: int = typer.Option(0, "--num-workers"),
    accelerator: str = typer.Option("auto", "--accelerator", help="cpu | gpu | auto"),
    device: str | None = typer.Option(None, "--device", hidden=True, help="old --accelerator"),
    option: list[str] | None = typer.Option(
        None, "--option", "-o", help="reader KEY=VALUE (over the checkpoint's data.options)"
    ),
    max_scans: int | None = typer.Option(
        None, "--max-scans", help="evaluate a seeded subset of this many scans"
    ),
    all_scans: bool = typer.Option(
        False,
        "--all-scans",
        help="evaluate every labelled scan, also those without a full input window (the first "
        "of each sequence get the history they have); default: as the checkpoint's "
        "data.window.full_window",
    ),
    threads: int | None = typer.Option(None, "--threads", min=1, help=THREADS_HELP),
) -> None:
    """Recall_obj, IoU_w/o and IoU of a fine-tuned checkpoint on a dataset split (a semseg
    checkpoint: per-class IoU and mIoU, and the confusion matrix)."""
    _passive_openmp()
    from topmos.pipelines.evaluate import evaluate_checkpoint

    out_console = console()
    if out is None and (write_predictions or pictures > 0):
        usage("--write-predictions and --pictures need --out")
    res = evaluate_checkpoint(
        checkpoint,
        data,
        split=split,
        out_dir=out,
        write_predictions=write_predictions,
        pictures=pictures,
        batch_size=batch_size,
        num_workers=num_workers,
        device=device_of(alias(accelerator, device, "--accelerator", "--device", "auto")),
        max_scans=max_scans,
        console=out_console,
        all_scans=all_scans,
        threads=threads,
        options=reader_options(option),
    )
    out_console.print(res.report.table(title=f"{checkpoint.name} on {data}, split {res.split!r}"))
    if res.excluded_scans:
        out_console.print(f"{res.excluded_scans} scans not evaluated: {res.excluded_reason}")
    out_console.print(
        f"{res.num_scans} scans in {res.seconds:.1f} s ({res.num_scans / max(res.seconds, 1e-9):.2f}"
        " scans/s)"
    )
    if res.json_path is not None:
        out_console.print(f"metrics: {res.json_path}")
    if res.confusion_path is not None:
        out_console.print(f"confusion matrix: {res.confusion_path}")
    if res.predictions and out is not None:
        out_console.print(f"predictions: {len(res.predictions)} files under {out / 'predictions'}")
    if res.submission is not None:
        out_console.print(
            f"prediction files (every point filled with a class), split {res.prediction_split!r}:"
            f" mIoU {100 * res.submission.miou:.2f} % (what the official evaluator computes)"
        )
    for p in res.pictures:
        out_console.print(f"picture: {p}")


@app.command("predict")
def predict(
    checkpoint: Path = typer.Argument(..., help="a `topmos finetune` checkpoint (.ckpt)"),
    scans_dir: Path = typer.Argument(
        ..., help="folder of scans (.bin/.pcd/.ply/.npy + poses.txt), or a folder of such folders"
    ),
    poses: str | None = typer.Option(
        None,
        "--poses",
        help="poses file (or folder of <sequence>.txt) if not SCANS_DIR/poses.txt; `kiss-icp`: "
        "estimate each missing poses.txt with KISS-ICP first (extra `odometry`)",
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="folder for the outputs, OUT/<sequence>/predictions/ (default: next to the scans, "
        "<scan folder>/predictions/)",
    ),
    batch_size: int = typer.Option(1, "--batch-size"),
    accelerator: str = typer.Option("auto", "--accelerator", help="cpu | gpu | auto"),
    device: str | None = typer.Option(None, "--device", hidden=True, help="old --accelerator"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
    threads: int | None = typer.Option(None, "--threads", min=1, help=THREADS_HELP),
) -> None:
    """Moving masks for your own scans: writes <scan folder>/predictions/<scan>.npy.

    Each .npy holds one int8 per input point: 1 moving, 0 static, -1 not predicted (outside the
    model's crop or within its min_range). A semseg checkpoint writes <scan folder>/semseg/<scan>.npy
    instead: one uint8 class id per point (0 not predicted), named in semseg/classes.json. Two
    scans with the same name (x.bin and x.pcd) are refused: their outputs would be the same file.
    """
    _passive_openmp()
    from topmos.cli.own import odometry_lines
    from topmos.pipelines.evaluate import predict_folder

    out_console = console()
    kiss_icp = poses == "kiss-icp"
    options: dict[str, Any] = reader_options(option)
    if poses is not None and not kiss_icp:
        options["poses"] = Path(poses)
    res = predict_folder(
        checkpoint,
        scans_dir,
        batch_size=batch_size,
        device=device_of(alias(accelerator, device, "--accelerator", "--device", "auto")),
        console=out_console,
        estimate_poses=kiss_icp,
        threads=threads,
        out_dir=out,
        **options,
    )
    for line in odometry_lines(res.odometry) if res.odometry is not None else []:
        out_console.print(line)
    folders = sorted({str(p.parent) for p in res.paths})
    what = "class-id files" if res.task == "semseg" else "masks"
    out_console.print(f"wrote {len(res.paths)} {what} to {', '.join(folders)}")
    out_console.print(
        f"{res.num_scans} scans in {res.seconds:.1f} s: {res.scans_per_s:.2f} scans/s "
        f"({res.threads} CPU threads)"
    )
