"""Evaluate a fine-tuned checkpoint on a dataset split, or predict moving masks for own scans.

* :func:`topmos.mos.evaluate.evaluate_model` (the runner): the network over given sequences -> a
  :class:`MOSReport` (pooled over every scan; predictions are mapped back onto the full scans,
  points outside the crop or inside ``min_range`` count as predicted static), optionally writing
  one prediction file per scan and keeping the predictions of a few scans for pictures.
* :func:`evaluate_checkpoint`: the same from a ``topmos finetune`` checkpoint and a dataset folder,
  writing ``metrics.json`` (all numbers, the checkpoint, the data, the split and the full
  configuration), predictions and BEV pictures (TP / FP / FN / TN) under ``out_dir``.
* :func:`predict_folder`: moving masks for unlabelled custom scans, written next to the input.

Prediction layouts (:mod:`topmos.evaluation.predictions`): SemanticKITTI data ->
``<out>/predictions/sequences/XX/predictions/NNNNNN.label`` (9 static, 251 moving, 0 not
predicted: what semantic-kitti-api reads); every other dataset ->
``<out>/predictions/<sequence>/NNNNNN.npy`` (int8: 1 moving, 0 static, -1 not predicted).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config import ConfigError
from topmos.data.readers import DatasetError
from topmos.data.registry import open_dataset
from topmos.data.scan import Sequence
from topmos.evaluation.metrics import MOSReport, point_outcomes
from topmos.evaluation.predictions import PredictionWriter, write_npy_prediction
from topmos.io import atomic_write, check_output_dir
from topmos.models.mos_head import MOSNet
from topmos.mos.checkpoint import load_mos_checkpoint
from topmos.mos.dataset import sample_keyframes
from topmos.mos.evaluate import cpu_threads, evaluate_model, resolve_device
from topmos.viz.mos import plot_mos_bev

#: splits tried, in order, when no test split is named (nuScenes / KITTI: "val"; synthetic: "test")
TEST_SPLIT_ORDER = ("test", "val", "valid", "mini_val")


@dataclass
class EvaluationResult:
    """What :func:`evaluate_checkpoint` computed and wrote."""

    report: MOSReport
    split: str
    sequences: list[str]
    num_scans: int
    seconds: float
    json_path: Path | None = None
    predictions: list[Path] = field(default_factory=list)
    pictures: list[Path] = field(default_factory=list)


@dataclass
class PredictResult:
    """What :func:`predict_folder` wrote (each path once); ``scans_per_s`` counts model + I/O
    time; ``threads``: the CPU threads the network ran with."""

    num_scans: int
    seconds: float
    paths: list[Path]
    threads: int = 1

    @property
    def scans_per_s(self) -> float:
        return self.num_scans / self.seconds if self.seconds > 0 else float("nan")


def _is_labelled(seqs: list[Sequence]) -> bool:
    return bool(seqs) and len(seqs[0]) > 0 and seqs[0][0].mos is not None


def resolve_test_split(dataset: Any, split: str | None = None) -> str:
    """The split to test on: ``split`` if given, else the first of :data:`TEST_SPLIT_ORDER` that
    exists, has sequences on disk and carries MOS labels (SemanticKITTI's ``test`` has none, so
    KITTI resolves to ``val`` = sequence 08; nuScenes to ``val``; the synthetic sets to ``test``)."""
    names = dataset.split_names()
    if split is not None:
        if split not in names:
            raise DatasetError(
                f"{dataset.root}: unknown split {split!r}; known: {', '.join(names)}"
            )
        return split
    for cand in TEST_SPLIT_ORDER:
        if cand in names and dataset.split_sequence_names(cand):
            if _is_labelled(dataset.sequences(cand)[:1]):
                return cand
    raise DatasetError(
        f"{dataset.root}: no labelled test split found (tried {', '.join(TEST_SPLIT_ORDER)}; "
        f"splits: {', '.join(names)}); name one with --split"
    )


def picture_keys(keys: list[tuple[str, int]], n: int) -> list[tuple[str, int]]:
    """``n`` evenly spread entries of ``keys`` (all of them when fewer)."""
    if n <= 0 or not keys:
        return []
    if n >= len(keys):
        return list(keys)
    pos = np.linspace(0, len(keys) - 1, n).round().astype(int)
    return [keys[i] for i in dict.fromkeys(pos.tolist())]


def render_pictures(
    sequences: list[Sequence],
    kept: dict[tuple[str, int], np.ndarray],
    out_dir: Path,
    title: str = "",
    extent: float | None = 50.0,
) -> list[Path]:
    """One BEV picture (TP / FP / FN / TN under IoU_w/o) per kept scan, into ``out_dir``."""
    by_name = {s.name: s for s in sequences}
    paths = []
    for (seq, idx), state in kept.items():
        scan = by_name[seq][idx]
        if scan.mos is None:
            continue
        outcomes = point_outcomes(state == 1, scan.mos, scan.ego_mask)
        label = f"{title} " if title else ""
        path = out_dir / f"{seq}_{idx:06d}.png"
        paths.append(
            plot_mos_bev(
                scan.points,
                outcomes,
                path,
                title=f"{label}{seq} scan {idx}",
                boxes=scan.boxes,
                extent=extent,
            )
        )
    return paths


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_path: str | Path,
    split: str | None = None,
    out_dir: str | Path | None = None,
    write_predictions: bool = False,
    pictures: int = 0,
    batch_size: int = 1,
    num_workers: int = 0,
    device: str = "auto",
    max_scans: int | None = None,
    engine: str | None = None,
    progress: bool = True,
    console: Any = None,
    net: MOSNet | None = None,
    config: Any = None,
    threads: int | None = None,
) -> EvaluationResult:
    """Evaluate a ``topmos finetune`` checkpoint on ``split`` of the dataset at ``data_path``.

    split: None = :func:`resolve_test_split`. out_dir: where ``metrics.json``, ``predictions/`` and
    ``pictures/`` go (None: nothing written; predictions and pictures need it). max_scans: a
    seeded subset of the split's scans (smoke runs). ``net``/``config`` skip loading (already
    loaded by the caller). threads: CPU threads of the network (:func:`cpu_threads`).
    """
    checkpoint = Path(checkpoint)
    if (write_predictions or pictures > 0) and out_dir is None:
        raise ConfigError("writing predictions or pictures needs an output folder (--out)")
    out = check_output_dir(out_dir, "evaluation folder") if out_dir is not None else None
    if net is None or config is None:
        net, config = load_mos_checkpoint(checkpoint, engine=engine)
    data = config.data
    dataset = open_dataset(data_path, kind=data.kind, **data.options)
    split = resolve_test_split(dataset, split)
    sequences = dataset.sequences(split)
    if not sequences:
        raise DatasetError(f"{data_path}: split {split!r} has no sequences on disk")
    keyframes = sample_keyframes(sequences, max_scans, config.train.seed, salt=2)
    keys = [(sequences[s].name, k) for s, k in keyframes]
    wanted = picture_keys(keys, pictures)
    writer = None
    if write_predictions:
        layout = "kitti" if dataset.kind == "kitti" else "npy"
        writer = PredictionWriter(out / "predictions", layout=layout)  # type: ignore[operator]
    t0 = time.perf_counter()
    with cpu_threads(threads, config.train.cpu_threads):
        report, kept, n = evaluate_model(
            net,
            sequences,
            data,
            threshold=config.loss.threshold,
            batch_size=batch_size,
            num_workers=num_workers,
            device=resolve_device(device),
            keyframes=keyframes,
            writer=writer,
            keep=set(wanted),
            progress=progress,
            description=f"evaluate {split}",
            console=console,
        )
    seconds = time.perf_counter() - t0
    result = EvaluationResult(
        report=report,
        split=split,
        sequences=[s.name for s in sequences],
        num_scans=n,
        seconds=seconds,
        predictions=list(writer.written) if writer is not None else [],
    )
    if out is not None:
        if wanted:
            result.pictures = render_pictures(sequences, kept, out / "pictures", checkpoint.stem)
        result.json_path = atomic_write(
            out / "metrics.json",
            json.dumps(
                {
                    "metrics": report.to_dict(),
                    "checkpoint": str(checkpoint),
                    "data": str(data_path),
                    "dataset_kind": dataset.kind,
                    "split": split,
                    "sequences": result.sequences,
                    "num_scans": n,
                    "max_scans": max_scans,
                    "threshold": config.loss.threshold,
                    "seconds": seconds,
                    "predictions": str(out / "predictions") if writer is not None else None,
                    "prediction_layout": writer.layout if writer is not None else None,
                    "pictures": [str(p) for p in result.pictures],
                    "config": config.model_dump(mode="json"),
                },
                indent=2,
                allow_nan=False,
            ),
        )
    return result


def duplicate_stems(sequences: list[Sequence]) -> list[tuple[Path, Path]]:
    """Pairs of scan files of one folder with the same name but another suffix (``x.bin``,
    ``x.pcd``): their masks would both be ``predictions/x.npy``."""
    pairs = []
    for s in sequences:
        seen: dict[str, Path] = {}
        for f in getattr(s, "files", None) or []:
            f = Path(f)
            if f.stem in seen:
                pairs.append((seen[f.stem], f))
            else:
                seen[f.stem] = f
    return pairs


def predict_folder(
    checkpoint: str | Path,
    scans_dir: str | Path,
    kind: str = "custom",
    batch_size: int = 1,
    num_workers: int = 0,
    device: str = "auto",
    engine: str | None = None,
    progress: bool = True,
    console: Any = None,
    threads: int | None = None,
    **options: Any,
) -> PredictResult:
    """Moving masks for every scan of a custom scan folder (or a folder of such folders).

    For each sequence folder ``F`` with scans ``F/<name>.<ext>``, writes ``F/predictions/<name>.npy``
    (int8 per point, input order: 1 moving, 0 static, -1 not predicted: outside the crop or inside
    ``min_range`` of the model's config). ``options`` go to the reader (``poses``, ...). Two scans
    of a folder with the same name (``x.bin`` and ``x.pcd``) are a DatasetError: their masks would
    overwrite each other. threads: CPU threads of the network (:func:`cpu_threads`).
    """
    dataset = open_dataset(scans_dir, kind=kind, **options)
    sequences = dataset.sequences(None)
    clashes = duplicate_stems(sequences)
    if clashes:
        a, b = clashes[0]
        more = f" (and {len(clashes) - 1} more pairs)" if len(clashes) > 1 else ""
        raise DatasetError(
            f"{b}: has the same name as {a.name}{more}; both masks would be "
            f"predictions/{a.stem}.npy. Rename or move one of them"
        )
    for s in sequences:
        check_output_dir(Path(s.folder) / "predictions", "predictions folder")
    net, config = load_mos_checkpoint(checkpoint, engine=engine)
    written: dict[Path, None] = {}

    class _NextToInput:
        """A prediction writer that puts each mask next to the scan file it belongs to."""

        def __init__(self) -> None:
            self.by_name = {s.name: s for s in sequences}

        def write(self, seq: str, idx: int, state: np.ndarray) -> Path:
            s = self.by_name[seq]
            files = getattr(s, "files", None)
            folder = getattr(s, "folder", None)
            if files is None or folder is None:
                raise DatasetError(f"{scans_dir}: sequence {seq!r} is not a folder of scan files")
            path = Path(folder) / "predictions" / f"{Path(files[idx]).stem}.npy"
            written[write_npy_prediction(path, state)] = None
            return path

    t0 = time.perf_counter()
    with cpu_threads(threads, config.train.cpu_threads) as n_threads:
        _, _, n = evaluate_model(
            net,
            sequences,
            config.data,
            threshold=config.loss.threshold,
            batch_size=batch_size,
            num_workers=num_workers,
            device=resolve_device(device),
            writer=_NextToInput(),
            progress=progress,
            description="predict",
            console=console,
        )
    return PredictResult(
        num_scans=n, seconds=time.perf_counter() - t0, paths=list(written), threads=n_threads
    )
