"""The Lightning trainer shared by pre-training and fine-tuning: devices, precision, threads,
seeding, the DDP strategy and the run folder's checkpoint rules."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import RichProgressBar

from topmos.config import ConfigError, TrainSettings
from topmos.models.quiet import quiet_libraries
from topmos.mos.torchfile import CheckpointError, safe_load

CKPT_DIR = "ckpt"
LAST = "last.ckpt"


def resolve_accelerator(accelerator: str) -> str:
    """``auto`` -> ``gpu`` when CUDA is available, else ``cpu``; checks an explicit ``gpu``."""
    if accelerator not in ("auto", "cpu", "gpu", "cuda"):
        raise ConfigError(
            f"--accelerator: unknown accelerator {accelerator!r}; use cpu, gpu or auto"
        )
    if accelerator == "auto":
        return "gpu" if torch.cuda.is_available() else "cpu"
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError("--accelerator gpu requested but torch sees no CUDA device")
    return "gpu" if accelerator == "cuda" else accelerator


def resolve_precision(precision: str, accelerator: str) -> str:
    if precision != "auto":
        return precision
    return "16-mixed" if accelerator == "gpu" else "32-true"


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512_BF16 or AMX), as torch detects it."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


def bf16_hint(method: str, accelerator: str, precision: str, native_bf16: bool) -> str | None:
    """A one-line pointer to ``bf16-mixed`` for TOP pre-training in float32 on a CPU with native
    bf16, where it ran the ``cpu-small`` step 1.75x faster (docs/benchmarks.md); else None."""
    if method != "top" or accelerator != "cpu" or precision not in ("32-true", "32"):
        return None
    if not native_bf16:
        return None
    return (
        "  this CPU has native bf16: --set train.precision=bf16-mixed ran TOP's step 1.75x "
        "faster on one (decoder in bf16, encoder float32; losses within 0.1 %, docs/benchmarks.md)"
    )


def last_checkpoint(run_dir: str | Path) -> Path | None:
    p = Path(run_dir) / CKPT_DIR / LAST
    return p if p.is_file() else None


def resume_checkpoint(run_dir: Path, resume: bool | str | Path | None = False) -> Path | None:
    """The checkpoint a run continues from, or None for a fresh run.

    resume: False/None (a fresh run: a folder that already holds checkpoints is refused), True
    (``run_dir/ckpt/last.ckpt``) or the path of any checkpoint of the run (an epoch or best
    checkpoint). The file is not opened here: :func:`check_resume` validates it.
    """
    run_dir = Path(run_dir)
    ckpts = sorted((run_dir / CKPT_DIR).glob("*.ckpt")) if (run_dir / CKPT_DIR).is_dir() else []
    if isinstance(resume, str | Path):
        path = Path(resume)
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: no such checkpoint to resume from"
                + (f" (the run has {', '.join(p.name for p in ckpts)})" if ckpts else "")
            )
        return path
    existing = last_checkpoint(run_dir)
    if resume:
        if existing is None:
            others = [p for p in ckpts if p.name != LAST]
            hint = (
                f"; it has {', '.join(p.name for p in others)}: resume from one with "
                f"--resume-from {others[-1]}"
                if others
                else "; start without --resume"
            )
            raise FileNotFoundError(f"{run_dir}: nothing to resume (no {CKPT_DIR}/{LAST}){hint}")
        return existing
    if existing is not None or ckpts:
        raise FileExistsError(
            f"{run_dir}: already holds checkpoints; pass --resume to continue or choose another --out"
        )
    return None


#: what a Lightning checkpoint of a run holds besides the weights (resuming needs all of it)
TRAINING_STATE = ("state_dict", "loops", "optimizer_states", "lr_schedulers", "callbacks")


def check_resume(path: Path, kind: str, method: str | None = None) -> dict[str, Any]:
    """Validate a checkpoint before Lightning resumes from it; returns its stored run config.

    The file is loaded safely (``weights_only=True``, content checksum verified,
    :func:`topmos.mos.torchfile.safe_load`) and must be a full training checkpoint of a ``kind``
    run (``pretrain``: the same ``method``; ``finetune``); CheckpointError naming the file else.
    """
    obj = safe_load(path, f"{kind} checkpoint")
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: not a Lightning checkpoint ({type(obj).__name__})")
    missing = [k for k in TRAINING_STATE if k not in obj]
    if missing:
        what = "an encoder export" if obj.get("format") == "topmos.encoder" else "weights only"
        raise CheckpointError(
            f"{path}: cannot resume from it: no training state ({', '.join(missing)} missing; "
            f"{what}?); resume from a checkpoint the run wrote in its {CKPT_DIR}/ folder"
        )
    config = (obj.get("hyper_parameters") or {}).get("config")
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: not a topmos checkpoint (no hyper_parameters.config)")
    theirs = "pretrain" if "method" in config else "finetune" if "fewshot" in config else None
    if theirs != kind:
        raise CheckpointError(
            f"{path}: a {theirs or 'foreign'} checkpoint; cannot resume a {kind} run from it"
        )
    if method is not None and config.get("method") != method:
        raise CheckpointError(
            f"{path}: this run pre-trains {config.get('method')!r}, cannot resume it as {method!r}"
        )
    return config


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
    ``options`` go to ``L.Trainer`` (logger, validation settings, ...). Progress bars only on a
    terminal; a log file or pipe gets one line per epoch (:class:`EpochLines`)."""
    quiet_libraries()
    strategy: Any = "auto"
    if devices * num_nodes > 1:
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(
            find_unused_parameters=train.find_unused_parameters,
            process_group_backend="nccl" if accelerator == "gpu" else "gloo",
        )
    tty = sys.stdout.isatty()
    bar: list[L.Callback] = [RichProgressBar() if tty else EpochLines()]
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
        enable_progress_bar=train.progress_bar and tty,
        enable_model_summary=False,
        use_distributed_sampler=False,
        num_sanity_val_steps=0,
        **options,
    )


class EpochLines(L.Callback):
    """Progress for a log file or pipe: one line per training epoch (a bar's redraws would fill
    the log with carriage returns), ``epoch E/N: step S, loss L, T s``."""

    def __init__(self) -> None:
        self._t0 = 0.0

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        import time

        self._t0 = time.perf_counter()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        import time

        if trainer.global_rank != 0:
            return
        metrics = trainer.callback_metrics
        loss = next((metrics[k] for k in ("train/loss_epoch", "train/loss") if k in metrics), None)
        shown = f", loss {float(loss):.4f}" if loss is not None else ""
        total = trainer.max_epochs if trainer.max_epochs and trainer.max_epochs > 0 else "?"
        print(
            f"epoch {trainer.current_epoch + 1}/{total}: step {trainer.global_step}{shown}, "
            f"{time.perf_counter() - self._t0:.1f} s",
            flush=True,
        )
