import numpy as np
import pytest

from topmos.data.readers import DatasetError
from topmos.data.readers.custom import CustomDataset, read_pcd, read_ply, read_points
from topmos.data.registry import open_dataset

RNG = np.random.default_rng(0)
PTS = RNG.normal(0, 10, (50, 3)).astype(np.float32)
INT = RNG.uniform(0, 1, 50).astype(np.float32)


def _pcd(path, binary: bool, extra_field: bool = True):
    fields = "x y z intensity t" if extra_field else "x y z intensity"
    n_f = 5 if extra_field else 4
    head = (
        "# .PCD v0.7\nVERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {' '.join(['4'] * n_f)}\nTYPE {' '.join(['F'] * n_f)}\n"
        f"COUNT {' '.join(['1'] * n_f)}\nWIDTH {len(PTS)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(PTS)}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    table = np.column_stack([PTS, INT] + ([np.zeros(len(PTS), np.float32)] if extra_field else []))
    if binary:
        path.write_bytes(head.encode() + table.astype("<f4").tobytes())
    else:
        path.write_text(head + "\n".join(" ".join(repr(float(v)) for v in r) for r in table) + "\n")


def _ply(path, binary: bool):
    head = (
        f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\n"
        f"comment test\nelement vertex {len(PTS)}\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar tag\nproperty float intensity\nend_header\n"
    )
    if binary:
        dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("tag", "u1"), ("i", "<f4")])
        arr = np.zeros(len(PTS), dt)
        arr["x"], arr["y"], arr["z"], arr["tag"], arr["i"] = *PTS.T, 7, INT
        path.write_bytes(head.encode() + arr.tobytes())
    else:
        rows = [
            f"{p[0]!r} {p[1]!r} {p[2]!r} 7 {i!r}"
            for p, i in zip(PTS.tolist(), INT.tolist(), strict=True)
        ]
        path.write_text(head + "\n".join(rows) + "\n")


@pytest.mark.parametrize("binary", [False, True])
def test_pcd_ascii_and_binary(tmp_path, binary):
    p = tmp_path / "a.pcd"
    _pcd(p, binary)
    pts, inten = read_pcd(p)
    assert np.array_equal(pts, PTS) and np.array_equal(inten, INT)


@pytest.mark.parametrize("binary", [False, True])
def test_ply_ascii_and_binary(tmp_path, binary):
    p = tmp_path / "a.ply"
    _ply(p, binary)
    pts, inten = read_ply(p)
    assert np.array_equal(pts, PTS) and np.array_equal(inten, INT)


def test_bin_and_npy(tmp_path):
    np.column_stack([PTS, INT]).astype("<f4").tofile(tmp_path / "a.bin")
    np.save(tmp_path / "b.npy", PTS)
    pts, inten = read_points(tmp_path / "a.bin")
    assert np.array_equal(pts, PTS) and np.array_equal(inten, INT)
    pts, inten = read_points(tmp_path / "b.npy")
    assert np.array_equal(pts, PTS) and not inten.any()


def _poses(n):
    rows = []
    for i in range(n):
        T = np.eye(4)[:3]
        T[0, 3] = 0.5 * i
        rows.append(" ".join(f"{v:.9f}" for v in T.ravel()))
    return "\n".join(rows) + "\n"


def test_folder_with_poses_mixed_formats_natural_order(tmp_path):
    d = tmp_path / "drive"
    d.mkdir()
    _pcd(d / "scan_2.pcd", True)
    _ply(d / "scan_10.ply", False)
    np.save(d / "scan_1.npy", np.column_stack([PTS, INT]))
    (d / "poses.txt").write_text(_poses(3))
    ds = open_dataset(d)
    assert ds.kind == "custom" and ds.sequence_names() == ["drive"]
    seq = ds.sequences()[0]
    assert [f.name for f in seq.files] == ["scan_1.npy", "scan_2.pcd", "scan_10.ply"]
    assert seq.poses()[2][0, 3] == pytest.approx(1.0)
    np.testing.assert_allclose(seq.timestamps(), [0.0, 0.1, 0.2])
    s = seq[1]
    assert np.array_equal(s.points, PTS) and s.mos is None and s.pose[0, 3] == 0.5


def test_subfolders_and_poses_option(tmp_path):
    for name in ("a", "b"):
        (tmp_path / "data" / name).mkdir(parents=True)
        np.save(tmp_path / "data" / name / "0.npy", PTS)
        (tmp_path / "poses").mkdir(exist_ok=True)
        (tmp_path / "poses" / f"{name}.txt").write_text(_poses(1))
    ds = CustomDataset(tmp_path / "data", poses=tmp_path / "poses", beam_divergence=0.0015)
    assert ds.sequence_names() == ["a", "b"]
    assert ds.sequence("b").beam_divergence == 0.0015


def test_missing_poses_explains_how_to_get_them(tmp_path):
    np.save(tmp_path / "0.npy", PTS)
    with pytest.raises(DatasetError) as err:
        open_dataset(tmp_path)
    msg = str(err.value)
    assert str(tmp_path) in msg and "poses" in msg and f"topmos poses {tmp_path}" in msg
    assert "--poses kiss-icp" in msg
