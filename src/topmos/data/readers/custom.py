"""Custom scan folders (for inference on your own data).

A folder of scans, one file per scan, sorted by file name: ``.bin`` (KITTI float32 x, y, z,
intensity), ``.pcd`` (ASCII or binary; fields x, y, z and optionally intensity), ``.ply`` (ASCII or
binary_little_endian; vertex x, y, z and optionally intensity) or ``.npy`` ((N, 3) or (N, 4)).
The root is either such a folder (one sequence) or a folder of such folders (one sequence each).

Poses (sensor -> world, KITTI style: 12 numbers = row-major 3x4 per line, one line per scan) come
from ``poses.txt`` next to the scans or from the ``poses`` option (a file, or a folder holding
``<sequence>.txt``). They are required: the 4D input stacks past scans in the current frame.
``topmos poses FOLDER`` estimates them with KISS-ICP (:mod:`topmos.data.odometry`).
Timestamps come from ``times.txt`` (seconds, one per line) if present, else ``scan_period``.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config.window import EGO_BOXES, Box
from topmos.data.readers import Dataset, DatasetError, check_not_empty, finite_mask
from topmos.data.readers.kitti import parse_kitti_poses, read_kitti_bin
from topmos.data.scan import Scan, Sequence

SCAN_SUFFIXES = (".bin", ".pcd", ".ply", ".npy")
_INTENSITY_NAMES = ("intensity", "remission", "reflectance", "i")


def scan_files(folder: Path) -> list[Path]:
    """The scan files directly in ``folder``, in natural file-name order (the scan order)."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES]
    # natural sort: scan_2 before scan_10
    return sorted(
        files, key=lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]
    )


def find_scan_folders(root: Path) -> list[Path]:
    """The folder itself if it holds scans, else its sub-folders that hold scans (sorted)."""
    root = Path(root)
    if not root.is_dir():
        return []
    if scan_files(root):
        return [root]
    return sorted(p for p in root.iterdir() if p.is_dir() and scan_files(p))


# --- point file parsers ---------------------------------------------------------------------------
def read_pcd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N,) float32 intensity (zeros if absent) of a ``.pcd`` file."""
    path = Path(path)
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DatasetError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        n = (
            int(header["POINTS"][0])
            if "POINTS" in header
            else int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        )
    except (KeyError, ValueError, IndexError) as exc:
        raise DatasetError(f"{path}: malformed PCD header ({exc})") from exc
    if "x" not in fields or "y" not in fields or "z" not in fields:
        raise DatasetError(f"{path}: PCD has no x, y, z fields (fields: {' '.join(fields)})")
    kind = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype(
        [
            (f"{name}_{j}" if c > 1 else name, f"<{kind[t.upper()]}{s}")
            for name, s, t, c in zip(fields, sizes, types, counts, strict=True)
            for j in range(c)
        ]
    )
    mode = header["DATA"][0].lower()
    if mode == "ascii":
        text = raw[pos:].decode("ascii", errors="replace").split()
        width = sum(counts)
        if len(text) < n * width:
            raise DatasetError(f"{path}: ASCII PCD holds {len(text) // width} of {n} points")
        table = np.asarray(text[: n * width], dtype=np.float64).reshape(n, width)
        cols = {name: table[:, k] for k, name in enumerate(dtype.names)}
    elif mode == "binary":
        need = n * dtype.itemsize
        if len(raw) - pos < need:
            raise DatasetError(
                f"{path}: binary PCD truncated: {len(raw) - pos} data bytes, expected {need}"
            )
        arr = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
        cols = {name: arr[name].astype(np.float64) for name in dtype.names}
    else:
        raise DatasetError(
            f"{path}: PCD DATA {mode!r} not supported (use ascii or binary; e.g. re-save with "
            "open3d or pcl_convert_pcd_ascii_binary)"
        )
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    inten = next((cols[k] for k in _INTENSITY_NAMES if k in cols), np.zeros(n))
    return pts.astype(np.float32), inten.astype(np.float32)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N,) float32 intensity of a ``.ply`` (vertex element)."""
    path = Path(path)
    raw = path.read_bytes()
    if not raw.startswith(b"ply"):
        raise DatasetError(f"{path}: not a PLY file (no 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise DatasetError(f"{path}: PLY header has no end_header")
    body = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append((tok[-1], "list"))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise DatasetError(f"{path}: unknown PLY property type {tok[1]!r}")
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("ascii", "binary_little_endian"):
        raise DatasetError(
            f"{path}: PLY format {fmt!r} not supported (ascii or binary_little_endian)"
        )
    if not elements or elements[0][0] != "vertex":
        raise DatasetError(f"{path}: PLY must start with the vertex element")
    _, n, props = elements[0]
    if any(t == "list" for _, t in props):
        raise DatasetError(f"{path}: list properties in the PLY vertex element are not supported")
    names = [p for p, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise DatasetError(f"{path}: PLY vertex has no x, y, z (properties: {' '.join(names)})")
    if fmt == "ascii":
        rows = raw[body:].decode("ascii", errors="replace").splitlines()
        rows = [r for r in rows if r.strip()][:n]
        if len(rows) < n:
            raise DatasetError(f"{path}: ASCII PLY holds {len(rows)} of {n} vertices")
        table = np.asarray(" ".join(rows).split(), dtype=np.float64).reshape(n, len(props))
        cols = {name: table[:, k] for k, name in enumerate(names)}
    else:
        dtype = np.dtype([(p, "<" + t) for p, t in props])
        if len(raw) - body < n * dtype.itemsize:
            raise DatasetError(
                f"{path}: binary PLY truncated: {len(raw) - body} bytes for {n} vertices "
                f"of {dtype.itemsize} bytes"
            )
        arr = np.frombuffer(raw, dtype=dtype, count=n, offset=body)
        cols = {name: arr[name].astype(np.float64) for name in names}
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    inten = next((cols[k] for k in _INTENSITY_NAMES if k in cols), np.zeros(n))
    return pts.astype(np.float32), inten.astype(np.float32)


def read_npy(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N,) intensity of an ``.npy`` holding (N, 3) or (N, 4)."""
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise DatasetError(f"{path}: .npy scans must be (N, 3) or (N, 4), got {arr.shape}")
    inten = arr[:, 3] if arr.shape[1] == 4 else np.zeros(len(arr))
    return arr[:, :3].astype(np.float32), inten.astype(np.float32)


def read_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float32 and intensity (N,) of any supported scan file (finite rows only)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        cloud = read_kitti_bin(path)
        return cloud[:, :3], cloud[:, 3]
    reader = {".pcd": read_pcd, ".ply": read_ply, ".npy": read_npy}.get(suffix)
    if reader is None:
        raise DatasetError(f"{path}: unsupported scan format (use {', '.join(SCAN_SUFFIXES)})")
    pts, inten = reader(path)
    ok = finite_mask(pts, path)
    if ok is not None:
        pts, inten = pts[ok], inten[ok]
    check_not_empty(len(pts), path)
    return pts, inten


def _missing_poses_error(folder: Path, n: int) -> DatasetError:
    have = importlib.util.find_spec("kiss_icp") is not None
    how = (
        f"estimate them with KISS-ICP: `topmos poses {folder}` (or `topmos predict CKPT {folder} "
        "--poses kiss-icp`)"
    )
    if not have:
        how += ", after `pip install 'topmos[odometry]'`"
    return DatasetError(
        f"{folder}: no poses for its {n} scans. topmos needs one sensor->world pose per scan "
        f"(KITTI style, 12 numbers per line) in {folder / 'poses.txt'} or via the `poses` option; "
        + how
    )


class CustomSequence(Sequence):
    """A folder of scan files with their poses (see module doc)."""

    def __init__(
        self,
        folder: Path,
        poses_file: Path | None = None,
        beam_divergence: float = 0.003,
        scan_period: float = 0.1,
    ):
        self.folder = Path(folder)
        self.name = self.folder.name
        self.beam_divergence = float(beam_divergence)
        self.files = scan_files(self.folder)
        if not self.files:
            raise DatasetError(f"{self.folder}: no scan files ({', '.join(SCAN_SUFFIXES)})")
        poses_file = Path(poses_file) if poses_file is not None else self.folder / "poses.txt"
        if not poses_file.is_file():
            raise _missing_poses_error(self.folder, len(self.files))
        self._poses = parse_kitti_poses(poses_file)
        if len(self._poses) != len(self.files):
            raise DatasetError(
                f"{poses_file}: {len(self._poses)} poses but {len(self.files)} scans in {self.folder}"
            )
        times = self.folder / "times.txt"
        if times.is_file():
            try:
                t = np.array([float(v) for v in times.read_text().split()])
            except ValueError as exc:
                raise DatasetError(f"{times}: times are not numeric") from exc
            if len(t) != len(self.files):
                raise DatasetError(f"{times}: {len(t)} times but {len(self.files)} scans")
            self._times = t
        else:
            self._times = np.arange(len(self.files)) * float(scan_period)

    def __len__(self) -> int:
        return len(self.files)

    def poses(self) -> np.ndarray:
        return self._poses.copy()

    def timestamps(self) -> np.ndarray:
        return self._times.copy()

    def load(self, index: int) -> Scan:
        path = self.files[index]
        pts, inten = read_points(path)
        return Scan(
            points=pts,
            intensity=inten,
            timestamp=float(self._times[index]),
            pose=self._poses[index],
            name=str(path),
        )


class CustomDataset(Dataset):
    """Scan folders without labels. Options: ``poses`` (file or folder of ``<name>.txt``),
    ``beam_divergence`` (rad, default 0.003), ``scan_period`` (s, default 0.1), ``ego_box``
    (the ego-vehicle box in the sensor frame that a window's ``ego_box: auto`` stands for: a
    box ``[[xmin, xmax], [ymin, ymax], [zmin, zmax]]`` or a dataset name of
    :data:`~topmos.config.window.EGO_BOXES`; default none)."""

    kind = "custom"

    def __init__(
        self,
        root: Path | str,
        poses: Path | str | None = None,
        beam_divergence: float = 0.003,
        scan_period: float = 0.1,
        ego_box: Any = None,
    ):
        super().__init__(root)
        self.ego_box = _ego_box_option(ego_box, self.root)
        self.folders = find_scan_folders(self.root)
        if not self.folders:
            raise DatasetError(
                f"{self.root}: no scan files ({', '.join(SCAN_SUFFIXES)}) here or in sub-folders"
            )
        self.poses_option = Path(poses) if poses is not None else None
        self.beam_divergence = beam_divergence
        self.scan_period = scan_period
        self._by_name = {f.name: f for f in self.folders}
        # fail early (and clearly) on missing poses
        for name in self._by_name:
            self.sequence(name)

    def _poses_file(self, folder: Path) -> Path | None:
        p = self.poses_option
        if p is None:
            return None
        if p.is_dir():
            return p / f"{folder.name}.txt"
        if len(self.folders) > 1:
            raise DatasetError(
                f"{p}: one poses file given for {len(self.folders)} sequences; pass a folder "
                "holding <sequence>.txt"
            )
        return p

    def sequence_names(self) -> list[str]:
        return list(self._by_name)

    def split_names(self) -> list[str]:
        return ["all"]

    def split_sequence_names(self, split: str) -> list[str]:
        return self.sequence_names()

    def sequence(self, name: str) -> CustomSequence:
        if name not in self._by_name:
            raise self._unknown_sequence(name)
        folder = self._by_name[name]
        seq = CustomSequence(
            folder, self._poses_file(folder), self.beam_divergence, self.scan_period
        )
        seq.ego_box = self.ego_box
        return seq


def _ego_box_option(value: Any, root: Path) -> Box | None:
    """The ``ego_box`` reader option as a Box (None: no ego box)."""
    if value is None or isinstance(value, Box):
        return value
    if isinstance(value, str) and value in EGO_BOXES:
        return EGO_BOXES[value]
    try:
        return Box.model_validate(value)
    except ValueError as exc:
        raise DatasetError(
            f"{root}: ego_box option {value!r}: give [[xmin, xmax], [ymin, ymax], [zmin, zmax]] "
            f"(m) or one of {', '.join(EGO_BOXES)}"
        ) from exc
