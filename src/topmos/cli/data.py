"""`topmos` commands: data (`info`, `show`, `labels nuscenes`)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from topmos.cli.app import TopmosTyper, alias, app, console, reader_options, usage
from topmos.data.classes import GROUPS

labels_app = TopmosTyper(help="Compute and cache labels derived from a dataset's annotations.")
app.add_typer(labels_app, name="labels")


@app.command("info")
def info(
    data: Path = typer.Argument(..., help="dataset folder (SemanticKITTI, nuScenes, custom)"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    split: str | None = typer.Option(None, help="only the sequences of this split"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
    max_scans: int = typer.Option(0, help="read at most this many scans per sequence (0: all)"),
) -> None:
    """Summarise a dataset: sequences, scans, points, MOS labels, moving objects per class group."""
    from topmos.pipelines.dataset import SequenceInfo, dataset_info

    out = console()
    res = dataset_info(data, kind, split, reader_options(option), max_scans, console=out)
    # two tables, each within 80 columns: point shares, then moving objects per class group
    # the path goes on a line of its own: a long one must not push the tables past 80 columns
    out.print(f"{res.kind} dataset {res.root}")
    table = Table(title="points by MOS state")
    for col in ("sequence", "scans", "points", "static %", "moving %", "unknown %", "ego %"):
        table.add_column(col, justify="right")
    objects = Table(title="moving objects per class group (annotated objects)")
    for col in ("sequence", *GROUPS):
        objects.add_column(col, justify="right")

    def row(r: SequenceInfo, scans: str, **style: str) -> None:
        pct = [f"{r.percent(w):.2f}" for w in ("static", "moving", "unknown", "ego")]
        table.add_row(r.name, scans, f"{r.points:,}", *pct, **style)
        objects.add_row(r.name, *[str(r.moving_objects[g]) for g in GROUPS], **style)

    for r in res.sequences:
        row(r, str(r.scans))
    row(res.total, "", style="bold")
    out.print(table)
    out.print(objects)
    out.print(f"splits: {', '.join(res.splits)}")


@app.command("show")
def show(
    data: Path = typer.Argument(..., help="dataset folder"),
    out: Path = typer.Argument(..., help="output PNG"),
    sequence: str | None = typer.Option(
        None, "--sequence", help="sequence name as on disk (e.g. 08, scene-0061; default: first)"
    ),
    scan: int = typer.Option(0, "--scan", help="scan index within the sequence"),
    seq: str | None = typer.Option(None, "--seq", hidden=True, help="old name of --sequence"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    color_by: str = typer.Option("mos", help="colour points by: mos | class"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
) -> None:
    """Render one scan as a bird's-eye view: points coloured by MOS state (default) or class
    (--color-by class), boxes by state, the ego at its pose."""
    from topmos.pipelines.dataset import show_scan

    if color_by not in ("mos", "class"):
        usage(f"--color-by must be mos or class, got {color_by!r}")
    sequence = alias(sequence, seq, "--sequence", "--seq")
    path = show_scan(data, out, sequence, scan, kind, color_by, reader_options(option))  # type: ignore[arg-type]
    typer.echo(f"wrote {path}")


@labels_app.command("nuscenes")
def labels_nuscenes(
    dataroot: Path = typer.Argument(..., help="nuScenes dataroot"),
    version: str | None = typer.Option(
        None,
        "--version",
        help="v1.0-mini | v1.0-trainval | ... (default: the one v1.0-* folder in DATAROOT)",
    ),
    out: Path | None = typer.Option(
        None, "--out", help="label cache folder to write (default: DATAROOT/topmos_labels/VERSION)"
    ),
    cache: Path | None = typer.Option(None, "--cache", hidden=True, help="old name of --out"),
    force: bool = typer.Option(False, help="recompute scenes already cached"),
    box_margin: float = typer.Option(
        0.1, help="m added per box side for the lidarseg-checked test"
    ),
    shutter: bool = typer.Option(True, help="sweep moving boxes over +-0.05 s (rolling shutter)"),
) -> None:
    """Compute the refined MOS labels of every keyframe once (paper appendix rule) and cache them."""
    from topmos.data.readers.nuscenes_labels import SHUTTER_WINDOW
    from topmos.pipelines.labels import build_label_cache

    stats = build_label_cache(
        dataroot,
        version,
        alias(out, cache, "--out", "--cache"),
        force=force,
        box_margin=box_margin,
        shutter_window=SHUTTER_WINDOW if shutter else None,
    )
    con = console()
    con.print(
        f"{stats['computed']} keyframes computed, {stats['changed']} recomputed because their "
        f"inputs changed, {stats['reused']} reused from the cache"
    )
    pts = stats["points"]
    total = max(sum(pts.values()), 1)
    t = Table(title=f"nuScenes MOS labels ({stats['version']}, {stats['keyframes']} keyframes)")
    t.add_column("points")
    t.add_column("count", justify="right")
    t.add_column("%", justify="right")
    for k in ("static", "moving", "unknown"):
        t.add_row(k, f"{pts[k]:,}", f"{100 * pts[k] / total:.2f}")
    t.add_row(
        "ego (subset)", f"{stats['ego_points']:,}", f"{100 * stats['ego_points'] / total:.2f}"
    )
    con.print(t)
    a = Table(title="annotations by class group and MOS state")
    for col in ("group", "static", "moving", "unknown"):
        a.add_column(col, justify="right")
    for g, row in stats["annotations"].items():
        a.add_row(g, str(row["static"]), str(row["moving"]), str(row["unknown"]))
    con.print(a)
