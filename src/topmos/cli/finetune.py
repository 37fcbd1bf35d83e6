"""`topmos finetune`, `topmos evaluate` and `topmos predict`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from topmos.cli.app import app, fail, typed
from topmos.config import PAPER_FRACTIONS, ConfigError, FinetuneConfig, build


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
    devices: int = typer.Option(1, "--devices", help="devices (DDP processes)"),
    accelerator: str = typer.Option("auto", "--accelerator", help="cpu | gpu | auto"),
    resume: bool = typer.Option(False, "--resume", help="continue from RUN_DIR/ckpt/last.ckpt"),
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
        *typed(task=task, fewshot__fraction=fraction, fewshot__seed=seed, train__seed=seed),
    ]
    try:
        cfg: FinetuneConfig = build("finetune", profile, config, items)
    except (ConfigError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from exc
    if print_config:
        typer.echo(cfg.to_yaml())
        raise typer.Exit()
    console = Console()
    if cfg.fewshot.fraction not in PAPER_FRACTIONS:
        console.print(
            f"[yellow]note: fraction {cfg.fewshot.fraction:g} is not one of the paper's "
            f"{', '.join(f'{f:g}' for f in PAPER_FRACTIONS)}[/yellow]"
        )
    try:
        result = run_finetune(
            cfg,
            data,
            out,
            init=init,
            resume=resume,
            test=not no_test,
            devices=devices,
            accelerator=accelerator,
            console=console,
        )
    except (FileExistsError, FileNotFoundError, RuntimeError, ValueError) as exc:
        fail(exc)  # also InitError, DatasetError: ValueErrors naming the file
    if not result.is_global_zero:
        return
    for m, info in result.selection.items():
        console.print(
            f"best {m}: {format_percent(info['value'])} % (validation) at epoch {info['epoch']}, "
            f"step {info['step']} -> {info['path']}"
        )
    if result.test and result.task == "semseg":
        for m, r in result.test.items():
            console.print(r.table(title=f"best {m}, test split {result.test_split!r}"))
    elif result.test:
        names = {m: f"best {m}" for m in result.test}
        console.print(
            comparison_table(
                {names[m]: r for m, r in result.test.items()},
                title=f"test split {result.test_split!r} [%]",
            )
        )
    console.print(f"run folder: {result.run_dir} (summary.json)")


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
    device: str = typer.Option("auto", "--device", help="cpu | cuda | auto"),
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
) -> None:
    """Recall_obj, IoU_w/o and IoU of a fine-tuned checkpoint on a dataset split (a semseg
    checkpoint: per-class IoU and mIoU, and the confusion matrix)."""
    from topmos.pipelines.evaluate import evaluate_checkpoint

    console = Console()
    if out is None and (write_predictions or pictures > 0):
        raise typer.BadParameter("--write-predictions and --pictures need --out")
    try:
        res = evaluate_checkpoint(
            checkpoint,
            data,
            split=split,
            out_dir=out,
            write_predictions=write_predictions,
            pictures=pictures,
            batch_size=batch_size,
            num_workers=num_workers,
            device=device,
            max_scans=max_scans,
            console=console,
            all_scans=all_scans,
        )
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        fail(exc)  # also InitError, DatasetError: ValueErrors naming the file
    console.print(res.report.table(title=f"{checkpoint.name} on {data}, split {res.split!r}"))
    if res.excluded_scans:
        console.print(f"{res.excluded_scans} scans not evaluated: {res.excluded_reason}")
    console.print(
        f"{res.num_scans} scans in {res.seconds:.1f} s ({res.num_scans / max(res.seconds, 1e-9):.2f}"
        " scans/s)"
    )
    if res.json_path is not None:
        console.print(f"metrics: {res.json_path}")
    if res.confusion_path is not None:
        console.print(f"confusion matrix: {res.confusion_path}")
    if res.predictions and out is not None:
        console.print(f"predictions: {len(res.predictions)} files under {out / 'predictions'}")
    if res.submission is not None:
        console.print(
            f"prediction files (every point filled with a class), split {res.prediction_split!r}:"
            f" mIoU {100 * res.submission.miou:.2f} % (what the official evaluator computes)"
        )
    for p in res.pictures:
        console.print(f"picture: {p}")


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
    batch_size: int = typer.Option(1, "--batch-size"),
    device: str = typer.Option("auto", "--device", help="cpu | cuda | auto"),
) -> None:
    """Moving masks for your own scans: writes <scan folder>/predictions/<scan>.npy.

    Each .npy holds one int8 per input point: 1 moving, 0 static, -1 not predicted (outside the
    model's crop or within its min_range). A semseg checkpoint writes <scan folder>/semseg/<scan>.npy
    instead: one uint8 class id per point (0 not predicted), named in semseg/classes.json.
    """
    from topmos.cli.own import odometry_lines
    from topmos.extras import MissingExtraError
    from topmos.pipelines.evaluate import predict_folder

    console = Console()
    kiss_icp = poses == "kiss-icp"
    options: dict[str, Any] = {} if poses is None or kiss_icp else {"poses": Path(poses)}
    try:
        res = predict_folder(
            checkpoint,
            scans_dir,
            batch_size=batch_size,
            device=device,
            console=console,
            estimate_poses=kiss_icp,
            **options,
        )
    except (FileNotFoundError, MissingExtraError, RuntimeError, ValueError) as exc:
        fail(exc)  # also InitError, DatasetError, OdometryError: ValueErrors naming the file
    for line in odometry_lines(res.odometry) if res.odometry is not None else []:
        console.print(line)
    folders = sorted({str(p.parent) for p in res.paths})
    what = "class-id files" if res.task == "semseg" else "masks"
    console.print(f"wrote {len(res.paths)} {what} to {', '.join(folders)}")
    console.print(f"{res.num_scans} scans in {res.seconds:.1f} s: {res.scans_per_s:.2f} scans/s")
