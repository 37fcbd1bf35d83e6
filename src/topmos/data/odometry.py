"""Poses for a folder of scans from KISS-ICP LiDAR odometry (the ``odometry`` extra).

:func:`estimate_folder_poses` registers the scans of one folder in scan order (natural file-name
order, as the custom reader sorts them) with KISS-ICP's Python pipeline and returns one sensor ->
world pose per scan, the first being the identity; :func:`write_folder_poses` writes them as
``poses.txt`` in the convention of :mod:`topmos.data.readers.custom` (12 numbers, row-major 3x4,
LiDAR frame), so ``topmos predict`` reads them unchanged.

Settings (:class:`OdometrySettings`): the sensor's range (from a preset, or detected from the first
scans), KISS-ICP's voxel size (``max_range / 100`` as in KISS-ICP), deskewing off (the custom
reader reads no per-point timestamps), and the ground left out of the registration (on by
default; ``drop_ground=False`` is plain KISS-ICP): flat ground, scanned in rings that move with the
sensor, pulls point-to-point ICP towards zero motion; on the synthetic streets plain KISS-ICP
estimates about 1 m of a 25-57 m drive, without the ground 0.3-0.6 % drift.

Every scan after the first is checked; the run stops with :class:`OdometryError` (one line naming
the scan file) when the odometry diverges: the registered scan moves faster than ``max_speed``
from the previous one, or fewer than ``min_overlap`` of its points lie within ``overlap_radius``
of the previous scan's points (unrelated scans, wrong order, a broken recording).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from topmos.config import Config
from topmos.data.readers import DatasetError
from topmos.data.readers.custom import SCAN_SUFFIXES, bin_layout, read_points, scan_files
from topmos.data.sensors import SensorConfig, get_sensor
from topmos.data.writers.custom import write_poses_file
from topmos.extras import require
from topmos.geometry.ground import ground_mask
from topmos.geometry.trajectory import trajectory_length

#: odometry needs at least this many scans
MIN_SCANS = 2
#: scans whose ranges set the detected ``max_range``
_DETECT_SCANS = 5


class OdometryError(DatasetError):
    """Odometry cannot run or diverged; the message names the folder or scan file."""


class OdometrySettings(Config):
    """KISS-ICP settings for a folder of scans (None: detected / KISS-ICP's default)."""

    #: m; None: the 99.5th percentile of point ranges in the first scans, rounded up to 10 m
    max_range: float | None = Field(None, gt=0.0)
    min_range: float = Field(0.0, ge=0.0)
    #: m; None: max_range / 100 (KISS-ICP's rule)
    voxel_size: float | None = Field(None, gt=0.0)
    #: motion compensation within a scan needs per-point timestamps, which scan files here lack
    deskew: bool = False
    #: leave the ground (plane fit per scan) out of the registration: see topmos.geometry.ground
    drop_ground: bool = True
    ground_margin: float = Field(0.3, gt=0.0)
    #: m/s between consecutive scans; faster = diverged
    max_speed: float = Field(60.0, gt=0.0)
    #: share of a registered scan's points that must lie near the previous scan's points
    #: (synthetic streets: 0.90-0.97 for consecutive scans, <= 0.57 for unrelated ones)
    min_overlap: float = Field(0.7, ge=0.0, le=1.0)
    #: m; None: voxel_size
    overlap_radius: float | None = Field(None, gt=0.0)
    #: points of each scan sampled for the overlap check
    check_points: int = Field(2000, ge=100)
    seed: int = 0

    @classmethod
    def from_sensor(cls, sensor: SensorConfig | str, **overrides: Any) -> OdometrySettings:
        """Range settings of a sensor preset (``kitti``, ``nuscenes``, ...) plus overrides."""
        s = get_sensor(sensor) if isinstance(sensor, str) else sensor
        return cls(**{"max_range": s.max_range, "min_range": s.min_range, **overrides})


@dataclass
class OdometryResult:
    """poses: (S, 4, 4) sensor -> world, ``poses[0]`` = identity; seconds: registration time."""

    folder: Path
    poses: np.ndarray
    seconds: float
    settings: OdometrySettings
    overlap: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (S,) check values

    @property
    def length(self) -> float:
        """Trajectory length (m)."""
        return trajectory_length(self.poses)

    @property
    def seconds_per_scan(self) -> float:
        return self.seconds / max(len(self.poses), 1)


def detect_max_range(clouds: list[np.ndarray]) -> float:
    """A ``max_range`` (m) for KISS-ICP from a few scans: their 99.5th range percentile, rounded
    up to 10 m, at least 20 m."""
    r = np.concatenate([np.linalg.norm(np.asarray(c, np.float64), axis=1) for c in clouds])
    return float(max(20.0, np.ceil(np.percentile(r, 99.5) / 10.0) * 10.0))


def _kiss(settings: OdometrySettings) -> Any:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.max_range = float(settings.max_range)  # type: ignore[arg-type]
    cfg.data.min_range = float(settings.min_range)
    cfg.data.deskew = bool(settings.deskew)
    cfg.mapping.voxel_size = float(settings.voxel_size)  # type: ignore[arg-type]
    return KissICP(cfg)


def _load(path: Path, layout: str | None = None) -> np.ndarray:
    pts, _ = read_points(path, layout)
    return pts.astype(np.float64)


def estimate_poses(
    files: list[Path],
    settings: OdometrySettings | None = None,
    times: np.ndarray | None = None,
    scan_period: float = 0.1,
    progress: Callable[[int], None] | None = None,
    where: str | Path = "",
    point_layout: str = "auto",
) -> OdometryResult:
    """KISS-ICP poses of the scan ``files`` in the given order (see module doc).

    times: (S,) seconds (for the speed check); default ``scan_period`` apart.
    progress: called with the number of scans registered after each scan.
    point_layout: of ``.bin`` scans, one for all ``files``
    (:func:`topmos.data.readers.custom.bin_layout`).
    """
    where = Path(where) if where else (Path(files[0]).parent if files else Path("."))
    require("kiss_icp", "odometry", "LiDAR odometry (KISS-ICP)")
    if len(files) < MIN_SCANS:
        raise OdometryError(
            f"{where}: odometry needs at least {MIN_SCANS} scans in scan order, found "
            f"{len(files)} ({', '.join(SCAN_SUFFIXES)})"
        )
    layout = bin_layout(files, point_layout, where)
    s = (settings or OdometrySettings()).model_copy()
    t = np.arange(len(files)) * float(scan_period) if times is None else np.asarray(times, float)
    if len(t) != len(files):
        raise OdometryError(f"{where}: {len(t)} timestamps for {len(files)} scans")
    cache: dict[int, np.ndarray] = {}
    if s.max_range is None:
        for i in range(min(_DETECT_SCANS, len(files))):
            cache[i] = _load(files[i], layout)
        s.max_range = detect_max_range(list(cache.values()))
    if s.voxel_size is None:
        s.voxel_size = s.max_range / 100.0
    radius = s.overlap_radius or s.voxel_size
    kiss = _kiss(s)
    rng = np.random.default_rng(s.seed)
    poses = np.empty((len(files), 4, 4))
    overlap = np.ones(len(files))
    prev_tree: cKDTree | None = None
    t0 = time.perf_counter()
    for i, path in enumerate(files):
        pts = cache.pop(i) if i in cache else _load(path, layout)
        r = np.linalg.norm(pts, axis=1)
        pts = pts[(r >= s.min_range) & (r <= s.max_range)]
        if s.drop_ground:
            pts = pts[~ground_mask(pts, margin=s.ground_margin)]
        if len(pts) < 10:
            raise OdometryError(
                f"{path}: only {len(pts)} points within {s.min_range:g}..{s.max_range:g} m"
                + (" above the ground" if s.drop_ground else "")
                + "; check --max-range / --min-range"
            )
        kiss.register_frame(pts, np.zeros(0))
        pose = np.array(kiss.last_pose, dtype=np.float64)
        poses[i] = pose
        sample = pts[rng.choice(len(pts), min(s.check_points, len(pts)), replace=False)]
        world = sample @ pose[:3, :3].T + pose[:3, 3]
        if prev_tree is not None:
            d, _ = prev_tree.query(world, k=1, distance_upper_bound=radius)
            overlap[i] = float(np.mean(np.isfinite(d)))
            dt = max(float(t[i] - t[i - 1]), 1e-6)
            speed = float(np.linalg.norm(pose[:3, 3] - poses[i - 1, :3, 3])) / dt
            if speed > s.max_speed:
                raise OdometryError(
                    f"{path}: odometry diverged at scan {i}: {speed:.0f} m/s from the previous "
                    f"scan (limit {s.max_speed:g} m/s); are the scans one recording, in order?"
                )
            if overlap[i] < s.min_overlap:
                raise OdometryError(
                    f"{path}: odometry diverged at scan {i}: only {100 * overlap[i]:.0f} % of its "
                    f"points lie within {radius:g} m of the previous scan after registration "
                    f"(need {100 * s.min_overlap:.0f} %); are the scans one recording, in order?"
                )
        prev_tree = cKDTree(world)
        if progress is not None:
            progress(i + 1)
    return OdometryResult(where, poses, time.perf_counter() - t0, s, overlap)


def _folder_times(folder: Path, n: int, scan_period: float) -> np.ndarray:
    path = folder / "times.txt"
    if not path.is_file():
        return np.arange(n) * float(scan_period)
    try:
        t = np.array([float(v) for v in path.read_text().split()])
    except ValueError as exc:
        raise OdometryError(f"{path}: times are not numeric") from exc
    if len(t) != n:
        raise OdometryError(f"{path}: {len(t)} times but {n} scans")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        raise OdometryError(
            f"{path}: times must increase from scan to scan (line {bad[0] + 2}: {t[bad[0] + 1]:g} "
            f"after {t[bad[0]]:g})"
        )
    return t


def estimate_folder_poses(
    folder: Path | str,
    settings: OdometrySettings | None = None,
    scan_period: float = 0.1,
    progress: Callable[[int], None] | None = None,
    point_layout: str = "auto",
) -> OdometryResult:
    """KISS-ICP poses of the scans of one folder (natural file-name order; ``times.txt`` used
    for the speed check when present; ``point_layout`` of ``.bin`` scans as the reader's)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise OdometryError(f"{folder}: no such folder")
    files = scan_files(folder)
    times = _folder_times(folder, len(files), scan_period) if len(files) >= MIN_SCANS else None
    return estimate_poses(
        files, settings, times, scan_period, progress, where=folder, point_layout=point_layout
    )


def write_folder_poses(result: OdometryResult, path: Path | str | None = None) -> Path:
    """Write ``result.poses`` to ``path`` (default ``<folder>/poses.txt``); returns the path."""
    return write_poses_file(path or result.folder / "poses.txt", result.poses)
