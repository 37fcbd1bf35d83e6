"""``run_finetune``: few-shot MOS fine-tuning (paper Sec. 5) with Lightning.

Protocol:

1. The training split's sequences are partitioned with ``fewshot.seed`` into a validation set and
   a pool; ``fewshot.fraction`` of the pool is the labelled subset
   (:func:`~topmos.training.mos_data.select_fewshot`). Both lists are printed and saved.
2. The encoder is initialised from ``init`` (encoder weights only: an ``export-encoder`` file or a
   pre-training / fine-tuning checkpoint; any key mismatch is an error) or from scratch; the MOS
   head always starts from scratch.
3. Training: binary cross-entropy on the subset's labelled points, Adam with a step decay.
4. After every validation, ``best_recall_obj.ckpt`` and ``best_iou_wo.ckpt`` are replaced when
   their metric improved (a separate best checkpoint per metric, as the paper's tables);
   ``last.ckpt`` is always replaced (``resume=True`` continues from it).
5. The test split is evaluated with both selected checkpoints.

Run directory (``out_dir``)::

    config.yaml                the resolved FinetuneConfig
    fewshot.json               subset / validation / pool sequences, fraction, seed, init
    ckpt/last.ckpt             latest state (atomic), resumable
    ckpt/best_recall_obj.ckpt  best validation Recall_obj so far (atomic)
    ckpt/best_iou_wo.ckpt      best validation IoU_w/o so far (atomic)
    ckpt/selection.json        epoch, step and value of each best checkpoint, validation history
    metrics.csv                CSV log (train loss and IoU, validation metrics, lr)
    test/best_<metric>/metrics.json   test-split report of each selected checkpoint
    summary.json               everything above in one file
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import RichProgressBar, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import DataLoader

from topmos.data.scan import Sequence
from topmos.evaluation.metrics import MOSReport
from topmos.training.datamodule import EpochSampler, open_sequences, seed_worker
from topmos.training.finetune_config import SELECTION_METRICS, FinetuneConfig
from topmos.training.mos_data import (
    FewShotSplit,
    MOSCollate,
    MOSDataset,
    sample_keyframes,
    select_fewshot,
)
from topmos.training.mos_module import MOSModule, init_encoder
from topmos.training.pretrain import resolve_accelerator, resolve_precision

CKPT_DIR = "ckpt"
LAST = "last.ckpt"


def best_name(metric: str) -> str:
    return f"best_{metric}.ckpt"


def _atomic_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


@dataclass
class FinetuneResult:
    """What a finished run left behind (``test`` maps a selection metric to its test report)."""

    run_dir: Path
    split: FewShotSplit
    best: dict[str, Path]
    selection: dict[str, Any]
    test: dict[str, MOSReport] = field(default_factory=dict)
    test_split: str | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    train_iou: list[float] = field(default_factory=list)  # pooled train IoU per epoch
    global_step: int = 0
    fewshot: dict[str, Any] = field(default_factory=dict)  # what fewshot.json holds
    is_global_zero: bool = True


class BestCheckpoints(L.Callback):
    """Keeps ``best_<metric>.ckpt`` for each selection metric and ``last.ckpt``, atomically.

    After each validation (reading ``pl_module.val_report``) a metric's checkpoint is replaced when
    its value is strictly larger than the best so far; NaN never counts as better. The best values
    and the validation history live in the callback's state, so a resumed run continues them.
    """

    def __init__(self, dirpath: Path, metrics: tuple[str, ...] = SELECTION_METRICS):
        self.dirpath = Path(dirpath)
        self.metrics = metrics
        self.best: dict[str, dict[str, Any]] = {}
        self.history: list[dict[str, Any]] = []

    def _save(self, trainer: L.Trainer, name: str) -> Path:
        path = self.dirpath / name
        tmp = self.dirpath / f".{name}.tmp"
        trainer.save_checkpoint(tmp, weights_only=False)  # every rank calls it; rank 0 writes
        if trainer.is_global_zero:
            os.replace(tmp, path)
        return path

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        report: MOSReport | None = getattr(pl_module, "val_report", None)
        if report is None:
            return
        entry = {
            "epoch": int(trainer.current_epoch),
            "step": int(trainer.global_step),
            **{m: _num(getattr(report, m)) for m in (*self.metrics, "iou")},
        }
        self.history.append(entry)
        improved = []
        for m in self.metrics:
            v = getattr(report, m)
            old = self.best.get(m, {}).get("value")
            if not math.isnan(v) and (old is None or v > old):
                improved.append(m)
                self.best[m] = {
                    "value": float(v),
                    "epoch": entry["epoch"],
                    "step": entry["step"],
                    "path": str(self.dirpath / best_name(m)),
                }
        # state first, so the checkpoints written below already hold the updated bests
        for m in improved:
            self._save(trainer, best_name(m))
        self._save(trainer, LAST)
        if trainer.is_global_zero:
            _atomic_text(
                self.dirpath / "selection.json",
                json.dumps({"best": self.best, "history": self.history}, indent=2),
            )

    def state_dict(self) -> dict[str, Any]:
        return {"best": self.best, "history": self.history}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.best = dict(state_dict.get("best", {}))
        self.history = list(state_dict.get("history", []))


def _num(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def fewshot_sequences(
    data_path: str | Path, config: FinetuneConfig
) -> tuple[FewShotSplit, list[Any], list[Any]]:
    """The few-shot split and its train / validation :class:`Sequence` objects."""
    from topmos.data.registry import open_dataset

    train_seqs = open_sequences(data_path, config.data)
    fs = config.fewshot
    val_named = None
    by_name = {s.name: s for s in train_seqs}
    if fs.val_split is not None:
        ds = open_dataset(data_path, kind=config.data.kind, **config.data.options)
        val_seqs = ds.sequences(fs.val_split)
        if not val_seqs:
            raise ValueError(f"{data_path}: validation split {fs.val_split!r} has no sequences")
        val_named = [s.name for s in val_seqs]
        by_name.update({s.name: s for s in val_seqs})
    split = select_fewshot(
        [s.name for s in train_seqs], fs.fraction, fs.seed, fs.val_fraction, val_named
    )
    return split, [by_name[n] for n in split.train], [by_name[n] for n in split.val]


def run_finetune(
    config: FinetuneConfig,
    data_path: str | Path,
    out_dir: str | Path,
    init: str | Path | None = None,
    resume: bool = False,
    test: bool = True,
    devices: int = 1,
    accelerator: str = "auto",
    extra_callbacks: list[L.Callback] | None = None,
    console: Any = None,
) -> FinetuneResult:
    """Fine-tune for MOS on a few-shot subset of the dataset at ``data_path`` (module docstring).

    init: encoder weights (None: from scratch). resume: continue from ``out_dir/ckpt/last.ckpt``
    (without it an ``out_dir`` holding checkpoints is refused). test: evaluate the test split with
    both selected checkpoints at the end. Returns a :class:`FinetuneResult`.
    """
    split, train_seqs, val_seqs = fewshot_sequences(data_path, config)
    result = fit_mos(
        config,
        train_seqs,
        val_seqs,
        out_dir,
        init=init,
        resume=resume,
        split=split,
        devices=devices,
        accelerator=accelerator,
        extra_callbacks=extra_callbacks,
        console=console,
        data_path=data_path,
    )
    if test and result.is_global_zero:
        test_selected(result, config, data_path, console=console)
        _write_summary(result)
    return result


def fit_mos(
    config: FinetuneConfig,
    train_seqs: list[Sequence],
    val_seqs: list[Sequence],
    out_dir: str | Path,
    init: str | Path | None = None,
    resume: bool = False,
    split: FewShotSplit | None = None,
    devices: int = 1,
    accelerator: str = "auto",
    extra_callbacks: list[L.Callback] | None = None,
    console: Any = None,
    data_path: str | Path | None = None,
) -> FinetuneResult:
    """Train on ``train_seqs`` with model selection on ``val_seqs`` (steps 2-4 of the protocol).

    Works on any :class:`Sequence` objects (in-memory ones included); ``split`` records how they
    were drawn (default: the given names, fraction 1).
    """
    from rich.console import Console
    from rich.markup import escape

    console = console or Console()
    run_dir = Path(out_dir)
    ckpt_dir = run_dir / CKPT_DIR
    last = ckpt_dir / LAST
    ckpt_path: Path | None = None
    if resume:
        if not last.is_file():
            raise FileNotFoundError(f"{run_dir}: nothing to resume (no {CKPT_DIR}/{LAST})")
        ckpt_path = last
    elif last.is_file() or any(ckpt_dir.glob("*.ckpt")):
        raise FileExistsError(
            f"{run_dir}: already holds checkpoints; pass --resume to continue or choose another --out"
        )
    if not train_seqs or not val_seqs:
        raise ValueError("fine-tuning needs at least one training and one validation sequence")
    run_dir.mkdir(parents=True, exist_ok=True)
    if split is None:
        names = [s.name for s in train_seqs]
        split = FewShotSplit(names, [s.name for s in val_seqs], names, 1.0, config.fewshot.seed)

    tcfg = config.train
    acc = resolve_accelerator(accelerator)
    precision = resolve_precision(tcfg.precision, acc)
    if acc == "cpu":
        torch.set_num_threads(tcfg.cpu_threads or max(1, (os.cpu_count() or 1) // devices))
    L.seed_everything(tcfg.seed, workers=True, verbose=False)

    train_keys = sample_keyframes(train_seqs, config.data.max_samples, tcfg.seed, salt=0)
    val_keys = sample_keyframes(val_seqs, config.fewshot.val_max_scans, tcfg.seed, salt=1)
    module = MOSModule(config)
    init_kind = None
    if init is not None:
        init_kind = init_encoder(module.net.encoder, init)
    fewshot_info = {
        **split.to_dict(),
        "train_scans": len(train_keys),
        "val_scans": len(val_keys),
        "init": str(init) if init is not None else None,
        "init_kind": init_kind,
        "data": str(data_path) if data_path is not None else None,
    }
    _atomic_text(run_dir / "config.yaml", config.to_yaml())
    _atomic_text(run_dir / "fewshot.json", json.dumps(fewshot_info, indent=2))
    o = config.optim
    console.print(
        f"[bold]finetune[/bold] \\[{config.profile}] -> {escape(str(run_dir))}\n"
        f"  init: {f'{init} ({init_kind}, encoder weights only)' if init else 'from scratch'}\n"
        f"  few-shot: fraction {split.fraction:g} (seed {split.seed}) -> {len(split.train)} of "
        f"{len(split.pool)} training sequences, {len(train_keys)} scans: {', '.join(split.train)}\n"
        f"  validation: {len(split.val)} sequences, {len(val_keys)} scans: {', '.join(split.val)}\n"
        f"  encoder: plan {config.model.plan}, engine {module.net.encoder.engine}; "
        f"batch {tcfg.batch_size}, {tcfg.epochs} epochs, Adam lr {o.lr:g} x {o.lr_decay:g} "
        f"per {o.lr_decay_unit}, precision {precision}"
        + (f"\n  resuming from {ckpt_path}" if ckpt_path else ""),
        highlight=False,
    )

    augment = config.augment.build() if config.augment.enabled else None
    train_ds = MOSDataset(train_seqs, config.data, augment, seed=tcfg.seed, keyframes=train_keys)
    val_ds = MOSDataset(val_seqs, config.data, None, keyframes=val_keys, evaluation=True)
    best_cb = BestCheckpoints(ckpt_dir)
    callbacks: list[L.Callback] = [best_cb]
    if tcfg.progress_bar:
        callbacks.append(RichProgressBar() if sys.stdout.isatty() else TQDMProgressBar())
    callbacks += extra_callbacks or []
    strategy: Any = "auto"
    if devices > 1:
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(
            find_unused_parameters=tcfg.find_unused_parameters,
            process_group_backend="nccl" if acc == "gpu" else "gloo",
        )
    trainer = L.Trainer(
        accelerator=acc,
        devices=devices,
        strategy=strategy,
        precision=precision,
        max_epochs=tcfg.epochs,
        max_steps=tcfg.max_steps,
        accumulate_grad_batches=tcfg.accumulate_grad_batches,
        gradient_clip_val=o.gradient_clip,
        deterministic=tcfg.deterministic,
        log_every_n_steps=tcfg.log_every_n_steps,
        check_val_every_n_epoch=config.val_every_n_epochs,
        callbacks=callbacks,
        logger=CSVLogger(save_dir=run_dir, name="", version=""),
        enable_checkpointing=False,
        enable_progress_bar=tcfg.progress_bar,
        enable_model_summary=False,
        use_distributed_sampler=False,  # the samplers below split the items over ranks
        num_sanity_val_steps=0,
    )
    # ranks are known once the trainer exists (under DDP each process builds its own loaders)
    rank, world = trainer.global_rank, trainer.world_size
    workers = tcfg.num_workers
    train_loader = DataLoader(
        train_ds,
        batch_size=tcfg.batch_size,
        sampler=EpochSampler(len(train_ds), True, tcfg.seed, num_replicas=world, rank=rank),
        collate_fn=MOSCollate(),
        num_workers=workers,
        worker_init_fn=seed_worker,
        pin_memory=acc == "gpu",
    )
    # each rank validates a disjoint slice; the metrics are merged in on_validation_epoch_end
    val_loader = DataLoader(
        val_ds,
        batch_size=tcfg.batch_size,
        sampler=list(range(rank, len(val_ds), world)),
        collate_fn=MOSCollate(),
        num_workers=workers,
        pin_memory=acc == "gpu",
    )
    trainer.fit(module, train_loader, val_loader, ckpt_path=ckpt_path)
    # the final state is always validated (max_steps or val_every_n_epochs may skip it)
    if not best_cb.history or best_cb.history[-1]["step"] != trainer.global_step:
        trainer.validate(module, val_loader, verbose=False)

    result = FinetuneResult(
        run_dir=run_dir,
        split=split,
        best={m: ckpt_dir / best_name(m) for m in best_cb.best},
        selection=dict(best_cb.best),
        history=list(best_cb.history),
        train_iou=list(module.train_iou_history),
        global_step=int(trainer.global_step),
        fewshot=fewshot_info,
        is_global_zero=bool(trainer.is_global_zero),
    )
    if result.is_global_zero:
        _write_summary(result)
    return result


def test_selected(
    result: FinetuneResult, config: FinetuneConfig, data_path: str | Path, console: Any = None
) -> None:
    """Evaluate the test split with each selected checkpoint (fills ``result.test``)."""
    from topmos.evaluation.evaluate import evaluate_checkpoint

    for metric in SELECTION_METRICS:
        path = result.best.get(metric)
        if path is None or not path.is_file():
            if console is not None:
                console.print(
                    f"[yellow]no checkpoint was selected by {metric} (the metric was undefined "
                    "on every validation, e.g. no moving object there); skipping its test[/yellow]"
                )
            continue
        ev = evaluate_checkpoint(
            path,
            data_path,
            split=config.fewshot.test_split,
            out_dir=result.run_dir / "test" / f"best_{metric}",
            batch_size=config.train.batch_size,
            max_scans=config.fewshot.test_max_scans,
            progress=config.train.progress_bar,
            console=console,
        )
        result.test[metric] = ev.report
        result.test_split = ev.split


def _write_summary(result: FinetuneResult) -> None:
    _atomic_text(
        result.run_dir / "summary.json",
        json.dumps(
            {
                "fewshot": result.fewshot,
                "selection": result.selection,
                "history": result.history,
                "train_iou": result.train_iou,
                "global_step": result.global_step,
                "test_split": result.test_split,
                "test": {m: r.to_dict() for m, r in result.test.items()},
            },
            indent=2,
        ),
    )
