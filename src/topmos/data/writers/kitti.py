"""Write a sequence in the SemanticKITTI layout (what the KITTI reader, LiDAR-MOS, 4DMOS read).

``root/sequences/XX/``:

* ``velodyne/NNNNNN.bin``  float32 (N, 4): x, y, z [m, sensor frame], remission.
* ``labels/NNNNNN.label``  uint32 (N,): SemanticKITTI id (low 16 bits) | instance << 16. Moving
  points (mos == 1) get the moving id of their class (252 car, 253 cyclist, 254 person, 258 truck;
  251 "moving" for classes without one), static points the static id, points with an unknown MOS
  state (mos == -1, e.g. hesitating agents) 0 = unlabeled, which every MOS evaluator ignores.
  Classes SemanticKITTI lacks (the ego body) are 0 = unlabeled whatever their state.
* ``poses.txt``  one row-major 3x4 ``T_world<-cam0`` per scan: ``Tr @ T_world<-lidar @ inv(Tr)``,
  so the standard conversion ``inv(Tr) @ P @ Tr`` gives back the LiDAR poses exactly.
* ``calib.txt``  ``P0..P3`` and ``Tr`` (LiDAR -> cam0) of KITTI odometry sequences 00-02.
* ``times.txt``  seconds since the first scan.

A sequence whose ``keyframe_every`` attribute is > 1 (the nuScenes preset: 20 Hz sweeps, 2 Hz
keyframes) contributes only its keyframes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from topmos.data.classes import KITTI_ID, KITTI_MOVING_ID, MOS_MOVING, MOS_UNKNOWN, Cls
from topmos.data.scan import Scan, Sequence
from topmos.io import atomic_write

#: Camera projections of KITTI odometry sequences 00-02 (public calibration values).
KITTI_P = {
    "P0": [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [
        718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0,
        0.003779761,
    ],
    "P3": [
        718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0,
        0.004915215,
    ],
}  # fmt: skip
#: LiDAR -> cam0 of KITTI odometry sequences 00-02 (row-major 3x4).
KITTI_TR_RAW = [
    4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
    -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
    9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01,
]  # fmt: skip

#: generic moving id for classes without their own SemanticKITTI moving id
KITTI_GENERIC_MOVING = 251


def kitti_tr() -> np.ndarray:
    """(4, 4) LiDAR -> cam0, the KITTI values with the rotation made exactly orthonormal.

    The published matrix is orthonormal only to ~1e-6; snapping it keeps the camera poses rigid.
    """
    T = np.eye(4)
    T[:3, :] = np.asarray(KITTI_TR_RAW).reshape(3, 4)
    u, _, vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = u @ vt
    return T


def kitti_label_ids(scan: Scan) -> np.ndarray:
    """(N,) uint32 SemanticKITTI labels of a scan: semantic id | instance << 16."""
    n = len(scan)
    sem_cls = scan.semantic if scan.semantic is not None else np.zeros(n, np.int16)
    lut_static = np.zeros(max(int(c) for c in Cls) + 1, np.uint32)
    lut_moving = np.full_like(lut_static, KITTI_GENERIC_MOVING)
    for c, k in KITTI_ID.items():
        lut_static[int(c)] = k
    for c, k in KITTI_MOVING_ID.items():
        lut_moving[int(c)] = k
    lut_moving[lut_static == 0] = 0  # no KITTI class (e.g. ego body): unlabeled whatever its state
    sem = lut_static[sem_cls]
    if scan.mos is not None:
        moving = scan.mos == MOS_MOVING
        sem = np.where(moving, lut_moving[sem_cls], sem)
        sem = np.where(scan.mos == MOS_UNKNOWN, 0, sem)
    inst = np.zeros(n, np.uint32) if scan.instance is None else scan.instance.astype(np.int64)
    if n and (np.min(inst) < 0 or np.max(inst) > 0xFFFF):
        raise ValueError(f"{scan.name}: instance ids must lie in 0..65535 for the KITTI layout")
    return (sem.astype(np.uint32) | (np.asarray(inst, np.uint32) << np.uint32(16))).astype(
        np.uint32
    )


def _row(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, np.float64).ravel())


def keyframe_sweeps(sequence: Sequence) -> list[int]:
    """Scan indices of the keyframe sweeps of a sequence (every scan unless ``keyframe_every``
    > 1): the scans the KITTI layout stores."""
    every = int(getattr(sequence, "keyframe_every", 1) or 1)
    return list(range(0, len(sequence), every))


def write_kitti_sequence(sequence: Sequence, root: Path, seq_id: int) -> Path:
    """Write ``sequence`` as ``root/sequences/{seq_id:02d}``; returns that folder.

    Point files are written atomically (temp + rename); re-running overwrites the sequence.
    """
    root = Path(root)
    out = root / "sequences" / f"{seq_id:02d}"
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    Tr = kitti_tr()
    Tr_inv = np.linalg.inv(Tr)
    poses, times = [], []
    t0 = None
    for j, i in enumerate(keyframe_sweeps(sequence)):
        scan = sequence.load(i)
        cloud = np.empty((len(scan), 4), np.float32)
        cloud[:, :3] = scan.points
        cloud[:, 3] = scan.intensity
        atomic_write(out / "velodyne" / f"{j:06d}.bin", cloud.tobytes())
        atomic_write(out / "labels" / f"{j:06d}.label", kitti_label_ids(scan).tobytes())
        poses.append(_row((Tr @ scan.pose @ Tr_inv)[:3, :]))
        t0 = scan.timestamp if t0 is None else t0
        times.append(f"{scan.timestamp - t0:.9e}")
    atomic_write(out / "poses.txt", "\n".join(poses) + "\n")
    atomic_write(out / "times.txt", "\n".join(times) + "\n")
    calib = [f"{k}: " + _row(v) for k, v in KITTI_P.items()] + ["Tr: " + _row(Tr[:3, :])]
    atomic_write(out / "calib.txt", "\n".join(calib) + "\n")
    return out
