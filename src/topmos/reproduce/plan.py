"""The paper's experiments as a stage graph: :func:`build_plan` (experiments + scale -> Plan).

Graph (names; each stage's folder is keyed by its settings and inputs, :mod:`~topmos.reproduce.dag`)::

    data/nus ----> preprocess/nus --> pretrain/nus/top ----------> export/nus/top --+
       |   \\-----------------------> pretrain/nus/<method> ----> export/nus/<m> --+
       |                                                                           v
       +------> finetune/<target>/<task>/<init>/f<fraction>/s<seed> --> evaluate/... --> report
    data/kitti ---^            (init: an export, or none for scratch)               ^
    data/nus --> cdf/nus, qualitative/nus (the table1 runs' checkpoints) -----------+

Experiments and the cells they read (``Plan.cells``):

* ``table1``: MOS on the source, inits {scratch, TOP, ALSO, 4DOcc, UnO} x the scale's fractions x
  seeds, both selections; ``iou``: the same runs' conventional IoU (no stages of its own);
* ``table2``: the source's encoders fine-tuned on the KITTI-like target (stride 5 at 10 Hz);
* ``table3``: semantic segmentation on the source, mIoU;
* ``table4``: TOP pre-trained with ``L_overlap`` only (``pretext.use_recon=false``) vs both;
* ``probe``: every init's encoder frozen under a linear MOS head;
* ``cdf``: object sizes of the source's test split; ``qualitative``: one test scan, every init.

Paired design: a cell's seed ``s`` sets ``fewshot.seed`` and ``train.seed`` for every init, so
all inits of a seed see the same labelled subset, validation scenes and test scans.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from topmos.config import FinetuneConfig, PretrainConfig, build
from topmos.data.simulator import WorldConfig
from topmos.reproduce.dag import Plan, Stage
from topmos.reproduce.scales import (
    INIT_SPECS,
    LABELS,
    METHODS,
    DataScale,
    FinetuneScale,
    Scale,
)
from topmos.reproduce.stages import StepSchedule, strip_volatile

EXPERIMENTS = ("table1", "table2", "table3", "table4", "iou", "cdf", "qualitative", "probe")
#: nuScenes "val" is the paper's test split; KITTI's "val" is sequence 08
TEST_SPLIT = {"nus": "val", "kitti": "val"}
#: the paper's subsets are fractions of the training split: nuScenes' scenes, SemanticKITTI's
#: scans (its few long sequences; the finetune-kitti profile's choice, set at every scale)
FEWSHOT_UNIT = {
    "nus": (("fewshot.unit", "sequence"), ("fewshot.fraction_of", "train")),
    "kitti": (("fewshot.unit", "scan"), ("fewshot.fraction_of", "train")),
}
SECTIONS = ("pretrain", "finetune", "preprocess")


@dataclass
class ReproduceOptions:
    """What ``topmos reproduce`` was asked (see the CLI)."""

    experiments: tuple[str, ...]
    scale: Scale
    out: Path
    seed: int = 0  # the synthetic world's seed family
    world: dict[str, Any] | None = None  # a WorldConfig mapping (``--world FILE``)
    nuscenes: Path | None = None
    kitti: Path | None = None
    overrides: dict[str, list[tuple[str, Any]]] = field(default_factory=dict)
    #: a sub-grid: only these inits, fractions, seeds (None: the scale's); the cells keep the
    #: keys they have in the full grid, so a full run later finds them done
    inits: tuple[str, ...] | None = None
    fractions: tuple[float, ...] | None = None
    seeds: tuple[int, ...] | None = None
    #: a committed store of finished stages (:mod:`topmos.reproduce.store`)
    store: Path | None = None
    #: stage kinds (or "all") that may keep runs finished with other code (:class:`Plan`)
    accept_code: tuple[str, ...] = ()
    #: stage kind -> code fingerprint (None: of the installed source, :mod:`.code`)
    code: dict[str, str] | None = None


def expand(experiments: Iterable[str]) -> tuple[str, ...]:
    """``all`` -> every experiment; unknown names are an error; order as :data:`EXPERIMENTS`."""
    asked = set()
    for e in experiments:
        if e == "all":
            asked |= set(EXPERIMENTS)
        elif e in EXPERIMENTS:
            asked.add(e)
        else:
            raise ValueError(f"unknown experiment {e!r}; choose from {', '.join(EXPERIMENTS)}, all")
    if not asked:
        raise ValueError("name at least one experiment (or all)")
    return tuple(e for e in EXPERIMENTS if e in asked)


def fmt_fraction(f: float) -> str:
    return f"f{round(100 * f, 4):g}"


class Planner:
    """Adds the stages of the asked experiments to one :class:`Plan` (module docstring)."""

    def __init__(self, opts: ReproduceOptions) -> None:
        from topmos.reproduce.code import code_fingerprints
        from topmos.reproduce.store import Store, previous_records

        self.o = opts
        self.s = opts.scale
        self.store = Store(opts.store) if opts.store is not None else None
        code = opts.code if opts.code is not None else code_fingerprints()
        previous = None
        if opts.accept_code:
            found = previous_records(opts.out, self.store)
            previous = lambda name: found.get(name, [])  # noqa: E731
        self.plan = Plan(opts.out, code, opts.accept_code, previous)
        self.cells: dict[str, list[dict[str, Any]]] = {}
        self.notes: list[str] = []
        self._check_subgrid()
        try:
            world = WorldConfig.model_validate({**dict(self.s.world), **(opts.world or {})})
        except ValidationError as exc:
            errors = "; ".join(
                f"{'.'.join(str(x) for x in e['loc']) or 'world'}: {e['msg']}" for e in exc.errors()
            )
            raise ValueError(f"--world: {errors}") from None
        self.world = world.model_dump(mode="json")

    def _check_subgrid(self) -> None:
        s, o = self.s, self.o
        known = set(s.inits) | set(s.ablation_inits)
        bad = sorted(set(o.inits or ()) - known)
        if bad:
            raise ValueError(
                f"--inits: {', '.join(bad)} not in this scale's rows ({', '.join(sorted(known))})"
            )
        fractions = {f for fs in s.fractions.values() for f in fs}
        bad_f = sorted(f for f in (o.fractions or ()) if not any(_same(f, g) for g in fractions))
        if bad_f:
            raise ValueError(
                f"--fractions: {', '.join(f'{x:g}' for x in bad_f)} not in this scale's fractions "
                f"({', '.join(f'{x:g}' for x in sorted(fractions))})"
            )

    def inits(self, rows: tuple[str, ...]) -> tuple[str, ...]:
        """``rows`` within the sub-grid's inits."""
        return rows if self.o.inits is None else tuple(r for r in rows if r in self.o.inits)

    def fractions(self, experiment: str) -> tuple[float, ...]:
        fs = self.s.fractions[experiment]
        if self.o.fractions is None:
            return fs
        return tuple(f for f in fs if any(_same(f, g) for g in self.o.fractions))

    def seeds(self, secondary: bool = False) -> tuple[int, ...]:
        if self.o.seeds is not None:
            return tuple(self.o.seeds)
        return self.s.seeds_secondary if secondary else self.s.seeds

    def pretrain_seed(self, seed: int) -> int:
        """The pre-training run a cell seed fine-tunes (:attr:`Scale.pretrain_seeds`)."""
        return seed % max(1, self.s.pretrain_seeds)

    # --- data ----------------------------------------------------------------------------

    def data(self, which: str) -> str:
        name = f"data/{which}"
        if name in self.plan:
            return name
        if not self.s.synthetic:
            root = self.o.nuscenes if which == "nus" else self.o.kitti
            if root is None:
                flag = "--nuscenes" if which == "nus" else "--kitti"
                raise ValueError(f"the paper scale reads real data: give {flag} ROOT")
            kind = "nuscenes" if which == "nus" else "kitti"
            self.plan.add(Stage(name, "external", {"path": str(root), "kind": kind}, cost=5.0))
            return name
        d = self.s.source if which == "nus" else self.s.target
        assert d is not None
        self.plan.add(
            Stage(name, "simulate", {"simulate": self._simulate(which, d)}, cost=self._sim_cost(d))
        )
        return name

    def _simulate(self, which: str, d: DataScale) -> dict[str, Any]:
        from topmos.data.writers.nuscenes import scene_names
        from topmos.pipelines.simulate import SimulateConfig

        if which == "nus":
            version = "v1.0-trainval"
            names = scene_names(version, d.train + d.test)
            cfg = SimulateConfig(
                preset=d.preset,
                sequences=d.train + d.test,
                scans=d.scans,
                seed=self.o.seed,
                format="nuscenes",
                keyframes_only=True,
                names=names,
                version=version,
                splits={"train": names[: d.train], "val": names[d.train :]},
                world=WorldConfig.model_validate(self.world),
            )
        else:
            if d.train != 8 or d.test != 1:
                raise ValueError("the KITTI-like target has sequences 00-07 (train) and 08 (test)")
            cfg = SimulateConfig(
                preset=d.preset,
                sequences=d.train + d.test,
                scans=d.scans,
                seed=self.o.seed + 1,  # another seed family than the source's streets
                format="kitti",
                world=WorldConfig.model_validate(self.world),
            )
        return cfg.model_dump(mode="json")

    def _sim_cost(self, d: DataScale) -> float:
        c = self.s.costs
        n = (d.train + d.test) * d.scans
        ref = c.reference_rays
        return _u(c.simulate_scan) * n * d.rays / ref + 5.0

    def _rays(self, which: str) -> float:
        d = self.s.source if which == "nus" else self.s.target
        return 1.0 if d is None else d.rays / self.s.costs.reference_rays

    # --- pre-training ------------------------------------------------------------------------

    def pretrain_config(self, method: str, variant: str, pseed: int = 0) -> PretrainConfig:
        s = self.s
        ov: list[tuple[str, Any]] = [("method", method), ("train.seed", pseed)]
        if s.pretrain_steps is not None:
            ov += [("train.max_steps", s.pretrain_steps), ("train.epochs", 10_000)]
        if s.pretrain_batch is not None:
            ov.append(("train.batch_size", s.pretrain_batch))
        ov.append(("data.max_samples", s.pretrain_max_samples))
        spec = INIT_SPECS.get(variant)
        if spec is not None:
            ov += list(spec.pretrain)
        ov += self.o.overrides.get("pretrain", [])
        ov += self.o.overrides.get(f"pretrain.{method}", [])
        return build("pretrain", s.pretrain_profile, overrides=ov)

    def preprocess(self) -> str:
        name = "preprocess/nus"
        if name in self.plan:
            return name
        data = self.data("nus")
        top = self.pretrain_config("top", "top")
        ov: list[tuple[str, Any]] = [("window", top.data.window.model_dump(mode="json"))]
        ov += self.o.overrides.get("preprocess", [])
        cfg = build("preprocess", "paper", overrides=ov)
        selection = top.data.model_dump(mode="json")
        keyframes = self._pretrain_keyframes("top")
        cost = _u(self.s.costs.preprocess_keyframe) * keyframes * self._rays("nus") + 5.0
        self.plan.add(
            Stage(
                name,
                "preprocess",
                {"config": cfg.model_dump(mode="json"), "data": selection},
                {"data": data},
                cost=cost,
                units={"keyframes": keyframes},
            )
        )
        return name

    def _pretrain_keyframes(self, method: str) -> int:
        d = self.s.source
        if d is None:
            return 0
        w = self.pretrain_config(method, method).data.window
        return d.train * len(w.keyframes(d.scans))

    def export(self, variant: str, pseed: int = 0) -> str:
        """The export stage of pre-training ``variant`` (an init of :data:`INIT_SPECS` with a
        method) with pre-training seed ``pseed`` (names without a suffix for seed 0)."""
        tail = variant if pseed == 0 else f"{variant}/p{pseed}"
        name = f"export/nus/{tail}"
        if name in self.plan:
            return name
        spec = INIT_SPECS.get(variant)
        if spec is None or spec.method is None:
            raise ValueError(f"init {variant!r} has no pre-training method")
        method = spec.method
        cfg = self.pretrain_config(method, variant, pseed)
        deps = {"data": self.data("nus")}
        if method == "top":
            deps["cache"] = self.preprocess()
        c = self.s.costs
        steps = self._pretrain_steps(cfg)
        step_cost = c.pretrain_step.get(method)
        cost = _u(step_cost) * steps * self._rays("nus") * (
            cfg.train.batch_size / c.reference_batch
        ) + _u(c.pretrain_overhead)
        pre = f"pretrain/nus/{tail}"
        self.plan.add(
            Stage(
                pre,
                "pretrain",
                {"config": strip_volatile(cfg.model_dump(mode="json"))},
                deps,
                cost=cost,
                gpus=1,
                units={"steps": steps, "samples": steps * cfg.train.batch_size},
            )
        )
        self.plan.add(Stage(name, "export", {}, {"pretrain": pre}, cost=3.0))
        return name

    def _pretrain_steps(self, cfg: PretrainConfig) -> int:
        if cfg.train.max_steps > 0:
            return cfg.train.max_steps
        kf = self._pretrain_keyframes(cfg.method)
        if cfg.data.max_samples:
            kf = min(kf, cfg.data.max_samples)
        return cfg.train.epochs * math.ceil(max(kf, 1) / cfg.train.batch_size)

    # --- fine-tuning -------------------------------------------------------------------------

    def _fscale(self, target: str, task: str) -> FinetuneScale:
        if task == "probe":
            return self.s.probe
        if task == "semseg":
            return self.s.semseg
        return self.s.transfer if target == "kitti" else self.s.mos

    def finetune_config(
        self, target: str, task: str, fraction: float, seed: int, init: str = "scratch"
    ) -> tuple[FinetuneConfig, FinetuneScale]:
        fs = self._fscale(target, task)
        ov: list[tuple[str, Any]] = [
            ("task", "semseg" if task == "semseg" else "mos"),
            ("fewshot.fraction", fraction),
            ("fewshot.seed", seed),
            ("train.seed", seed),
        ]
        ov += FEWSHOT_UNIT[target]
        if fs.batch is not None:
            ov.append(("train.batch_size", fs.batch))
        if fs.lr is not None:
            ov.append(("optim.lr", fs.lr))
        if fs.pos_weight is not None:
            ov.append(("loss.pos_weight", fs.pos_weight))
        if fs.val_max_scans is not None:
            ov.append(("fewshot.val_max_scans", fs.val_max_scans))
        ov.append(("fewshot.test_split", TEST_SPLIT[target]))
        ov += list(fs.overrides)
        if task == "probe":
            ov.append(("head.hidden", []))  # a linear head
        spec = INIT_SPECS.get(init)
        if spec is not None:
            ov += list(spec.finetune)
        ov += self.o.overrides.get("finetune", [])
        return build("finetune", fs.profile, overrides=ov), fs

    def evaluate(self, target: str, task: str, init: str, fraction: float, seed: int) -> str:
        """The evaluate stage of one cell (adding its fine-tuning run)."""
        tail = f"{target}/{task}/{init}/{fmt_fraction(fraction)}/s{seed}"
        name = f"evaluate/{tail}"
        if name in self.plan:
            return name
        cfg, fs = self.finetune_config(target, task, fraction, seed, init)
        deps = {"data": self.data(target)}
        spec = INIT_SPECS.get(init)
        if spec is None:
            raise ValueError(f"unknown init {init!r}; known: {', '.join(INIT_SPECS)}")
        if spec.method is not None:
            deps["init"] = self.export(init, self.pretrain_seed(seed))
        scans = self._labelled_scans(target, cfg)
        steps = fs.schedule.steps(scans, cfg.train.batch_size)
        if steps is None:
            steps = cfg.train.epochs * math.ceil(max(scans, 1) / cfg.train.batch_size)
        c = self.s.costs
        unit = _u({"probe": c.probe_step, "semseg": c.semseg_step}.get(task, c.finetune_step))
        vals = (fs.schedule.validations or cfg.train.epochs) + 1
        val_scans = cfg.fewshot.val_max_scans or 16
        rays = self._rays(target)
        eval_scan = _u(c.eval_scan) * rays
        ft_cost = (
            unit * steps * rays * cfg.train.batch_size / c.reference_batch
            + vals * val_scans * eval_scan
            + _u(c.finetune_overhead)
        )
        ft = f"finetune/{tail}"
        self.plan.add(
            Stage(
                ft,
                "finetune",
                {
                    "config": strip_volatile(cfg.model_dump(mode="json")),
                    "schedule": _schedule_dict(fs.schedule),
                    "probe": task == "probe",
                },
                deps,
                cost=ft_cost,
                gpus=1,
                units={"steps": steps, "labelled_scans": scans, "val_scans": vals * val_scans},
            )
        )
        # the paper's selections, and the last checkpoint (no selection, never a degenerate pick)
        metrics = [*cfg.selection_metrics, *(["last"] if cfg.task == "mos" else [])]
        test_scans = fs.test_max_scans or self._test_scans(target)
        ev_cost = len(metrics) * test_scans * eval_scan * 1.3 + _u(c.eval_overhead)
        self.plan.add(
            Stage(
                name,
                "evaluate",
                {
                    "split": TEST_SPLIT[target],
                    "max_scans": fs.test_max_scans,
                    "metrics": metrics,
                    "task": "semseg" if task == "semseg" else "mos",
                    "batch_size": 1,
                    # the same test scans for every seed and init (the subset's own seed)
                    "sample_seed": 0,
                },
                {"data": deps["data"], "finetune": ft},
                cost=ev_cost,
                gpus=1,
                units={"scans": len(metrics) * test_scans},
            )
        )
        return name

    def _labelled_scans(self, target: str, cfg: FinetuneConfig) -> int:
        d = self.s.source if target == "nus" else self.s.target
        if d is None:
            return 1000
        n_val = max(1, round(cfg.fewshot.val_fraction * d.train))
        pool = d.train - n_val
        ref = d.train if getattr(cfg.fewshot, "fraction_of", "pool") == "train" else pool
        per_seq = len(cfg.data.window.for_inputs().keyframes(d.scans))
        if getattr(cfg.fewshot, "unit", "sequence") == "scan":
            return max(1, round(cfg.fewshot.fraction * ref * per_seq))
        return min(pool, max(1, round(cfg.fewshot.fraction * ref))) * per_seq

    def _test_scans(self, target: str) -> int:
        d = self.s.source if target == "nus" else self.s.target
        return 100 if d is None else d.num_test_scans

    def cell(
        self, experiment: str, target: str, task: str, init: str, fraction: float, seed: int
    ) -> None:
        ev = self.evaluate(target, task, init, fraction, seed)
        self.cells.setdefault(experiment, []).append(
            {
                "init": init,
                "fraction": fraction,
                "seed": seed,
                "task": task,
                "target": target,
                "evaluate": ev,
                "finetune": ev.replace("evaluate/", "finetune/", 1),
            }
        )

    # --- experiments -------------------------------------------------------------------------

    def add(self, experiment: str) -> None:
        s = self.s
        fr = s.fractions
        extra = dict(s.extra_inits)
        grid = {
            "table1": ("nus", "mos", self.inits(s.inits + extra.get("table1", ())), False),
            "iou": ("nus", "mos", self.inits(s.inits), False),
            "table2": ("kitti", "mos", self.inits(s.inits + extra.get("table2", ())), True),
            "table3": ("nus", "semseg", self.inits(s.inits), True),
            "table4": ("nus", "mos", self.inits(s.ablation_inits), False),
            "probe": ("nus", "probe", self.inits(s.inits), True),
        }
        if experiment in grid:
            target, task, inits, secondary = grid[experiment]
            for f in self.fractions(experiment):
                for seed in self.seeds(secondary):
                    for init in inits:
                        self.cell(experiment, target, task, init, f, seed)
        elif experiment == "cdf":
            data = self.data("nus")
            d = s.source
            scans = 200 if d is None else d.num_test_scans
            self.plan.add(
                Stage(
                    "cdf/nus",
                    "cdf",
                    {"split": TEST_SPLIT["nus"]},
                    {"data": data},
                    cost=_u(s.costs.read_scan) * scans + 3.0,
                    units={"scans": scans},
                )
            )
        elif experiment == "qualitative":
            f, seed = fr["qualitative"][0], s.seeds[0]
            # only when the sub-grid holds the whole panel (else its key would differ)
            if self.inits(s.inits) != s.inits or f not in self.fractions("qualitative"):
                return
            if seed not in self.seeds():
                return
            deps = {"data": self.data("nus")}
            for init in s.inits:
                ev = self.evaluate("nus", "mos", init, f, seed)
                deps[init] = ev.replace("evaluate/", "finetune/", 1)
            for init in s.inits:
                self.plan.need("qualitative/nus", deps[init], {"best_iou_wo"})
            self.plan.add(
                Stage(
                    "qualitative/nus",
                    "qualitative",
                    {
                        "split": TEST_SPLIT["nus"],
                        "metric": "iou_wo",
                        "inits": list(s.inits),
                        "labels": {i: LABELS.get(i, i) for i in s.inits},
                        "caption": f"{round(100 * f, 4):g} % labelled, seed {seed}, "
                        "selected by IoU_w/o",
                    },
                    deps,
                    cost=len(s.inits) * 3 * _u(s.costs.eval_scan) + 15.0,
                )
            )
        else:  # pragma: no cover - expand() guards the names
            raise ValueError(experiment)

    def report(self) -> str:
        """The report stage, fed by every other stage of the plan."""
        deps = {s.name: s.name for s in self.plan}
        self.plan.add(
            Stage(
                "report",
                "report",
                {
                    "scale": self.s.name,
                    "experiments": list(self.o.experiments),
                    "cells": self.cells,
                    "labels": LABELS,
                    "bootstrap": self.s.bootstrap,
                    "synthetic": self.s.synthetic,
                    "world_seed": self.o.seed,
                    "pretrain_seeds": self.s.pretrain_seeds,
                    "subgrid": {
                        "inits": list(self.o.inits) if self.o.inits is not None else None,
                        "fractions": list(self.o.fractions)
                        if self.o.fractions is not None
                        else None,
                        "seeds": list(self.o.seeds) if self.o.seeds is not None else None,
                    },
                    "overrides": {k: [list(p) for p in v] for k, v in self.o.overrides.items()},
                },
                deps,
                cost=self.s.costs.report if self.s.costs.report is not None else 30.0,
            )
        )
        # the report reads the files of the evaluation, cdf and qualitative stages; of the others
        # only their records, so a stage restored from a store without its files stays done
        for name, stage in self.plan.stages.items():
            if stage.kind not in ("evaluate", "cdf", "qualitative", "report"):
                self.plan.need("report", name, set())
        return "report"


def _same(a: float, b: float) -> bool:
    return abs(a - b) < 1e-9


def _u(x: float | None) -> float:
    """A unit cost, NaN when it was not benchmarked (the estimate is then unknown)."""
    return math.nan if x is None else float(x)


def _schedule_dict(s: StepSchedule) -> dict[str, Any]:
    return {
        k: getattr(s, k) for k in ("epochs", "min_steps", "max_steps", "validations", "decay_to")
    }


def build_plan(opts: ReproduceOptions) -> tuple[Plan, Planner]:
    """The plan of ``opts.experiments`` at ``opts.scale`` with the report stage last."""
    planner = Planner(opts)
    for experiment in opts.experiments:
        planner.add(experiment)
    planner.report()
    return planner.plan, planner


def parse_overrides(items: Iterable[str]) -> dict[str, list[tuple[str, Any]]]:
    """``--set SECTION.key=value`` (SECTION: pretrain, finetune or preprocess; ``pretrain.<method>``
    for one method's runs, e.g. ``pretrain.top.pretext.free_ratio=4``, which also sets TOP's
    ablation) -> per-section ``(key, value)`` overrides (the value parsed as YAML)."""
    from topmos.config.base import parse_override

    out: dict[str, list[tuple[str, Any]]] = {}
    for item in items:
        key, value = parse_override(item)
        section, _, rest = key.partition(".")
        if section not in SECTIONS or not rest:
            raise ValueError(
                f"--set {item!r}: the key must start with one of {', '.join(SECTIONS)} "
                "(e.g. finetune.optim.lr=2e-3, pretrain.top.pretext.free_ratio=4)"
            )
        head, _, tail = rest.partition(".")
        if section == "pretrain" and head in METHODS:
            if not tail:
                raise ValueError(f"--set {item!r}: name a setting of the {head} runs")
            section, rest = f"pretrain.{head}", tail
        out.setdefault(section, []).append((rest, value))
    return out
