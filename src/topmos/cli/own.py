"""`topmos poses` and `topmos view`: your own recordings, from a folder of scans to a 3D recording.

The jobs are :mod:`topmos.pipelines.poses` (KISS-ICP, the ``odometry`` extra) and
:mod:`topmos.pipelines.view` (Rerun, the ``viewer`` extra); these commands parse, call and print.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from pydantic import ValidationError

from topmos.cli.app import app, console, fail, reader_options, typed


def odometry_lines(poses: Any) -> list[str]:
    """One line per folder of a :class:`~topmos.pipelines.poses.PosesResult`: the poses file,
    the trajectory length, the time per scan and the settings used."""
    return [
        f"{path}: {len(res.poses)} poses, trajectory length {res.length:.1f} m, "
        f"{1000 * res.seconds_per_scan:.0f} ms per scan (max range "
        f"{res.settings.max_range:g} m, voxel {res.settings.voxel_size:g} m)"
        for res, path in zip(poses.results, poses.paths, strict=True)
    ]


def _settings_error(exc: ValidationError) -> str:
    """A pydantic error of the odometry settings in terms of the command's options."""
    return "; ".join(
        f"--{'-'.join(map(str, e['loc'])).replace('_', '-')}: {e['msg']}" for e in exc.errors()
    )


@app.command("poses")
def poses(
    scans_dir: Path = typer.Argument(
        ..., help="folder of scans (.bin/.pcd/.ply/.npy, natural name order) or of such folders"
    ),
    out: Path | None = typer.Option(
        None, "--out", help="poses file to write (one folder only; default FOLDER/poses.txt)"
    ),
    force: bool = typer.Option(False, "--force", help="overwrite an existing poses.txt"),
    preset: str | None = typer.Option(
        None, "--preset", help="sensor preset for the range (kitti, nuscenes, ...); else detected"
    ),
    max_range: float | None = typer.Option(None, "--max-range", help="m (default: detected)"),
    min_range: float | None = typer.Option(None, "--min-range", help="m (default: 0 or preset)"),
    voxel_size: float | None = typer.Option(None, "--voxel-size", help="m (max range / 100)"),
    keep_ground: bool = typer.Option(
        False, "--keep-ground", help="register the ground too (plain KISS-ICP; see docs)"
    ),
    min_overlap: float | None = typer.Option(
        None, "--min-overlap", help="divergence check: share of points near the previous scan"
    ),
    max_speed: float | None = typer.Option(None, "--max-speed", help="divergence check (m/s)"),
    ground_truth: Path | None = typer.Option(
        None, "--ground-truth", help="poses file to score the estimate against (one folder)"
    ),
    point_layout: str = typer.Option(
        "auto",
        "--point-layout",
        help=".bin scans: kitti (4 float32), nuscenes (5 float32) or auto (.pcd.bin names, "
        "else the file sizes)",
    ),
) -> None:
    """LiDAR odometry (KISS-ICP) for a folder of scans: writes FOLDER/poses.txt.

    The poses are sensor -> world, the first scan at the identity, in the KITTI text layout the
    custom reader expects (12 numbers per line), so `topmos predict` reads them unchanged.
    Needs the extra: pip install 'topmos\\[odometry]'.
    """
    from topmos.data.odometry import OdometrySettings
    from topmos.pipelines.poses import estimate_scan_poses

    given = dict(
        typed(
            max_range=max_range,
            min_range=min_range,
            voxel_size=voxel_size,
            min_overlap=min_overlap,
            max_speed=max_speed,
        )
    )
    given["drop_ground"] = not keep_ground
    try:
        if preset is not None:
            settings = OdometrySettings.from_sensor(preset, **given)
        else:
            settings = OdometrySettings(**given)
    except ValidationError as exc:
        fail(_settings_error(exc))
    # an unknown preset (ConfigError), DatasetError, OdometryError, a poses file that exists,
    # a missing extra: one line through the commands' error boundary (topmos.cli.app)
    out_console = console()
    res = estimate_scan_poses(
        scans_dir,
        settings,
        out=out,
        force=force,
        ground_truth=ground_truth,
        console=out_console,
        point_layout=point_layout,
    )
    for line in odometry_lines(res):
        out_console.print(line)
    if res.score is not None:
        seg, ab = res.score.segments, res.score.absolute
        out_console.print(
            f"against {res.score.ground_truth}: translation {seg.translation_pct:.2f} % (m per "
            f"100 m), rotation {seg.rotation_deg_per_100m:.2f} deg per 100 m over segments of "
            f"{', '.join(f'{v:g}' for v in seg.lengths)} m; position RMSE "
            f"{ab.translation_rmse:.3f} m, final {ab.final_translation:.3f} m"
        )


@app.command("view")
def view(
    data: Path = typer.Argument(..., help="dataset folder or folder of scans (with poses)"),
    out: Path | None = typer.Option(
        None, "--out", help="recording file to write (default: ./<sequence>.rrd)"
    ),
    predictions: Path | None = typer.Option(
        None,
        "--predictions",
        help="folder of predictions (predict / evaluate --write-predictions); default: "
        "FOLDER/predictions next to a scan folder when present",
    ),
    overlap: Path | None = typer.Option(
        None, "--overlap", help="overlap cache (topmos preprocess): samples of its keyframes"
    ),
    sequence: str | None = typer.Option(None, "--sequence", help="sequence (default: first)"),
    kind: str | None = typer.Option(None, help="kitti | nuscenes | custom (default: detect)"),
    option: list[str] | None = typer.Option(None, "--option", "-o", help="reader KEY=VALUE"),
    every: int = typer.Option(1, "--every", min=1, help="log every k-th scan"),
    max_scans: int | None = typer.Option(None, "--max-scans", min=1, help="at most this many"),
    spawn: bool | None = typer.Option(
        None, "--spawn/--no-spawn", help="also open the viewer (default: when a display exists)"
    ),
) -> None:
    """A 3D recording of a sequence for the Rerun viewer: points by true / predicted moving
    state (TP/FP/FN when both), the ego trajectory, boxes, overlap samples.

    Writes a .rrd file (headless); open it with `rerun FILE.rrd`. Needs the extra:
    pip install 'topmos\\[viewer]'.
    """
    from topmos.pipelines.view import record_sequence

    out_console = console()
    res = record_sequence(
        data,
        out,
        predictions=predictions,
        overlap=overlap,
        sequence=sequence,
        kind=kind,
        options=reader_options(option),
        every=every,
        max_scans=max_scans,
        spawn=spawn,
        console=out_console,
    )
    rec = res.recording
    out_console.print(
        f"wrote {rec.path}: {rec.frames} frames of {res.sequence} ({', '.join(res.layers)}) in "
        f"{rec.seconds:.1f} s; open it with `rerun {rec.path}`"
    )
    if res.viewer_started:
        out_console.print("viewer started")
    if res.viewer_error is not None:
        typer.echo(f"warning: could not start the viewer: {res.viewer_error}", err=True)
