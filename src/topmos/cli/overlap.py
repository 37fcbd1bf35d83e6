"""`topmos` commands: overlap (`preprocess`, `show-overlap`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

from topmos.cli.app import app, reader_options


def _fail(exc: Exception | str) -> None:
    Console(stderr=True).print(f"[red]error:[/red] {exc}")
    raise typer.Exit(1)


def _ratio(value: str, name: str) -> float | None:
    if value.strip().lower() == "all":
        return None
    try:
        v = float(value)
    except ValueError:
        raise typer.BadParameter(f"{name}: expected a number or 'all', got {value!r}") from None
    if v < 0:
        raise typer.BadParameter(f"{name}: must be >= 0, got {v}")
    return v


def _crop(value: str) -> Any:
    if value.strip().lower() == "none":
        return None
    try:
        v = [float(x) for x in value.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise typer.BadParameter(
            f"--crop: expected xmin,xmax,ymin,ymax,zmin,zmax or none, got {value!r}"
        )
    return ((v[0], v[1]), (v[2], v[3]), (v[4], v[5]))


def _open_sequences(data: Path, kind: str | None, split: str | None, option: list[str] | None):
    from topmos.data.readers import DatasetError
    from topmos.data.registry import open_dataset

    try:
        ds = open_dataset(data, kind, **reader_options(option))
        return ds.sequences(split)
    except DatasetError as exc:
        _fail(exc)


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
    beam_divergence: float | None = typer.Option(
        None, "--beam-divergence", help="theta (rad); default: each sequence's sensor value"
    ),
    lambda_occ: float = typer.Option(0.9, "--lambda-occ"),
    max_range: float = typer.Option(100.0, "--max-range", help="m, along both beams"),
    min_confidence: float = typer.Option(0.1, "--min-confidence"),
    k_free: str = typer.Option(
        "10", "--k-free", help="keep <= K x occupied free samples, or 'all'"
    ),
    k_unknown: str = typer.Option("5", "--k-unknown", help="same for unknown samples"),
    seed: int = typer.Option(0, "--seed", help="seed of the capping subsets"),
    n_past: int = typer.Option(6, "--n-past", min=0),
    n_future: int = typer.Option(6, "--n-future", min=0),
    n_input: int = typer.Option(6, "--n-input", min=1, help="only for the full-window rule"),
    stride: int = typer.Option(1, "--stride", min=1, help="scan step (KITTI 10 Hz: 5)"),
    crop: str = typer.Option(
        "-70,70,-70,70,-4.5,4.5", "--crop", help="xmin,xmax,ymin,ymax,zmin,zmax (m) or none"
    ),
    min_range: float = typer.Option(0.0, "--min-range", help="drop points closer (m)"),
    all_keyframes: bool = typer.Option(
        False, "--all-keyframes", help="also keyframes without a full input/adjacent window"
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="rebuild a cache made with other settings"
    ),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Pre-compute the temporal overlapping samples of every keyframe (TOP pre-processing)."""
    from topmos.config import ConfigError
    from topmos.data.overlap_cache import CacheError, OverlapCache, PreprocessSettings, preprocess

    console = Console()
    if verify is not None:
        try:
            cache = OverlapCache(verify)
            expected = None
            if data is not None:
                from topmos.data.overlap_cache import keyframe_indices

                seqs = _open_sequences(data, kind, split, option)
                expected = [
                    (s.name, k) for s in seqs for k in keyframe_indices(len(s), cache.settings)
                ]
            problems = cache.verify(expected)
        except CacheError as exc:
            _fail(exc)
        _print_manifest(console, cache.manifest(), f"cache {verify}")
        if problems:
            for p in problems:
                Console(stderr=True).print(f"[red]problem:[/red] {p}")
            raise typer.Exit(1)
        console.print(f"[green]ok[/green]: {len(cache.keyframes())} valid entries")
        return
    if data is None or out is None:
        _fail("give DATA and --out CACHE (or --verify CACHE)")
    try:
        settings = PreprocessSettings(
            beam_divergence=beam_divergence,
            lambda_occ=lambda_occ,
            max_range=max_range,
            min_confidence=min_confidence,
            k_free=_ratio(k_free, "--k-free"),
            k_unknown=_ratio(k_unknown, "--k-unknown"),
            seed=seed,
            n_past=n_past,
            n_future=n_future,
            n_input=n_input,
            stride=stride,
            crop=_crop(crop),
            min_range=min_range,
            full_window=not all_keyframes,
        )
    except (ConfigError, ValueError) as exc:
        _fail(f"invalid settings: {exc}")
    if shard >= num_shards:
        _fail(f"--shard {shard} must be < --num-shards {num_shards}")
    seqs = _open_sequences(data, kind, split, option)
    try:
        rep = preprocess(
            seqs,
            out,
            settings,
            workers=workers,
            num_shards=num_shards,
            shard=shard,
            overwrite=overwrite,
            progress=not quiet,
        )
    except CacheError as exc:
        _fail(exc)
    console.print(
        f"shard {shard}/{num_shards}: {rep.keyframes} keyframes: {rep.computed} computed, "
        f"{rep.skipped} already valid, {rep.repaired} repaired; {rep.seconds:.1f} s"
    )
    table = Table(title="samples (this shard)")
    for col in ("class", "before capping", "stored"):
        table.add_column(col, justify="right")
    for n in rep.before:
        table.add_row(n, f"{rep.before[n]:,}", f"{rep.after[n]:,}")
    console.print(table)
    per = rep.bytes / max(rep.keyframes, 1)
    console.print(f"size: {rep.bytes / 2**20:.1f} MiB, {per / 2**20:.2f} MiB per keyframe")
    from topmos.data.overlap_cache import write_manifest

    _print_manifest(console, write_manifest(out), f"cache {out} (all shards so far)")


def _print_manifest(console: Console, manifest: dict[str, Any], title: str) -> None:
    t = manifest["totals"]
    table = Table(title=f"{title}: {t['keyframes']} keyframes, {t['bytes'] / 2**20:.1f} MiB")
    for col in ("class", "before capping", "stored"):
        table.add_column(col, justify="right")
    for n in t["before"]:
        table.add_row(n, f"{t['before'][n]:,}", f"{t['after'][n]:,}")
    console.print(table)


@app.command("show-overlap")
def show_overlap(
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
    n_past: int = typer.Option(6, "--n-past", min=0),
    n_future: int = typer.Option(6, "--n-future", min=0),
    stride: int = typer.Option(1, "--stride", min=1),
    extent: float = typer.Option(50.0, "--extent", help="half width of the view (m)"),
) -> None:
    """Draw a BEV of one keyframe's overlap samples coloured free / occupied / unknown."""
    import numpy as np

    from topmos.data.overlap_cache import (
        CachedOverlap,
        CacheError,
        OverlapCache,
        PreprocessSettings,
        compute_entry,
    )
    from topmos.data.sample import SampleBuilder
    from topmos.viz.overlap import plot_overlap_bev

    seqs = _open_sequences(data, kind, split, option)
    if not seqs:
        _fail(f"{data}: no sequences")
    if sequence is None:
        seq = seqs[0]
    else:
        by = {s.name: s for s in seqs}
        if sequence not in by:
            _fail(f"{data}: no sequence {sequence!r}; have {', '.join(by)}")
        seq = by[sequence]
    try:
        if cache is not None:
            c = OverlapCache(cache)
            settings = c.settings
            entry = c.load(seq.name, scan)
        else:
            settings = PreprocessSettings(
                beam_divergence=beam_divergence, n_past=n_past, n_future=n_future, stride=stride
            )
            entry = None
        builder = SampleBuilder(
            seq,
            n_input=1,
            n_past=settings.n_past,
            n_future=settings.n_future,
            stride=settings.stride,
            crop=settings.crop,
            min_range=settings.min_range,
        )
        if not 0 <= scan < len(builder):
            _fail(f"sequence {seq.name!r}: --scan {scan} out of range (0..{len(builder) - 1})")
        sample = builder[scan]
        if slot is not None and not 0 <= slot < len(sample.adjacent):
            _fail(f"--slot {slot}: the keyframe has {len(sample.adjacent)} adjacent scans")
        if entry is None:
            theta = settings.beam_divergence or seq.beam_divergence
            arrays, stats = compute_entry(sample, theta, settings)
            entry = CachedOverlap(
                seq.name, scan, **arrays, offsets=np.asarray(stats["offsets"]), stats=stats
            )
    except (CacheError, ValueError) as exc:
        _fail(exc)
    keep = np.ones(len(entry), bool)
    origins = np.array([a.origin for a in sample.adjacent]).reshape(-1, 3)
    what = f"{seq.name} scan {scan}, {len(sample.adjacent)} adjacent scans"
    if slot is not None:
        if not 0 <= slot < len(sample.adjacent):
            _fail(f"--slot {slot}: the keyframe has {len(sample.adjacent)} adjacent scans")
        keep = entry.slot == slot
        origins = origins[slot : slot + 1]
        what = f"{seq.name} scan {scan}, adjacent offset {sample.adjacent[slot].offset:+d}"
    pos = entry.positions(sample.current.points)[keep]
    path = plot_overlap_bev(
        sample.current.points, pos, entry.label[keep], out_png, origins, extent, title=what
    )
    Console().print(f"wrote {path} ({int(keep.sum()):,} samples)")
