"""``topmos view``: a 3D recording of one sequence for the Rerun viewer (the ``viewer`` extra).

:func:`record_sequence` opens the dataset (any reader, or a folder of scans with poses), gathers
the frames (:func:`topmos.viz.viewer.sequence_frames`: points by true / predicted state, boxes,
overlap samples of cached keyframes), writes the ``.rrd`` file first (headless), and then, when
asked or when a display exists, starts the viewer on it in its own process; a viewer that cannot
start is a warning in the result, the recording stays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from topmos.data.registry import open_dataset
from topmos.io import Progress, ProgressArg
from topmos.viz.viewer import (
    RecordingResult,
    display_available,
    frame_indices,
    open_viewer,
    sequence_frames,
    write_recording,
)


@dataclass
class ViewResult:
    """The recording written, the sequence it shows, its layers under ``world/sensor``
    (``truth``, ``predicted``, ``outcome``, ``scan``, ``boxes``, ``overlap``), and whether the viewer was started (``viewer_error``:
    why it could not be)."""

    recording: RecordingResult
    sequence: str
    layers: list[str]
    viewer_started: bool = False
    viewer_error: str | None = None


def record_sequence(
    data: Path | str,
    out: Path | str | None = None,
    predictions: Path | str | None = None,
    overlap: Path | str | None = None,
    sequence: str | None = None,
    kind: str | None = None,
    options: dict[str, Any] | None = None,
    every: int = 1,
    max_scans: int | None = None,
    spawn: bool | None = None,
    progress: ProgressArg = True,
    console: Any = None,
) -> ViewResult:
    """Write the recording of ``sequence`` (default: the first) of the dataset at ``data``.

    out: the ``.rrd`` file (default ``./<sequence>.rrd``). predictions: a folder of prediction
    files (default: ``<scan folder>/predictions`` when present). overlap: an overlap cache.
    every / max_scans: every k-th scan, at most this many. spawn: start the viewer (None: when a
    display exists). Raises ValueError (DatasetError, CacheError), FileNotFoundError or
    MissingExtraError, each one line.
    """
    ds = open_dataset(data, kind, **(options or {}))
    if sequence is not None:
        seq = ds.sequence(sequence)
    else:
        names = ds.sequence_names()
        if not names:
            raise ValueError(f"{data}: no sequences")
        seq = ds.sequence(names[0])
    name = str(seq.name)
    path = Path(out) if out is not None else Path(f"{name}.rrd")
    frames = sequence_frames(seq, predictions, overlap, every=every, max_scans=max_scans)
    total = len(frame_indices(len(seq), every, max_scans))
    with Progress(f"logging {name}", total, progress, console) as bar:
        rec = write_recording(
            frames,
            path,
            trajectory=seq.poses(),
            name=name,
            progress=lambda k: bar.update(completed=k),
        )
    layers = [e.rsplit("/", 1)[-1] for e in rec.entities if e.startswith("world/sensor/")]
    result = ViewResult(rec, name, layers)
    if display_available() if spawn is None else spawn:
        try:
            open_viewer(rec.path)
            result.viewer_started = True
        except (RuntimeError, OSError) as exc:
            result.viewer_error = str(exc)
    return result
