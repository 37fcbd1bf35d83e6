"""The core data model: a LiDAR scan, its object boxes, and a sequence of scans.

Frames
------
* ``Scan.points`` are in the scan's own **sensor frame** (x, y, z in metres, sensor at the origin).
* ``Scan.pose`` is the 4x4 rigid transform **sensor -> world**: ``p_world = pose @ [p_sensor, 1]``.
* ``Boxes`` of a scan are in that scan's sensor frame too (centre, yaw about the sensor's z axis,
  velocity in m/s).

Every reader (SemanticKITTI, nuScenes, custom folders) and the simulator yields these objects, so
nothing downstream knows where data came from.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from topmos.config.window import Box
from topmos.data.classes import MOS_MOVING, MOS_STATIC, MOS_UNKNOWN


@dataclass
class Boxes:
    """M oriented 3D boxes of one scan, in that scan's sensor frame (struct of arrays).

    center: (M, 3) float64, box centre.
    size: (M, 3) float64, length (along heading), width, height.
    yaw: (M,) float64, heading about +z (rad), 0 = along +x.
    velocity: (M, 3) float64, m/s (NaN where unknown).
    cls: (M,) int16, internal class (:class:`topmos.data.classes.Cls`).
    instance: (M,) int32, instance id, unique within a sequence (> 0).
    moving: (M,) int8, MOS state: 0 static, 1 moving, -1 unknown.
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    cls: np.ndarray
    instance: np.ndarray
    moving: np.ndarray

    def __post_init__(self) -> None:
        m = len(self.center)
        for name in ("size", "yaw", "velocity", "cls", "instance", "moving"):
            if len(getattr(self, name)) != m:
                raise ValueError(f"Boxes.{name} has {len(getattr(self, name))} rows, expected {m}")

    def __len__(self) -> int:
        return len(self.center)

    @staticmethod
    def empty() -> Boxes:
        return Boxes(
            center=np.zeros((0, 3)),
            size=np.zeros((0, 3)),
            yaw=np.zeros(0),
            velocity=np.zeros((0, 3)),
            cls=np.zeros(0, np.int16),
            instance=np.zeros(0, np.int32),
            moving=np.zeros(0, np.int8),
        )

    def select(self, mask: np.ndarray) -> Boxes:
        return Boxes(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    @property
    def speed(self) -> np.ndarray:
        """(M,) horizontal speed in m/s (NaN where the velocity is unknown)."""
        return np.linalg.norm(self.velocity[:, :2], axis=1)

    def corners_bev(self) -> np.ndarray:
        """(M, 4, 2) BEV corners, counter-clockwise."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        half = self.size[:, :2] / 2.0
        local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
        xy = local[None] * half[:, None, :]  # (M,4,2)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (M,2,2)
        return np.einsum("mij,mkj->mki", rot, xy) + self.center[:, None, :2]

    def points_inside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) int index of the first box containing each point (-1: none).

        points: (N, 3) in the same frame as the boxes. ``margin`` enlarges each box (m).
        """
        out = np.full(len(points), -1, dtype=np.int64)
        for k in range(len(self)):
            d = points - self.center[k]
            c, s = np.cos(-self.yaw[k]), np.sin(-self.yaw[k])
            lx = c * d[:, 0] - s * d[:, 1]
            ly = s * d[:, 0] + c * d[:, 1]
            half = self.size[k] / 2.0 + margin
            inside = (
                (np.abs(lx) <= half[0]) & (np.abs(ly) <= half[1]) & (np.abs(d[:, 2]) <= half[2])
            )
            out[inside & (out < 0)] = k
        return out

    def transformed(self, T: np.ndarray) -> Boxes:
        """Boxes expressed in another frame; ``T`` (4,4) maps the current frame to the new one."""
        R = T[:3, :3]
        center = self.center @ R.T + T[:3, 3]
        dyaw = np.arctan2(R[1, 0], R[0, 0])
        return Boxes(
            center=center,
            size=self.size.copy(),
            yaw=self.yaw + dyaw,
            velocity=self.velocity @ R.T,
            cls=self.cls.copy(),
            instance=self.instance.copy(),
            moving=self.moving.copy(),
        )


@dataclass
class Scan:
    """One LiDAR scan.

    points: (N, 3) float32, sensor frame.
    intensity: (N,) float32 (remission in [0, 1] for KITTI, 0..255 for nuScenes).
    timestamp: seconds (float).
    pose: (4, 4) float64, sensor -> world.
    semantic: (N,) int16 internal class (:class:`~topmos.data.classes.Cls`), optional.
    instance: (N,) int32 instance id (0 = none), optional.
    mos: (N,) int8 MOS label: 0 static, 1 moving, -1 unknown/ignored, optional.
    ego_mask: (N,) bool, True for returns from the ego vehicle's own body, optional.
    boxes: object boxes in the sensor frame, optional.
    name: an identifier for messages (file path or token).
    """

    points: np.ndarray
    intensity: np.ndarray
    timestamp: float
    pose: np.ndarray
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None
    mos: np.ndarray | None = None
    ego_mask: np.ndarray | None = None
    boxes: Boxes | None = None
    name: str = ""
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(
                f"{self.name or 'scan'}: points must be (N, 3), got {self.points.shape}"
            )
        n = len(self.points)
        self.intensity = np.asarray(self.intensity, dtype=np.float32)
        self.pose = np.asarray(self.pose, dtype=np.float64)
        if self.pose.shape != (4, 4):
            raise ValueError(f"{self.name or 'scan'}: pose must be 4x4, got {self.pose.shape}")
        for attr in ("intensity", "semantic", "instance", "mos", "ego_mask"):
            v = getattr(self, attr)
            if v is not None and len(v) != n:
                raise ValueError(
                    f"{self.name or 'scan'}: {attr} has {len(v)} entries but the scan has {n} points"
                )

    def __len__(self) -> int:
        return len(self.points)

    @property
    def origin(self) -> np.ndarray:
        """(3,) sensor position in the world frame."""
        return self.pose[:3, 3].copy()

    def points_world(self) -> np.ndarray:
        """(N, 3) float64 points in the world frame."""
        return self.points.astype(np.float64) @ self.pose[:3, :3].T + self.pose[:3, 3]

    def select(self, mask: np.ndarray) -> Scan:
        """A new scan with only the points where ``mask`` (N,) is True (boxes kept)."""

        def pick(v: np.ndarray | None) -> np.ndarray | None:
            return None if v is None else v[mask]

        return Scan(
            points=self.points[mask],
            intensity=self.intensity[mask],
            timestamp=self.timestamp,
            pose=self.pose,
            semantic=pick(self.semantic),
            instance=pick(self.instance),
            mos=pick(self.mos),
            ego_mask=pick(self.ego_mask),
            boxes=self.boxes,
            name=self.name,
            extras={k: v[mask] for k, v in self.extras.items()},
        )

    def mos_counts(self) -> dict[str, int]:
        if self.mos is None:
            return {}
        return {
            "static": int((self.mos == MOS_STATIC).sum()),
            "moving": int((self.mos == MOS_MOVING).sum()),
            "unknown": int((self.mos == MOS_UNKNOWN).sum()),
        }


class Sequence(ABC):
    """An ordered, randomly accessible sequence of scans (one KITTI sequence, one nuScenes scene).

    Subclasses implement ``__len__`` and ``load(i)``. ``beam_divergence`` (rad) is the sensor's,
    needed by the TOP pre-processing. ``label_space`` names the semantic label space the scans'
    ``extras`` carry (:mod:`topmos.data.label_spaces`; None: no semantic labels); ``ego_box`` the
    dataset's ego-vehicle box in the sensor frame (what a window's ``ego_box: auto`` stands for;
    None: the dataset has none).
    """

    name: str = ""
    beam_divergence: float = 0.003
    label_space: str | None = None
    ego_box: Box | None = None

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def load(self, index: int) -> Scan:
        """Load scan ``index`` (0-based) from disk or memory."""

    def __getitem__(self, index: int) -> Scan:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"sequence {self.name!r}: scan {index} out of range (0..{n - 1})")
        return self.load(index)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self.load(i)

    def timestamps(self) -> np.ndarray:
        """(S,) timestamps in seconds; subclasses may override to avoid loading points."""
        return np.array([self.load(i).timestamp for i in range(len(self))])

    def poses(self) -> np.ndarray:
        """(S, 4, 4) sensor -> world poses; subclasses may override to avoid loading points."""
        return np.stack([self.load(i).pose for i in range(len(self))])


class InMemorySequence(Sequence):
    """A sequence held in memory (simulator output, tests)."""

    def __init__(self, scans: list[Scan], name: str = "", beam_divergence: float = 0.003):
        self.scans = scans
        self.name = name
        self.beam_divergence = beam_divergence

    def __len__(self) -> int:
        return len(self.scans)

    def load(self, index: int) -> Scan:
        return self.scans[index]
