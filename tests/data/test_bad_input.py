"""Every malformed input gives an error (or warning) that names the file and the problem."""

import shutil

import numpy as np
import pytest

from tests.helpers.readers_synth import make_sequence
from topmos.data.readers import DatasetError, NonFinitePointsWarning
from topmos.data.readers.custom import read_points
from topmos.data.readers.kitti import KittiDataset
from topmos.data.registry import open_dataset
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.data.writers.nuscenes import write_nuscenes


@pytest.fixture
def kitti(tmp_path):
    write_kitti_sequence(make_sequence(n_scans=2, keyframe_every=1), tmp_path, 0)
    return tmp_path, tmp_path / "sequences" / "00"


def test_truncated_kitti_bin(kitti):
    root, folder = kitti
    f = folder / "velodyne" / "000001.bin"
    f.write_bytes(f.read_bytes()[:-6])
    seq = KittiDataset(root).sequence("00")
    seq[0]
    with pytest.raises(
        DatasetError, match=r"000001\.bin: file size \d+ bytes is not a multiple of 16"
    ):
        seq[1]


def test_label_count_mismatch(kitti):
    root, folder = kitti
    f = folder / "labels" / "000000.label"
    f.write_bytes(f.read_bytes()[:-8])
    with pytest.raises(
        DatasetError, match=r"000000\.label: \d+ labels but 000000\.bin has \d+ points"
    ):
        KittiDataset(root).sequence("00")[0]


def test_nan_points_dropped_with_warning_and_count(kitti):
    root, folder = kitti
    f = folder / "velodyne" / "000000.bin"
    cloud = np.fromfile(f, np.float32).reshape(-1, 4)
    n = len(cloud)
    cloud[[3, 7], 0] = np.nan
    cloud[11, 2] = np.inf
    cloud.tofile(f)
    raw = np.fromfile(folder / "labels" / "000000.label", np.uint32)
    with pytest.warns(NonFinitePointsWarning, match=r"000000\.bin: dropped 3 of \d+ points"):
        scan = KittiDataset(root).sequence("00")[0]
    assert len(scan) == n - 3 and np.isfinite(scan.points).all()
    keep = np.ones(n, bool)
    keep[[3, 7, 11]] = False
    assert np.array_equal(scan.instance, (raw[keep] >> 16).astype(np.int32))  # labels stay aligned


def test_missing_poses_calib_and_lines(kitti):
    root, folder = kitti
    lines = (folder / "poses.txt").read_text().splitlines()
    (folder / "poses.txt").write_text(lines[0] + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt: 1 pose lines but 2 scans"):
        KittiDataset(root).sequence("00").poses()
    (folder / "poses.txt").write_text(lines[0] + "\n" + lines[1][:40] + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:2: expected 12 numbers per pose"):
        KittiDataset(root).sequence("00").poses()
    (folder / "poses.txt").unlink()
    with pytest.raises(DatasetError, match=r"poses\.txt: poses file missing"):
        KittiDataset(root).sequence("00")[0]
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    calib = (folder / "calib.txt").read_text().splitlines()
    (folder / "calib.txt").write_text("\n".join(c for c in calib if not c.startswith("Tr")) + "\n")
    with pytest.raises(DatasetError, match=r"calib\.txt: no 'Tr:' line"):
        KittiDataset(root).sequence("00").poses()
    (folder / "calib.txt").unlink()
    with pytest.raises(DatasetError, match=r"calib\.txt: calib file missing"):
        KittiDataset(root).sequence("00").poses()


def test_unknown_sequence(kitti):
    root, _ = kitti
    with pytest.raises(DatasetError, match=r"unknown sequence '05' \(kitti\); available: 00"):
        KittiDataset(root).sequence("05")


def test_empty_scans(tmp_path):
    (tmp_path / "e.bin").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"e\.bin: the scan has no points"):
        read_points(tmp_path / "e.bin")
    np.save(tmp_path / "n.npy", np.full((4, 3), np.nan, np.float32))
    with (
        pytest.warns(NonFinitePointsWarning),
        pytest.raises(DatasetError, match=r"n\.npy: the scan has no points"),
    ):
        read_points(tmp_path / "n.npy")


def test_bad_custom_files(tmp_path):
    (tmp_path / "a.pcd").write_bytes(
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 10\nHEIGHT 1\n"
        b"POINTS 10\nDATA binary\n" + b"\0" * 50
    )
    with pytest.raises(DatasetError, match=r"a\.pcd: binary PCD truncated"):
        read_points(tmp_path / "a.pcd")
    (tmp_path / "b.ply").write_bytes(
        b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nend_header\n"
    )
    with pytest.raises(DatasetError, match=r"b\.ply: PLY format 'binary_big_endian' not supported"):
        read_points(tmp_path / "b.ply")
    np.save(tmp_path / "c.npy", np.zeros((5, 7)))
    with pytest.raises(DatasetError, match=r"c\.npy: \.npy scans must be \(N, 3\) or \(N, 4\)"):
        read_points(tmp_path / "c.npy")


def test_nuscenes_dataroot_without_tables(tmp_path):
    (tmp_path / "v1.0-mini").mkdir()
    (tmp_path / "v1.0-mini" / "scene.json").write_text("[]")
    with pytest.raises(
        DatasetError, match=r"v1\.0-mini: not a nuScenes table folder, missing category\.json"
    ):
        open_dataset(tmp_path)
    shutil.rmtree(tmp_path / "v1.0-mini")
    (tmp_path / "samples").mkdir()
    (tmp_path / "sweeps").mkdir()
    with pytest.raises(DatasetError, match="no nuScenes table folder"):
        open_dataset(tmp_path)


def test_nuscenes_truncated_lidar_and_lidarseg(tmp_path):
    pytest.importorskip("nuscenes")
    write_nuscenes([make_sequence(n_scans=11)], tmp_path)
    ds = open_dataset(tmp_path)
    seq = ds.sequence("scene-0061")
    f = sorted((tmp_path / "samples" / "LIDAR_TOP").iterdir())[0]
    data = f.read_bytes()
    f.write_bytes(data[:-8])
    with pytest.raises(
        DatasetError, match=r"\.pcd\.bin: file size \d+ bytes is not a multiple of 20"
    ):
        seq[0]
    f.write_bytes(data[:-20])  # one point fewer than its lidarseg file
    with pytest.raises(
        DatasetError, match=r"_lidarseg\.bin: \d+ lidarseg labels but .*\.pcd\.bin has"
    ):
        seq[0]
