"""The kinds of stage a reproduction runs, each a function ``(StageContext) -> StageResult``.

Every function calls the package's pipelines (never a subprocess) and writes only inside its stage
folder; what it returns becomes the stage's ``done.json`` (:mod:`topmos.reproduce.dag`): the
output files downstream stages and the report read, and an ``info`` mapping of numbers. Each kind
resumes what it can from a folder an interrupted run left behind:

* ``simulate``: starts over (the dataset is rewritten);
* ``external``: a dataset on disk (the paper scale's real roots), checked and passed on;
* ``preprocess``: the overlap cache keeps the keyframes already written;
* ``pretrain`` / ``finetune``: continue from ``run/ckpt/last.ckpt`` when there is one, else start
  the run folder afresh;
* ``export``, ``evaluate``, ``cdf``, ``qualitative``, ``report``: short, redone.

Configs travel as their ``model_dump(mode="json")`` without the settings that only change speed
(:data:`VOLATILE`); the worker puts those back (threads, loader workers, progress bars) from its
own options.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topmos.io import atomic_write
from topmos.reproduce.dag import done_record

#: config keys that change how fast a stage runs, never what it computes (kept out of the keys)
VOLATILE = (
    "train.num_workers",
    "train.cpu_threads",
    "train.progress_bar",
    "train.log_every_n_steps",
)


@dataclass
class StageContext:
    """What a stage function gets: its folder, params, input folders (role -> folder) and the
    worker's execution options."""

    folder: Path
    name: str
    params: dict[str, Any]
    inputs: dict[str, Path]
    threads: int = 1
    accelerator: str = "auto"
    devices: int = 1

    def record(self, role: str) -> dict[str, Any]:
        """The ``done.json`` of input ``role``."""
        return done_record(self.inputs[role])

    def output(self, role: str, name: str) -> Path:
        """The file or folder ``name`` that input ``role`` lists in its outputs."""
        rec = self.record(role)
        rel = rec["outputs"].get(name)
        if rel is None:
            raise ValueError(f"{self.inputs[role]}: the stage has no output {name!r}")
        return self.inputs[role] / rel

    def data_root(self, role: str = "data") -> Path:
        """The dataset root an input provides (a simulated folder or an external root)."""
        rec = self.record(role)
        if "path" in rec.get("info", {}):
            return Path(rec["info"]["path"])
        return self.inputs[role] / rec["outputs"]["data"]


@dataclass
class StageResult:
    outputs: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


StageFunction = Callable[[StageContext], StageResult]


def strip_volatile(dump: dict[str, Any]) -> dict[str, Any]:
    """A config dump without the :data:`VOLATILE` keys (a copy)."""
    out = json.loads(json.dumps(dump))
    for key in VOLATILE:
        node = out
        *parents, last = key.split(".")
        for p in parents:
            node = node.get(p, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    return out


def with_execution(dump: dict[str, Any], ctx: StageContext) -> dict[str, Any]:
    """``dump`` with the worker's execution settings: ``ctx.threads`` torch threads, no loader
    worker process (the stages already run one per core), no progress bar."""
    out = json.loads(json.dumps(dump))
    train = out.setdefault("train", {})
    train.update(cpu_threads=ctx.threads, num_workers=0, progress_bar=False)
    return out


def _fresh(folder: Path) -> Path:
    if folder.exists():
        shutil.rmtree(folder)
    return folder


def _resumable(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a ``last.ckpt`` to continue from; a run folder without one (a
    run killed before its first checkpoint) is removed so that the run starts afresh."""
    if (run_dir / "ckpt" / "last.ckpt").is_file():
        return True
    _fresh(run_dir)
    return False


# --- data --------------------------------------------------------------------------------------


def run_simulate(ctx: StageContext) -> StageResult:
    """Simulate the synthetic dataset ``params["simulate"]`` (a SimulateConfig dump)."""
    from topmos.pipelines.simulate import SimulateConfig, simulate_dataset

    cfg = SimulateConfig.model_validate(ctx.params["simulate"])
    root = _fresh(ctx.folder / "data")
    res = simulate_dataset(cfg, root, progress=False)
    return StageResult({"data": "data"}, {"stats": res.stats, "names": res.names})


def run_external(ctx: StageContext) -> StageResult:
    """A dataset already on disk (``params["path"]``, reader ``params["kind"]``): opened once so
    that a wrong root fails here, with the reader's one-line error."""
    from topmos.data.registry import open_dataset

    path = Path(ctx.params["path"]).expanduser().resolve()
    ds = open_dataset(path, ctx.params.get("kind"), **ctx.params.get("options", {}))
    splits = {s: len(ds.split_sequence_names(s)) for s in ds.split_names()}
    return StageResult({}, {"path": str(path), "kind": ds.kind, "splits": splits})


def run_preprocess(ctx: StageContext) -> StageResult:
    """The TOP overlap cache of the pre-training sequences (``params["data"]``: DataSettings
    dump, ``params["config"]``: PreprocessConfig dump); keyframes already cached are kept."""
    from topmos.config import DataSettings, PreprocessConfig
    from topmos.data.overlap.preprocess import preprocess
    from topmos.data.registry import open_sequences

    cfg = PreprocessConfig.model_validate(ctx.params["config"])
    data = DataSettings.model_validate(ctx.params["data"])
    seqs = open_sequences(ctx.data_root(), data)
    rep = preprocess(seqs, ctx.folder / "cache", cfg, workers=1, progress=False)
    return StageResult(
        {"cache": "cache"},
        {"computed": rep.computed, "seconds": rep.seconds, "sequences": len(seqs)},
    )


# --- pre-training ------------------------------------------------------------------------------


def run_pretrain_stage(ctx: StageContext) -> StageResult:
    """One pre-training run (``params["config"]``: PretrainConfig dump), resumed from its
    ``last.ckpt`` when interrupted."""
    from topmos.config import PretrainConfig
    from topmos.pipelines.pretrain import run_pretrain

    cfg = PretrainConfig.model_validate(with_execution(ctx.params["config"], ctx))
    cache = ctx.output("cache", "cache") if "cache" in ctx.inputs else None
    run_dir = ctx.folder / "run"
    resume = _resumable(run_dir)
    res = run_pretrain(
        cfg,
        ctx.data_root(),
        cache,
        run_dir,
        resume=resume,
        accelerator=ctx.accelerator,
        devices=ctx.devices,
    )
    if res.last_checkpoint is None:
        raise RuntimeError(f"{run_dir}: pre-training wrote no checkpoint")
    curve = loss_curve(run_dir)
    return StageResult(
        {"checkpoint": str(res.last_checkpoint.relative_to(ctx.folder)), "log": "run/csv"},
        {
            "method": cfg.method,
            "global_step": res.global_step,
            "epochs": res.epochs_done,
            "metrics": res.metrics,
            "loss_curve": curve,
            "resumed": resume,
        },
    )


def loss_curve(run_dir: Path) -> dict[str, list[float]]:
    """``{"step": [...], "loss": [...]}``: the logged training loss of a pre-training run over all
    its starts (``csv/version_*/metrics.csv``), by step: the per-step values, or the per-epoch
    means where no step was logged (runs shorter than ``log_every_n_steps``)."""
    import csv

    found: dict[str, dict[int, float]] = {"train/loss_step": {}, "train/loss_epoch": {}}
    for f in sorted((run_dir / "csv").glob("version_*/metrics.csv")):
        with open(f, newline="") as fh:
            for row in csv.DictReader(fh):
                s = row.get("step")
                for name, points in found.items():
                    v = row.get(name)
                    if v not in (None, "") and s not in (None, ""):
                        points[int(float(s))] = float(v)
    points = found["train/loss_step"] or found["train/loss_epoch"]
    steps = sorted(points)
    return {"step": [float(s) for s in steps], "loss": [points[s] for s in steps]}


def run_export(ctx: StageContext) -> StageResult:
    """The encoder of a finished pre-training run (``topmos export-encoder``)."""
    from topmos.training.export import export_encoder

    export_encoder(ctx.output("pretrain", "checkpoint"), ctx.folder / "encoder.pt")
    return StageResult({"encoder": "encoder.pt"})


# --- fine-tuning -------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepSchedule:
    """The fine-tuning length of a scale: ``epochs`` passes over the labelled scans, but at least
    ``min_steps`` and at most ``max_steps`` optimiser steps, ``validations`` model-selection
    validations evenly spread over the steps (every ``ceil(steps / validations)`` steps, the
    final state always validated: exactly ``validations`` at every fraction), and the learning rate
    decayed per step so that it ends at ``decay_to`` of its start whatever the run's length.
    ``None`` everywhere: the config's own epochs and decay (the paper scale)."""

    epochs: int | None = None
    min_steps: int | None = None
    max_steps: int | None = None
    validations: int | None = None
    decay_to: float | None = None

    def steps(self, scans: int, batch: int) -> int | None:
        """Optimiser steps for ``scans`` labelled scans at ``batch``; None: the config's own."""
        if self.epochs is None:
            return None
        n = self.epochs * math.ceil(scans / batch)
        if self.min_steps is not None:
            n = max(n, self.min_steps)
        if self.max_steps is not None:
            n = min(n, self.max_steps)
        return max(1, n)

    def apply(self, dump: dict[str, Any], scans: int) -> dict[str, Any]:
        """The fine-tuning config dump with epochs, ``max_steps``, validation interval and
        per-step decay set for ``scans`` labelled scans."""
        out = json.loads(json.dumps(dump))
        train = out.setdefault("train", {})
        steps = self.steps(scans, int(train.get("batch_size", 1)))
        if steps is None:
            return out
        per_epoch = max(1, math.ceil(scans / int(train.get("batch_size", 1))))
        epochs = math.ceil(steps / per_epoch)
        train["epochs"] = epochs
        train["max_steps"] = steps
        if self.validations:
            # every ceil(steps / validations) steps, the final state always: exactly
            # ``validations`` validations whatever the fraction (epochs may be shorter or longer)
            out["val_every_n_steps"] = max(1, math.ceil(steps / self.validations))
        if self.decay_to is not None:
            out.setdefault("optim", {}).update(
                lr_decay_unit="step", lr_decay=float(self.decay_to ** (1.0 / steps))
            )
        return out


class FreezeEncoder:
    """Lightning callback of the linear probe: the encoder's weights do not train and its batch
    norms stay in eval mode (running statistics of the pre-trained encoder); only the head
    learns."""

    def __new__(cls) -> Any:
        import lightning as L

        class _Freeze(L.Callback):
            def on_fit_start(self, trainer: Any, pl_module: Any) -> None:
                for p in pl_module.net.encoder.parameters():
                    p.requires_grad_(False)

            def on_train_batch_start(self, trainer: Any, pl_module: Any, *args: Any) -> None:
                pl_module.net.encoder.eval()

        return _Freeze()


def labelled_scans(split: Any, train_seqs: list[Any], window: Any) -> int:
    """How many scans the few-shot subset labels: the split's own count where it reports one,
    else every keyframe of the subset sequences under the fine-tuning window."""
    shares = getattr(split, "shares", None) or {}
    if "scans" in shares:
        return int(shares["scans"])
    return sum(len(window.keyframes(len(s))) for s in train_seqs)


def run_finetune_stage(ctx: StageContext) -> StageResult:
    """One few-shot fine-tuning run: ``params["config"]`` (FinetuneConfig dump),
    ``params["schedule"]`` (:class:`StepSchedule`), ``params["probe"]`` (frozen encoder); the
    encoder from input ``init`` when given. Trains and selects; the test is the ``evaluate``
    stage."""
    from topmos.config import FinetuneConfig
    from topmos.pipelines.finetune import fewshot_sequences, run_finetune

    base = FinetuneConfig.model_validate(with_execution(ctx.params["config"], ctx))
    data = ctx.data_root()
    split, train_seqs, _ = fewshot_sequences(data, base)
    scans = labelled_scans(split, train_seqs, base.data.window.for_inputs())
    schedule = StepSchedule(**ctx.params.get("schedule", {}))
    cfg = FinetuneConfig.model_validate(schedule.apply(base.model_dump(mode="json"), scans))
    init = ctx.output("init", "encoder") if "init" in ctx.inputs else None
    run_dir = ctx.folder / "run"
    resume = _resumable(run_dir)
    callbacks = [FreezeEncoder()] if ctx.params.get("probe") else None
    res = run_finetune(
        cfg,
        data,
        run_dir,
        init=init,
        resume=resume,
        test=False,
        accelerator=ctx.accelerator,
        devices=ctx.devices,
        extra_callbacks=callbacks,
    )
    outputs = {
        f"best_{m}": str(p.relative_to(ctx.folder)) for m, p in res.best.items() if p.is_file()
    }
    outputs["selection"] = "run/ckpt/selection.json"
    outputs["fewshot"] = "run/fewshot.json"
    if (run_dir / "ckpt" / "last.ckpt").is_file():
        outputs["last"] = "run/ckpt/last.ckpt"  # the final state (always validated last)
    return StageResult(
        outputs,
        {
            "task": cfg.task,
            "probe": bool(ctx.params.get("probe")),
            "selection": res.selection,
            "history": res.history,
            "train_iou": res.train_iou,
            "global_step": res.global_step,
            "epochs": cfg.train.epochs,
            "max_steps": cfg.train.max_steps,
            "labelled_scans": scans,
            "fewshot": {k: v for k, v in res.fewshot.items() if k not in ("init", "data")},
            "resumed": resume,
        },
    )


# --- evaluation --------------------------------------------------------------------------------


def scan_records(
    dataset_root: Path, kind: str | None, options: dict[str, Any], split: str, pred_root: Path
) -> Any:
    """Per-scan counts (:class:`~topmos.reproduce.stats.ScanRecords`) of the predictions an
    evaluation wrote under ``pred_root`` (``<out>/predictions``, either layout), recomputed from
    the prediction files and the scans' labels with the same metric code
    (:class:`~topmos.evaluation.metrics.MOSMetrics`, one scan at a time), in split order."""
    from topmos.data.registry import open_dataset
    from topmos.evaluation.metrics import MOSMetrics
    from topmos.evaluation.predictions import (
        kitti_prediction_path,
        moving_mask,
        npy_prediction_path,
        read_prediction,
    )
    from topmos.reproduce.stats import ScanRecords

    ds = open_dataset(dataset_root, kind, **options)
    where = kitti_prediction_path if ds.kind == "kitti" else npy_prediction_path
    keys: list[str] = []
    conf_wo: list[tuple[int, ...]] = []
    conf: list[tuple[int, ...]] = []
    obj_scan: list[int] = []
    obj_points: list[int] = []
    obj_tp: list[int] = []
    for seq in ds.sequences(split):
        for i in range(len(seq)):
            path = where(pred_root, seq.name, i)
            if not path.is_file():
                continue
            scan = seq[i]
            m = MOSMetrics()
            m.update_from_scan(scan, moving_mask(read_prediction(path, len(scan))))
            r = m.compute()
            o = m.objects()
            obj_scan.extend([len(keys)] * len(o["points"]))
            obj_points.extend(o["points"].tolist())
            obj_tp.extend(o["tp"].tolist())
            keys.append(f"{seq.name}/{i}")
            c, cw = r.confusion, r.confusion_wo
            conf.append((c.tp, c.fp, c.fn, c.tn))
            conf_wo.append((cw.tp, cw.fp, cw.fn, cw.tn))
    return ScanRecords(
        np.array(keys), np.array(conf_wo), np.array(conf), obj_scan, obj_points, obj_tp
    )


def run_evaluate(ctx: StageContext) -> StageResult:
    """Test every checkpoint a fine-tuning run selected (one evaluation per distinct checkpoint;
    a metric whose best is the same epoch as another's reuses it), and with ``"last"`` among
    ``params["metrics"]`` the final state; the test scans drawn with ``params["sample_seed"]``
    (None: the run's training seed) when ``params["max_scans"]`` limits them. MOS: ``metrics.json`` and the
    per-scan counts ``scans.npz`` (checked against the pooled report); semseg: ``metrics.json``."""
    from topmos.pipelines.evaluate import evaluate_checkpoint

    p = ctx.params
    data = ctx.data_root()
    ft = ctx.record("finetune")
    selection = ft["info"].get("selection", {})
    outputs: dict[str, Any] = {}
    info: dict[str, Any] = {}
    seen: dict[tuple[int, int], str] = {}
    history = ft["info"].get("history") or [{}]
    for metric in p["metrics"]:
        source = "last" if metric == "last" else f"best_{metric}"
        if source not in ft["outputs"]:
            info[metric] = None  # never selected (the metric was undefined on every validation)
            continue
        sel = history[-1] if metric == "last" else selection.get(metric, {})
        where = (int(sel.get("epoch", -1)), int(sel.get("step", -1)))
        if where in seen and where != (-1, -1):
            outputs[metric] = outputs[seen[where]]
            info[metric] = {**info[seen[where]], "same_as": seen[where]}
            continue
        out = ctx.folder / f"best_{metric}"
        _fresh(out)
        ev = evaluate_checkpoint(
            ctx.output("finetune", source),
            data,
            split=p.get("split"),
            out_dir=out,
            write_predictions=p.get("task", "mos") == "mos",
            batch_size=int(p.get("batch_size", 1)),
            max_scans=p.get("max_scans"),
            sample_seed=p.get("sample_seed"),
            progress=False,
        )
        entry: dict[str, Any] = {
            "report": ev.report.to_dict(),
            "checkpoint": source,
            "num_scans": ev.num_scans,
            "split": ev.split,
            "seconds": ev.seconds,
            "selected": sel,
        }
        files: dict[str, str] = {"metrics": f"best_{metric}/metrics.json"}
        if p.get("task", "mos") == "mos":
            if ev.predictions:
                rec = scan_records(
                    data, p.get("kind"), p.get("options", {}), ev.split, out / "predictions"
                )
                _check_records(rec, ev.report, out)
                atomic_write(out / "scans.npz", lambda f, r=rec: np.savez_compressed(f, **r.save()))
                files["scans"] = f"best_{metric}/scans.npz"
                entry.update(rec.metrics())  # the pooled metrics again, and the predicted share
                entry = {k: _py(v) for k, v in entry.items()}
            shutil.rmtree(out / "predictions", ignore_errors=True)
        outputs[metric] = files
        info[metric] = entry
        seen[where] = metric
    return StageResult(outputs, info)


def _py(v: Any) -> Any:
    if isinstance(v, np.ndarray | np.floating | np.integer):
        x = v.item()
        return None if isinstance(x, float) and not math.isfinite(x) else x
    return v


def _check_records(records: Any, report: Any, where: Path) -> None:
    """The per-scan counts must add up to the pooled report exactly."""
    got_wo = records.conf_wo.sum(axis=0).tolist()
    c = report.confusion_wo
    want = [c.tp, c.fp, c.fn, c.tn]
    if got_wo != want or len(records.obj_points) != report.num_objects:
        raise RuntimeError(
            f"{where}: per-scan counts {got_wo} / {len(records.obj_points)} objects disagree with "
            f"the pooled report {want} / {report.num_objects} objects"
        )


# --- the appendix figure and the qualitative panel ---------------------------------------------


def run_cdf(ctx: StageContext) -> StageResult:
    """Object sizes of the moving objects of the test split (every labelled scan) and the ego
    share of the moving points (``params["split"]``)."""
    from topmos.data.registry import open_dataset
    from topmos.reproduce.cdf import (
        PAPER_SIZE,
        PAPER_SMALLEST_SHARE,
        ObjectCensus,
        point_share_of_smallest,
        size_cdf,
    )

    p = ctx.params
    ds = open_dataset(ctx.data_root(), p.get("kind"), **p.get("options", {}))
    census = ObjectCensus()
    for seq in ds.sequences(p["split"]):
        for i in range(len(seq)):
            census.add(seq[i])
    sizes = census.object_sizes()
    cdf = size_cdf(sizes)
    obj_at, pts_at = cdf.at_size(PAPER_SIZE)
    atomic_write(ctx.folder / "sizes.npy", lambda f: np.save(f, sizes))
    atomic_write(ctx.folder / "cdf.json", json.dumps(cdf.to_dict()))
    return StageResult(
        {"sizes": "sizes.npy", "cdf": "cdf.json"},
        {
            "split": p["split"],
            "scans": census.scans,
            "objects": cdf.num_objects,
            "object_points": cdf.num_points,
            "object_share_at_19": obj_at,
            "point_share_at_19": pts_at,
            "point_share_of_smallest_90": _py(
                np.float64(point_share_of_smallest(sizes, PAPER_SMALLEST_SHARE))
            ),
            "median_size": float(np.median(sizes)) if len(sizes) else None,
            "moving_points": census.moving_points,
            "moving_ego_points": census.moving_ego_points,
            "ego_share": _py(np.float64(census.ego_share)),
        },
    )


def run_qualitative(ctx: StageContext) -> StageResult:
    """One test scan (the one with the most moving non-ego points among the evaluated ones of
    the first test sequence) under every init's checkpoint selected by ``params["metric"]``,
    side by side (TP / FP / FN)."""
    from topmos.data.registry import open_dataset
    from topmos.evaluation.metrics import MOSMetrics, point_outcomes
    from topmos.mos.checkpoint import load_mos_checkpoint
    from topmos.mos.evaluate import evaluate_model
    from topmos.viz.mos import plot_mos_side_by_side

    p = ctx.params
    metric = p.get("metric", "iou_wo")
    inits = [r for r in p["inits"] if f"best_{metric}" in ctx.record(r)["outputs"]]
    if not inits:
        raise RuntimeError(f"no fine-tuning run selected a {metric} checkpoint")
    nets = {r: load_mos_checkpoint(ctx.output(r, f"best_{metric}")) for r in inits}
    config = next(iter(nets.values()))[1]
    ds = open_dataset(ctx.data_root(), config.data.kind, **config.data.options)
    seq = ds.sequences(p["split"])[0]
    window = config.data.window.for_inputs()
    candidates = window.keyframes(len(seq)) or list(range(len(seq)))

    def moving_points(k: int) -> int:
        s = seq[k]
        if s.mos is None:
            return -1
        ego = s.ego_mask if s.ego_mask is not None else np.zeros(len(s), bool)
        return int(((s.mos == 1) & ~ego).sum())

    k = max(candidates, key=moving_points)
    scan = seq[k]
    outcomes, titles, scores = [], [], {}
    for role in inits:
        net, cfg = nets[role]
        _, kept, _ = evaluate_model(
            net, [seq], cfg.data, keyframes=[(0, k)], keep={(seq.name, k)}, progress=False
        )
        state = kept[(seq.name, k)]
        outcomes.append(point_outcomes(state == 1, scan.mos, scan.ego_mask))
        m = MOSMetrics()
        m.update_from_scan(scan, state == 1)
        r = m.compute()
        scores[role] = {
            "iou_wo": _py(np.float64(r.iou_wo)),
            "recall_obj": _py(np.float64(r.recall_obj)),
        }
        label = p.get("labels", {}).get(role, role)
        titles.append(f"{label}: IoU_w/o {_pct(r.iou_wo)}, Recall_obj {_pct(r.recall_obj)}")
    plot_mos_side_by_side(
        scan.points,
        outcomes,
        titles,
        ctx.folder / "qualitative.png",
        boxes=scan.boxes,
        extent=40.0,
        suptitle=(
            f"{seq.name} scan {k} ({p.get('caption', '')}): green TP, red FP, blue FN, "
            "grey TN (ego / unknown: tan)"
        ),
    )
    return StageResult(
        {"picture": "qualitative.png"}, {"sequence": seq.name, "scan": k, "scores": scores}
    )


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.1f}"


def run_report(ctx: StageContext) -> StageResult:
    """Aggregate every input into ``report.md``, ``results.json``, ``results.csv`` and the
    figures (:mod:`topmos.reproduce.report`)."""
    from topmos.reproduce.report import write_report

    files = write_report(ctx)
    return StageResult({"report": files})


#: kind -> function; every stage of a plan names one of these
STAGE_KINDS: dict[str, StageFunction] = {
    "simulate": run_simulate,
    "external": run_external,
    "preprocess": run_preprocess,
    "pretrain": run_pretrain_stage,
    "export": run_export,
    "finetune": run_finetune_stage,
    "evaluate": run_evaluate,
    "cdf": run_cdf,
    "qualitative": run_qualitative,
    "report": run_report,
}
