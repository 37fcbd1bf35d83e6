"""``run_pretrain``: one pre-training run (any method) with Lightning, on CPU, one GPU or many.

Run directory layout (``out_dir``)::

    config.yaml          the resolved PretrainConfig (written before training starts)
    ckpt/epoch*.ckpt     one checkpoint per epoch (Lightning writes them atomically)
    ckpt/last.ckpt       the latest one; ``resume=True`` continues from it (or ``resume=PATH``
                         from any checkpoint of the run)
    csv/version_N/metrics.csv   CSV log of the N-th start (steps and epoch means)
    tensorboard/         TensorBoard events

Distributed: ``devices * num_nodes > 1`` uses DDP (``gloo`` on CPU, ``nccl`` on CUDA), one process
per device, each with ``train.batch_size`` samples per step; the global batch is printed at the
start. Launch multi-node runs with the usual Lightning environment (``torchrun``/SLURM set
``MASTER_ADDR``, ``NODE_RANK``, ...) and the same command on every node.

Precision ``auto``: ``16-mixed`` on CUDA, ``32-true`` on CPU. Seeding: ``seed_everything`` plus a
per-item generator keyed by (seed, epoch, item), so the targets and augmentations of a run do not
depend on the number of workers or ranks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only

from topmos.config import ConfigError, PretrainConfig
from topmos.io import atomic_write, check_output_dir
from topmos.training.datamodule import PretrainDataModule
from topmos.training.module import PretrainModule, SamplesPerSecond
from topmos.training.trainer import (
    CKPT_DIR,
    bf16_hint,
    check_resume,
    cpu_has_native_bf16,
    last_checkpoint,
    make_trainer,
    prepare_run,
    resume_checkpoint,
)


@dataclass
class PretrainResult:
    """What a finished run left behind."""

    run_dir: Path
    last_checkpoint: Path | None
    global_step: int
    epochs_done: int
    metrics: dict[str, float] = field(default_factory=dict)  # last logged values (rank 0)


def run_pretrain(
    config: PretrainConfig,
    data_path: str | Path | None,
    cache_path: str | Path | None,
    out_dir: str | Path,
    method: str | None = None,
    resume: bool | str | Path = False,
    devices: int = 1,
    num_nodes: int = 1,
    accelerator: str = "auto",
    extra_callbacks: list[L.Callback] | None = None,
    sequences: list[Any] | None = None,
    cache: Any | None = None,
    allow_partial: bool = False,
) -> PretrainResult:
    """Pre-train the encoder with ``config.method`` on ``data_path``; see the module docstring.

    ``method`` (optional) must agree with ``config.method``. ``sequences`` / ``cache`` replace
    ``data_path`` / ``cache_path`` with in-memory objects (simulator output, tests; single
    process or DDP with a launcher that imports them itself). ``resume`` continues from
    ``out_dir/ckpt/last.ckpt`` (True) or from the checkpoint file it names (step count, optimiser,
    schedule), validated before Lightning opens it (:func:`~topmos.training.trainer.check_resume`);
    without it, an ``out_dir`` that already holds checkpoints is refused. An overlap cache must
    cover every keyframe of the run (``allow_partial``: train on those it covers) and its entries
    must have been computed from the data as they are now (their input fingerprints). Returns a
    :class:`PretrainResult`.
    """
    if method is not None and method != config.method:
        raise ConfigError(
            f"method {method!r} does not match the config's method {config.method!r}; "
            "build the config for the method you run (topmos.config.build('pretrain', ...))"
        )
    if devices < 1 or num_nodes < 1:
        raise ConfigError(f"devices and num_nodes must be >= 1, got {devices} and {num_nodes}")
    run_dir = check_output_dir(out_dir, "run folder")
    ckpt_path = resume_checkpoint(run_dir, resume)
    if ckpt_path is not None:  # validated (safely loaded, checksum, same method) before Lightning
        check_resume(ckpt_path, "pretrain", method=config.method)
    acc, precision = prepare_run(config.train, accelerator, devices)

    module = PretrainModule(config)
    datamodule = PretrainDataModule(
        config,
        module.task,
        data_path,
        cache_path,
        sequences=sequences,
        cache=cache,
        allow_partial=allow_partial,
    )
    datamodule.setup("fit")
    n_items = len(datamodule.dataset)
    run_dir.mkdir(parents=True, exist_ok=True)  # only once the data and the cache opened

    callbacks: list[L.Callback] = [
        ModelCheckpoint(
            dirpath=run_dir / CKPT_DIR,
            filename="epoch{epoch:03d}-step{step:07d}",
            auto_insert_metric_name=False,
            every_n_epochs=1,
            save_top_k=-1,
            save_last=True,
            enable_version_counter=False,  # always overwrite last.ckpt (even in a moved run dir)
        ),
        SamplesPerSecond(),
    ]
    loggers = [
        # one version folder per start (a resume must not overwrite the earlier metrics.csv)
        CSVLogger(save_dir=run_dir, name="csv"),
        TensorBoardLogger(
            save_dir=run_dir, name="tensorboard", version="", default_hp_metric=False
        ),
    ]
    trainer = make_trainer(
        config.train,
        acc,
        precision,
        devices,
        num_nodes,
        gradient_clip=config.optim.gradient_clip,
        callbacks=callbacks,
        extra_callbacks=extra_callbacks,
        logger=loggers,
        limit_val_batches=0,
    )
    if trainer.is_global_zero:
        # the settings as run: ego_box "auto" resolved to the dataset's box
        atomic_write(
            run_dir / "config.yaml", config.model_copy(update={"data": datamodule.data}).to_yaml()
        )
    _announce(
        config,
        datamodule.data,
        module,
        n_items,
        devices,
        num_nodes,
        acc,
        precision,
        run_dir,
        ckpt_path,
        datamodule.dataset.coverage,
    )
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)

    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    return PretrainResult(
        run_dir=run_dir,
        last_checkpoint=last_checkpoint(run_dir),
        global_step=int(trainer.global_step),
        epochs_done=int(trainer.current_epoch),
        metrics=metrics,
    )


def _box_text(box: Any) -> str:
    return "none" if box is None else " x ".join(f"[{lo:g}, {hi:g}]" for lo, hi in box.pairs)


@rank_zero_only
def _announce(
    config: PretrainConfig,
    data: Any,
    module: PretrainModule,
    n_items: int,
    devices: int,
    num_nodes: int,
    accelerator: str,
    precision: str,
    run_dir: Path,
    ckpt_path: Path | None,
    coverage: tuple[int, int] | None = None,
) -> None:
    t = config.train
    cover = ""
    if coverage is not None and coverage[0] < coverage[1]:
        cover = (
            f" (PARTIAL cache: {coverage[0]} of {coverage[1]} selected keyframes, "
            f"{100 * coverage[0] / max(coverage[1], 1):.1f} %, --allow-partial)"
        )
    world = devices * num_nodes
    per_rank = -(-n_items // world)
    batches = math.ceil(per_rank / t.batch_size)
    steps_per_epoch = math.ceil(batches / t.accumulate_grad_batches)
    total = (
        steps_per_epoch * t.epochs
        if t.max_steps <= 0
        else min(t.max_steps, steps_per_epoch * t.epochs)
    )
    n_params = sum(p.numel() for p in module.parameters())
    print(
        f"pretrain {config.method} [{config.profile}] -> {run_dir}\n"
        f"  encoder: plan {config.model.plan}, engine {module.encoder.engine}, d={config.model.out_dim}, "
        f"{n_params / 1e6:.2f} M parameters (incl. decoder)\n"
        f"  data: {n_items} keyframes{cover}; {config.data.window.n_input} input scans, "
        f"{config.data.window.n_past} past + {config.data.window.n_future} future adjacent, "
        f"ego box {_box_text(data.window.ego_box)}\n"
        f"  {accelerator} x {devices} device(s) x {num_nodes} node(s), precision {precision}\n"
        f"  batch {t.batch_size} per device x {world} process(es) x {t.accumulate_grad_batches} "
        f"accumulation = global batch {config.global_batch(devices, num_nodes)}\n"
        f"  {steps_per_epoch} optimiser steps per epoch, {t.epochs} epochs, {total} steps; "
        f"lr {config.optim.lr_start:g} -> {config.optim.lr_max:g} "
        f"({config.optim.warmup_fraction:.0%} warm-up) -> {config.optim.lr_min:g} (cosine)"
        + (f"\n  resuming from {ckpt_path}" if ckpt_path is not None else ""),
        flush=True,
    )
    hint = bf16_hint(config.method, accelerator, precision, cpu_has_native_bf16())
    if hint is not None:
        print(hint, flush=True)
