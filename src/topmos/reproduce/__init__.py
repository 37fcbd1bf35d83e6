"""``topmos reproduce``: the paper's experiments as one resumable command (a layer above
:mod:`topmos.pipelines`, below :mod:`topmos.cli`).

* :mod:`~topmos.reproduce.plan`: experiments + scale -> a graph of stages;
* :mod:`~topmos.reproduce.dag`: stages, their keys, folders and done markers;
* :mod:`~topmos.reproduce.stages`: what each kind of stage runs (the pipelines);
* :mod:`~topmos.reproduce.runner`: local worker processes or submitit jobs, the progress view;
* :mod:`~topmos.reproduce.stats`, :mod:`~topmos.reproduce.cdf`: paired statistics, object sizes;
* :mod:`~topmos.reproduce.report`: report.md, results.json, results.csv, figures;
* :mod:`~topmos.reproduce.scales`: smoke / cpu / paper, and the cost model of the plan.
* :mod:`~topmos.reproduce.code`: the code fingerprint of each stage kind (part of the keys);
* :mod:`~topmos.reproduce.store`: the committed store a run resumes from on a fresh machine.

:func:`reproduce` is the command's pipeline; :func:`describe_plan` its ``--dry-run``.
"""

from __future__ import annotations

import json
import math
import shlex
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topmos.io import atomic_write
from topmos.reproduce.dag import Plan, is_done, read_json
from topmos.reproduce.plan import Planner, ReproduceOptions, build_plan, expand, parse_overrides
from topmos.reproduce.runner import (
    LAUNCHERS,
    RunSummary,
    SlurmOptions,
    done_stages,
    publish,
    report_finished,
    run_plan,
    stage_records,
)
from topmos.reproduce.scales import SCALES, Scale, UnitCosts, get_scale

__all__ = [
    "SCALES",
    "PlanSummary",
    "ReproduceOptions",
    "ReproduceResult",
    "Scale",
    "SlurmOptions",
    "UnitCosts",
    "build_plan",
    "describe_plan",
    "expand",
    "format_plan",
    "get_scale",
    "parse_overrides",
    "reproduce",
]


@dataclass
class KindSummary:
    kind: str
    stages: int = 0
    done: int = 0
    cost_s: float = 0.0  # estimated seconds of the stages still to run
    units: dict[str, float] = field(default_factory=dict)


@dataclass
class PlanSummary:
    """What ``--dry-run`` prints: per stage kind the stages, how many are done, the estimated
    seconds left and the work (steps, scans); the critical path."""

    kinds: list[KindSummary]
    total_s: float  # estimated core- (or GPU-) seconds left
    critical_s: float  # the longest chain of stages left
    jobs: int
    cost_source: str

    @property
    def wall_s(self) -> float:
        """Estimated wall time at ``jobs`` parallel stages: the work spread over the jobs, but
        never shorter than the longest chain."""
        return max(self.total_s / max(self.jobs, 1), self.critical_s)


def describe_plan(plan: Plan, planner: Planner, jobs: int = 1) -> PlanSummary:
    """The :class:`PlanSummary` of ``plan`` against what its folders and its store already hold
    (nothing is copied)."""
    kinds: dict[str, KindSummary] = {}
    left_cost: dict[str, float] = {}
    records, absent = stage_records(plan, planner.store, restore=False)
    finished = done_stages(plan, records, absent)
    for stage in plan:
        k = kinds.setdefault(stage.kind, KindSummary(stage.kind))
        k.stages += 1
        done = stage.name in finished
        if done:
            k.done += 1
            left_cost[stage.name] = 0.0
        else:
            k.cost_s += stage.cost
            left_cost[stage.name] = stage.cost
            for u, v in stage.units.items():
                k.units[u] = k.units.get(u, 0) + v
    finish: dict[str, float] = {}
    for stage in plan:  # insertion order is topological
        start = max((finish[d] for d in stage.deps.values()), default=0.0)
        finish[stage.name] = start + left_cost[stage.name]
    total = sum(k.cost_s for k in kinds.values())
    return PlanSummary(
        list(kinds.values()),
        total,
        max(finish.values(), default=0.0),
        jobs,
        planner.s.costs.source,
    )


def format_plan(summary: PlanSummary, device: str = "CPU") -> str:
    """The dry-run text."""

    def hours(s: float) -> str:
        return "n/a" if not math.isfinite(s) else f"{s / 3600:.2f} h"

    unit = "core" if device == "CPU" else "GPU"
    lines = [f"{'stage kind':<12} {'stages':>6} {'done':>5} {f'left ({unit} h)':>14}  work left"]
    for k in summary.kinds:
        work = ", ".join(f"{int(v)} {u}" for u, v in k.units.items())
        lines.append(f"{k.kind:<12} {k.stages:>6} {k.done:>5} {hours(k.cost_s):>14}  {work}")
    lines.append(
        f"total: {hours(summary.total_s)} of {unit} time left; longest chain "
        f"{hours(summary.critical_s)}; at {summary.jobs} parallel stage(s) about "
        f"{hours(summary.wall_s)} of wall time" + (" on an idle machine" if device == "CPU" else "")
    )
    lines.append(f"unit costs: {summary.cost_source}")
    return "\n".join(lines)


@dataclass
class ReproduceResult:
    plan: Plan
    planner: Planner
    summary: PlanSummary
    run: RunSummary | None = None
    published: list[Path] = field(default_factory=list)
    partial: bool = False  # the report covers only the finished stages


def _log_run(
    out: Path, entry: dict[str, Any], index: int | None = None, store: Path | None = None
) -> int:
    """Append (or update) one invocation in ``OUT/runs.json`` (and in ``STORE/runs.json``, the
    record that travels with a run across machines: read from there when given); returns its
    index."""
    paths = [out / "runs.json"] + ([Path(store) / "runs.json"] if store is not None else [])
    data = read_json(paths[-1]) or read_json(paths[0]) or {"runs": []}
    runs = data.setdefault("runs", [])
    if index is None:
        runs.append(entry)
        index = len(runs) - 1
    else:
        runs[index].update(entry)
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, json.dumps(data, indent=1))
    return index


def reproduce(
    opts: ReproduceOptions,
    jobs: int = 1,
    threads: int = 1,
    launcher: str = "local",
    accelerator: str = "auto",
    slurm: SlurmOptions | None = None,
    dry_run: bool = False,
    redo_kinds: set[str] = frozenset(),
    echo: Any = print,
    report_only: bool = False,
) -> ReproduceResult:
    """Plan ``opts`` and (unless ``dry_run``) run what is not done, then publish the report's
    files to ``opts.out``; when the report stage could not run (a failed stage), the report of
    what is finished instead (``report_only``: that alone, running nothing). Returns the plan,
    its summary and what the run did."""
    if launcher not in LAUNCHERS:
        raise ValueError(f"unknown launcher {launcher!r}; choose one of {', '.join(LAUNCHERS)}")
    plan, planner = build_plan(opts)
    summary = describe_plan(plan, planner, jobs)
    result = ReproduceResult(plan, planner, summary)
    if dry_run:
        return result
    if report_only:
        if planner.store is not None:
            stage_records(plan, planner.store, restore=True)
        result.partial = not report_done(plan)
        result.published = report_finished(plan) if result.partial else publish(plan)
        return result
    opts.out.mkdir(parents=True, exist_ok=True)
    index = _log_run(
        opts.out,
        {
            "started": time.time(),
            "command": " ".join(shlex.quote(a) for a in sys.argv),
            "experiments": list(opts.experiments),
            "scale": opts.scale.name,
            "jobs": jobs,
            "threads": threads,
            "launcher": launcher,
            "estimate_s": summary.wall_s if math.isfinite(summary.wall_s) else None,
            "code": dict(plan.code or {}),
            "git": _git(),
            "host": socket.gethostname(),
            "cpu": _cpu(),
            "accept_code": list(opts.accept_code),
            "accepted": dict(plan.accepted),
            "subgrid": {
                "inits": list(opts.inits) if opts.inits is not None else None,
                "fractions": list(opts.fractions) if opts.fractions is not None else None,
                "seeds": list(opts.seeds) if opts.seeds is not None else None,
            },
        },
        store=opts.store,
    )
    t0 = time.perf_counter()
    result.run = run_plan(
        plan,
        jobs=jobs,
        threads=threads,
        launcher=launcher,
        accelerator=accelerator,
        slurm=slurm,
        redo_kinds=redo_kinds,
        echo=echo,
        store=planner.store,
    )
    _log_run(
        opts.out,
        {
            "seconds": time.perf_counter() - t0,
            "ran": len(result.run.ran),
            "skipped": len(result.run.skipped),
            "failed": sorted(result.run.failed),
        },
        index,
        store=opts.store,
    )
    result.published = publish(plan)
    if not result.published:
        result.published = report_finished(plan)
        result.partial = bool(result.published)
    return result


def _git() -> str | None:
    from topmos.reproduce.report import versions

    return versions().get("git")


def _cpu() -> str:
    from topmos.reproduce.report import machine

    m = machine()
    return f"{m['cpu']}, {m['cores']} cores"


def report_done(plan: Plan, report_stage: str = "report") -> bool:
    """Whether the plan's report stage is finished (under its current key)."""
    return is_done(plan.folder(report_stage), plan.key(report_stage))
