"""`topmos` commands: data (`info`, `show`, `labels nuscenes`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from topmos.cli.app import app, reader_options

labels_app = typer.Typer(help="Compute and cache labels derived from a dataset's annotations.")
app.add_typer(labels_app, name="labels")


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(1)


@app.command("info")
def info(
    data: Path = typer.Argument(..., help="dataset folder (SemanticKITTI, nuScenes, custom)"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    split: str | None = typer.Option(None, help="only the sequences of this split"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
    max_scans: int = typer.Option(0, help="read at most this many scans per sequence (0: all)"),
) -> None:
    """Summarise a dataset: sequences, scans, points, MOS labels, moving objects per class group."""
    from rich.progress import Progress

    from topmos.data.classes import CLASS_GROUP, GROUPS, MOS_MOVING
    from topmos.data.readers import DatasetError
    from topmos.data.registry import open_dataset

    try:
        ds = open_dataset(data, kind, **reader_options(option))
        seqs = ds.sequences(split)
    except DatasetError as exc:
        _fail(exc)
    console = Console()
    table = Table(title=f"{ds.kind} dataset {ds.root}")
    for col in ("sequence", "scans", "points", "static %", "moving %", "unknown %", "ego %"):
        table.add_column(col, justify="right")
    for g in GROUPS:
        table.add_column(f"moving {g}", justify="right")
    totals = np.zeros(5, np.int64)
    total_objs = {g: 0 for g in GROUPS}
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("reading scans", total=len(seqs))
        for seq in seqs:
            n = len(seq) if max_scans <= 0 else min(len(seq), max_scans)
            c = np.zeros(5, np.int64)  # points, static, moving, unknown, ego
            objs: dict[str, set[int]] = {g: set() for g in GROUPS}
            try:
                for i in range(n):
                    scan = seq[i]
                    c[0] += len(scan)
                    if scan.mos is not None:
                        c[1] += int((scan.mos == 0).sum())
                        c[2] += int((scan.mos == 1).sum())
                        c[3] += int((scan.mos == -1).sum())
                    if scan.ego_mask is not None:
                        c[4] += int(scan.ego_mask.sum())
                    if (
                        scan.mos is not None
                        and scan.instance is not None
                        and scan.semantic is not None
                    ):
                        mv = (scan.mos == MOS_MOVING) & (scan.instance > 0)
                        for inst, cls in set(
                            zip(scan.instance[mv].tolist(), scan.semantic[mv].tolist(), strict=True)
                        ):
                            g = CLASS_GROUP.get(int(cls))
                            if g is not None:
                                objs[g].add(int(inst))
            except DatasetError as exc:
                _fail(exc)
            pct = [f"{100 * v / max(c[0], 1):.2f}" for v in c[1:]]
            table.add_row(seq.name, str(n), f"{c[0]:,}", *pct, *(str(len(objs[g])) for g in GROUPS))
            totals += c
            for g in GROUPS:
                total_objs[g] += len(objs[g])
            bar.advance(task)
    pct = [f"{100 * v / max(totals[0], 1):.2f}" for v in totals[1:]]
    table.add_row(
        "all", "", f"{totals[0]:,}", *pct, *(str(total_objs[g]) for g in GROUPS), style="bold"
    )
    console.print(table)
    console.print(f"splits: {', '.join(ds.split_names())}")


@app.command("show")
def show(
    data: Path = typer.Argument(..., help="dataset folder"),
    out: Path = typer.Argument(..., help="output PNG"),
    seq: str = typer.Option(..., "--seq", help="sequence name (e.g. 08, scene-0061)"),
    scan: int = typer.Option(0, "--scan", help="scan index within the sequence"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    color_by: str = typer.Option("mos", help="colour points by: mos | class"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
) -> None:
    """Render one scan as a bird's-eye view with labels and boxes."""
    from topmos.data.readers import DatasetError
    from topmos.data.registry import open_dataset

    try:
        ds = open_dataset(data, kind, **reader_options(option))
        sequence = ds.sequence(seq)
        s = sequence[scan]
    except (DatasetError, IndexError) as exc:
        _fail(exc)
    from topmos.viz.bev import plot_scan_bev

    if color_by not in ("mos", "class"):
        raise typer.BadParameter(f"--color-by must be mos or class, got {color_by!r}")
    colors = None
    if (color_by == "mos" and s.mos is None) or (color_by == "class" and s.semantic is None):
        # unlabelled data (custom scans, KITTI test split): colour by height instead
        import matplotlib

        z = s.points[:, 2]
        zn = (z - np.percentile(z, 2)) / max(float(np.ptp(z)), 1e-6)
        colors = matplotlib.colormaps["viridis"](np.clip(zn, 0, 1))[:, :3]
    title = f"{ds.kind} {sequence.name} scan {scan}"
    plot_scan_bev(s, out, title=title, color_by=color_by, colors=colors)
    typer.echo(f"wrote {out}")


@labels_app.command("nuscenes")
def labels_nuscenes(
    dataroot: Path = typer.Argument(..., help="nuScenes dataroot"),
    version: str = typer.Option("v1.0-mini", help="v1.0-mini | v1.0-trainval | ..."),
    cache: Path | None = typer.Option(
        None, help="cache folder (default: DATAROOT/topmos_labels/VERSION)"
    ),
    force: bool = typer.Option(False, help="recompute scenes already cached"),
    box_margin: float = typer.Option(
        0.1, help="m added per box side for the lidarseg-checked test"
    ),
    shutter: bool = typer.Option(True, help="sweep moving boxes over +-0.05 s (rolling shutter)"),
) -> None:
    """Compute the refined MOS labels of every keyframe once (paper appendix rule) and cache them."""
    from topmos.data.readers import DatasetError
    from topmos.data.readers.nuscenes_labels import build_label_cache

    try:
        from topmos.data.readers.nuscenes_labels import SHUTTER_WINDOW

        stats = build_label_cache(
            dataroot,
            version,
            cache,
            force=force,
            box_margin=box_margin,
            shutter_window=SHUTTER_WINDOW if shutter else None,
        )
    except DatasetError as exc:
        _fail(exc)
    console = Console()
    pts = stats["points"]
    total = max(sum(pts.values()), 1)
    t = Table(title=f"nuScenes MOS labels ({version}, {stats['keyframes']} keyframes)")
    t.add_column("points")
    t.add_column("count", justify="right")
    t.add_column("%", justify="right")
    for k in ("static", "moving", "unknown"):
        t.add_row(k, f"{pts[k]:,}", f"{100 * pts[k] / total:.2f}")
    t.add_row(
        "ego (subset)", f"{stats['ego_points']:,}", f"{100 * stats['ego_points'] / total:.2f}"
    )
    console.print(t)
    a = Table(title="annotations by class group and MOS state")
    for col in ("group", "static", "moving", "unknown"):
        a.add_column(col, justify="right")
    for g, row in stats["annotations"].items():
        a.add_row(g, str(row["static"]), str(row["moving"]), str(row["unknown"]))
    console.print(a)
