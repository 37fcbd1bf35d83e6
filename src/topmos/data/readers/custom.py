"""Custom scan folders (for inference on your own data).

A folder of scans, one file per scan, sorted by file name: ``.bin`` (float32 x, y, z, intensity
and, in nuScenes' layout, ring), ``.pcd`` (ASCII or binary; fields x, y, z and optionally
intensity), ``.ply`` (ASCII or binary_little_endian; vertex x, y, z and optionally intensity) or
``.npy`` ((N, 3) or (N, 4)). The ``.bin`` layout (:func:`bin_layout`): the ``point_layout``
option, else nuScenes' 5 float32 for ``.pcd.bin`` names, else the file sizes decide (16 bytes
per point: KITTI's 4 float32, 20: nuScenes' 5); sizes that fit both are an error naming the
options, never a guess. A binary ``.pcd`` may carry zero padding after its payload, as real
writers leave it (PCL reads ``POINTS`` points and ignores the rest).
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
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config.window import EGO_BOXES, Box
from topmos.data.readers import Dataset, DatasetError, check_not_empty, finite_mask
from topmos.data.readers.kitti import (
    check_scan_file,
    parse_kitti_poses,
    parse_times,
    read_kitti_bin,
)
from topmos.data.scan import Scan, Sequence
from topmos.errors import one_line
from topmos.geometry.trajectory import vertical_motion_share

SCAN_SUFFIXES = (".bin", ".pcd", ".ply", ".npy")
_INTENSITY_NAMES = ("intensity", "remission", "reflectance", "i")


def _natural(p: Path) -> list[int | str]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def scan_files(folder: Path) -> list[Path]:
    """The scan files directly in ``folder``, in natural file-name order (the scan order)."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES]
    return sorted(files, key=_natural)  # natural sort: scan_2 before scan_10


def _scan_like_folders(folder: Path) -> list[Path]:
    """Sub-folders of ``folder`` named like scan files (``000001.bin/``): refused, they would be
    silently skipped (a scan missing from the sequence)."""
    return sorted(
        (p for p in folder.iterdir() if p.is_dir() and p.suffix.lower() in SCAN_SUFFIXES),
        key=_natural,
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
# Each parser checks the header against the payload it describes: a count that disagrees with the
# data, an unknown type or size, a missing name is a DatasetError naming the file; never a
# silently shorter scan or a KeyError / IndexError.

#: the largest COUNT of one PCD field accepted (descriptors such as VFH have a few hundred)
MAX_PCD_COUNT = 4096
#: PCD TYPE letter -> numpy kind, and the SIZE values each allows
_PCD_TYPES = {"F": ("f", (4, 8)), "I": ("i", (1, 2, 4, 8)), "U": ("u", (1, 2, 4, 8))}


def _pcd_ints(path: Path, header: dict[str, list[str]], key: str) -> list[int]:
    try:
        vals = [int(v) for v in header[key]]
    except ValueError:
        raise DatasetError(
            f"{path}: PCD {key} must be integers, got {' '.join(header[key])}"
        ) from None
    if not vals or any(v < 0 for v in vals):
        raise DatasetError(f"{path}: PCD {key} must be non-negative integers, got {header[key]}")
    return vals


def _pcd_count(path: Path, header: dict[str, list[str]]) -> int:
    """The number of points: POINTS and WIDTH * HEIGHT, which must agree when both are given."""
    wh = None
    if "WIDTH" in header:
        width = _pcd_ints(path, header, "WIDTH")[0]
        height = _pcd_ints(path, header, "HEIGHT")[0] if "HEIGHT" in header else 1
        wh = width * height
    if "POINTS" in header:
        n = _pcd_ints(path, header, "POINTS")[0]
        if wh is not None and wh != n:
            raise DatasetError(
                f"{path}: PCD header disagrees with itself: POINTS {n} but WIDTH * HEIGHT = {wh}"
            )
        return n
    if wh is None:
        raise DatasetError(f"{path}: PCD header has neither POINTS nor WIDTH")
    return wh


def read_pcd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N,) float32 intensity (zeros if absent) of a ``.pcd`` file."""
    path = Path(path)
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DatasetError(f"{path}: PCD header has no DATA line (not a PCD file or truncated)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE"):
        if not header.get(key):
            raise DatasetError(f"{path}: PCD header has no {key} line")
    fields = header["FIELDS"]
    sizes = _pcd_ints(path, header, "SIZE")
    types = [t.upper() for t in header["TYPE"]]
    counts = _pcd_ints(path, header, "COUNT") if "COUNT" in header else [1] * len(fields)
    lengths = {"FIELDS": len(fields), "SIZE": len(sizes), "TYPE": len(types), "COUNT": len(counts)}
    if len(set(lengths.values())) != 1:
        shown = ", ".join(f"{k} {v}" for k, v in lengths.items())
        raise DatasetError(f"{path}: PCD header lines have different lengths ({shown} entries)")
    if len(set(fields)) != len(fields):
        raise DatasetError(f"{path}: PCD FIELDS repeats a name ({' '.join(fields)})")
    for name, size, t, c in zip(fields, sizes, types, counts, strict=True):
        if t not in _PCD_TYPES:
            raise DatasetError(f"{path}: PCD field {name!r} has unknown TYPE {t!r} (F, I or U)")
        if size not in _PCD_TYPES[t][1]:
            raise DatasetError(
                f"{path}: PCD field {name!r}: SIZE {size} is not valid for TYPE {t} "
                f"({', '.join(map(str, _PCD_TYPES[t][1]))})"
            )
        if not 1 <= c <= MAX_PCD_COUNT:
            raise DatasetError(
                f"{path}: PCD field {name!r} has COUNT {c} (expected 1..{MAX_PCD_COUNT})"
            )
    n = _pcd_count(path, header)
    if "x" not in fields or "y" not in fields or "z" not in fields:
        raise DatasetError(f"{path}: PCD has no x, y, z fields (fields: {' '.join(fields)})")
    dtype = np.dtype(
        [
            (f"{name}_{j}" if c > 1 else name, f"<{_PCD_TYPES[t][0]}{s}")
            for name, s, t, c in zip(fields, sizes, types, counts, strict=True)
            for j in range(c)
        ]
    )
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    if mode == "ascii":
        rows = [r for r in raw[pos:].decode("ascii", errors="replace").splitlines() if r.strip()]
        width = sum(counts)
        if len(rows) != n:
            raise DatasetError(
                f"{path}: ASCII PCD holds {len(rows)} point lines but its header says {n} "
                "(POINTS / WIDTH * HEIGHT)"
            )
        tokens = " ".join(rows).split()
        if len(tokens) != n * width:
            raise DatasetError(
                f"{path}: ASCII PCD has {len(tokens)} values for {n} points of {width} values"
            )
        try:
            table = np.asarray(tokens, dtype=np.float64).reshape(n, width)
        except ValueError:
            raise DatasetError(f"{path}: ASCII PCD holds a value that is not a number") from None
        cols = {name: table[:, k] for k, name in enumerate(dtype.names)}
    elif mode == "binary":
        need, have = n * dtype.itemsize, len(raw) - pos
        if have < need:
            raise DatasetError(
                f"{path}: binary PCD truncated: {have} data bytes, POINTS {n} x {dtype.itemsize} "
                f"bytes = {need}"
            )
        # real writers pad the payload (PCL's reader reads POINTS x size bytes and ignores the
        # rest); zero padding is accepted, other trailing bytes mean the header undercounts
        if have > need and np.frombuffer(raw, np.uint8, offset=pos + need).any():
            raise DatasetError(
                f"{path}: binary PCD longer than its header says and the {have - need} bytes "
                f"after POINTS {n} x {dtype.itemsize} bytes are not zero padding (wrong POINTS "
                "or SIZE?)"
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


def _ply_header(
    path: Path, raw: bytes
) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]], int]:
    """(format, elements [(name, count, [(property, type or 'list')])], payload offset)."""
    if not raw.startswith(b"ply\n") and not raw.startswith(b"ply\r\n"):
        raise DatasetError(f"{path}: not a PLY file (no 'ply' magic line)")
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    pos = 0
    lineno = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DatasetError(f"{path}: PLY header has no end_header line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos, lineno = end + 1, lineno + 1
        tok = line.split()
        where = f"{path}: PLY header line {lineno}"
        if lineno == 1 or not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "end_header":
            break
        if tok[0] == "format":
            if len(tok) != 3:
                raise DatasetError(f"{where}: expected 'format <type> <version>'")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise DatasetError(f"{where}: expected 'element <name> <count>', got {line!r}")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise DatasetError(f"{where}: property before any element")
            if len(tok) >= 2 and tok[1] == "list":
                if len(tok) != 5:
                    raise DatasetError(f"{where}: expected 'property list <type> <type> <name>'")
                elements[-1][2].append((tok[4], "list"))
                continue
            if len(tok) != 3:
                raise DatasetError(f"{where}: expected 'property <type> <name>', got {line!r}")
            if tok[1] not in _PLY_TYPES:
                raise DatasetError(f"{where}: unknown PLY property type {tok[1]!r}")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        else:
            raise DatasetError(f"{where}: unknown header keyword {tok[0]!r}")
    return fmt or "", elements, pos


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N,) float32 intensity of a ``.ply`` (vertex element)."""
    path = Path(path)
    raw = path.read_bytes()
    fmt, elements, body = _ply_header(path, raw)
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
    if len(set(names)) != len(names):
        raise DatasetError(f"{path}: PLY vertex repeats a property name ({' '.join(names)})")
    if not {"x", "y", "z"} <= set(names):
        raise DatasetError(f"{path}: PLY vertex has no x, y, z (properties: {' '.join(names)})")
    only_vertices = len(elements) == 1
    if fmt == "ascii":
        rows = [r for r in raw[body:].decode("ascii", errors="replace").splitlines() if r.strip()]
        if len(rows) < n or (only_vertices and len(rows) != n):
            raise DatasetError(f"{path}: ASCII PLY holds {len(rows)} lines for {n} vertices")
        rows = rows[:n]
        try:
            table = np.asarray(" ".join(rows).split(), dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{path}: ASCII PLY holds a value that is not a number") from None
        if table.size != n * len(props) or any(len(r.split()) != len(props) for r in rows):
            raise DatasetError(f"{path}: ASCII PLY vertex lines must hold {len(props)} values each")
        table = table.reshape(n, len(props))
        cols = {name: table[:, k] for k, name in enumerate(names)}
    else:
        dtype = np.dtype([(p, "<" + t) for p, t in props])
        need, have = n * dtype.itemsize, len(raw) - body
        if have < need or (only_vertices and have != need):
            what = "truncated" if have < need else "longer than its header says"
            raise DatasetError(
                f"{path}: binary PLY {what}: {have} bytes for {n} vertices of {dtype.itemsize} "
                "bytes"
            )
        arr = np.frombuffer(raw, dtype=dtype, count=n, offset=body)
        cols = {name: arr[name].astype(np.float64) for name in names}
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    inten = next((cols[k] for k in _INTENSITY_NAMES if k in cols), np.zeros(n))
    return pts.astype(np.float32), inten.astype(np.float32)


def read_npy(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N,) intensity of an ``.npy`` holding a numeric (N, 3) or (N, 4)
    array. Loaded with ``allow_pickle=False``; the header is checked against the file size
    first, so a corrupt header never allocates what the file does not hold."""
    path = Path(path)
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            try:
                version = fmt.read_magic(f)
            except ValueError:
                raise DatasetError(
                    f"{path}: not a NumPy .npy file (no \\x93NUMPY header); save scans with "
                    "numpy.save"
                ) from None
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            try:
                shape, fortran, dtype = read(f)
            except Exception as exc:  # noqa: BLE001 - numpy parses the header with ast / tokenize
                raise DatasetError(
                    f"{path}: corrupt .npy header ({type(exc).__name__}: {one_line(exc)[:100]})"
                ) from None
            start = f.tell()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if dtype.hasobject:
        raise DatasetError(
            f"{path}: .npy holds Python objects (dtype {dtype}), not numbers; scans must be a "
            "float array (N, 3) or (N, 4)"
        )
    if dtype.names is not None or dtype.kind not in "fiu":
        raise DatasetError(
            f"{path}: .npy dtype {dtype} is not a plain number type; scans must be a float "
            "array (N, 3) or (N, 4)"
        )
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise DatasetError(f"{path}: .npy scans must be (N, 3) or (N, 4), got {shape}")
    need = int(np.prod(shape)) * dtype.itemsize
    have = path.stat().st_size - start
    if have != need:
        what = "truncated" if have < need else "longer than its header says"
        raise DatasetError(f"{path}: .npy {what}: {have} data bytes for shape {shape} ({need})")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DatasetError(f"{path}: unreadable .npy ({one_line(exc)[:120]})") from None
    inten = arr[:, 3] if arr.shape[1] == 4 else np.zeros(len(arr))
    return arr[:, :3].astype(np.float32), inten.astype(np.float32)


#: float32 values per point of a ``.bin`` scan, by point layout (reader option ``point_layout``)
BIN_LAYOUTS: dict[str, tuple[str, ...]] = {
    "kitti": ("x", "y", "z", "intensity"),
    "nuscenes": ("x", "y", "z", "intensity", "ring"),
}
#: the nuScenes sweep name: its layout is nuScenes' whatever the size says
NUSCENES_BIN_SUFFIX = ".pcd.bin"
POINT_LAYOUT_CHOICES = ("auto", *BIN_LAYOUTS)


def _layout_help() -> str:
    return ", ".join(
        f"point_layout={k} ({len(v)} float32: {' '.join(v)})" for k, v in BIN_LAYOUTS.items()
    )


def bin_layout(files: list[Path], layout: str = "auto", where: Path | None = None) -> str | None:
    """The point layout (a key of :data:`BIN_LAYOUTS`) of the ``.bin`` scans among ``files``
    (None: none is a ``.bin``), one for the whole folder (one recording, one sensor).

    ``layout`` other than ``auto`` is taken as given. ``auto``: ``.pcd.bin`` names (all of them)
    are nuScenes sweeps; otherwise the file sizes decide: the layout whose point size (16 or 20
    bytes) divides every size. Sizes that fit neither are a DatasetError naming the file. Sizes
    that fit both (all multiples of 80 bytes: one in five single scans, or scans of a fixed point
    count) are read as ``.bin``'s own format, KITTI's, unless the first file's fifth values, read
    as 5 floats, are all whole numbers 0..255 (nuScenes' ring column; a KITTI scan's fifth values
    are its coordinates and reflectances): then the content contradicts the name and it is a
    DatasetError naming the file and the options, not a guess either way.
    """
    bins = [Path(f) for f in files if Path(f).suffix.lower() == ".bin"]
    if not bins:
        return None
    if layout != "auto":
        if layout not in BIN_LAYOUTS:
            raise DatasetError(
                f"{where or bins[0].parent}: point_layout {layout!r}: use one of "
                f"{', '.join(POINT_LAYOUT_CHOICES)}"
            )
        return layout
    if all(f.name.lower().endswith(NUSCENES_BIN_SUFFIX) for f in bins):
        return "nuscenes"
    sizes = {f: f.stat().st_size if f.is_file() else 0 for f in bins}
    fits = [k for k, v in BIN_LAYOUTS.items() if all(s % (4 * len(v)) == 0 for s in sizes.values())]
    if len(fits) == 1:
        return fits[0]
    if not fits:
        sizes_of = [4 * len(v) for v in BIN_LAYOUTS.values()]
        # a file that fits no layout; else each layout is ruled out by a different file
        odd = next((f for f, n in sizes.items() if all(n % k for k in sizes_of)), bins[0])
        raise DatasetError(
            f"{odd}: file size {sizes[odd]} bytes fits no point layout (16 or 20 bytes per "
            f"point): truncated or not a scan; the layouts are {_layout_help()}"
        )
    first = next(f for f in bins if sizes[f] > 0) if any(sizes.values()) else bins[0]
    if not _looks_like_rings(first):
        return "kitti"
    what = f"{first}" if len(bins) == 1 else f"{where or first.parent}: all {len(bins)} .bin scans"
    raise DatasetError(
        f"{what}: the size ({sizes[first]} bytes{'' if len(bins) == 1 else ', ...'}) fits "
        "both point layouts and, read as 5 float32, every point's fifth value is a ring number "
        f"(as in nuScenes sweeps, usually named .pcd.bin); give the reader option {_layout_help()} "
        "(--option point_layout=..., topmos poses --point-layout ...)"
    )


def _looks_like_rings(path: Path) -> bool:
    """Whether every fifth float32 of ``path`` (the fifth value of a 5-float point) is a whole
    number in 0..255, as nuScenes' ring index (column 5 of its sweeps)."""
    try:
        flat = np.fromfile(path, dtype="<f4")
    except OSError:
        return False
    if len(flat) < 5 or len(flat) % 5:
        return False
    ring = flat[4::5]
    return bool(np.all((ring >= 0) & (ring <= 255) & (ring == np.round(ring))))


def read_bin(path: Path, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float32 and intensity (N,) of a ``.bin`` of the point ``layout`` (all rows;
    :func:`read_points` drops the non-finite ones)."""
    if layout == "kitti":
        cloud = read_kitti_bin(path)
        return cloud[:, :3], cloud[:, 3]
    cols = len(BIN_LAYOUTS[layout])
    size = path.stat().st_size
    if size % (4 * cols):
        raise DatasetError(
            f"{path}: file size {size} bytes is not a multiple of {4 * cols} ({cols} float32 per "
            f"point, point_layout={layout}): truncated or another layout ({_layout_help()})"
        )
    cloud = np.fromfile(path, dtype="<f4").reshape(-1, cols)
    return cloud[:, :3], cloud[:, 3]


def read_points(path: Path, layout: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float32 and intensity (N,) of any supported scan file (finite rows only).

    layout: the point layout of a ``.bin`` (:data:`BIN_LAYOUTS`; None: decided from this file's
    name and size by :func:`bin_layout`, an error when it cannot decide).
    """
    path = Path(path)
    check_scan_file(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        pts, inten = read_bin(path, layout or bin_layout([path]) or "kitti")
        ok = finite_mask(pts, path)
        if ok is not None:
            pts, inten = pts[ok], inten[ok]
        check_not_empty(len(pts), path)
        return pts, inten
    reader = {".pcd": read_pcd, ".ply": read_ply, ".npy": read_npy}.get(suffix)
    if reader is None:
        raise DatasetError(f"{path}: unsupported scan format (use {', '.join(SCAN_SUFFIXES)})")
    pts, inten = reader(path)
    ok = finite_mask(pts, path)
    if ok is not None:
        pts, inten = pts[ok], inten[ok]
    check_not_empty(len(pts), path)
    return pts, inten


#: warn when more than this share of a path of at least VERTICAL_MIN_PATH m goes along z
VERTICAL_SHARE, VERTICAL_MIN_PATH = 0.5, 2.0


def warn_vertical_motion(poses_file: Path, poses: np.ndarray) -> bool:
    """Warn (once per file) when the poses move mostly along z: camera-frame poses, e.g.
    SemanticKITTI's ``poses.txt`` copied beside its scans, where the LiDAR poses are
    ``inv(Tr) @ P @ Tr`` (``Tr`` from ``calib.txt``; docs/datasets.md). Returns whether it warned."""
    share, length = vertical_motion_share(poses)
    if length < VERTICAL_MIN_PATH or share <= VERTICAL_SHARE:
        return False
    warnings.warn(
        f"{poses_file}: {100 * share:.0f} % of the {length:.1f} m path goes along z (up): these "
        "look like camera-frame poses (SemanticKITTI's poses.txt is in the camera frame; the "
        "LiDAR poses are inv(Tr) @ P @ Tr with Tr from calib.txt, docs/datasets.md)",
        stacklevel=2,
    )
    return True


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
        point_layout: str = "auto",
    ):
        self.folder = Path(folder)
        self.name = self.folder.name
        self.beam_divergence = float(beam_divergence)
        self.files = scan_files(self.folder)
        if not self.files:
            raise DatasetError(f"{self.folder}: no scan files ({', '.join(SCAN_SUFFIXES)})")
        #: the point layout of the folder's .bin scans (None: it has none)
        self.point_layout = bin_layout(self.files, point_layout, self.folder)
        odd = _scan_like_folders(self.folder)
        if odd:
            raise DatasetError(
                f"{odd[0]}: a folder named like a scan file (it would be skipped: a scan missing "
                "from the sequence); rename or move it"
            )
        poses_file = Path(poses_file) if poses_file is not None else self.folder / "poses.txt"
        if not poses_file.exists():
            raise _missing_poses_error(self.folder, len(self.files))
        self._poses = parse_kitti_poses(poses_file)
        if len(self._poses) != len(self.files):
            raise DatasetError(
                f"{poses_file}: {len(self._poses)} poses but {len(self.files)} scans in {self.folder}"
            )
        warn_vertical_motion(poses_file, self._poses)
        times = self.folder / "times.txt"
        if times.exists():
            self._times = parse_times(times, len(self.files), self.folder)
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
        pts, inten = read_points(path, self.point_layout)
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
    :data:`~topmos.config.window.EGO_BOXES`; default none), ``point_layout`` (of ``.bin`` scans:
    ``kitti``, ``nuscenes`` or ``auto``, the default: see :func:`bin_layout`)."""

    kind = "custom"

    def __init__(
        self,
        root: Path | str,
        poses: Path | str | None = None,
        beam_divergence: float = 0.003,
        scan_period: float = 0.1,
        ego_box: Any = None,
        point_layout: str = "auto",
    ):
        super().__init__(root)
        if point_layout not in POINT_LAYOUT_CHOICES:
            raise DatasetError(
                f"{self.root}: point_layout {point_layout!r}: use one of "
                f"{', '.join(POINT_LAYOUT_CHOICES)}"
            )
        self.point_layout = point_layout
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
            folder,
            self._poses_file(folder),
            self.beam_divergence,
            self.scan_period,
            self.point_layout,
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
