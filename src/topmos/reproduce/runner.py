"""Running a :class:`~topmos.reproduce.dag.Plan`: local worker processes or submitit jobs.

:func:`run_plan` skips every stage that is done (:func:`~topmos.reproduce.dag.is_done`), writes a
``spec.json`` for the others and runs each once its inputs are done:

* ``launcher="local"``: ``jobs`` worker processes (spawned; each imports torch once and runs one
  stage at a time with ``threads`` torch threads, its output going to the stage's ``log.txt``).
  A worker dies with the runner (Linux ``PR_SET_PDEATHSIG``), so ``kill -9`` of the command
  leaves no orphan writing into a stage folder; a rerun resumes.
* ``launcher="slurm"``: one submitit job per stage on SLURM, submitted at once with ``afterok``
  dependencies on the jobs of its inputs (GPUs, partition, time, CPUs per job as options);
  ``launcher="submitit-local"``: submitit's local executor (no dependency support, so stages are
  submitted as their inputs finish; what the tests use).

Every stage runs through :func:`execute_stage` (also the submitit job function): it takes the
stage's lock, runs the kind's function and writes ``done.json`` last. A stage whose lock another
process holds is waited for. The progress view prints one line per event (stage started,
finished, failed) with the counts done / running / left and an ETA from the plan's cost
estimates, scaled by how long the finished stages really took; ``OUT/progress.json`` holds the
same numbers for a look from another shell.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topmos.allocator import tune_cpu_allocator
from topmos.io import atomic_write
from topmos.reproduce.dag import (
    BY_KEY,
    DONE,
    LOG,
    SPEC,
    Plan,
    StageBusy,
    _paths,
    has_record,
    identity,
    is_done,
    missing_files,
    pruned_files,
    read_json,
    stage_lock,
    write_done,
)
from topmos.reproduce.store import Store

LAUNCHERS = ("local", "slurm", "submitit-local")


@dataclass
class SlurmOptions:
    """Resources of every submitit job (``gpus`` only for stages that use a device)."""

    partition: str | None = None
    gpus: int = 1
    cpus: int | None = None
    time_min: int = 24 * 60
    mem_gb: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # more sbatch parameters


@dataclass
class RunSummary:
    """What :func:`run_plan` did: stage names skipped (done before), run, failed (with the
    error), and the wall time."""

    skipped: list[str] = field(default_factory=list)
    ran: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked


# --- the worker side ---------------------------------------------------------------------------


def _die_with_parent() -> None:
    """Ask Linux to kill this process when its parent dies (no-op elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def worker_init(threads: int) -> None:
    """Initializer of a local worker process: die with the runner, ``threads`` torch threads,
    the CPU allocator setting of the CLI (:mod:`topmos.allocator`)."""
    _die_with_parent()
    tune_cpu_allocator()
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    import torch

    torch.set_num_threads(threads)


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class _Redirect:
    """Send this process's stdout and stderr (file descriptors 1 and 2) to a log file."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> _Redirect:
        sys.stdout.flush()
        sys.stderr.flush()
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.saved = (os.dup(1), os.dup(2))
        os.dup2(self.fd, 1)
        os.dup2(self.fd, 2)
        return self

    def __exit__(self, *exc: object) -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(self.saved[0], 1)
        os.dup2(self.saved[1], 2)
        for fd in (*self.saved, self.fd):
            os.close(fd)


def execute_stage(
    folder: str | Path, threads: int = 1, accelerator: str = "auto", redirect: bool = True
) -> dict[str, Any]:
    """Run the stage whose ``spec.json`` is in ``folder`` and return its ``done.json``.

    A stage already done (another process finished it) returns at once; StageBusy when another
    process runs it now. Errors are raised after the traceback is written to ``error.txt``.
    """
    from topmos.reproduce.stages import STAGE_KINDS, StageContext

    folder = Path(folder)
    spec = read_json(folder / SPEC)
    if spec is None:
        raise FileNotFoundError(f"{folder}: no readable {SPEC}")
    inputs = {r: Path(p) for r, p in spec["inputs"].items()}
    with stage_lock(folder):
        if is_done(folder, spec["key"], inputs):
            return read_json(folder / DONE) or {}
        input_runs = {r: identity(read_json(f / DONE) or {}) for r, f in inputs.items()}
        (folder / DONE).unlink(missing_ok=True)
        (folder / "error.txt").unlink(missing_ok=True)
        started, t0, c0 = time.time(), time.perf_counter(), _cpu_seconds()
        ctx = StageContext(
            folder=folder,
            name=spec["name"],
            params=spec["params"],
            inputs=inputs,
            threads=threads,
            accelerator=accelerator,
        )
        try:
            if redirect:
                with _Redirect(folder / LOG):
                    print(f"=== {spec['name']} ({spec['kind']} {spec['key']})", flush=True)
                    result = STAGE_KINDS[spec["kind"]](ctx)
            else:
                result = STAGE_KINDS[spec["kind"]](ctx)
        except BaseException:
            atomic_write(folder / "error.txt", traceback.format_exc())
            raise
        return write_done(
            folder,
            spec,
            result.outputs,
            result.info,
            wall_s=time.perf_counter() - t0,
            cpu_s=_cpu_seconds() - c0,
            started=started,
            input_runs=input_runs,
        )


# --- the runner side ---------------------------------------------------------------------------


class ProgressView:
    """One line per event: done / running / left, the ETA, what happened (module docstring)."""

    def __init__(
        self, plan: Plan, todo: list[str], jobs: int, echo: Callable[[str], None] | None
    ) -> None:
        self.plan, self.jobs = plan, max(1, jobs)
        self.total = len(plan)
        self.done = len(plan) - len(todo)
        self.left = set(todo)
        self.running: dict[str, float] = {}
        self.estimated = 0.0
        self.actual = 0.0
        self.echo = echo
        self.t0 = time.perf_counter()
        self.on_done: Callable[[str], Any] | None = None  # e.g. save the stage to a store

    def ratio(self) -> float:
        """Measured / estimated seconds of the stages finished in this run (1 before any)."""
        return self.actual / self.estimated if self.estimated > 0 else 1.0

    def eta(self) -> float:
        r = self.ratio()
        now = time.perf_counter()
        rest = sum(self.plan.stages[n].cost * r for n in self.left)
        rest += sum(
            max(0.0, self.plan.stages[n].cost * r - (now - t)) for n, t in self.running.items()
        )
        return rest / self.jobs

    def line(self, text: str) -> None:
        eta = self.eta()
        status = (
            f"[{self.done}/{self.total} done, {len(self.running)} running, "
            f"{len(self.left)} waiting; ETA {_hms(eta)}]"
        )
        if self.echo is not None:
            self.echo(f"{status} {text}")
        atomic_write(
            self.plan.out / "progress.json",
            json.dumps(
                {
                    "done": self.done,
                    "running": sorted(self.running),
                    "waiting": len(self.left),
                    "total": self.total,
                    "eta_s": round(eta),
                    "elapsed_s": round(time.perf_counter() - self.t0),
                    "estimate_ratio": round(self.ratio(), 3),
                    "updated": time.time(),
                },
                indent=1,
            ),
        )

    def start(self, name: str) -> None:
        self.left.discard(name)
        self.running[name] = time.perf_counter()
        self.line(f"start {name}")

    def finish(self, name: str, record: dict[str, Any] | None, error: str | None = None) -> None:
        t = self.running.pop(name, time.perf_counter())
        self.left.discard(name)
        wall = time.perf_counter() - t
        if error is None:
            if self.on_done is not None:
                self.on_done(name)
            self.done += 1
            self.estimated += self.plan.stages[name].cost
            self.actual += float((record or {}).get("wall_s", wall))
            self.line(f"done  {name} ({wall:.0f} s)")
        else:
            self.line(f"FAILED {name}: {error}")

    def block(self, name: str, why: str) -> None:
        self.left.discard(name)
        self.line(f"skip  {name}: {why}")


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def stage_records(
    plan: Plan, store: Store | None = None, restore: bool = True
) -> tuple[dict[str, dict[str, Any]], dict[str, set[str]]]:
    """The finished run of every stage that has one under its plan key, and the files of it
    that are absent (left out by a store). ``restore``: copy a stage the folders lack (or hold
    only in part) from ``store`` first; else read the store's record without copying."""
    records: dict[str, dict[str, Any]] = {}
    absent: dict[str, set[str]] = {}
    for stage in plan:
        name, folder, key = stage.name, plan.folder(stage.name), plan.key(stage.name)
        rec = read_json(folder / DONE)
        miss: set[str] | None = None
        if rec is not None and rec.get("key") == key:
            miss = missing_files(folder, rec)
            if miss and not miss <= pruned_files(folder):
                rec, miss = None, None  # a file changed or vanished: not a usable record
        else:
            rec = None
        if (rec is None or miss) and store is not None and store.has(plan, name):
            if restore:
                store.restore(plan, name)
                rec = read_json(folder / DONE)
                miss = missing_files(folder, rec or {})
            else:
                rec = read_json(store.folder(stage.kind, key) / DONE)
                miss = {
                    f
                    for f in (rec or {}).get("files", {})
                    if not (store.folder(stage.kind, key) / f).is_file()
                }
        if rec is not None:
            records[name] = rec
            absent[name] = miss or set()
    return records, absent


def done_stages(
    plan: Plan,
    records: dict[str, dict[str, Any]],
    absent: dict[str, set[str]],
    redo_kinds: set[str] = frozenset(),
) -> set[str]:
    """The stages that need not run: a finished record whose inputs are still the runs it read
    (:func:`~topmos.reproduce.dag.identity`), with every file there, or with files missing only
    where no dependant still to run reads them (:meth:`Plan.need`). A stage that runs makes its
    dependants stale unless its kind is identified by its key (the data kinds). ``redo_kinds``
    run again, and so do their dependants."""
    order = [s.name for s in plan]
    dependants = plan.direct_dependants()
    ok: dict[str, bool] = {}
    for name in order:
        rec = records.get(name)
        stage = plan.stages[name]
        good = rec is not None and stage.kind not in redo_kinds
        if good and stage.deps:
            seen = rec.get("input_runs") or {}  # type: ignore[union-attr]
            for role, dep in stage.deps.items():
                if not ok[dep] or identity(records[dep]) != seen.get(role):
                    good = False
                    break
        ok[name] = good
    done = {n for n in order if ok[n]}
    while True:
        changed = False
        for name in reversed(order):
            if name not in done or not absent.get(name):
                continue
            rec = records[name]
            for c in dependants[name]:
                if c in done:
                    continue
                wanted = plan.needs.get((c, name))
                files = (
                    set(rec.get("files", {}))
                    if wanted is None
                    else {f for w in wanted for f in _paths(rec.get("outputs", {}).get(w, []))}
                )
                if files & absent[name]:
                    done.discard(name)
                    changed = True
                    break
        # a stage that runs again makes what read it stale (not the data kinds: same data)
        for name in order:
            if name in done:
                continue
            if plan.stages[name].kind in BY_KEY and name in records:
                continue
            for c in dependants[name]:
                if c in done:
                    done.discard(c)
                    changed = True
        if not changed:
            return done


def prepare(
    plan: Plan, redo_kinds: set[str] = frozenset(), store: Store | None = None
) -> tuple[list[str], list[str]]:
    """(stages done before, stages to run) in plan order (:func:`done_stages`, restoring from
    ``store`` what the folders lack); writes every ``spec.json`` of the latter (removing their
    old ``done.json``) and ``OUT/plan.json``. ``redo_kinds``: run the stages of these kinds
    again."""
    plan.out.mkdir(parents=True, exist_ok=True)
    atomic_write(plan.out / "plan.json", json.dumps(plan.to_json(), indent=1))
    records, absent = stage_records(plan, store, restore=True)
    finished = done_stages(plan, records, absent, set(redo_kinds))
    done, todo = [], []
    for stage in plan:
        folder = plan.folder(stage.name)
        if stage.name in finished:
            done.append(stage.name)
            if store is not None and not store.has(plan, stage.name):
                store.save(plan, stage.name)
            continue
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write(folder / SPEC, json.dumps(plan.spec(stage.name), indent=1))
        (folder / DONE).unlink(missing_ok=True)
        todo.append(stage.name)
    return done, todo


def run_plan(
    plan: Plan,
    jobs: int = 1,
    threads: int = 1,
    launcher: str = "local",
    accelerator: str = "auto",
    slurm: SlurmOptions | None = None,
    redo_kinds: set[str] = frozenset(),
    echo: Callable[[str], None] | None = print,
    poll_s: float = 1.0,
    store: Store | None = None,
) -> RunSummary:
    """Run every stage of ``plan`` that is not done (module docstring); ``store``: restore the
    finished stages it holds first, save every stage into it as it finishes."""
    if launcher not in LAUNCHERS:
        raise ValueError(f"unknown launcher {launcher!r}; choose one of {', '.join(LAUNCHERS)}")
    if jobs < 1 or threads < 1:
        raise ValueError(f"--jobs and --threads must be >= 1, got {jobs} and {threads}")
    t0 = time.perf_counter()
    done, todo = prepare(plan, redo_kinds, store)
    summary = RunSummary(skipped=list(done))
    view = ProgressView(plan, todo, jobs, echo)
    if store is not None:
        view.on_done = lambda name: store.save(plan, name)
    if not todo:
        view.line("every stage is done")
    elif launcher == "local":
        _run_local(plan, todo, set(done), jobs, threads, accelerator, view, summary, poll_s)
    else:
        cluster = "slurm" if launcher == "slurm" else "local"
        _run_submitit(plan, todo, set(done), jobs, threads, cluster, slurm, view, summary, poll_s)
    summary.seconds = time.perf_counter() - t0
    return summary


def _blocked_by(plan: Plan, name: str, failed: set[str]) -> bool:
    return any(d in failed for d in plan.stages[name].deps.values())


def _run_local(
    plan: Plan,
    todo: list[str],
    done: set[str],
    jobs: int,
    threads: int,
    accelerator: str,
    view: ProgressView,
    summary: RunSummary,
    poll_s: float,
) -> None:
    import multiprocessing as mp

    waiting = list(todo)
    running: dict[Future[dict[str, Any]], str] = {}
    busy: dict[str, float] = {}  # stage -> when to look again (another process holds it)
    failed: set[str] = set()
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(
        jobs, mp_context=ctx, initializer=worker_init, initargs=(threads,)
    ) as pool:
        while waiting or running:
            for name in list(waiting):
                if _blocked_by(plan, name, failed | set(summary.blocked)):
                    waiting.remove(name)
                    summary.blocked.append(name)
                    view.block(name, "an input failed")
                    continue
                if len(running) >= jobs:
                    break
                if name in busy and time.perf_counter() < busy[name]:
                    continue
                if all(d in done for d in plan.stages[name].deps.values()):
                    waiting.remove(name)
                    view.start(name)
                    fut = pool.submit(execute_stage, str(plan.folder(name)), threads, accelerator)
                    running[fut] = name
            if not running:
                if waiting:
                    time.sleep(poll_s)  # only stages another process runs: look again later
                continue
            finished, _ = wait(list(running), timeout=poll_s, return_when=FIRST_COMPLETED)
            for fut in finished:
                name = running.pop(fut)
                try:
                    record = fut.result()
                except StageBusy:
                    view.running.pop(name, None)
                    busy[name] = time.perf_counter() + 10.0
                    waiting.append(name)
                    view.line(f"busy  {name}: another process runs it; waiting for it")
                    continue
                except Exception as exc:  # noqa: BLE001 - reported, dependants blocked
                    failed.add(name)
                    summary.failed[name] = _one_line(exc)
                    view.finish(name, None, summary.failed[name] + _log_hint(plan, name))
                    continue
                done.add(name)
                summary.ran.append(name)
                view.finish(name, record)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _log_hint(plan: Plan, name: str) -> str:
    return f" (see {plan.folder(name) / LOG} and error.txt)"


def _run_submitit(
    plan: Plan,
    todo: list[str],
    done: set[str],
    jobs: int,
    threads: int,
    cluster: str,
    slurm: SlurmOptions | None,
    view: ProgressView,
    summary: RunSummary,
    poll_s: float,
) -> None:
    from topmos.extras import require

    submitit = require("submitit", "cluster", "--launcher slurm / submitit-local")
    slurm = slurm or SlurmOptions()
    executor = submitit.AutoExecutor(folder=plan.out / "submitit" / "%j", cluster=cluster)
    eager = cluster == "slurm"  # only SLURM holds jobs until their dependencies succeed
    jobs_of: dict[str, Any] = {}
    waiting = list(todo)
    failed: set[str] = set()

    def submit(name: str) -> None:
        stage = plan.stages[name]
        params: dict[str, Any] = {
            "name": name.replace("/", "_"),
            "timeout_min": slurm.time_min,
            "cpus_per_task": slurm.cpus or threads,
        }
        if slurm.mem_gb is not None:
            params["mem_gb"] = slurm.mem_gb
        if cluster == "slurm":
            if stage.gpus and slurm.gpus:
                params["gpus_per_node"] = slurm.gpus
            if slurm.partition:
                params["slurm_partition"] = slurm.partition
            deps = [jobs_of[d].job_id for d in stage.deps.values() if d in jobs_of]
            extra = dict(slurm.extra)
            if deps:
                extra["dependency"] = "afterok:" + ":".join(str(j) for j in deps)
            params["slurm_additional_parameters"] = extra
        executor.update_parameters(**params)
        accelerator = "gpu" if cluster == "slurm" and stage.gpus and slurm.gpus else "auto"
        jobs_of[name] = executor.submit(execute_stage, str(plan.folder(name)), threads, accelerator)
        view.start(name)
        atomic_write(
            plan.folder(name) / "job.json",
            json.dumps({"job_id": str(jobs_of[name].job_id), "cluster": cluster}),
        )

    if eager:
        for name in waiting:
            submit(name)
        waiting = []
    while waiting or any(n not in done and n not in failed for n in jobs_of):
        for name in list(waiting):
            if _blocked_by(plan, name, failed | set(summary.blocked)):
                waiting.remove(name)
                summary.blocked.append(name)
                view.block(name, "an input failed")
                continue
            active = sum(1 for n in jobs_of if n not in done and n not in failed)
            if active >= jobs:
                break
            if all(d in done for d in plan.stages[name].deps.values()):
                waiting.remove(name)
                submit(name)
        for name, job in list(jobs_of.items()):
            if name in done or name in failed or not job.done():
                continue
            try:
                record = job.result()
            except Exception as exc:  # noqa: BLE001 - reported, dependants cancelled
                failed.add(name)
                summary.failed[name] = _one_line(exc)
                view.finish(name, None, summary.failed[name] + _log_hint(plan, name))
                for other in plan.dependants([name]):
                    if other in jobs_of and other not in done:
                        jobs_of[other].cancel(check=False)
                        failed.add(other)
                        summary.blocked.append(other)
                        view.block(other, "an input failed (job cancelled)")
                continue
            done.add(name)
            summary.ran.append(name)
            view.finish(name, record)
        time.sleep(poll_s)


def publish(plan: Plan, report_stage: str = "report") -> list[Path]:
    """Copy the report stage's files (``report.md``, ``results.*``, ``figures/``) to ``OUT``."""
    folder = plan.folder(report_stage)
    rec = read_json(folder / DONE)
    if rec is None:
        return []
    return copy_report(plan.out, folder, rec["outputs"].get("report", []))


def copy_report(out: Path, folder: Path, files: list[str]) -> list[Path]:
    """Copy the report ``files`` (relative to ``folder``) to ``out``; old figures go first."""
    shutil.rmtree(out / "figures", ignore_errors=True)
    copied = []
    for rel in files:
        src = folder / rel
        dst = out / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
        copied.append(dst)
    return copied


#: the folder of the report of what is finished (``OUT/stages/report/partial``)
PARTIAL = "partial"


def partial_cells(
    cells: dict[str, list[dict[str, Any]]], done: set[str]
) -> tuple[dict[str, list[dict[str, Any]]], int, int]:
    """The ``cells`` whose seed is finished for every init of its experiment and fraction (so
    the paired statistics stay paired), the number kept and the number planned."""
    kept: dict[str, list[dict[str, Any]]] = {}
    n_kept = n_all = 0
    for experiment, cs in cells.items():
        groups: dict[tuple[float, int], list[dict[str, Any]]] = {}
        for c in cs:
            groups.setdefault((c["fraction"], c["seed"]), []).append(c)
        n_all += len(cs)
        for group in groups.values():
            if all(c["evaluate"] in done and c["finetune"] in done for c in group):
                kept.setdefault(experiment, []).extend(group)
                n_kept += len(group)
    return kept, n_kept, n_all


def report_finished(plan: Plan, report_stage: str = "report") -> list[Path]:
    """The report of what is finished (a run cut short, a failed stage, a session that ends):
    the report stage run on the finished stages only, with the cells whose seeds are complete
    across inits, labelled partial, copied to ``OUT``. Nothing when no cell is finished."""
    from topmos.reproduce.stages import StageContext, run_report

    stage = plan.stages[report_stage]
    done = {n for n in stage.deps.values() if has_record(plan.folder(n), plan.key(n))}
    if not done:
        return []
    cells, n_kept, n_all = partial_cells(stage.params.get("cells", {}), done)
    left = sorted(set(stage.deps.values()) - done)
    params = {
        **stage.params,
        "cells": cells,
        "partial": {"cells": n_kept, "cells_planned": n_all, "stages_left": left},
    }
    folder = plan.folder(report_stage).parent / PARTIAL
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    inputs = {role: plan.folder(n) for role, n in stage.deps.items() if n in done}
    ctx = StageContext(folder, report_stage, params, inputs)
    res = run_report(ctx)
    return copy_report(plan.out, folder, res.outputs["report"])
