"""Issue 10: property-based fuzzing of the custom-scan and SemanticKITTI readers.

Valid files are truncated, bit-flipped and header-edited at random (hypothesis). Every mutated
file must give either a correct read (a scan whose invariants hold and, where an independent
decoding of the same bytes exists, equal to it) or a one-line DatasetError that names the file;
any other exception type fails the test. Examples are derandomized (the same cases every run)
and no example database is written; ``TOPMOS_FUZZ_EXAMPLES=5000`` runs that many random (not
derandomized) cases per test, for a deeper search than CI's.
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from topmos.data.readers import DatasetError  # noqa: E402
from topmos.data.readers.custom import read_points  # noqa: E402
from topmos.data.readers.kitti import KittiDataset  # noqa: E402

_DEEP = os.environ.get("TOPMOS_FUZZ_EXAMPLES")
FUZZ = settings(
    max_examples=int(_DEEP or 250),
    deadline=None,
    derandomize=not _DEEP,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
N = 16
#: cases run per test: {test: {"read": n, "error": n}} (printed with -s; see the docstring)
CASES: dict[str, dict[str, int]] = {}
_rng = np.random.default_rng(7)
POINTS = (_rng.normal(size=(N, 4)) * [10, 10, 2, 0.3]).astype("<f4")


# --- valid files --------------------------------------------------------------------------------
def bin_bytes() -> bytes:
    return POINTS.tobytes()


def pcd_bytes(mode: str) -> bytes:
    head = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
        f"COUNT 1 1 1 1\nWIDTH {N}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {N}\nDATA {mode}\n"
    )
    if mode == "binary":
        return head.encode() + POINTS.tobytes()
    rows = "".join(" ".join(f"{v:.6g}" for v in r) + "\n" for r in POINTS)
    return (head + rows).encode()


def ply_bytes(fmt: str) -> bytes:
    head = (
        f"ply\nformat {fmt} 1.0\ncomment fuzz\nelement vertex {N}\nproperty float x\n"
        "property float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    if fmt == "binary_little_endian":
        return head.encode() + POINTS.tobytes()
    rows = "".join(" ".join(f"{v:.6g}" for v in r) + "\n" for r in POINTS)
    return (head + rows).encode()


def npy_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, POINTS[:, :3])
    return buf.getvalue()


FILES = {
    "scan.bin": bin_bytes(),
    "ascii.pcd": pcd_bytes("ascii"),
    "binary.pcd": pcd_bytes("binary"),
    "ascii.ply": ply_bytes("ascii"),
    "binary.ply": ply_bytes("binary_little_endian"),
    "scan.npy": npy_bytes(),
}
#: tokens a header edit may put in place of a header token
TOKENS = [
    "", "0", "1", "-1", "3", "4", "7", "8", "16", "17", "99999999999", "-5", "nan", "inf", "1e9",
    "x", "y", "z", "F", "I", "U", "Q", "ascii", "binary", "binary_compressed", "vertex", "float",
    "double", "uchar", "list", "property", "element", "end_header", "DATA", "POINTS", "WIDTH",
    "\xff", "ply", "\x93NUMPY", "{'descr': '<f4'}", "(3,)",
]  # fmt: skip


def mutations(data: bytes) -> st.SearchStrategy[bytes]:
    """Truncations, bit flips, and header edits (a token replaced, a header line dropped or
    doubled) of ``data``."""
    n = len(data)
    head_end = max(data.find(b"end_header"), data.find(b"DATA"), 0)
    head_end = data.find(b"\n", head_end) + 1 if head_end else min(n, 128)

    def truncate(i: int) -> bytes:
        return data[:i]

    def flip(i: int, bit: int) -> bytes:
        b = bytearray(data)
        b[i] ^= 1 << bit
        return bytes(b)

    def edit(line: int, col: int, token: str, op: str) -> bytes:
        lines = data[:head_end].split(b"\n")
        line %= max(len(lines) - 1, 1)
        if op == "drop":
            del lines[line]
        elif op == "double":
            lines.insert(line, lines[line])
        else:
            parts = lines[line].split(b" ")
            parts[col % len(parts)] = token.encode("latin-1")
            lines[line] = b" ".join(parts)
        return b"\n".join(lines) + data[head_end:]

    return st.one_of(
        st.builds(truncate, st.integers(0, n - 1)),
        st.builds(flip, st.integers(0, n - 1), st.integers(0, 7)),
        st.builds(
            edit,
            st.integers(0, 40),
            st.integers(0, 10),
            st.sampled_from(TOKENS),
            st.sampled_from(["replace", "replace", "drop", "double"]),
        ),
    )


def count(test: str, outcome: str) -> None:
    CASES.setdefault(test, {"read": 0, "error": 0})[outcome] += 1


def report(test: str) -> None:
    c = CASES.get(test, {"read": 0, "error": 0})
    print(f"fuzz {test}: {c['read'] + c['error']} cases, {c['read']} read, {c['error']} errors")
    assert c["read"] + c["error"] >= 50  # hypothesis really explored


def check_one_line(err: DatasetError, *paths: Path) -> None:
    msg = str(err)
    assert "\n" not in msg, msg
    assert any(str(p) in msg for p in paths), msg


def check_scan(points: np.ndarray, intensity: np.ndarray) -> None:
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 3
    assert len(points) >= 1 and np.isfinite(points).all()
    assert intensity.shape == (len(points),)


def reference_bin(data: bytes) -> np.ndarray | None:
    """An independent decoding of a .bin: float32 rows of 4 (KITTI) when 16 bytes divide the
    size, else rows of 5 (nuScenes) when 20 do; finite xyz rows kept."""
    cols = 4 if len(data) % 16 == 0 else 5 if len(data) % 20 == 0 else 0
    if not cols:
        return None
    cloud = np.frombuffer(data, "<f4").reshape(-1, cols)
    return cloud[np.isfinite(cloud[:, :3]).all(axis=1)]


# --- the custom reader ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@pytest.mark.parametrize("name", sorted(FILES))
def test_custom_reader_survives_mutations(fuzz_dir, name):
    original = FILES[name]
    path = fuzz_dir / name
    path.write_bytes(original)
    pts, inten = read_points(path)  # the valid file reads exactly
    assert np.allclose(pts, POINTS[:, :3], rtol=1e-5, atol=1e-5)

    @FUZZ
    @given(mutations(original))
    def run(data: bytes) -> None:
        path.write_bytes(data)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pts, inten = read_points(path)
        except DatasetError as err:
            check_one_line(err, path)
            count(name, "error")
            return
        count(name, "read")
        check_scan(pts, inten)
        if name == "scan.bin":  # a correct read is the decoding of the bytes
            ref = reference_bin(data)
            assert ref is not None and np.array_equal(pts, ref[:, :3])
        elif name in ("binary.pcd", "binary.ply", "scan.npy"):
            assert len(pts) <= N  # a payload never gives more points than it holds

    run()
    report(name)


# --- the SemanticKITTI reader ---------------------------------------------------------------------
KITTI_FILES = ("velodyne/000000.bin", "labels/000000.label", "poses.txt", "calib.txt", "times.txt")


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    from tests.helpers.readers_synth import make_sequence
    from topmos.data.writers.kitti import write_kitti_sequence

    root = tmp_path_factory.mktemp("fuzz_kitti")
    write_kitti_sequence(make_sequence(n_scans=2, keyframe_every=1), root, 0)
    return root


@pytest.mark.parametrize("name", KITTI_FILES)
def test_kitti_reader_survives_mutations(kitti_root, tmp_path_factory, name):
    folder = kitti_root / "sequences" / "00"
    work = tmp_path_factory.mktemp("k")
    root = work / "kitti"
    shutil.copytree(kitti_root, root)
    seq_dir = root / "sequences" / "00"
    target = seq_dir / name
    original = (folder / name).read_bytes()
    scan0 = KittiDataset(root).sequence("00")[0]

    @FUZZ
    @given(mutations(original))
    def run(data: bytes) -> None:
        target.write_bytes(data)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                seq = KittiDataset(root).sequence("00")
                poses, times = seq.poses(), seq.timestamps()
                scan = seq[0]
        except DatasetError as err:
            check_one_line(err, target, seq_dir)
            count(f"kitti {name}", "error")
            return
        count(f"kitti {name}", "read")
        check_scan(scan.points, scan.intensity)
        assert np.isfinite(poses).all() and np.isfinite(times).all() and len(poses) == len(seq)
        assert len(scan.mos) == len(scan.semantic) == len(scan.instance) == len(scan)
        if name == "velodyne/000000.bin":
            ref = reference_bin(data)
            assert ref is not None and np.array_equal(scan.points, ref[:, :3])
        else:  # another file changed: the points are those of the intact scan
            assert np.array_equal(scan.points, scan0.points)

    run()
    report(f"kitti {name}")
