"""The Lightning trainer shared by pre-training and fine-tuning: devices, precision, threads,
seeding, the DDP strategy and the run folder's checkpoint rules."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import RichProgressBar, TQDMProgressBar

from topmos.config import TrainSettings

CKPT_DIR = "ckpt"
LAST = "last.ckpt"


def resolve_accelerator(accelerator: str) -> str:
    """``auto`` -> ``gpu`` when CUDA is available, else ``cpu``; checks an explicit ``gpu``."""
    if accelerator not in ("auto", "cpu", "gpu", "cuda"):
        raise ValueError(f"unknown accelerator {accelerator!r}; use cpu, gpu or auto")
    if accelerator == "auto":
        return "gpu" if torch.cuda.is_available() else "cpu"
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise RuntimeError("--accelerator gpu requested but torch sees no CUDA device")
    return "gpu" if accelerator == "cuda" else accelerator


def resolve_precision(precision: str, accelerator: str) -> str:
    if precision != "auto":
        return precision
    return "16-mixed" if accelerator == "gpu" else "32-true"


def last_checkpoint(run_dir: str | Path) -> Path | None:
    p = Path(run_dir) / CKPT_DIR / LAST
    return p if p.is_file() else None


def resume_checkpoint(run_dir: Path, resume: bool) -> Path | None:
    """``run_dir/ckpt/last.ckpt`` to resume from, or None for a fresh run; a fresh run in a folder
    that already holds checkpoints, or a resume without one, is an error."""
    existing = last_checkpoint(run_dir)
    if resume:
        if existing is None:
            raise FileNotFoundError(
                f"{run_dir}: nothing to resume (no {CKPT_DIR}/{LAST}); start without --resume"
            )
        return existing
    if existing is not None or any((run_dir / CKPT_DIR).glob("*.ckpt")):
        raise FileExistsError(
            f"{run_dir}: already holds checkpoints; pass --resume to continue or choose another --out"
        )
    return None


def prepare_run(train: TrainSettings, accelerator: str, devices: int) -> tuple[str, str]:
    """Resolve ``(accelerator, precision)``, set the CPU threads per process (``cpu_threads``,
    else the cores shared by the devices) and seed everything with ``train.seed``."""
    acc = resolve_accelerator(accelerator)
    precision = resolve_precision(train.precision, acc)
    if acc == "cpu":
        torch.set_num_threads(train.cpu_threads or max(1, (os.cpu_count() or 1) // devices))
    L.seed_everything(train.seed, workers=True, verbose=False)
    return acc, precision


def make_trainer(
    train: TrainSettings,
    accelerator: str,
    precision: str,
    devices: int,
    num_nodes: int = 1,
    gradient_clip: float | None = None,
    callbacks: list[L.Callback] | None = None,
    extra_callbacks: list[L.Callback] | None = None,
    **options: Any,
) -> L.Trainer:
    """The trainer of a run: DDP (``gloo`` on CPU, ``nccl`` on CUDA) when ``devices * num_nodes``
    > 1, the schedule and logging of ``train``, a progress bar after ``callbacks`` (rich on a
    terminal) and before ``extra_callbacks``; the samplers split the items over ranks themselves.
    ``options`` go to ``L.Trainer`` (logger, validation settings, ...)."""
    strategy: Any = "auto"
    if devices * num_nodes > 1:
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(
            find_unused_parameters=train.find_unused_parameters,
            process_group_backend="nccl" if accelerator == "gpu" else "gloo",
        )
    bar = [RichProgressBar() if sys.stdout.isatty() else TQDMProgressBar()]
    return L.Trainer(
        accelerator=accelerator,
        devices=devices,
        num_nodes=num_nodes,
        strategy=strategy,
        precision=precision,
        max_epochs=train.epochs,
        max_steps=train.max_steps,
        accumulate_grad_batches=train.accumulate_grad_batches,
        gradient_clip_val=gradient_clip,
        deterministic=train.deterministic,
        log_every_n_steps=train.log_every_n_steps,
        callbacks=[
            *(callbacks or []),
            *(bar if train.progress_bar else []),
            *(extra_callbacks or []),
        ],
        enable_progress_bar=train.progress_bar,
        enable_model_summary=False,
        use_distributed_sampler=False,
        num_sanity_val_steps=0,
        **options,
    )
