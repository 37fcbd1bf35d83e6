"""The readers on real recordings (``shared/realdata`` beside the repository; see
``tests/helpers/realdata.py``): a KITTI raw drive as padded binary PCDs, a SemanticKITTI scan with
its label file, a nuScenes ``.pcd.bin`` sweep. Each test skips, naming the path, without them.

The references are independent of the readers: the bytes parsed here with numpy from the header
offset, the label ids counted straight from the ``.label`` file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.realdata import realdata
from topmos.data.classes import KITTI_TO_CLS, MOS_MOVING, MOS_UNKNOWN, Cls
from topmos.data.readers import DatasetError
from topmos.data.readers.custom import CustomDataset, bin_layout, read_pcd, read_points
from topmos.data.readers.kitti import KittiDataset
from topmos.data.readers.nuscenes import read_pcd_bin
from topmos.data.writers.custom import write_poses_file

PCD_DIR = "kitti-raw-hdl64-pcd"
SKITTI = "semantickitti-single/sequences/00"
NUSC = "nuscenes-single"


def _pcd_header(raw: bytes) -> tuple[dict[str, str], int]:
    """The header lines {KEY: rest} and the payload offset of a PCD file."""
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    lines = raw[:end].decode("ascii").splitlines()
    head = {ln.split()[0]: ln.partition(" ")[2] for ln in lines if ln and not ln.startswith("#")}
    return head, end


def test_real_pcds_read_with_their_padding() -> None:
    """Every real PCD of the drive: the header's POINTS points, the payload read exactly (the
    zero padding after it ignored, as PCL does), values in the HDL-64E's ranges."""
    folder = realdata(PCD_DIR)
    files = sorted(folder.glob("*.pcd"))
    assert len(files) == 80
    padded = 0
    for k, path in enumerate(files):
        raw = path.read_bytes()
        head, start = _pcd_header(raw)
        assert head["FIELDS"].split() == ["x", "y", "z", "intensity"]
        n = int(head["POINTS"])
        assert n == int(head["WIDTH"])
        padded += len(raw) - start > 16 * n
        pts, inten = read_pcd(path)
        assert pts.shape == (n, 3) and inten.shape == (n,)
        if k % 20 == 0:  # the bytes themselves, parsed here
            ref = np.frombuffer(raw, "<f4", count=4 * n, offset=start).reshape(n, 4)
            np.testing.assert_array_equal(pts, ref[:, :3])
            np.testing.assert_array_equal(inten, ref[:, 3])
        # value ranges of a 64-beam sensor on a street: within 120 m, z below the sensor's
        # 1.73 m mount mostly, KITTI's reflectance in [0, 1)
        r = np.linalg.norm(pts[:, :2], axis=1)
        assert r.max() < 120.0 and -20.0 < pts[:, 2].min() and pts[:, 2].max() < 10.0
        assert np.median(pts[:, 2]) < 0.0  # most returns below the sensor
        assert 0.0 <= inten.min() and inten.max() <= 1.0
        assert 100_000 < n < 140_000
    assert padded == 80  # the real writer pads every file: what the reader must accept


def test_real_pcd_folder_reads_as_a_sequence(tmp_path: Path) -> None:
    """The drive folder through the custom reader (poses from a separate file: the recording
    folder is read-only), scan by scan the same points as :func:`read_pcd`."""
    folder = realdata(PCD_DIR)
    poses = tmp_path / "poses.txt"
    write_poses_file(poses, np.tile(np.eye(4), (80, 1, 1)))
    seq = CustomDataset(folder, poses=poses).sequence(folder.name)
    assert len(seq) == 80 and seq.point_layout is None  # no .bin scans
    scan = seq.load(79)
    ref, _ = read_pcd(folder / "0000000079.pcd")
    np.testing.assert_array_equal(scan.points, ref)
    np.testing.assert_allclose(np.diff(seq.timestamps()), 0.1)


def test_real_pcd_with_wrong_padding_is_refused(tmp_path: Path) -> None:
    """The same real file with non-zero bytes after its payload: an error naming the file."""
    raw = (realdata(PCD_DIR) / "0000000000.pcd").read_bytes()
    bad = tmp_path / "bad.pcd"
    bad.write_bytes(raw[:-10] + b"\x01" * 10)
    with pytest.raises(DatasetError, match=r"bad\.pcd: .*not zero padding"):
        read_pcd(bad)
    cut = tmp_path / "cut.pcd"
    _, start = _pcd_header(raw)
    cut.write_bytes(raw[: start + 16 * 1000])
    with pytest.raises(DatasetError, match=r"cut\.pcd: binary PCD truncated"):
        read_pcd(cut)


def _kitti_root(tmp_path: Path) -> Path:
    """A SemanticKITTI root linking the real scan and label (no poses or calibration were
    published with them: identity ones are written beside)."""
    src = realdata(SKITTI)
    seq = tmp_path / "sequences" / "00"
    for sub, name in (("velodyne", "000000.bin"), ("labels", "000000.label")):
        (seq / sub).mkdir(parents=True)
        os.symlink(src / sub / name, seq / sub / name)
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (seq / "times.txt").write_text("0.0\n")
    return tmp_path


def test_real_semantickitti_scan_and_labels(tmp_path: Path) -> None:
    """The KITTI reader on the real scan: points as in the file, the class histogram and the
    moving points as the label file's own ids say."""
    root = _kitti_root(tmp_path)
    src = realdata(SKITTI)
    raw_pts = np.fromfile(src / "velodyne" / "000000.bin", "<f4").reshape(-1, 4)
    ids = np.fromfile(src / "labels" / "000000.label", "<u4") & 0xFFFF
    scan = KittiDataset(root).sequence("00").load(0)
    assert len(scan) == len(raw_pts) == 124_668
    np.testing.assert_array_equal(scan.points, raw_pts[:, :3])
    # moving: the SemanticKITTI moving ids 252-259 (and 251) of the file, nothing else
    moving_ids = (ids >= 251) & (ids <= 259)
    assert int(moving_ids.sum()) == 88
    np.testing.assert_array_equal(scan.mos == MOS_MOVING, moving_ids)
    np.testing.assert_array_equal(scan.mos == MOS_UNKNOWN, (ids == 0) | (ids == 1))
    assert len(np.unique(scan.instance[moving_ids])) == 1  # one moving object
    # class histogram: each id of the file counted into its class
    want: dict[int, int] = {}
    for i, c in zip(*np.unique(ids, return_counts=True), strict=True):
        cls = int(KITTI_TO_CLS.get(int(i), Cls.UNLABELED))
        want[cls] = want.get(cls, 0) + int(c)
    got = dict(
        zip(*(v.tolist() for v in np.unique(scan.semantic, return_counts=True)), strict=True)
    )
    assert got == want
    # the 19-class train index of semantic-kitti.yaml's learning map, counted by hand from the
    # file's ids: road 40 + lane-marking 60, car 10, moving-motorcyclist 255 -> motorcyclist
    train = np.bincount(scan.extras["semantic19"], minlength=20)
    assert train[9] == 34228 + 1053 and train[1] == 4234 and train[8] == 88
    assert train[0] == 2184 + 4 + 1471 + 1227  # unlabeled, outlier, other-structure, -object
    assert train[15] == 27123 and train[11] == 26360 and train[13] == 18268


def test_real_nuscenes_sweep_reads_as_five_floats(tmp_path: Path) -> None:
    """The real ``.pcd.bin``: nuScenes' 5 float32 per point (34,688 points), both through the
    nuScenes reader's loader and a custom folder; its ring column is the HDL-32E's 32 rings."""
    folder = realdata(NUSC)
    (path,) = folder.glob("*.pcd.bin")
    assert path.stat().st_size % 16 == 0 and path.stat().st_size % 20 == 0  # size can't decide
    cloud = read_pcd_bin(path)
    assert cloud.shape == (34_688, 5)
    assert set(np.unique(cloud[:, 4]).tolist()) == set(range(32))
    assert 0.0 <= cloud[:, 3].min() and cloud[:, 3].max() <= 255.0
    assert np.linalg.norm(cloud[:, :2], axis=1).max() < 110.0
    # the custom reader: the name decides the layout, not a 4-float guess
    assert bin_layout([path]) == "nuscenes"
    pts, inten = read_points(path)
    np.testing.assert_array_equal(pts, cloud[:, :3])
    np.testing.assert_array_equal(inten, cloud[:, 3])
    scans = tmp_path / "scans"
    scans.mkdir()
    os.symlink(path, scans / "sweep.pcd.bin")
    write_poses_file(scans / "poses.txt", np.eye(4)[None])
    seq = CustomDataset(scans).sequence("scans")
    assert seq.point_layout == "nuscenes" and len(seq.load(0)) == 34_688
    # the same bytes under a plain .bin name: the size fits 4 and 5 floats and the fifth values
    # are ring numbers, so it is an error naming the file and the options, never 43,360 points
    # of garbage
    plain = tmp_path / "plain"
    plain.mkdir()
    os.symlink(path, plain / "sweep.bin")
    write_poses_file(plain / "poses.txt", np.eye(4)[None])
    with pytest.raises(DatasetError, match=r"sweep\.bin: .*point_layout=kitti.*point_layout="):
        CustomDataset(plain)
    seq = CustomDataset(plain, point_layout="nuscenes").sequence("plain")
    np.testing.assert_array_equal(seq.load(0).points, cloud[:, :3])


def test_real_drive_poses_forward_and_reversed_agree(tmp_path: Path) -> None:
    """KISS-ICP on the first 12 real scans (no ground truth exists): every scan a pose, a city
    car's speed, and the scans registered in reversed order give the same path within 10 cm and
    0.5 deg (the whole 80-scan drive: benchmarks/real_drive.py, 8.7 cm over 30 m)."""
    pytest.importorskip("kiss_icp")
    from topmos.data.odometry import OdometrySettings, estimate_folder_poses

    files = sorted(realdata(PCD_DIR).glob("*.pcd"))[:12]
    fwd_dir, rev_dir = tmp_path / "fwd", tmp_path / "rev"
    fwd_dir.mkdir()
    rev_dir.mkdir()
    for j, f in enumerate(files):
        os.symlink(f, fwd_dir / f"{j:02d}.pcd")
        os.symlink(f, rev_dir / f"{len(files) - 1 - j:02d}.pcd")
    P = estimate_folder_poses(fwd_dir, OdometrySettings()).poses
    R = estimate_folder_poses(rev_dir, OdometrySettings()).poses[::-1]
    R = np.linalg.inv(R[0]) @ R  # anchored at scan 0 as the forward run
    assert P.shape == (12, 4, 4) and np.isfinite(P).all()
    speed = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) / 0.1
    assert 2.0 < speed.min() and speed.max() < 8.0  # m/s: the drive moves at 3-4.7 m/s
    assert np.ptp(P[:, 2, 3]) < 0.1  # a flat street
    assert np.linalg.norm(P[:, :3, 3] - R[:, :3, 3], axis=1).max() < 0.1  # measured 5.2 cm
    cos = (np.trace(np.transpose(P[:, :3, :3], (0, 2, 1)) @ R[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5
