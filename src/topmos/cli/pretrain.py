"""`topmos pretrain` and `topmos export-encoder`."""

from __future__ import annotations

from pathlib import Path

import typer

from topmos.cli.app import app, fail
from topmos.config import ConfigError, PretrainConfig, build, method_names


@app.command("pretrain")
def pretrain(
    data: Path = typer.Argument(
        ..., help="dataset folder (KITTI / nuScenes layout, auto-detected)"
    ),
    out: Path = typer.Option(..., "--out", help="run folder: checkpoints, logs, config.yaml"),
    method: str = typer.Option("top", "--method", help=" | ".join(method_names())),
    cache: Path | None = typer.Option(
        None, "--cache", help="overlap cache from `topmos preprocess` (needed by TOP)"
    ),
    profile: str = typer.Option("paper", "--profile", help="paper | cpu-small"),
    config: Path | None = typer.Option(None, "--config", help="YAML file with overrides"),
    set_: list[str] = typer.Option(
        [], "--set", help="override a setting, e.g. --set train.epochs=3 (repeatable)"
    ),
    devices: int = typer.Option(1, "--devices", help="devices (processes) per node"),
    num_nodes: int = typer.Option(1, "--num-nodes", help="nodes (multi-node DDP)"),
    accelerator: str = typer.Option("auto", "--accelerator", help="cpu | gpu | auto"),
    resume: bool = typer.Option(False, "--resume", help="continue from RUN_DIR/ckpt/last.ckpt"),
    print_config: bool = typer.Option(
        False, "--print-config", help="print the resolved config and exit"
    ),
) -> None:
    """Pre-train the sparse 4D UNet encoder with a self-supervised method (TOP by default).

    Example (a few minutes on a laptop CPU):

        topmos pretrain --method top DATA --cache CACHE --out runs/top --profile cpu-small
    """
    from topmos.pipelines.pretrain import run_pretrain
    from topmos.pretext.registry import pretext_settings

    try:
        cfg: PretrainConfig = build("pretrain", profile, config, [*set_, ("method", method)])
        pretext_settings(cfg)  # the method's own section, checked before anything runs
    except (ConfigError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from exc
    if print_config:
        typer.echo(cfg.to_yaml())
        raise typer.Exit()
    try:
        result = run_pretrain(
            cfg,
            data,
            cache,
            out,
            resume=resume,
            devices=devices,
            num_nodes=num_nodes,
            accelerator=accelerator,
        )
    except (FileExistsError, FileNotFoundError, RuntimeError, ValueError) as exc:
        fail(exc)  # also CacheError, DatasetError, ConfigError: ValueErrors naming the problem
    if result.last_checkpoint is not None:
        loss = result.metrics.get("train/loss_epoch")
        shown = f", last epoch loss {loss:.4f}" if loss is not None else ""
        typer.echo(
            f"done: {result.global_step} steps, {result.epochs_done} epochs{shown}\n"
            f"checkpoint: {result.last_checkpoint}\n"
            f"export the encoder: topmos export-encoder {result.run_dir / 'ckpt'} encoder.pt"
        )


@app.command("export-encoder")
def export_encoder_cmd(
    checkpoint: Path = typer.Argument(..., help="a .ckpt file, RUN_DIR/ckpt or RUN_DIR"),
    out: Path = typer.Argument(..., help="output file, e.g. encoder.pt"),
) -> None:
    """Write the pre-trained encoder (weights + its config, versioned) for fine-tuning."""
    from topmos.mos.checkpoint import ExportError, read_export
    from topmos.training.export import export_encoder

    try:
        path = export_encoder(checkpoint, out)
    except ExportError as exc:
        fail(exc)
    obj = read_export(path)
    n = sum(v.numel() for v in obj["state_dict"].values())
    src = obj["source"]
    typer.echo(
        f"wrote {path}: {len(obj['state_dict'])} tensors, {n / 1e6:.2f} M values, plan "
        f"{obj['config']['plan']}, method {src['method']}, step {src['global_step']}"
    )
