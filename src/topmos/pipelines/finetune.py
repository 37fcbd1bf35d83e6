"""``run_finetune``: few-shot fine-tuning (paper Sec. 5), from a dataset folder to tested
checkpoints: MOS, or semantic segmentation with ``config.task == "semseg"`` (the paper's Table 3:
the same few-shot selection, selection by validation mIoU, ``best_miou.ckpt`` tested).

Protocol:

1. The training split's sequences are partitioned with ``fewshot.seed`` into a validation set and
   a pool; the labelled subset is drawn from the pool, ``fewshot.fraction`` of the training
   split's (or pool's) sequences or scans (:func:`~topmos.training.fewshot.select_fewshot`). The
   lists and the sequence and scan shares obtained are printed and saved.
2.-4. :func:`topmos.training.finetune.fit_mos`: initialise the encoder, train, keep a best
   checkpoint per selection metric (the run folder is described there).
5. The test split is evaluated with every selected checkpoint
   (:func:`topmos.pipelines.evaluate.evaluate_checkpoint`, ``test/best_<metric>/metrics.json``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L

from topmos.config import FinetuneConfig
from topmos.data.label_spaces import label_space
from topmos.data.readers import DatasetError
from topmos.data.registry import open_dataset, open_sequences
from topmos.io import check_output_dir
from topmos.mos.checkpoint import encoder_weights
from topmos.pipelines.evaluate import evaluate_checkpoint, resolve_test_split
from topmos.training.fewshot import FewShotSplit, select_fewshot
from topmos.training.finetune import FinetuneResult, fit_mos, resolve_task, write_summary

#: what a fine-tuning user can do about a missing test split (options of `topmos finetune`)
TEST_SPLIT_HINT = "pass --no-test to skip the test, or --set fewshot.test_split=NAME"


def fewshot_sequences(
    data_path: str | Path, config: FinetuneConfig
) -> tuple[FewShotSplit, list[Any], list[Any]]:
    """The few-shot split and its train / validation :class:`Sequence` objects."""
    train_seqs = open_sequences(data_path, config.data)
    fs = config.fewshot
    val_named = None
    by_name = {s.name: s for s in train_seqs}
    if fs.val_split is not None:
        ds = open_dataset(data_path, kind=config.data.kind, **config.data.options)
        val_seqs = ds.sequences(fs.val_split)
        if not val_seqs:
            raise DatasetError(f"{data_path}: validation split {fs.val_split!r} has no sequences")
        val_named = [s.name for s in val_seqs]
        by_name.update({s.name: s for s in val_seqs})
    window = config.data.window.for_inputs()
    short = window.too_few_scans({s.name: len(s) for s in train_seqs})
    if short is not None:
        raise DatasetError(f"{data_path}: {short}")
    split = select_fewshot(
        [s.name for s in train_seqs],
        fs.fraction,
        fs.seed,
        fs.val_fraction,
        val_named,
        unit=fs.unit,
        fraction_of=fs.fraction_of,
        keyframes={s.name: window.keyframes(len(s)) for s in train_seqs},
    )
    return split, [by_name[n] for n in split.train], [by_name[n] for n in split.val]


def run_finetune(
    config: FinetuneConfig,
    data_path: str | Path,
    out_dir: str | Path,
    init: str | Path | None = None,
    resume: bool | str | Path = False,
    test: bool = True,
    devices: int = 1,
    num_nodes: int = 1,
    accelerator: str = "auto",
    extra_callbacks: list[L.Callback] | None = None,
    console: Any = None,
) -> FinetuneResult:
    """Fine-tune on a few-shot subset of the dataset at ``data_path`` (module docstring); the task
    (MOS or semantic segmentation) is ``config.task``.

    init: encoder weights (None: from scratch). resume: continue from ``out_dir/ckpt/last.ckpt``
    (without it an ``out_dir`` holding checkpoints is refused). test: evaluate the test split with
    every selected checkpoint at the end. Returns a :class:`FinetuneResult`.
    """
    check_output_dir(out_dir, "run folder")  # bad paths and files first, before any data
    if init is not None:  # a bad or unsafe --init file is refused before any data is read
        encoder_weights(init)
    split, train_seqs, val_seqs = fewshot_sequences(data_path, config)
    if test:  # fail before training, not after it
        check_test_split(config, data_path, [*train_seqs, *val_seqs])
    result = fit_mos(
        config,
        train_seqs,
        val_seqs,
        out_dir,
        init=init,
        resume=resume,
        split=split,
        devices=devices,
        num_nodes=num_nodes,
        accelerator=accelerator,
        extra_callbacks=extra_callbacks,
        console=console,
        data_path=data_path,
    )
    if test and result.is_global_zero:
        test_selected(result, config, data_path, console=console)
        write_summary(result)
    return result


def check_test_split(config: FinetuneConfig, data_path: str | Path, sequences: list[Any]) -> str:
    """The labelled split the run will be tested on (``fewshot.test_split`` or the dataset's
    default), resolved before any training; a ValueError naming ``--no-test`` otherwise."""
    dataset = open_dataset(data_path, kind=config.data.kind, **config.data.options)
    space = None
    if config.task == "semseg":
        space = label_space(str(resolve_task(config, sequences).semseg.label_space))
    return resolve_test_split(dataset, config.fewshot.test_split, space, hint=TEST_SPLIT_HINT)


def test_selected(
    result: FinetuneResult, config: FinetuneConfig, data_path: str | Path, console: Any = None
) -> None:
    """Evaluate the test split with each selected checkpoint (fills ``result.test``)."""
    for metric in config.selection_metrics:
        path = result.best.get(metric)
        if path is None or not path.is_file():
            if console is not None:
                console.print(
                    f"[yellow]no checkpoint was selected by {metric} (the metric was undefined "
                    "on every validation, e.g. no moving object or no labelled point there); "
                    "skipping its test[/yellow]"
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
