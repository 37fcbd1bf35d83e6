"""``fit_mos``: the training part of few-shot fine-tuning (paper Sec. 5) with Lightning, for MOS
or, with ``config.task == "semseg"``, semantic segmentation (the paper's Table 3).

Steps 2-4 of the protocol (step 1, the few-shot split, and step 5, the test, are in
:func:`topmos.pipelines.finetune.run_finetune`):

2. The encoder is initialised from ``init`` (encoder weights only: an ``export-encoder`` file or a
   pre-training / fine-tuning checkpoint; any key mismatch is an error) or from scratch; the MOS
   head always starts from scratch. The encoder's input features (``model.input_features``) are
   the file's (:func:`~topmos.mos.checkpoint.adopt_input_features`).
3. Training: binary cross-entropy on the subset's labelled points (semseg: cross-entropy over the
   label space's classes, :class:`~topmos.training.semseg_module.SemsegModule`), Adam with a step
   decay.
4. After every validation, ``best_recall_obj.ckpt`` and ``best_iou_wo.ckpt`` are replaced when
   their metric improved (a separate best checkpoint per metric, as the paper's tables; semseg:
   ``best_miou.ckpt``, validation mIoU in the label space's official convention);
   ``last.ckpt`` is always replaced (``resume=True`` continues from it, ``resume=PATH`` from any
   checkpoint of the run; validated before Lightning opens it).

Run directory (``out_dir``)::

    config.yaml                the resolved FinetuneConfig
    fewshot.json               subset / validation / pool sequences, fraction, seed, init
    ckpt/last.ckpt             latest state (atomic), resumable
    ckpt/best_recall_obj.ckpt  best validation Recall_obj so far (atomic)
    ckpt/best_iou_wo.ckpt      best validation IoU_w/o so far (atomic)
    ckpt/best_miou.ckpt        semseg instead of the two above: best validation mIoU (atomic)
    ckpt/selection.json        epoch, step and value of each best checkpoint, validation history
    metrics.csv                CSV log (train loss and IoU, validation metrics, lr); a resumed run
                               appends to it
    test/best_<metric>/metrics.json   test-split report of each selected checkpoint
    summary.json               everything above in one file
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
from torch.utils.data import DataLoader

from topmos.config import SELECTION_METRICS, FinetuneConfig
from topmos.data.label_spaces import common_label_space, label_space
from topmos.data.readers import DatasetError
from topmos.data.scan import Sequence
from topmos.evaluation.metrics import MOSReport
from topmos.evaluation.semseg import SemsegReport
from topmos.io import atomic_path, atomic_write, check_output_dir
from topmos.mos.checkpoint import adopt_input_features, init_encoder
from topmos.mos.dataset import MOSCollate, MOSDataset, excluded_scans, sample_keyframes
from topmos.mos.semseg_dataset import SemsegDataset
from topmos.training.csvlog import AppendingCSVLogger
from topmos.training.datamodule import EpochSampler, seed_worker
from topmos.training.fewshot import FewShotSplit
from topmos.training.mos_module import MOSModule
from topmos.training.semseg_module import SemsegModule
from topmos.training.trainer import (
    CKPT_DIR,
    LAST,
    check_resume,
    make_trainer,
    prepare_run,
    resume_checkpoint,
)


def best_name(metric: str) -> str:
    return f"best_{metric}.ckpt"


@dataclass
class FinetuneResult:
    """What a finished run left behind (``test`` maps a selection metric to its test report).

    ``train_iou``: the pooled train IoU per epoch (semseg: the train mIoU over the classes present).
    """

    run_dir: Path
    split: FewShotSplit
    best: dict[str, Path]
    selection: dict[str, Any]
    test: dict[str, MOSReport | SemsegReport] = field(default_factory=dict)
    test_split: str | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    train_iou: list[float] = field(default_factory=list)
    global_step: int = 0
    fewshot: dict[str, Any] = field(default_factory=dict)  # what fewshot.json holds
    is_global_zero: bool = True
    task: str = "mos"


class BestCheckpoints(L.Callback):
    """Keeps ``best_<metric>.ckpt`` for each selection metric and ``last.ckpt``, atomically.

    After each validation (reading ``pl_module.val_report``) a metric's checkpoint is replaced when
    its value is strictly larger than the best so far; NaN never counts as better. The best values
    and the validation history live in the callback's state, so a resumed run continues them.
    ``logged``: further report fields recorded in the history (not selected on). The defaults are
    MOS's; semantic segmentation selects on ``("miou",)`` and logs ``("miou_present",)``.
    """

    def __init__(
        self,
        dirpath: Path,
        metrics: tuple[str, ...] = SELECTION_METRICS,
        logged: tuple[str, ...] = ("iou",),
    ):
        self.dirpath = Path(dirpath)
        self.metrics = metrics
        self.logged = logged
        self.best: dict[str, dict[str, Any]] = {}
        self.history: list[dict[str, Any]] = []

    def _save(self, trainer: L.Trainer, name: str) -> Path:
        path = self.dirpath / name
        # every rank calls save_checkpoint (a collective); only rank 0 writes the file
        if trainer.is_global_zero:
            with atomic_path(path) as tmp:
                trainer.save_checkpoint(tmp, weights_only=False)
        else:
            trainer.save_checkpoint(path, weights_only=False)
        return path

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        report: MOSReport | SemsegReport | None = getattr(pl_module, "val_report", None)
        if report is None:
            return
        entry = {
            "epoch": int(trainer.current_epoch),
            "step": int(trainer.global_step),
            **{m: _num(getattr(report, m)) for m in (*self.metrics, *self.logged)},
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
            atomic_write(
                self.dirpath / "selection.json",
                json.dumps({"best": self.best, "history": self.history}, indent=2),
            )

    def state_dict(self) -> dict[str, Any]:
        return {"best": self.best, "history": self.history}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.best = dict(state_dict.get("best", {}))
        self.history = list(state_dict.get("history", []))


def _excluded_reason(window: Any) -> str:
    """Why the scans that are not keyframes of a MOS window are left out."""
    if not window.full_window:
        return "none excluded: full_window is off"
    return (
        f"fewer than {window.n_input} input scans at stride {window.stride}: the first "
        f"{(window.n_input - 1) * window.stride} of each sequence (data.window.full_window)"
    )


def _num(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


#: the validation report fields each task records in the history besides its selection metrics
TASK_LOGGED: dict[str, tuple[str, ...]] = {"mos": ("iou",), "semseg": ("miou_present",)}


def resolve_task(config: FinetuneConfig, sequences: list[Sequence]) -> FinetuneConfig:
    """``config`` with the semseg label space filled in from the data when it names none (all
    ``sequences`` must share one); unchanged for MOS."""
    if config.task != "semseg" or config.semseg.label_space is not None:
        return config
    space = common_label_space(sequences)
    semseg = config.semseg.model_copy(update={"label_space": space.name})
    return config.model_copy(update={"semseg": semseg})


def finetune_module(config: FinetuneConfig) -> MOSModule | SemsegModule:
    """The task's LightningModule (config resolved by :func:`resolve_task`)."""
    return SemsegModule(config) if config.task == "semseg" else MOSModule(config)


def finetune_dataset(
    config: FinetuneConfig,
    sequences: list[Sequence],
    augment: Any = None,
    seed: int = 0,
    keyframes: list[tuple[int, int]] | None = None,
    evaluation: bool = False,
) -> MOSDataset:
    """The task's dataset of labelled 4D samples (semseg: targets in the config's label space)."""
    if config.task == "semseg":
        space = label_space(str(config.semseg.label_space))
        return SemsegDataset(
            sequences, config.data, space, augment, seed, keyframes, evaluation=evaluation
        )
    return MOSDataset(
        sequences, config.data, augment, seed=seed, keyframes=keyframes, evaluation=evaluation
    )


def fit_mos(
    config: FinetuneConfig,
    train_seqs: list[Sequence],
    val_seqs: list[Sequence],
    out_dir: str | Path,
    init: str | Path | None = None,
    resume: bool | str | Path = False,
    split: FewShotSplit | None = None,
    devices: int = 1,
    num_nodes: int = 1,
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
    run_dir = check_output_dir(out_dir, "run folder")
    ckpt_dir = run_dir / CKPT_DIR
    ckpt_path = resume_checkpoint(run_dir, resume)
    if ckpt_path is not None:  # validated (safely loaded, checksum, a fine-tuning run) first
        check_resume(ckpt_path, "finetune")
    if not train_seqs or not val_seqs:
        raise DatasetError("fine-tuning needs at least one training and one validation sequence")
    run_dir.mkdir(parents=True, exist_ok=True)
    if split is None:
        names = [s.name for s in train_seqs]
        split = FewShotSplit(names, [s.name for s in val_seqs], names, 1.0, config.fewshot.seed)

    config = resolve_task(config, [*train_seqs, *val_seqs])
    if init is not None:  # the encoder sees the inputs it was pre-trained on
        config = adopt_input_features(config, init)
    tcfg = config.train
    acc, precision = prepare_run(tcfg, accelerator, devices)

    # with data.window.full_window only scans with all n_input input scans are used (as TOP)
    window = config.data.window.for_inputs()
    subset = None
    if split.scans is not None:  # fewshot.unit scan: the drawn scans only
        subset = [(s, k) for s, q in enumerate(train_seqs) for k in split.scans.get(q.name, [])]
    train_keys = sample_keyframes(
        train_seqs, config.data.max_samples, tcfg.seed, 0, window, keys=subset
    )
    val_keys = sample_keyframes(val_seqs, config.fewshot.val_max_scans, tcfg.seed, 1, window)
    excluded = {
        "train": excluded_scans(train_seqs, window),  # of the subset's sequences
        "val": excluded_scans(val_seqs, window),
    }
    module = finetune_module(config)
    init_kind = None
    if init is not None:
        init_kind = init_encoder(module.net.encoder, init)
    fewshot_info = {
        **split.to_dict(),
        "train_scans": len(train_keys),
        "val_scans": len(val_keys),
        "excluded_scans": excluded,
        "excluded_reason": _excluded_reason(window),
        "init": str(init) if init is not None else None,
        "init_kind": init_kind,
        "data": str(data_path) if data_path is not None else None,
    }
    atomic_write(run_dir / "config.yaml", config.to_yaml())
    atomic_write(run_dir / "fewshot.json", json.dumps(fewshot_info, indent=2))
    o = config.optim
    console.print(
        f"[bold]finetune[/bold] \\[{config.profile}] -> {escape(str(run_dir))}\n"
        f"  init: {f'{init} ({init_kind}, encoder weights only)' if init else 'from scratch'}\n"
        f"  few-shot: {split.describe()}: {', '.join(split.train)}; {len(train_keys)} training "
        f"scans\n"
        f"  validation: {len(split.val)} sequences, {len(val_keys)} scans: {', '.join(split.val)}\n"
        + (
            f"  not used: {excluded['train']} training and {excluded['val']} validation scans "
            f"({_excluded_reason(window)})\n"
            if excluded["train"] or excluded["val"]
            else ""
        )
        + f"  encoder: plan {config.model.plan}, engine {module.net.encoder.engine}; "
        f"batch {tcfg.batch_size}, {tcfg.epochs} epochs, Adam lr {o.lr:g} x {o.lr_decay:g} "
        f"per {o.lr_decay_unit}, precision {precision}"
        + (
            f"\n  task: semantic segmentation, {config.semseg.label_space} "
            f"({module.net.num_classes} classes), selection by validation mIoU"
            if config.task == "semseg"
            else ""
        )
        + (f"\n  resuming from {ckpt_path}" if ckpt_path else ""),
        highlight=False,
    )

    augment = config.augment.build() if config.augment.enabled else None
    train_ds = finetune_dataset(config, train_seqs, augment, seed=tcfg.seed, keyframes=train_keys)
    val_ds = finetune_dataset(config, val_seqs, None, keyframes=val_keys, evaluation=True)
    best_cb = BestCheckpoints(ckpt_dir, config.selection_metrics, TASK_LOGGED[config.task])
    trainer = make_trainer(
        tcfg,
        acc,
        precision,
        devices,
        num_nodes=num_nodes,
        gradient_clip=o.gradient_clip,
        callbacks=[best_cb],
        extra_callbacks=extra_callbacks,
        **(
            {"check_val_every_n_epoch": None, "val_check_interval": config.val_every_n_steps}
            if config.val_every_n_steps
            else {"check_val_every_n_epoch": config.val_every_n_epochs}
        ),
        # a resumed run appends to metrics.csv (Lightning's CSVLogger would delete it)
        logger=AppendingCSVLogger(save_dir=run_dir, name="", version=""),
        enable_checkpointing=False,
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
    trainer.fit(module, train_loader, val_loader, ckpt_path=ckpt_path, weights_only=True)
    # the final state is always validated (max_steps or val_every_n_epochs may skip it)
    if not best_cb.history or best_cb.history[-1]["step"] != trainer.global_step:
        trainer.validate(module, val_loader, verbose=False)

    result = FinetuneResult(
        run_dir=run_dir,
        split=split,
        best={m: ckpt_dir / best_name(m) for m in best_cb.best},
        selection=dict(best_cb.best),
        history=list(best_cb.history),
        train_iou=list(
            module.train_miou_history
            if isinstance(module, SemsegModule)
            else module.train_iou_history
        ),
        global_step=int(trainer.global_step),
        fewshot=fewshot_info,
        is_global_zero=bool(trainer.is_global_zero),
        task=config.task,
    )
    if result.is_global_zero:
        write_summary(result)
    return result


def write_summary(result: FinetuneResult) -> None:
    """``run_dir/summary.json``: the few-shot split, the selection, the history and the tests."""
    atomic_write(
        result.run_dir / "summary.json",
        json.dumps(
            {
                "task": result.task,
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
