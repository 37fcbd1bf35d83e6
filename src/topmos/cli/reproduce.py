"""`topmos reproduce`: the paper's experiments as one resumable command (:mod:`topmos.reproduce`)."""

from __future__ import annotations

from pathlib import Path

import typer

from topmos.cli.app import app, fail

EXPERIMENT_HELP = "table1 table2 table3 table4 iou cdf qualitative probe, or all"


@app.command("reproduce")
def reproduce_cmd(
    experiments: list[str] = typer.Argument(..., help=EXPERIMENT_HELP, show_default=False),
    scale: str = typer.Option(
        "cpu", "--scale", help="smoke (CI), cpu (2-core machine), paper (GPUs)"
    ),
    out: Path = typer.Option(..., "--out", help="folder of the stages, the report and figures"),
    world: Path | None = typer.Option(
        None, "--world", help="WorldConfig YAML of the synthetic street (as topmos simulate)"
    ),
    seed: int = typer.Option(0, "--seed", help="seed family of the synthetic worlds"),
    num_seeds: int | None = typer.Option(
        None, "--num-seeds", help="fine-tuning seeds per cell, 0..N-1 (default: the scale's)"
    ),
    seeds: str | None = typer.Option(
        None,
        "--seeds",
        help="sub-grid: only these seeds, e.g. 0,2 or 3-5 (seeds beyond the scale's add cells)",
    ),
    inits: str | None = typer.Option(
        None, "--inits", help="sub-grid: only these rows, e.g. scratch,top"
    ),
    fractions: str | None = typer.Option(
        None, "--fractions", help="sub-grid: only these labelled fractions, e.g. 0.05,0.1"
    ),
    store: Path | None = typer.Option(
        None,
        "--store",
        help="folder of the finished stages' small results (commit it): restored into --out "
        "first, every finished stage saved into it",
    ),
    accept_code: str | None = typer.Option(
        None,
        "--accept-code",
        help="stage kinds (comma list, or all) whose runs finished under other code are kept "
        "when their settings match; the report lists them",
    ),
    nuscenes: Path | None = typer.Option(None, "--nuscenes", help="paper scale: nuScenes root"),
    kitti: Path | None = typer.Option(None, "--kitti", help="paper scale: SemanticKITTI root"),
    jobs: int = typer.Option(1, "--jobs", help="stages run at the same time"),
    threads: int = typer.Option(1, "--threads", help="torch threads of each stage"),
    launcher: str = typer.Option(
        "local", "--launcher", help="local (processes), slurm (submitit), submitit-local"
    ),
    partition: str | None = typer.Option(None, "--partition", help="SLURM partition"),
    gpus: int = typer.Option(1, "--gpus", help="SLURM: GPUs per training / evaluation job"),
    cpus: int | None = typer.Option(None, "--cpus", help="SLURM: CPUs per job (default --threads)"),
    time_min: int = typer.Option(24 * 60, "--time", help="SLURM: time limit per job, minutes"),
    mem_gb: float | None = typer.Option(None, "--mem", help="SLURM: memory per job, GB"),
    accelerator: str = typer.Option("auto", "--accelerator", help="local stages: cpu, gpu, auto"),
    set_: list[str] = typer.Option(
        [],
        "--set",
        help="SECTION.key=value on every stage of a kind (pretrain, finetune, preprocess), "
        "e.g. finetune.optim.lr=3e-3; reruns exactly the stages it changes",
    ),
    redo: list[str] = typer.Option([], "--redo", help="run the stages of this kind again"),
    step_times: Path | None = typer.Option(
        None, "--step-times", help="unit costs from benchmarks/reproduce_costs.py (the estimate)"
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="print the plan and its estimate only"),
    report_only: bool = typer.Option(
        False,
        "--report-only",
        help="run nothing: write DIR/report.md and the rest from the stages finished so far "
        "(labelled partial while stages are left)",
    ),
) -> None:
    """Run the paper's experiments: stages keyed by their settings, finished ones skipped,
    interrupted ones resumed, then DIR/report.md, results.json, results.csv and figures
    (--report-only: from what is finished so far, running nothing).

    Scales: smoke (every stage on tiny data, minutes), cpu (the synthetic benchmark sized for a
    2-core machine, --dry-run prints its hours), paper (real data with --nuscenes / --kitti, the
    paper's settings; --dry-run prints the GPU hours given --step-times). --store DIR keeps the
    finished stages' small results in DIR (commit it) so that a run on a fresh machine resumes.
    """
    from topmos.config import ConfigError
    from topmos.config.base import read_yaml_mapping
    from topmos.extras import MissingExtraError
    from topmos.reproduce import (
        ReproduceOptions,
        SlurmOptions,
        UnitCosts,
        expand,
        format_plan,
        get_scale,
        parse_overrides,
        reproduce,
    )

    try:
        sc = get_scale(scale)
        if step_times is not None:
            from dataclasses import replace

            sc = replace(sc, costs=UnitCosts.load(step_times))
        if num_seeds is not None and num_seeds < 1:
            raise ValueError("--num-seeds must be >= 1")
        if num_seeds is not None and seeds is not None:
            raise ValueError("give --num-seeds or --seeds, not both")
        if (world is not None or seed) and not sc.synthetic:
            raise ValueError("--world and --seed choose a synthetic world: not for --scale paper")
        if (nuscenes or kitti) and sc.synthetic:
            raise ValueError("--nuscenes / --kitti are the real roots of --scale paper")
        opts = ReproduceOptions(
            experiments=expand(experiments),
            scale=sc.with_seeds(num_seeds),
            out=out,
            seed=seed,
            world=read_yaml_mapping(world) if world is not None else None,
            nuscenes=nuscenes,
            kitti=kitti,
            overrides=parse_overrides(set_),
            inits=_names(inits, "--inits"),
            fractions=_floats(fractions, "--fractions"),
            seeds=_ints(seeds, "--seeds"),
            store=store,
            accept_code=_names(accept_code, "--accept-code") or (),
        )
        slurm = SlurmOptions(
            partition=partition, gpus=gpus, cpus=cpus, time_min=time_min, mem_gb=mem_gb
        )
        res = reproduce(
            opts,
            jobs=jobs,
            threads=threads,
            launcher=launcher,
            accelerator=accelerator,
            slurm=slurm,
            dry_run=dry_run,
            redo_kinds=set(redo),
            echo=lambda line: typer.echo(line),
            report_only=report_only,
        )
    except (ValueError, FileNotFoundError, MissingExtraError, ConfigError) as exc:
        fail(exc)
    except KeyboardInterrupt:
        fail("interrupted; run the same command again to resume", code=130)
    device = "CPU" if sc.synthetic else "GPU"
    typer.echo(
        f"plan: {len(res.plan)} stages for {', '.join(opts.experiments)} at scale {sc.name} "
        f"-> {out}"
    )
    typer.echo(format_plan(res.summary, device))
    if dry_run:
        return
    partial = " (partial: only the finished stages)" if res.partial else ""
    if report_only:
        if not res.published:
            fail(f"{out}: no stage of this plan has finished yet; nothing to report")
        typer.echo(f"report: {out / 'report.md'}{partial}")
        return
    run = res.run
    assert run is not None
    typer.echo(
        f"ran {len(run.ran)} stages, {len(run.skipped)} were done before, "
        f"{len(run.failed)} failed, {len(run.blocked)} not run; {run.seconds / 60:.1f} min"
    )
    for name, err in run.failed.items():
        typer.echo(f"  failed: {name}: {err}", err=True)
    if res.published:
        typer.echo(f"report: {out / 'report.md'}{partial}")
    if not run.ok:
        raise typer.Exit(1)


def _names(text: str | None, flag: str) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise ValueError(f"{flag}: name at least one")
    return names


def _floats(text: str | None, flag: str) -> tuple[float, ...] | None:
    names = _names(text, flag)
    if names is None:
        return None
    try:
        return tuple(float(x) for x in names)
    except ValueError:
        raise ValueError(f"{flag} {text!r}: expected numbers, e.g. 0.05,0.1") from None


def _ints(text: str | None, flag: str) -> tuple[int, ...] | None:
    """``0,2`` or ``3-5`` (inclusive) or both, in the given order without repeats."""
    names = _names(text, flag)
    if names is None:
        return None
    out: list[int] = []
    try:
        for part in names:
            a, sep, b = part.partition("-")
            values = range(int(a), int(b) + 1) if sep else [int(a)]
            out += [v for v in values if v not in out]
    except ValueError:
        raise ValueError(f"{flag} {text!r}: expected seeds, e.g. 0,2 or 3-5") from None
    if not out or min(out) < 0:
        raise ValueError(f"{flag} {text!r}: expected seeds >= 0")
    return tuple(out)
