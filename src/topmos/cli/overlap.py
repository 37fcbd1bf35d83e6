"""`topmos` commands: overlap (`preprocess`, `show-overlap`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from topmos.cli.app import app, config_message, console, reader_options, typed, usage
from topmos.config import Box, PreprocessConfig, build

_D = PreprocessConfig()  # the defaults shown in --help (the paper profile's)
_PAPER_BUDGET = build("preprocess", "paper").max_samples  # the profile sets the budget
_CROP = (
    ",".join(f"{v:g}" for pair in _D.window.crop.pairs for v in pair) if _D.window.crop else "none"
)


def _ratio(value: str, name: str) -> float | None:
    if value.strip().lower() == "all":
        return None
    try:
        v = float(value)
    except ValueError:
        usage(f"{name}: expected a number or 'all', got {value!r}")
    if v < 0:
        usage(f"{name}: must be >= 0, got {v}")
    return v


def _budget(value: str) -> int | None:
    if value.strip().lower() in ("none", "all"):
        return None
    try:
        v = int(value.replace("_", ""))
    except ValueError:
        usage(f"--max-samples: expected a whole number or 'none', got {value!r}")
    if v < 1:
        usage(f"--max-samples: must be >= 1, got {v}")
    return v


def _crop(value: str) -> Box | None:
    try:
        return Box.parse(value)
    except ValueError as exc:
        usage(f"--crop: {config_message(exc)}")


def _print_manifest(out: Any, manifest: dict[str, Any], title: str) -> None:
    t = manifest["totals"]
    table = Table(title=f"{title}: {t['keyframes']} keyframes, {t['bytes'] / 2**20:.1f} MiB")
    for col in ("class", "before capping", "stored"):
        table.add_column(col, justify="right")
    for n in t["before"]:
        table.add_row(n, f"{t['before'][n]:,}", f"{t['after'][n]:,}")
    out.print(table)


@app.command("preprocess")
def preprocess_cmd(
    data: Path | None = typer.Argument(
        None, help="dataset folder (SemanticKITTI, nuScenes, custom)"
    ),
    out: Path | None = typer.Option(None, "--out", help="cache folder to create or complete"),
    verify: Path | None = typer.Option(None, "--verify", help="check this cache instead"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    split: str | None = typer.Option(None, help="only the sequences of this split (default: all)"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
    workers: int = typer.Option(1, "--workers", min=1, help="processes"),
    num_shards: int = typer.Option(1, "--num-shards", min=1, help="split the work K ways"),
    shard: int = typer.Option(0, "--shard", min=0, help="which part this process does (0..K-1)"),
    config: Path | None = typer.Option(None, "--config", help="YAML file with settings"),
    set_: list[str] = typer.Option(
        [], "--set", help="override a setting, e.g. --set lambda_occ=0.8 (repeatable)"
    ),
    beam_divergence: float | None = typer.Option(
        None, "--beam-divergence", help="theta (rad); default: each sequence's sensor value"
    ),
    lambda_occ: float | None = typer.Option(
        None, "--lambda-occ", help=f"occupancy threshold (default {_D.lambda_occ})"
    ),
    max_range: float | None = typer.Option(
        None, "--max-range", help=f"m, along both beams (default {_D.max_range:g})"
    ),
    min_confidence: float | None = typer.Option(
        None, "--min-confidence", help=f"(default {_D.min_confidence})"
    ),
    k_free: str | None = typer.Option(
        None,
        "--k-free",
        help=f"keep <= K x occupied free samples, or 'all' (then no --max-samples budget) "
        f"(default {_D.k_free:g})",
    ),
    k_unknown: str | None = typer.Option(
        None, "--k-unknown", help=f"same for unknown samples (default {_D.k_unknown:g})"
    ),
    max_samples: str | None = typer.Option(
        None,
        "--max-samples",
        help="per-keyframe budget of stored samples, shared 1 : k-free : k-unknown "
        f"(occupied : free : unknown), or 'none' (default {_PAPER_BUDGET})",
    ),
    seed: int | None = typer.Option(
        None, "--seed", help=f"seed of the capping subsets (default {_D.seed})"
    ),
    n_past: int | None = typer.Option(
        None, "--n-past", min=0, help=f"(default {_D.window.n_past})"
    ),
    n_future: int | None = typer.Option(
        None, "--n-future", min=0, help=f"(default {_D.window.n_future})"
    ),
    n_input: int | None = typer.Option(
        None,
        "--n-input",
        min=1,
        help=f"only for the full-window rule (default {_D.window.n_input})",
    ),
    stride: int | None = typer.Option(
        None, "--stride", min=1, help=f"scan step (KITTI 10 Hz: 5; default {_D.window.stride})"
    ),
    crop: str | None = typer.Option(
        None,
        "--crop",
        help=f"xmin,xmax,ymin,ymax,zmin,zmax (m) or none (default {_CROP})",
    ),
    min_range: float | None = typer.Option(
        None, "--min-range", help=f"drop points closer (m) (default {_D.window.min_range:g})"
    ),
    all_keyframes: bool = typer.Option(
        False, "--all-keyframes", help="also keyframes without a full input/adjacent window"
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="rebuild a cache made with other settings"
    ),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Pre-compute the temporal overlapping samples of every keyframe (TOP pre-processing).

    A rerun completes the cache: it keeps every entry whose settings and input scans (points and
    poses, fingerprinted) are unchanged and recomputes the others, saying how many. --verify
    CACHE checks every entry, and its input fingerprints against DATA (default: the dataset the
    cache was built from, CACHE/source.json).
    """
    from topmos.pipelines.preprocess import DatasetSelection, run_preprocess, verify_cache

    out_console = console()
    selection = (
        DatasetSelection(data, kind, split, reader_options(option)) if data is not None else None
    )
    if verify is not None:
        res = verify_cache(verify, selection)
        _print_manifest(out_console, res.manifest, f"cache {verify}")
        src = res.checked_against
        inputs = (
            f"input fingerprints checked against {src.path}"
            if src is not None
            else "input fingerprints NOT checked (give DATA to check them against the dataset)"
        )
        if res.problems:
            for p in res.problems:
                typer.echo(f"problem: {p}", err=True)
            typer.echo(f"{len(res.problems)} problems; {inputs}", err=True)
            raise typer.Exit(1)
        out_console.print(f"[green]ok[/green]: {res.entries} valid entries; {inputs}")
        return
    if selection is None or out is None:
        usage("give DATA and --out CACHE (or --verify CACHE)")
    items = [*set_, *typed(beam_divergence=beam_divergence, lambda_occ=lambda_occ)]
    items += typed(max_range=max_range, min_confidence=min_confidence, seed=seed)
    if k_free is not None:
        items.append(("k_free", _ratio(k_free, "--k-free")))
    if k_unknown is not None:
        items.append(("k_unknown", _ratio(k_unknown, "--k-unknown")))
    if max_samples is not None:
        items.append(("max_samples", _budget(max_samples)))
    items += typed(
        window__n_past=n_past,
        window__n_future=n_future,
        window__n_input=n_input,
        window__stride=stride,
        window__min_range=min_range,
    )
    if crop is not None:
        items.append(("window.crop", _crop(crop)))
    if all_keyframes:
        items.append(("window.full_window", False))
    cfg = build("preprocess", "paper", config, items)
    if shard >= num_shards:
        usage(f"--shard {shard} must be < --num-shards {num_shards}")
    res = run_preprocess(
        selection,
        out,
        cfg,
        workers=workers,
        num_shards=num_shards,
        shard=shard,
        overwrite=overwrite,
        progress=not quiet,
    )
    rep = res.report
    out_console.print(
        f"shard {shard}/{num_shards}: {rep.keyframes} keyframes: {rep.computed} computed "
        f"({rep.changed} because their input scans changed, {rep.repaired} repaired), "
        f"{rep.skipped} already valid; {rep.seconds:.1f} s"
    )
    if num_shards > 1:  # with one shard the cache's table below is the same
        table = Table(title="samples (this shard)")
        for col in ("class", "before capping", "stored"):
            table.add_column(col, justify="right")
        for n in rep.before:
            table.add_row(n, f"{rep.before[n]:,}", f"{rep.after[n]:,}")
        out_console.print(table)
    per = rep.bytes / max(rep.keyframes, 1)
    out_console.print(f"size: {rep.bytes / 2**20:.1f} MiB, {per / 2**20:.2f} MiB per keyframe")
    _print_manifest(
        out_console,
        res.manifest,
        f"cache {out}" + (" (all shards so far)" if num_shards > 1 else ""),
    )
    typer.echo(
        f"next: topmos pretrain {data} --cache {out} --out runs/top (--profile cpu-small on a CPU)"
    )


@app.command("show-overlap")
def show_overlap_cmd(
    data: Path = typer.Argument(..., help="dataset folder"),
    out_png: Path = typer.Argument(..., help="picture to write (.png)"),
    scan: int = typer.Option(..., "--scan", help="keyframe (scan index in its sequence)"),
    sequence: str | None = typer.Option(None, "--sequence", help="sequence name (default: first)"),
    slot: int | None = typer.Option(None, "--slot", help="only this adjacent scan (0-based slot)"),
    cache: Path | None = typer.Option(None, "--cache", help="read the samples from this cache"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    split: str | None = typer.Option(None, help="look up --sequence in this split"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
    beam_divergence: float | None = typer.Option(None, "--beam-divergence", help="theta (rad)"),
    n_past: int | None = typer.Option(
        None, "--n-past", min=0, help=f"(default {_D.window.n_past})"
    ),
    n_future: int | None = typer.Option(
        None, "--n-future", min=0, help=f"(default {_D.window.n_future})"
    ),
    stride: int | None = typer.Option(
        None, "--stride", min=1, help=f"(default {_D.window.stride})"
    ),
    extent: float = typer.Option(50.0, "--extent", help="half width of the view (m)"),
) -> None:
    """Draw a BEV of one keyframe's overlap samples coloured free / occupied / unknown."""
    from topmos.pipelines.preprocess import DatasetSelection, show_overlap

    items = typed(
        beam_divergence=beam_divergence,
        window__n_past=n_past,
        window__n_future=n_future,
        window__stride=stride,
    )
    cfg = build("preprocess", "paper", None, items)
    pic = show_overlap(
        DatasetSelection(data, kind, split, reader_options(option)),
        out_png,
        scan,
        sequence=sequence,
        slot=slot,
        cache=cache,
        config=cfg,
        extent=extent,
    )
    drawn = ", ".join(f"{k} {v:,}" for k, v in pic.drawn.items())
    console().print(f"wrote {pic.path} ({pic.samples:,} samples; drawn: {drawn})")
