import warnings

import numpy as np
import pytest

from topmos.data.readers import DatasetError
from topmos.data.readers.custom import (
    CustomDataset,
    bin_layout,
    read_pcd,
    read_ply,
    read_points,
)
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
    # 50 points of 16 bytes = 800 bytes = 40 points of 20: KITTI's, as no ring column is there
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


def _pose_lines(positions: np.ndarray, rotation: np.ndarray | None = None) -> str:
    r = np.eye(3) if rotation is None else rotation
    return "".join(
        " ".join(f"{v:.9g}" for v in np.column_stack([r, p]).ravel()) + "\n" for p in positions
    )


def test_camera_frame_poses_are_warned_about(tmp_path):
    """SemanticKITTI's poses.txt (cam0: z forward) beside its scans reads as an ego that drives
    up; the LiDAR poses inv(Tr) P Tr of the same drive do not warn."""
    from topmos.data.readers.kitti import parse_kitti_poses

    n = 6
    forward = np.arange(n)[:, None] * np.array([[0.0, 0.0, 1.0]])  # 1 m per scan along cam z
    d = tmp_path / "camera"
    d.mkdir()
    for i in range(n):
        np.save(d / f"{i:03d}.npy", PTS)
    (d / "poses.txt").write_text(_pose_lines(forward))
    with pytest.warns(UserWarning, match=r"100 % of the 5.0 m path goes along z.*inv\(Tr\)"):
        open_dataset(d).sequences()
    # the same drive in the LiDAR frame: Tr maps LiDAR (x fwd, y left, z up) to cam0
    # (x right, y down, z fwd); the LiDAR poses inv(Tr) P Tr then move along x
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    cam = parse_kitti_poses(d / "poses.txt")
    lidar = np.linalg.inv(tr) @ cam @ tr
    assert np.allclose(lidar[-1, :3, 3], [5.0, 0.0, 0.0])
    (d / "poses.txt").write_text(_pose_lines(lidar[:, :3, 3], lidar[0, :3, :3]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        open_dataset(d).sequences()


def _bin(path, n, cols):
    """n points of ``cols`` float32 (x, y, z, intensity, ring...) written as ``path``."""
    table = np.column_stack([PTS[:n], INT[:n]] + [np.full(n, 7.0)] * (cols - 4))
    table.astype("<f4").tofile(path)
    return table.astype(np.float32)


def test_bin_layout_from_sizes_names_and_option(tmp_path):
    """Sizes that fit one layout decide it; 16 and 20 bytes both dividing every size is an error
    naming the options; a .pcd.bin name is nuScenes' 5 floats; the option is taken as given."""
    k = tmp_path / "k"
    k.mkdir()
    ref = [_bin(k / f"{i}.bin", n, 4) for i, n in enumerate((46, 50))]  # 736 bytes: 16 only
    assert bin_layout(sorted(k.glob("*.bin"))) == "kitti"
    (k / "poses.txt").write_text(_poses(2))
    seq = CustomDataset(k).sequence("k")
    assert seq.point_layout == "kitti"
    # 50 points (800 bytes) alone fit both; the folder's other file decides it
    assert np.array_equal(seq.load(1).points, ref[1][:, :3])
    nu = tmp_path / "n"
    nu.mkdir()
    ref = _bin(nu / "0.bin", 49, 5)  # 980 bytes: 20 only
    assert bin_layout([nu / "0.bin"]) == "nuscenes"
    pts, inten = read_points(nu / "0.bin")
    assert np.array_equal(pts, ref[:, :3]) and np.array_equal(inten, ref[:, 3])
    _bin(nu / "1.pcd.bin", 48, 5)  # 960 bytes fits both; the name decides
    assert bin_layout([nu / "1.pcd.bin"]) == "nuscenes"
    # sizes that fit both (40 points of 16 bytes = 32 of 20): KITTI's 4 floats, unless the
    # fifth values are ring numbers, as in a nuScenes sweep under a plain .bin name
    both = tmp_path / "both"
    both.mkdir()
    for i in range(3):
        _bin(both / f"{i}.bin", 40, 4)
    (both / "poses.txt").write_text(_poses(3))
    assert CustomDataset(both).sequence("both").point_layout == "kitti"
    rings = tmp_path / "rings"
    rings.mkdir()
    for i in range(3):
        _bin(rings / f"{i}.bin", 48, 5)  # 960 bytes: 60 points of 16, 48 of 20
    (rings / "poses.txt").write_text(_poses(3))
    with pytest.raises(DatasetError, match=r"rings: all 3 \.bin scans: .*fifth value is a ring"):
        CustomDataset(rings)
    assert CustomDataset(rings, point_layout="kitti").sequence("rings").point_layout == "kitti"
    seq = CustomDataset(rings, point_layout="nuscenes").sequence("rings")
    assert np.array_equal(seq.load(0).points, PTS[:48])
    with pytest.raises(DatasetError, match="point_layout 'xyz'"):
        CustomDataset(both, point_layout="xyz")
    (tmp_path / "odd.bin").write_bytes(b"\0" * 1004)  # neither 16 nor 20 divides it
    with pytest.raises(DatasetError, match=r"odd\.bin: file size 1004 bytes fits no point layout"):
        read_points(tmp_path / "odd.bin")
    # a layout that contradicts the size: the error names the file and the layouts
    with pytest.raises(DatasetError, match=r"0\.bin: .*not a multiple of 20"):
        read_points(k / "0.bin", "nuscenes")


def test_binary_pcd_zero_padding_is_read_other_trailing_bytes_refused(tmp_path):
    _pcd(tmp_path / "a.pcd", True, extra_field=False)
    raw = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "pad.pcd").write_bytes(raw + b"\0" * 3906)  # as the real KITTI raw PCDs
    pts, inten = read_pcd(tmp_path / "pad.pcd")
    assert np.array_equal(pts, PTS) and np.array_equal(inten, INT)
    (tmp_path / "junk.pcd").write_bytes(raw + b"\0" * 8 + b"\1" * 8)
    with pytest.raises(DatasetError, match=r"junk\.pcd: .*16 bytes after .*not zero padding"):
        read_pcd(tmp_path / "junk.pcd")
