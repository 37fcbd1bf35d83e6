"""Poses for folders of scans from KISS-ICP: ``topmos poses`` and ``topmos predict --poses
kiss-icp``.

* :func:`estimate_scan_poses`: every scan folder under a root (one folder of scans, or a folder of
  such folders) gets a ``poses.txt`` (or the ``out`` file, one folder only) from
  :func:`topmos.data.odometry.estimate_folder_poses`, with a progress bar per folder; optionally
  scored against a ground-truth poses file (:func:`score_trajectory`).
* :func:`estimate_missing_poses`: the same for the folders that have no ``poses.txt`` yet (what
  ``predict --poses kiss-icp`` does before predicting).

Errors are one line (ValueErrors: :class:`~topmos.data.readers.DatasetError`,
:class:`~topmos.data.odometry.OdometryError`; ``FileExistsError`` for a poses file that would be
overwritten; :class:`~topmos.extras.MissingExtraError` without the ``odometry`` extra).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topmos.data.odometry import (
    OdometryResult,
    OdometrySettings,
    estimate_folder_poses,
    write_folder_poses,
)
from topmos.data.readers import DatasetError
from topmos.data.readers.custom import SCAN_SUFFIXES, find_scan_folders, scan_files
from topmos.data.readers.kitti import parse_kitti_poses
from topmos.geometry.trajectory import (
    AbsoluteErrors,
    SegmentErrors,
    absolute_errors,
    fitting_lengths,
    segment_errors,
)
from topmos.io import Progress, ProgressArg


@dataclass(frozen=True)
class TrajectoryScore:
    """An estimate against a ground-truth poses file: KITTI segment errors over segment lengths
    that fit the path (:func:`~topmos.geometry.trajectory.fitting_lengths`, every scan a start)
    and the absolute errors after anchoring both at their first pose."""

    ground_truth: Path
    segments: SegmentErrors
    absolute: AbsoluteErrors


@dataclass
class PosesResult:
    """What :func:`estimate_scan_poses` / :func:`estimate_missing_poses` wrote: per scan folder
    its odometry result and its poses file; ``score`` when a ground truth was given."""

    results: list[OdometryResult] = field(default_factory=list)
    paths: list[Path] = field(default_factory=list)
    score: TrajectoryScore | None = None


def score_trajectory(ground_truth: Path | str, estimate: np.ndarray) -> TrajectoryScore:
    """Score ``estimate`` (S, 4, 4) against the KITTI-format poses file ``ground_truth``."""
    path = Path(ground_truth)
    if not path.is_file():
        raise DatasetError(f"{path}: ground-truth poses file not found")
    gt = parse_kitti_poses(path)
    if len(gt) != len(estimate):
        raise DatasetError(f"{path}: {len(gt)} poses but {len(estimate)} scans")
    seg = segment_errors(gt, estimate, fitting_lengths(gt), step=1)
    return TrajectoryScore(path, seg, absolute_errors(gt, estimate))


def _estimate(
    folders: list[Path],
    settings: OdometrySettings | None,
    out: Path | None,
    progress: ProgressArg,
    console: Any,
    point_layout: str = "auto",
) -> PosesResult:
    result = PosesResult()
    for folder in folders:
        with Progress(f"KISS-ICP {folder.name}", len(scan_files(folder)), progress, console) as bar:
            res = estimate_folder_poses(
                folder,
                settings,
                progress=lambda k, bar=bar: bar.update(completed=k),
                point_layout=point_layout,
            )
        result.results.append(res)
        result.paths.append(write_folder_poses(res, out))
    return result


def estimate_scan_poses(
    scans_dir: Path | str,
    settings: OdometrySettings | None = None,
    out: Path | str | None = None,
    force: bool = False,
    ground_truth: Path | str | None = None,
    progress: ProgressArg = True,
    console: Any = None,
    point_layout: str = "auto",
) -> PosesResult:
    """KISS-ICP poses of every scan folder under ``scans_dir`` (see the module docstring).

    out: the poses file to write (one folder only; default ``<folder>/poses.txt``). force:
    overwrite existing poses files (else FileExistsError before anything is computed).
    ground_truth: a poses file to score the estimate against (one folder only).
    point_layout: of ``.bin`` scans (the custom reader's option of that name).
    """
    root = Path(scans_dir)
    folders = find_scan_folders(root)
    if not folders:
        raise DatasetError(
            f"{root}: no scan files ({'/'.join(SCAN_SUFFIXES)}) here or in sub-folders"
        )
    if (out is not None or ground_truth is not None) and len(folders) > 1:
        raise DatasetError(
            f"{root}: --out / --ground-truth need a single scan folder, found {len(folders)}"
        )
    target = [Path(out) if out is not None else f / "poses.txt" for f in folders]
    existing = [p for p in target if p.exists()]
    if existing and not force:
        raise FileExistsError(f"{existing[0]} exists; pass --force to overwrite it")
    result = _estimate(
        folders, settings, Path(out) if out else None, progress, console, point_layout
    )
    if ground_truth is not None:
        result.score = score_trajectory(ground_truth, result.results[0].poses)
    return result


def estimate_missing_poses(
    scans_dir: Path | str,
    settings: OdometrySettings | None = None,
    progress: ProgressArg = True,
    console: Any = None,
    point_layout: str = "auto",
) -> PosesResult:
    """KISS-ICP poses for every scan folder under ``scans_dir`` without a ``poses.txt`` (none
    estimated when every folder has one)."""
    folders = [f for f in find_scan_folders(Path(scans_dir)) if not (f / "poses.txt").is_file()]
    return _estimate(folders, settings, None, progress, console, point_layout)
