"""`topmos simulate`: write a synthetic dataset in a real on-disk layout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from topmos.cli.app import app, bad_config, fail
from topmos.config import ConfigError


def _print_summary(console: Console, stats: dict[str, Any], out: Path, cfg: Any) -> None:
    table = Table(title=f"synthetic dataset: {out} ({cfg.format} layout, sensor {cfg.preset})")
    table.add_column("statistic")
    table.add_column("value", justify="right")
    table.add_row("scans simulated", str(stats["scans"]))
    table.add_row(
        "points per scan: mean (min..max)",
        f"{stats['points_per_scan']:.0f} ({stats['points_min']}..{stats['points_max']})",
    )
    table.add_row("moving points", f"{stats['moving_pct']:.2f} %")
    table.add_row("  of them on objects (not ego)", f"{stats['moving_obj_pct']:.2f} %")
    table.add_row("unknown (ambiguous speed) points", f"{stats['unknown_pct']:.2f} %")
    table.add_row("ego points", f"{stats['ego_pct']:.2f} %")
    for name, n in sorted(stats["objects"].items()):
        table.add_row(f"objects: {name}", f"{n} ({stats['moving_objects'].get(name, 0)} moving)")
    console.print(table)


@app.command("simulate")
def simulate(
    out_dir: Path = typer.Argument(..., help="Output folder (must be empty unless --force)."),
    preset: str = typer.Option(
        "nuscenes-small", "--preset", help="Sensor: nuscenes, nuscenes-small, kitti, kitti-small."
    ),
    sequences: int = typer.Option(1, "--sequences", min=1, help="Number of sequences/scenes."),
    scans: int = typer.Option(
        10, "--scans", min=1, help="Keyframes per sequence (nuScenes: 10 sweeps per keyframe)."
    ),
    seed: int = typer.Option(0, "--seed", min=0, help="Sequence i uses seed*1000+i."),
    fmt: str = typer.Option(
        "kitti",
        "--format",
        help="On-disk layout: kitti, nuscenes, or custom (a plain folder of scans per sequence, "
        "as your own recording: OUT_DIR/sim-XX/NNNNNN.bin + poses.txt + times.txt).",
    ),
    no_poses: bool = typer.Option(
        False,
        "--no-poses",
        help="--format custom: write no poses.txt (the truth goes to poses_gt.txt), to try "
        "`topmos poses` / `predict --poses kiss-icp`.",
    ),
    force: bool = typer.Option(False, "--force", help="Write into a non-empty OUT_DIR."),
    preview: Path | None = typer.Option(
        None, "--preview", help="PNG: BEV of the first keyframe of the first sequence."
    ),
    keyframes_only: bool = typer.Option(
        False,
        "--keyframes-only",
        help="Ray-cast only the keyframes (skip in-between sweeps). Always on for --format kitti, "
        "which stores keyframes only.",
    ),
    world: Path | None = typer.Option(None, "--world", help="YAML file with WorldConfig knobs."),
    overrides: list[str] = typer.Option(
        [], "--set", help="WorldConfig override KEY=VALUE (repeatable)."
    ),
) -> None:
    """Simulate a synthetic LiDAR street dataset and write it in the KITTI, nuScenes or custom
    (folder of scans) layout."""
    from topmos.data.simulator import WorldConfig
    from topmos.pipelines.simulate import SimulateConfig, simulate_dataset

    if fmt not in ("kitti", "nuscenes", "custom"):
        raise typer.BadParameter(
            f"unknown format {fmt!r}; use kitti, nuscenes or custom", param_hint="--format"
        )
    if no_poses and fmt != "custom":
        raise typer.BadParameter("--no-poses is for --format custom", param_hint="--no-poses")
    try:
        cfg = SimulateConfig(
            preset=preset,
            sequences=sequences,
            scans=scans,
            seed=seed,
            format=fmt,
            keyframes_only=keyframes_only,
            poses=not no_poses,
        )
    except ValidationError as exc:
        raise bad_config(exc, param_hint="--preset") from exc
    if out_dir.exists() and not out_dir.is_dir():
        raise typer.BadParameter(f"{out_dir} exists and is not a folder", param_hint="OUT_DIR")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        fail(
            f"{out_dir} is not empty; pass --force to write into it "
            "(existing files of the same sequences are overwritten)",
            code=2,
        )
    try:
        cfg.world = WorldConfig.load(world, overrides)
    except ConfigError as exc:
        fail(exc, code=2)
    console = Console()
    result = simulate_dataset(cfg, out_dir, preview=preview, console=console)
    _print_summary(console, result.stats, out_dir, cfg)
    if result.preview is not None:
        console.print(f"preview written to {result.preview}")
