"""A 3D recording of a sequence for the Rerun viewer (the ``viewer`` extra: ``rerun-sdk``).

:func:`sequence_frames` gathers, per scan, what there is to see (pure numpy, no viewer needed);
:func:`write_recording` logs the frames to a Rerun ``.rrd`` file (headless), :func:`open_viewer`
starts the viewer on it where a display exists; :func:`read_recording` opens a ``.rrd`` again and
summarises it (entities, frames, points), which is how the tests check a recording.

Entities (world frame = the dataset's world; z up):

=================================  ==============================================================
``world/trajectory``               static line through every sensor position
``world/sensor``                   the sensor pose of the frame (Transform3D); children below are
                                   in the sensor frame
``world/sensor/points/truth``      points by true MOS state: static, moving, unknown, ego
``world/sensor/points/predicted``  points by predicted state: static, moving, not predicted
``world/sensor/points/outcome``    both known: TP / FP / FN / TN / ignored (IoU_w/o's rules)
``world/sensor/points/scan``       neither known: points coloured by height
``world/sensor/boxes``             object boxes where the dataset has them, by moving state
``world/sensor/overlap``           TOP overlap samples of keyframes in an overlap cache:
                                   free / occupied / unknown
=================================  ==============================================================

Timelines: ``frame`` (scan index in the sequence) and ``time`` (seconds from the scan's
timestamp). Colours are carried as class ids with an annotation context, so the viewer shows
the legend names and a recording stays small.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topmos.data.classes import CLASS_NAMES, MOS_MOVING, MOS_UNKNOWN
from topmos.data.overlap.cache import OverlapCache
from topmos.data.sample import SampleBuilder
from topmos.data.scan import Boxes, Sequence
from topmos.evaluation.metrics import point_outcomes
from topmos.evaluation.predictions import read_prediction
from topmos.extras import require
from topmos.io import atomic_path

APPLICATION_ID = "topmos"

#: class id -> (name, RGB) of each point layer
TRUTH_CLASSES = {0: ("static", (170, 170, 170)), 1: ("moving", (230, 30, 30)),
                 2: ("unknown", (230, 190, 60)), 3: ("ego", (60, 120, 230))}  # fmt: skip
PREDICTED_CLASSES = {0: ("static", (170, 170, 170)), 1: ("moving", (230, 30, 30)),
                     2: ("not predicted", (70, 70, 70))}  # fmt: skip
#: outcome codes of topmos.evaluation.metrics.point_outcomes shifted by +1 (class ids are >= 0)
OUTCOME_CLASSES = {0: ("ignored", (224, 207, 168)), 1: ("TN", (180, 180, 180)),
                   2: ("FP", (214, 39, 40)), 3: ("FN", (31, 95, 214)),
                   4: ("TP", (44, 160, 44))}  # fmt: skip
OVERLAP_CLASSES = {0: ("free", (51, 140, 242)), 1: ("occupied", (230, 25, 25)),
                   2: ("unknown", (255, 166, 0))}  # fmt: skip
BOX_CLASSES = {0: ("static object", (120, 200, 120)), 1: ("moving object", (255, 60, 60)),
               2: ("unknown state", (230, 190, 60))}  # fmt: skip


@dataclass
class Frame:
    """What one scan shows. points (N, 3) float32 sensor frame; pose (4, 4) sensor -> world;
    truth / predicted (N,) int8 states (1 / 0 / -1) or None; ego (N,) bool or None;
    overlap: (positions (K, 3) sensor frame, label (K,) 0 free / 1 occupied / 2 unknown)."""

    index: int
    timestamp: float
    pose: np.ndarray
    points: np.ndarray
    truth: np.ndarray | None = None
    predicted: np.ndarray | None = None
    ego: np.ndarray | None = None
    boxes: Boxes | None = None
    overlap: tuple[np.ndarray, np.ndarray] | None = None


def truth_classes(mos: np.ndarray, ego: np.ndarray | None) -> np.ndarray:
    """(N,) uint16 class ids of :data:`TRUTH_CLASSES` from MOS labels and the ego mask."""
    out = np.where(mos == MOS_MOVING, 1, np.where(mos == MOS_UNKNOWN, 2, 0)).astype(np.uint16)
    if ego is not None:
        out[np.asarray(ego, bool)] = 3
    return out


def predicted_classes(state: np.ndarray) -> np.ndarray:
    """(N,) uint16 class ids of :data:`PREDICTED_CLASSES` from a prediction state array."""
    s = np.asarray(state)
    return np.where(s == 1, 1, np.where(s == 0, 0, 2)).astype(np.uint16)


def outcome_classes(state: np.ndarray, mos: np.ndarray, ego: np.ndarray | None) -> np.ndarray:
    """(N,) uint16 class ids of :data:`OUTCOME_CLASSES` (IoU_w/o's TP / FP / FN / TN / ignored)."""
    return (point_outcomes(np.asarray(state) == 1, mos, ego) + 1).astype(np.uint16)


# --- gathering frames ------------------------------------------------------------------------


def prediction_candidates(sequence: Sequence, index: int, root: Path | None) -> list[Path]:
    """Where the prediction of scan ``index`` may lie, in the layouts topmos writes.

    root None: next to a scan folder (``topmos predict``: ``<folder>/predictions/<scan>.npy``).
    Otherwise ``root`` may be that ``predictions`` folder, an ``evaluate --out`` folder or its
    ``predictions`` sub-folder (``sequences/XX/predictions/NNNNNN.label`` or
    ``<sequence>/NNNNNN.npy``).
    """
    files = getattr(sequence, "files", None)
    folder = getattr(sequence, "folder", None)
    stem = Path(files[index]).stem if files is not None else f"{index:06d}"
    name = str(sequence.name)
    seq_dir = f"{int(name):02d}" if name.isdigit() else name
    out: list[Path] = []
    if root is None:
        if folder is not None:
            out.append(Path(folder) / "predictions" / f"{stem}.npy")
        return out
    for base in (root, root / "predictions"):
        out += [
            base / f"{stem}.npy",
            base / name / f"{stem}.npy",
            base / name / f"{index:06d}.npy",
            base / "sequences" / seq_dir / "predictions" / f"{index:06d}.label",
        ]
    return list(dict.fromkeys(out))


def _find_prediction(sequence: Sequence, index: int, root: Path | None) -> Path | None:
    return next((p for p in prediction_candidates(sequence, index, root) if p.is_file()), None)


def frame_indices(n: int, every: int = 1, max_scans: int | None = None) -> list[int]:
    """Scan indices ``0, every, 2 every, ...`` (at most ``max_scans``)."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    idx = list(range(0, n, every))
    return idx if max_scans is None else idx[: max(0, int(max_scans))]


def sequence_frames(
    sequence: Sequence,
    predictions: Path | str | None = None,
    overlap_cache: Path | str | None = None,
    every: int = 1,
    max_scans: int | None = None,
    max_overlap_samples: int = 200_000,
    seed: int = 0,
) -> Iterator[Frame]:
    """The frames of ``sequence`` to log (lazily, one scan loaded at a time; the prediction
    files and the cache are checked before the first frame).

    predictions: a folder in one of the layouts of :func:`prediction_candidates`; None looks
    next to the scans. Raises FileNotFoundError when a folder is given and holds no prediction
    of any chosen scan; scans without one are shown without the predicted layer.
    overlap_cache: a ``topmos preprocess`` cache; its keyframes of this sequence get their
    overlap samples (at most ``max_overlap_samples`` each, a seeded subset, occupied first).
    """
    indices = frame_indices(len(sequence), every, max_scans)
    root = Path(predictions) if predictions is not None else None
    pred_paths = {i: _find_prediction(sequence, i, root) for i in indices}
    if root is not None and not any(pred_paths.values()):
        tried = prediction_candidates(sequence, indices[0], root) if indices else []
        raise FileNotFoundError(
            f"{root}: no prediction files for sequence {sequence.name!r} "
            f"(looked for e.g. {', '.join(str(p) for p in tried[:4])})"
        )
    cache, builder = _overlap_source(sequence, overlap_cache)
    return _frames(sequence, indices, pred_paths, cache, builder, max_overlap_samples, seed)


def _frames(
    sequence: Sequence,
    indices: list[int],
    pred_paths: dict[int, Path | None],
    cache: Any,
    builder: Any,
    max_overlap_samples: int,
    seed: int,
) -> Iterator[Frame]:
    rng = np.random.default_rng(seed)
    for i in indices:
        scan = sequence[i]
        pred = None
        if pred_paths[i] is not None:
            pred = read_prediction(pred_paths[i], len(scan))
        ov = None
        if cache is not None and (sequence.name, i) in cache:
            entry = cache.load(sequence.name, i)
            pos = entry.positions(builder[i].current.points)
            keep = _cap(entry.label, max_overlap_samples, rng)
            ov = (pos[keep], entry.label[keep])
        yield Frame(
            index=i,
            timestamp=float(scan.timestamp),
            pose=scan.pose,
            points=scan.points,
            truth=scan.mos,
            predicted=pred,
            ego=scan.ego_mask,
            boxes=scan.boxes,
            overlap=ov,
        )


def _overlap_source(sequence: Sequence, cache_path: Path | str | None) -> tuple[Any, Any]:
    if cache_path is None:
        return None, None
    cache = OverlapCache(cache_path)
    # the builder the cache entries were computed with: their beam indices are rows of its scans
    return cache, SampleBuilder.from_window(sequence, cache.window.for_targets())


def _cap(label: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``k`` samples: every occupied one first, then a seeded subset."""
    if len(label) <= k:
        return np.arange(len(label))
    occ = np.flatnonzero(label == 1)[:k]
    rest = np.flatnonzero(label != 1)
    extra = rng.choice(rest, min(len(rest), k - len(occ)), replace=False)
    return np.sort(np.concatenate([occ, extra]))


# --- logging -----------------------------------------------------------------------------------


@dataclass
class RecordingResult:
    path: Path
    frames: int
    entities: list[str]
    seconds: float


def display_available() -> bool:
    """True when a graphical display is reachable (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _context(rr: Any, classes: dict[int, tuple[str, tuple[int, int, int]]]) -> Any:
    return rr.AnnotationContext([(k, name, rgb) for k, (name, rgb) in classes.items()])


def _height_colors(points: np.ndarray) -> np.ndarray:
    z = points[:, 2]
    lo, hi = np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0)
    t = np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)
    return (np.stack([40 + 200 * t, 90 + 120 * (1 - np.abs(2 * t - 1)), 240 - 200 * t], 1)).astype(
        np.uint8
    )


def _box_archetype(rr: Any, boxes: Boxes) -> Any:
    state = np.where(boxes.moving == MOS_MOVING, 1, np.where(boxes.moving == MOS_UNKNOWN, 2, 0))
    return rr.Boxes3D(
        centers=boxes.center,
        half_sizes=boxes.size / 2.0,
        rotation_axis_angles=[
            rr.RotationAxisAngle(axis=[0, 0, 1], radians=float(y)) for y in boxes.yaw
        ],
        class_ids=state.astype(np.uint16),
        labels=[
            f"{CLASS_NAMES[int(c)]} {int(i)}"
            for c, i in zip(boxes.cls, boxes.instance, strict=True)
        ],
    )


def write_recording(
    frames: Iterable[Frame],
    path: Path | str,
    trajectory: np.ndarray | None = None,
    name: str = "topmos",
    progress: Callable[[int], None] | None = None,
) -> RecordingResult:
    """Log ``frames`` to the Rerun file ``path`` (written through :func:`topmos.io.atomic_path`:
    a temporary file renamed when complete; :func:`open_viewer` shows it).

    trajectory: (S, 4, 4) poses drawn as the static ego path (default: the frames' poses).
    progress: called with the number of frames logged.
    """
    rr = require("rerun", "viewer", "The 3D viewer (Rerun)")
    path = Path(path)
    t0 = time.perf_counter()
    entities: set[str] = set()
    n = 0
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{name}-{time.time_ns()}")
        rec.save(str(tmp))

        def log(entity: str, archetype: Any, static: bool = False) -> None:
            rec.log(entity, archetype, static=static)
            entities.add(entity)

        try:
            rec.send_recording_name(name)
            log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            for entity, classes in (
                ("world/sensor/points/truth", TRUTH_CLASSES),
                ("world/sensor/points/predicted", PREDICTED_CLASSES),
                ("world/sensor/points/outcome", OUTCOME_CLASSES),
                ("world/sensor/overlap", OVERLAP_CLASSES),
                ("world/sensor/boxes", BOX_CLASSES),
            ):
                rec.log(entity, _context(rr, classes), static=True)
            poses: list[np.ndarray] = []
            for f in frames:
                rec.set_time("frame", sequence=int(f.index))
                rec.set_time("time", duration=float(f.timestamp))
                poses.append(f.pose)
                log(
                    "world/sensor",
                    rr.Transform3D(translation=f.pose[:3, 3], mat3x3=f.pose[:3, :3]),
                )
                _log_points(rr, log, f)
                if f.boxes is not None and len(f.boxes):
                    log("world/sensor/boxes", _box_archetype(rr, f.boxes))
                if f.overlap is not None:
                    pos, lab = f.overlap
                    log(
                        "world/sensor/overlap",
                        rr.Points3D(pos, class_ids=lab.astype(np.uint16), radii=0.04),
                    )
                n += 1
                if progress is not None:
                    progress(n)
            traj = trajectory if trajectory is not None else (np.stack(poses) if poses else None)
            if traj is not None and len(traj) > 1:
                log(
                    "world/trajectory",
                    rr.LineStrips3D([np.asarray(traj)[:, :3, 3]], colors=[(255, 255, 255)]),
                    static=True,
                )
        finally:  # close the file before atomic_path renames it (or removes it on failure)
            rec.flush()
            rec.disconnect()
    return RecordingResult(path, n, sorted(entities), time.perf_counter() - t0)


def open_viewer(path: Path | str, wait: float = 3.0) -> Any:
    """Start the Rerun viewer on the recording ``path`` in its own process; returns it.

    Raises RuntimeError (one line) when the viewer exits with an error within ``wait`` seconds,
    e.g. for want of a display; the recording itself is not touched.
    """
    import subprocess
    import sys

    require("rerun", "viewer", "The 3D viewer (Rerun)")
    proc = subprocess.Popen(
        [sys.executable, "-m", "rerun", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        code = proc.wait(timeout=wait)
    except subprocess.TimeoutExpired:
        return proc  # still running: the window is up
    if code != 0:
        err = (proc.stderr.read().decode(errors="replace") if proc.stderr else "").strip()
        last = err.splitlines()[-1] if err else ""
        raise RuntimeError(f"the Rerun viewer exited with code {code} ({last[:200]})")
    return proc


def _log_points(rr: Any, log: Callable[..., None], f: Frame) -> None:
    radii = 0.03
    if f.truth is not None:
        log(
            "world/sensor/points/truth",
            rr.Points3D(f.points, class_ids=truth_classes(f.truth, f.ego), radii=radii),
        )
    if f.predicted is not None:
        log(
            "world/sensor/points/predicted",
            rr.Points3D(f.points, class_ids=predicted_classes(f.predicted), radii=radii),
        )
    if f.truth is not None and f.predicted is not None:
        log(
            "world/sensor/points/outcome",
            rr.Points3D(
                f.points, class_ids=outcome_classes(f.predicted, f.truth, f.ego), radii=radii
            ),
        )
    if f.truth is None and f.predicted is None:
        log(
            "world/sensor/points/scan",
            rr.Points3D(f.points, colors=_height_colors(f.points), radii=radii),
        )


# --- reading back -------------------------------------------------------------------------------


@dataclass
class RecordingSummary:
    """What a recording holds: per entity, the frame indices logged (``frame`` timeline; empty
    for static entities), and per point entity the point count and class ids of each frame."""

    path: Path
    application_id: str
    entities: dict[str, list[int]] = field(default_factory=dict)
    points: dict[str, dict[int, int]] = field(default_factory=dict)
    class_ids: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)

    @property
    def frames(self) -> list[int]:
        """Every frame index that has data."""
        return sorted({i for v in self.entities.values() for i in v})


def read_recording(path: Path | str, class_ids: bool = False) -> RecordingSummary:
    """Open a ``.rrd`` written by :func:`write_recording` and summarise it (see
    :class:`RecordingSummary`); ``class_ids`` also returns each point layer's ids per frame."""
    require("rerun", "viewer", "Reading a Rerun recording")
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    try:
        reader = RrdReader(path)
        stores = reader.recordings()
        store = reader.store()
    except (ValueError, OSError, RuntimeError) as exc:
        raise ValueError(f"{path}: not a readable Rerun recording ({exc})") from exc
    app = stores[0].application_id if stores else ""
    out = RecordingSummary(path, app)
    for chunk in store.stream():
        ent = chunk.entity_path.lstrip("/")
        if ent.startswith("__"):
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        frames = batch.column("frame").to_pylist() if "frame" in names else []
        out.entities.setdefault(ent, []).extend(int(v) for v in frames)
        if "Points3D:positions" in names and frames:
            pos = batch.column("Points3D:positions").to_pylist()
            counts = out.points.setdefault(ent, {})
            for fr, p in zip(frames, pos, strict=True):
                counts[int(fr)] = len(p or [])
            if class_ids and "Points3D:class_ids" in names:
                ids = batch.column("Points3D:class_ids").to_pylist()
                store_ids = out.class_ids.setdefault(ent, {})
                for fr, c in zip(frames, ids, strict=True):
                    store_ids[int(fr)] = np.asarray(c or [], dtype=np.int64)
    for v in out.entities.values():
        v.sort()
    return out
