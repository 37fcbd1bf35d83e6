"""Write a sequence as a plain folder of scans (what the custom reader reads, and what a user's
own recording looks like).

``root/<name>/``:

* ``NNNNNN.bin``  float32 (N, 4): x, y, z [m, sensor frame], intensity; every scan of the sequence.
* ``poses.txt``  one row-major 3x4 sensor -> world pose per scan (the LiDAR frame itself, no
  camera calibration: the custom reader's convention). Omitted with ``poses=False``; then the true
  poses go to ``poses_gt.txt`` instead (the reader never reads it), so the folder can be given to
  ``topmos poses`` and the estimate scored against the truth.
* ``times.txt``  seconds since the first scan, one per line.

No labels: the custom layout is for inference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from topmos.data.scan import Sequence
from topmos.io import atomic_write

#: file holding the true poses when ``poses.txt`` is omitted
GROUND_TRUTH_POSES = "poses_gt.txt"


def kitti_pose_lines(poses: np.ndarray) -> str:
    """(S, 4, 4) poses -> text, one line of 12 numbers (row-major 3x4) per pose."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (S, 4, 4), got {p.shape}")
    return "".join(" ".join(f"{v:.12e}" for v in T[:3, :].ravel()) + "\n" for T in p)


def write_poses_file(path: Path | str, poses: np.ndarray) -> Path:
    """Write ``poses`` (S, 4, 4) in the KITTI text format, atomically; returns the path."""
    path = Path(path)
    atomic_write(path, kitti_pose_lines(poses).encode())
    return path


def write_custom_sequence(
    sequence: Sequence, root: Path | str, name: str | None = None, poses: bool = True
) -> Path:
    """Write every scan of ``sequence`` to ``root/<name>`` (default: the sequence's name).

    poses: write ``poses.txt``; False writes the true poses to ``poses_gt.txt`` instead.
    Files are written atomically; rerunning overwrites the folder's files and removes what would
    no longer match (scans past the new length, ``poses.txt`` when ``poses=False``). Returns the
    folder.
    """
    out = Path(root) / (name or sequence.name)
    out.mkdir(parents=True, exist_ok=True)
    all_poses, times = [], []
    for i in range(len(sequence)):
        scan = sequence.load(i)
        cloud = np.empty((len(scan), 4), np.float32)
        cloud[:, :3] = scan.points
        cloud[:, 3] = scan.intensity
        atomic_write(out / f"{i:06d}.bin", cloud.tobytes())
        all_poses.append(scan.pose)
        times.append(scan.timestamp)
    for old in out.glob("*.bin"):  # scans of an earlier, longer run would join this sequence
        if old.stem.isdigit() and int(old.stem) >= len(sequence):
            old.unlink()
    t = np.asarray(times, dtype=np.float64)
    atomic_write(out / "times.txt", "".join(f"{v:.9e}\n" for v in t - t[0]).encode())
    if poses:
        write_poses_file(out / "poses.txt", np.stack(all_poses))
        (out / GROUND_TRUTH_POSES).unlink(missing_ok=True)
    else:
        write_poses_file(out / GROUND_TRUTH_POSES, np.stack(all_poses))
        (out / "poses.txt").unlink(missing_ok=True)
    return out
