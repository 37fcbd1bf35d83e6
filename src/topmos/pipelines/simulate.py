"""Simulate a synthetic LiDAR dataset and write it in the SemanticKITTI, nuScenes or custom layout.

Sequence ``i`` is simulated with seed :func:`~topmos.data.simulator.sequence_seed` ``(seed, i)``,
the one rule of ``topmos simulate`` and ``topmos demo``, whatever the layout. The KITTI layout
stores keyframes only, so only those are ray-cast for it; the nuScenes layout and the custom one (a
plain folder of scans per sequence, :mod:`topmos.data.writers.custom`) store every sweep unless
``keyframes_only``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from topmos.config import Config
from topmos.data.scan import Scan, Sequence
from topmos.data.sensors import SENSOR_PRESETS, get_sensor
from topmos.data.simulator import WorldConfig, sequence_seed, simulate_sequence
from topmos.data.writers.custom import write_custom_sequence
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.data.writers.nuscenes import write_nuscenes
from topmos.io import Progress, ProgressArg, atomic_write
from topmos.pipelines.dataset import DatasetStats
from topmos.viz.bev import plot_scan_bev


class SimulateConfig(Config):
    """What to simulate and how to write it."""

    preset: str = "nuscenes-small"  # sensor, see topmos.data.sensors.SENSOR_PRESETS
    sequences: int = Field(1, ge=1)
    scans: int = Field(10, ge=1)  # keyframes per sequence (nuScenes: 10 sweeps each)
    seed: int = Field(0, ge=0)  # sequence i uses sequence_seed(seed, i)
    format: Literal["kitti", "nuscenes", "custom"] = "kitti"
    keyframes_only: bool = False  # ray-cast only the keyframes (always so for kitti)
    world: WorldConfig = WorldConfig()
    names: list[str] | None = None  # sequence names (default sim-00, sim-01, ...)
    version: str = "v1.0-mini"  # nuScenes layout: the table version
    splits: dict[str, list[str]] | None = None  # nuScenes layout: written as splits.json
    #: custom layout: write poses.txt; False puts the true poses in poses_gt.txt instead (to try
    #: `topmos poses` / `predict --poses kiss-icp` and score the estimate)
    poses: bool = True

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, v: str) -> str:
        if v not in SENSOR_PRESETS:
            raise ValueError(f"unknown preset {v!r}; choose one of: {', '.join(SENSOR_PRESETS)}")
        return v

    @model_validator(mode="after")
    def _poses_only_custom(self) -> SimulateConfig:
        if not self.poses and self.format != "custom":
            raise ValueError("poses=False (--no-poses) is for the custom format")
        return self

    def sequence_names(self) -> list[str]:
        names = self.names or [f"sim-{i:02d}" for i in range(self.sequences)]
        if len(names) != self.sequences:
            raise ValueError(f"{len(names)} names for {self.sequences} sequences")
        return names


@dataclass
class SimulateResult:
    """What :func:`simulate_dataset` wrote: the dataset root, the sequence names, the summary
    statistics (:meth:`DatasetStats.summary`) and the preview picture (if asked for)."""

    root: Path
    names: list[str]
    stats: dict[str, Any]
    preview: Path | None = None


def simulate_dataset(
    config: SimulateConfig,
    out: str | Path,
    preview: str | Path | None = None,
    progress: ProgressArg = True,
    console: Any = None,
) -> SimulateResult:
    """Simulate ``config.sequences`` sequences and write them under ``out`` (module docstring).

    preview: also draw the first keyframe of the first sequence there (BEV, PNG). Existing files of
    the same sequences are overwritten.
    """
    out = Path(out)
    sensor = get_sensor(config.preset)
    keyframes_only = config.keyframes_only or config.format == "kitti"
    n_sweeps = config.scans * sensor.keyframe_every
    per_seq = config.scans if keyframes_only else n_sweeps
    names = config.sequence_names()
    out.mkdir(parents=True, exist_ok=True)
    seqs: list[Sequence] = []  # kept only for the nuScenes writer (it needs all scenes)
    stats = DatasetStats()
    first: Scan | None = None
    with Progress("simulating scans", config.sequences * per_seq, progress, console) as bar:
        for i, name in enumerate(names):
            done = i * per_seq
            seq = simulate_sequence(
                sensor,
                n_sweeps,
                sequence_seed(config.seed, i),
                config.world,
                name=name,
                keyframes_only=keyframes_only,
                progress=lambda k, done=done: bar.update(completed=done + k),
            )
            stats.add(seq)
            if first is None:
                first = seq[0]
            if config.format == "kitti":
                bar.update(description=f"writing sequence {i:02d}")
                write_kitti_sequence(seq, out, i)
                bar.update(description="simulating scans")
            elif config.format == "custom":
                bar.update(description=f"writing sequence {name}")
                write_custom_sequence(seq, out, poses=config.poses)
                bar.update(description="simulating scans")
            else:
                seqs.append(seq)
        if config.format == "nuscenes":
            bar.update(description="writing the nuScenes tables")
            write_nuscenes(seqs, out, version=config.version)
            if config.splits is not None:
                atomic_write(
                    out / config.version / "splits.json", json.dumps(config.splits, indent=2)
                )
    picture = None
    if preview is not None and first is not None:
        title = f"{config.preset}: {first.name} (class, moving ringed)"
        picture = plot_scan_bev(first, preview, title=title)
    return SimulateResult(out, names, stats.summary(), picture)
