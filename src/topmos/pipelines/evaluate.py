"""Evaluate a fine-tuned checkpoint on a dataset split, or predict moving masks (semantic classes)
for own scans.

* :func:`topmos.mos.evaluate.evaluate_model` (the runner): the network over given sequences -> a
  :class:`MOSReport` (pooled over every scan; predictions are mapped back onto the full scans,
  points outside the crop or inside ``min_range`` count as predicted static), optionally writing
  one prediction file per scan and keeping the predictions of a few scans for pictures.
* :func:`evaluate_checkpoint`: the same from a ``topmos finetune`` checkpoint and a dataset folder,
  writing ``metrics.json`` (all numbers, the checkpoint, the data, the split and the full
  configuration), predictions and BEV pictures (TP / FP / FN / TN) under ``out_dir``.
* :func:`predict_folder`: moving masks for unlabelled custom scans, written next to the input
  (``estimate_poses``: KISS-ICP poses first for the folders without ``poses.txt``,
  :func:`topmos.pipelines.poses.estimate_missing_poses`).
* Semantic-segmentation checkpoints (``task: semseg``) take the same two entry points
  (:func:`evaluate_semseg_checkpoint`, :func:`predict_semseg_folder`): a
  :class:`~topmos.evaluation.semseg.SemsegReport` (per-class IoU, mIoU in the label space's
  official convention), ``confusion.json``, predictions in the official formats
  (:class:`SemsegPredictionFiles`) and BEV pictures of ground truth beside prediction.

Prediction layouts (:mod:`topmos.evaluation.predictions`): SemanticKITTI data ->
``<out>/predictions/sequences/XX/predictions/NNNNNN.label`` (9 static, 251 moving, 0 not
predicted: what semantic-kitti-api reads); every other dataset ->
``<out>/predictions/<sequence>/NNNNNN.npy`` (int8: 1 moving, 0 static, -1 not predicted).
Semantic layouts: nuScenes data -> the lidarseg submission folder
``<out>/predictions/lidarseg/<split>/<sample_data_token>_lidarseg.bin`` +
``<out>/predictions/<split>/submission.json`` (``<split>`` the devkit's name, e.g. ``mini_val``);
SemanticKITTI data -> ``<out>/predictions/sequences/XX/predictions/NNNNNN.label`` (original ids).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config import ConfigError
from topmos.data.label_spaces import LabelSpace, semseg_labels
from topmos.data.odometry import OdometrySettings
from topmos.data.readers import DatasetError
from topmos.data.registry import open_dataset
from topmos.data.scan import Sequence
from topmos.evaluation.metrics import MOSReport, point_outcomes
from topmos.evaluation.predictions import PredictionWriter, write_npy_prediction
from topmos.evaluation.semseg import CONVENTION_OF_SPACE, SemsegConfusion, SemsegReport
from topmos.evaluation.semseg_predictions import (
    KittiSemanticWriter,
    NuScenesLidarsegWriter,
    fill_unpredicted,
)
from topmos.io import atomic_write, check_output_dir
from topmos.models.mos_head import MOSNet
from topmos.mos.checkpoint import FinetunedModel, load_finetuned
from topmos.mos.dataset import excluded_scans, sample_keyframes
from topmos.mos.evaluate import cpu_threads, evaluate_model, resolve_device
from topmos.mos.semseg_evaluate import evaluate_semseg_model
from topmos.mos.torchfile import CheckpointError
from topmos.pipelines.poses import PosesResult, estimate_missing_poses
from topmos.viz.mos import plot_mos_bev
from topmos.viz.semseg import plot_semseg_bev

#: splits tried, in order, when no test split is named (nuScenes / KITTI: "val"; synthetic: "test")
TEST_SPLIT_ORDER = ("test", "val", "valid", "mini_val")


@dataclass
class EvaluationResult:
    """What :func:`evaluate_checkpoint` computed and wrote.

    Semantic checkpoints (``task == "semseg"``): ``report`` is a :class:`SemsegReport`,
    ``confusion_path`` the saved matrix, ``submission`` the score of the prediction files as
    written (every point filled with a class, what the official evaluators compute) and
    ``prediction_split`` the split folder they were written under.
    """

    report: MOSReport | SemsegReport
    split: str
    sequences: list[str]
    num_scans: int
    seconds: float
    excluded_scans: int = 0  # labelled scans of the split left out (no full input window)
    excluded_reason: str = ""
    json_path: Path | None = None
    predictions: list[Path] = field(default_factory=list)
    pictures: list[Path] = field(default_factory=list)
    task: str = "mos"
    confusion_path: Path | None = None
    submission: SemsegReport | None = None
    prediction_split: str | None = None


@dataclass
class PredictResult:
    """What :func:`predict_folder` wrote (each path once); ``scans_per_s`` counts model + I/O
    time (not the odometry); ``odometry``: the poses estimated first (``estimate_poses``);
    ``threads``: the CPU threads the network ran with."""

    num_scans: int
    seconds: float
    paths: list[Path]
    odometry: PosesResult | None = None
    task: str = "mos"
    threads: int = 1

    @property
    def scans_per_s(self) -> float:
        return self.num_scans / self.seconds if self.seconds > 0 else float("nan")


def _is_labelled(seqs: list[Sequence], space: LabelSpace | None = None) -> bool:
    if not seqs or len(seqs[0]) == 0:
        return False
    scan = seqs[0][0]
    return scan.mos is not None if space is None else semseg_labels(scan, space) is not None


def resolve_test_split(
    dataset: Any,
    split: str | None = None,
    space: LabelSpace | None = None,
    hint: str = "name one with --split",
) -> str:
    """The split to test on: ``split`` if given, else the first of :data:`TEST_SPLIT_ORDER` that
    exists, has sequences on disk and carries MOS labels (semantic labels of ``space`` when given;
    SemanticKITTI's ``test`` has none, so KITTI resolves to ``val`` = sequence 08; nuScenes to
    ``val``; the synthetic sets to ``test``)."""
    names = dataset.split_names()
    if split is not None:
        if split not in names:
            raise DatasetError(
                f"{dataset.root}: unknown split {split!r}; known: {', '.join(names)}; {hint}"
            )
        return split
    for cand in TEST_SPLIT_ORDER:
        if cand in names and dataset.split_sequence_names(cand):
            if _is_labelled(dataset.sequences(cand)[:1], space):
                return cand
    raise DatasetError(
        f"{dataset.root}: no labelled test split found (tried {', '.join(TEST_SPLIT_ORDER)}; "
        f"splits: {', '.join(names)}); {hint}"
    )


def picture_keys(keys: list[tuple[str, int]], n: int) -> list[tuple[str, int]]:
    """``n`` evenly spread entries of ``keys`` (all of them when fewer)."""
    if n <= 0 or not keys:
        return []
    if n >= len(keys):
        return list(keys)
    pos = np.linspace(0, len(keys) - 1, n).round().astype(int)
    return [keys[i] for i in dict.fromkeys(pos.tolist())]


def clear_pictures(folder: Path) -> int:
    """Remove the pictures an earlier evaluation wrote into ``folder`` (its ``*.png``), so that a
    rerun into the same ``--out`` never shows old pictures beside new metrics; returns how many."""
    old = sorted(folder.glob("*.png")) if folder.is_dir() else []
    for p in old:
        p.unlink()
    return len(old)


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
    all_scans: bool = False,
    options: dict[str, Any] | None = None,
    threads: int | None = None,
    sample_seed: int | None = None,
) -> EvaluationResult:
    """Evaluate a ``topmos finetune`` checkpoint on ``split`` of the dataset at ``data_path``
    (a semantic-segmentation checkpoint goes to :func:`evaluate_semseg_checkpoint`).

    split: None = :func:`resolve_test_split`. out_dir: where ``metrics.json``, ``predictions/`` and
    ``pictures/`` go (None: nothing written; predictions and pictures need it). max_scans: a
    seeded subset of the split's scans (smoke runs). ``net``/``config`` skip loading (already
    loaded by the caller). With the checkpoint's ``data.window.full_window`` (the default) only
    scans with all ``n_input`` input scans are evaluated and the others are counted in
    ``excluded_scans``; ``all_scans`` evaluates every scan, the first ones of a sequence with the
    history they have (fewer input scans, as 4DMOS), e.g. for a benchmark submission.
    options: reader options over the checkpoint's ``data.options`` (e.g. ``version``).
    threads: CPU threads of the network (:func:`cpu_threads`). sample_seed: the seed of the
    ``max_scans`` subset (None: the checkpoint's ``train.seed``; a fixed one gives every run the
    same test scans).
    """
    checkpoint = Path(checkpoint)
    if (write_predictions or pictures > 0) and out_dir is None:
        raise ConfigError("writing predictions or pictures needs an output folder (--out)")
    if out_dir is not None:
        check_output_dir(out_dir, "evaluation folder")
    if net is None or config is None:
        model = load_finetuned(checkpoint, engine=engine)
        if model.task == "semseg":
            return evaluate_semseg_checkpoint(
                model,
                checkpoint,
                data_path,
                split=split,
                out_dir=out_dir,
                write_predictions=write_predictions,
                pictures=pictures,
                batch_size=batch_size,
                num_workers=num_workers,
                device=device,
                max_scans=max_scans,
                progress=progress,
                console=console,
                options=options,
                threads=threads,
                sample_seed=sample_seed,
            )
        net, config = model.net, model.config
    data = config.data
    dataset = open_dataset(data_path, kind=data.kind, **{**data.options, **(options or {})})
    split = resolve_test_split(dataset, split)
    sequences = dataset.sequences(split)
    if not sequences:
        raise DatasetError(f"{data_path}: split {split!r} has no sequences on disk")
    out = Path(out_dir) if out_dir is not None else None
    window = data.window.for_inputs()
    if all_scans:
        window = window.model_copy(update={"full_window": False})
    excluded = excluded_scans(sequences, window)
    reason = (
        f"fewer than {window.n_input} input scans at stride {window.stride} (the first "
        f"{(window.n_input - 1) * window.stride} of each sequence); --all-scans evaluates them"
        if excluded
        else ""
    )
    seed = config.train.seed if sample_seed is None else sample_seed
    keyframes = sample_keyframes(sequences, max_scans, seed, 2, window)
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
        excluded_scans=excluded,
        excluded_reason=reason,
        predictions=list(writer.written) if writer is not None else [],
    )
    if out is not None:
        clear_pictures(out / "pictures")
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
                    "all_scans": all_scans,
                    "excluded_scans": excluded,
                    "excluded_reason": reason,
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
    estimate_poses: bool = False,
    odometry: OdometrySettings | None = None,
    out_dir: str | Path | None = None,
    threads: int | None = None,
    **options: Any,
) -> PredictResult:
    """Moving masks for every scan of a custom scan folder (or a folder of such folders); class
    ids for a semantic-segmentation checkpoint (:func:`predict_semseg_folder`).

    For each sequence folder ``F`` with scans ``F/<name>.<ext>``, writes ``F/predictions/<name>.npy``
    (int8 per point, input order: 1 moving, 0 static, -1 not predicted: outside the crop or inside
    ``min_range`` of the model's config). ``options`` go to the reader (``poses``, ...).
    estimate_poses: first write ``F/poses.txt`` with KISS-ICP (settings ``odometry``, an
    :class:`~topmos.data.odometry.OdometrySettings`; default detected) for every folder without
    one (after the checkpoint loaded, so a bad checkpoint costs no odometry). Two scans of a
    folder with the same name (``x.bin`` and ``x.pcd``) are a DatasetError: their outputs would
    overwrite each other. threads: CPU threads of the network (:func:`cpu_threads`). out_dir:
    write ``out_dir/<sequence>/predictions/<name>.npy`` instead (the scan folders stay untouched).
    """
    model = load_finetuned(checkpoint, engine=engine)
    if console is not None:  # the checkpoint decides these, not an option: say what they are
        console.print(f"the checkpoint's window: {model.config.data.window.describe()}")
    estimated = None
    if estimate_poses:
        estimated = estimate_missing_poses(
            scans_dir,
            odometry,
            progress=progress,
            console=console,
            point_layout=str((options or {}).get("point_layout", "auto")),
        )
    dataset = open_dataset(scans_dir, kind=kind, **options)
    sequences = dataset.sequences(None)
    out_folder = "semseg" if model.task == "semseg" else "predictions"
    check_predict_outputs(sequences, out_folder)
    if model.task == "semseg":
        with cpu_threads(threads, model.config.train.cpu_threads) as n_threads:
            res = predict_semseg_folder(
                model,
                sequences,
                scans_dir,
                batch_size,
                num_workers,
                device,
                progress,
                console,
                odometry=estimated,
                out_dir=out_dir,
            )
        res.threads = n_threads
        return res
    net, config = model.net, model.config
    written: dict[Path, None] = {}

    class _NextToInput:
        """A prediction writer that puts each mask next to the scan file it belongs to."""

        def __init__(self) -> None:
            self.by_name = {s.name: s for s in sequences}

        def write(self, seq: str, idx: int, state: np.ndarray) -> Path:
            path = next_to_input(scans_dir, self.by_name[seq], idx, "predictions", out_dir)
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
    return PredictResult(n, time.perf_counter() - t0, list(written), estimated, threads=n_threads)


def duplicate_stems(sequences: list[Sequence]) -> list[tuple[Path, Path]]:
    """Pairs of scan files of one folder with the same name but another suffix (``x.bin``,
    ``x.pcd``): their outputs would both be ``x.npy``."""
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


def check_predict_outputs(sequences: list[Sequence], folder: str) -> None:
    """DatasetError when two scans of a folder would write the same ``<folder>/<name>.npy``,
    OutputPathError when ``<scan folder>/<folder>`` cannot be a folder; before any work."""
    clashes = duplicate_stems(sequences)
    if clashes:
        a, b = clashes[0]
        more = f" (and {len(clashes) - 1} more pairs)" if len(clashes) > 1 else ""
        raise DatasetError(
            f"{b}: has the same name as {a.name}{more}; both outputs would be "
            f"{folder}/{a.stem}.npy. Rename or move one of them"
        )
    for s in sequences:
        where = getattr(s, "folder", None)
        if where is not None:
            check_output_dir(Path(where) / folder, f"{folder} folder")


def next_to_input(
    scans_dir: str | Path,
    sequence: Sequence,
    index: int,
    folder: str,
    out_dir: str | Path | None = None,
) -> Path:
    """``<sequence folder>/<folder>/<scan file stem>.npy``: where a custom scan's prediction goes
    (``out_dir/<sequence name>/<folder>/...`` with an ``out_dir``)."""
    files = getattr(sequence, "files", None)
    where = getattr(sequence, "folder", None)
    if files is None or where is None:
        raise DatasetError(f"{scans_dir}: sequence {sequence.name!r} is not a folder of scan files")
    base = Path(where) if out_dir is None else Path(out_dir) / sequence.name
    return base / folder / f"{Path(files[index]).stem}.npy"


# --- semantic segmentation --------------------------------------------------------------------


class SemsegPredictionFiles:
    """The official semantic prediction files of an evaluated split, one per scan.

    nuScenes data: the lidarseg submission layout under ``root`` (split folder: the devkit's name
    of the split, :meth:`NuScenesDataset.devkit_split`, or topmos's name for a custom split the
    devkit does not know); SemanticKITTI data: ``.label`` files of original ids. Both need a class
    on every point, so points the network never saw (outside the crop, inside ``min_range``) take
    the class of the nearest predicted point (:func:`fill_unpredicted`); ``confusion`` scores the
    files as written, which is what the official evaluators compute from them.
    """

    def __init__(
        self,
        root: Path,
        dataset: Any,
        split: str,
        sequences: list[Sequence],
        space: LabelSpace,
    ) -> None:
        self.by_name = {s.name: s for s in sequences}
        self.confusion = SemsegConfusion.for_space(space)
        self.written: list[Path] = []
        self.split: str | None = None
        self._nus: NuScenesLidarsegWriter | None = None
        self._kitti: KittiSemanticWriter | None = None
        if dataset.kind == "nuscenes":
            self.devkit_split = dataset.devkit_split(split)
            self.split = self.devkit_split or split
            self._nus = NuScenesLidarsegWriter(root, self.split)
            self.layout = "nuscenes-lidarseg"
        elif dataset.kind == "kitti":
            self._kitti = KittiSemanticWriter(root)
            self.layout = "semantic-kitti"
        else:
            raise DatasetError(
                f"{dataset.root}: no official semantic prediction format for {dataset.kind!r} "
                "data (nuScenes and SemanticKITTI layouts have one)"
            )

    def write(self, sequence: str, index: int, pred: np.ndarray, info: dict[str, Any]) -> Path:
        """pred: (N,) full-scan train indices (0 = not predicted); info: the evaluation item's
        ``points`` (N, 3) and, when labelled, ``semseg`` ground truth."""
        seq = self.by_name[sequence]
        filled = fill_unpredicted(info["points"], pred)
        if self._nus is not None:
            # a LIDAR_TOP .pcd.bin holds 5 float32 per point, a KITTI velodyne .bin 4
            source = Path(seq.nusc.get_sample_data_path(seq.sd_tokens[index]))
            row_bytes = 20
        else:
            source, row_bytes = Path(seq.scan_files[index]), 16
        n_file = source.stat().st_size // row_bytes
        if n_file != len(filled):
            raise DatasetError(
                f"{source}: {n_file} points in the file but {len(filled)} were read (rows with "
                "NaN/inf coordinates dropped); a submission needs one class per point of the file"
            )
        if "semseg" in info:
            self.confusion.update(info["semseg"], filled, where=info.get("name", ""))
        if self._nus is not None:
            path = self._nus.write(seq.sd_tokens[index], filled)
        else:
            assert self._kitti is not None
            path = self._kitti.write(sequence, index, filled)
        self.written.append(path)
        return path

    def finish(self) -> Path | None:
        """Write what completes the folder (nuScenes: ``<split>/submission.json``)."""
        return self._nus.finish() if self._nus is not None else None


def render_semseg_pictures(
    sequences: list[Sequence],
    kept: dict[tuple[str, int], np.ndarray],
    space: LabelSpace,
    out_dir: Path,
    title: str = "",
    extent: float | None = 50.0,
) -> list[Path]:
    """One BEV picture (ground truth | prediction, errors highlighted) per kept labelled scan."""
    by_name = {s.name: s for s in sequences}
    paths = []
    for (seq, idx), pred in kept.items():
        scan = by_name[seq][idx]
        gt = semseg_labels(scan, space)
        if gt is None:
            continue
        label = f"{title} " if title else ""
        paths.append(
            plot_semseg_bev(
                scan.points,
                gt,
                pred,
                space.class_names,
                out_dir / f"{seq}_{idx:06d}.png",
                title=f"{label}{seq} scan {idx} ({space.name})",
                extent=extent,
            )
        )
    return paths


def evaluate_semseg_checkpoint(
    model: FinetunedModel,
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
    progress: bool = True,
    console: Any = None,
    options: dict[str, Any] | None = None,
    threads: int | None = None,
    sample_seed: int | None = None,
) -> EvaluationResult:
    """Per-class IoU and mIoU of a semantic-segmentation checkpoint on ``split`` of a dataset.

    The confusion matrix is pooled over every point of every scan (points that never entered the
    network count as misses of their class) and scored in the label space's official convention
    (:data:`CONVENTION_OF_SPACE`: the devkit's for nuScenes, semantic-kitti-api's for KITTI). With
    ``out_dir``: ``metrics.json`` (report, the files' score, checkpoint, data, split, config),
    ``confusion.json``, ``predictions/`` (:class:`SemsegPredictionFiles`) and ``pictures/``.
    sample_seed: the seed of the ``max_scans`` subset (None: the checkpoint's ``train.seed``).
    """
    checkpoint = Path(checkpoint)
    config, space = model.config, model.label_space
    if space is None:
        raise CheckpointError(f"{checkpoint}: a semantic checkpoint without a label space")
    dataset = open_dataset(
        data_path, kind=config.data.kind, **{**config.data.options, **(options or {})}
    )
    split = resolve_test_split(dataset, split, space)
    sequences = dataset.sequences(split)
    if not sequences:
        raise DatasetError(f"{data_path}: split {split!r} has no sequences on disk")
    theirs = getattr(sequences[0], "label_space", None)
    if theirs != space.name:
        raise DatasetError(
            f"{checkpoint}: trained on the {space.name} classes but {data_path} provides "
            f"{theirs or 'no semantic labels'}"
        )
    if (write_predictions or pictures > 0) and out_dir is None:
        raise ConfigError("writing predictions or pictures needs an output folder (--out)")
    out = Path(out_dir) if out_dir is not None else None
    seed = config.train.seed if sample_seed is None else sample_seed
    keyframes = sample_keyframes(sequences, max_scans, seed, salt=2)
    keys = [(sequences[s].name, k) for s, k in keyframes]
    wanted = picture_keys(keys, pictures)
    writer = None
    if write_predictions:
        assert out is not None
        writer = SemsegPredictionFiles(out / "predictions", dataset, split, sequences, space)
    t0 = time.perf_counter()
    with cpu_threads(threads, config.train.cpu_threads):
        confusion, kept, n = evaluate_semseg_model(
            model.net,
            sequences,
            config.data,
            space,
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
    convention = CONVENTION_OF_SPACE[space.name]
    report = confusion.compute(convention)  # type: ignore[arg-type]
    result = EvaluationResult(
        report=report,
        split=split,
        sequences=[s.name for s in sequences],
        num_scans=n,
        seconds=seconds,
        task="semseg",
    )
    if writer is not None:
        writer.finish()
        result.predictions = list(writer.written)
        result.submission = writer.confusion.compute(convention)  # type: ignore[arg-type]
        result.prediction_split = writer.split
    if out is not None:
        result.confusion_path = confusion.save(out / "confusion.json")
        clear_pictures(out / "pictures")
        if wanted:
            result.pictures = render_semseg_pictures(
                sequences, kept, space, out / "pictures", checkpoint.stem
            )
        result.json_path = atomic_write(
            out / "metrics.json",
            json.dumps(
                {
                    "task": "semseg",
                    "metrics": report.to_dict(),
                    "prediction_files_metrics": (
                        result.submission.to_dict() if result.submission is not None else None
                    ),
                    "confusion": str(result.confusion_path),
                    "checkpoint": str(checkpoint),
                    "data": str(data_path),
                    "dataset_kind": dataset.kind,
                    "split": split,
                    "sequences": result.sequences,
                    "num_scans": n,
                    "max_scans": max_scans,
                    "seconds": seconds,
                    "predictions": str(out / "predictions") if writer is not None else None,
                    "prediction_layout": writer.layout if writer is not None else None,
                    "prediction_split": result.prediction_split,
                    "pictures": [str(p) for p in result.pictures],
                    "config": config.model_dump(mode="json"),
                },
                indent=2,
                allow_nan=False,
            ),
        )
    return result


def predict_semseg_folder(
    model: FinetunedModel,
    sequences: list[Sequence],
    scans_dir: str | Path,
    batch_size: int = 1,
    num_workers: int = 0,
    device: str = "auto",
    progress: bool = True,
    console: Any = None,
    odometry: PosesResult | None = None,
    out_dir: str | Path | None = None,
) -> PredictResult:
    """Class ids for custom scans: ``<folder>/semseg/<scan>.npy`` (uint8 per input point, the
    label space's train index 1..C, 0 = not predicted: outside the crop or inside ``min_range``)
    and ``<folder>/semseg/classes.json`` naming the indices."""
    space = model.label_space
    assert space is not None
    paths: list[Path] = []
    by_name = {s.name: s for s in sequences}
    legend = json.dumps(
        {
            "label_space": space.name,
            "classes": {str(k): n for k, n in enumerate(space.class_names) if k > 0},
            "0": "not predicted (outside the model's crop or within its min_range)",
        },
        indent=2,
    )

    folders: set[Path] = set()

    class _NextToInput:
        def write(self, seq: str, idx: int, pred: np.ndarray, info: dict[str, Any]) -> Path:
            path = next_to_input(scans_dir, by_name[seq], idx, "semseg", out_dir)
            if path.parent not in folders:
                folders.add(path.parent)
                atomic_write(path.parent / "classes.json", legend)
            paths.append(atomic_write(path, lambda f: np.save(f, pred.astype(np.uint8))))
            return path

    t0 = time.perf_counter()
    _, _, n = evaluate_semseg_model(
        model.net,
        sequences,
        model.config.data,
        space,
        batch_size=batch_size,
        num_workers=num_workers,
        device=resolve_device(device),
        writer=_NextToInput(),
        progress=progress,
        description="predict",
        console=console,
    )
    return PredictResult(n, time.perf_counter() - t0, paths, odometry, task="semseg")
