"""Issue 10, items 3 and 4: bad input is a one-line error naming the file, everywhere; nothing
is overwritten or lost."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.helpers.mos_scene import make_sequence
from tests.helpers.pretrain_data import tiny_sequence
from tests.reliability.conftest import write_scan_folder
from topmos.cli import app
from topmos.config import ConfigError, build
from topmos.data.readers import DatasetError
from topmos.data.readers.custom import read_points
from topmos.data.registry import open_dataset
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.mos.torchfile import save
from topmos.training.mos_module import MOSModule

runner = CliRunner()


def error_line(result) -> str:
    """The single ``error:`` line of a failed command (and no traceback)."""
    assert result.exit_code != 0, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


@pytest.fixture
def kitti(tmp_path):
    root = tmp_path / "data"
    write_kitti_sequence(tiny_sequence(n=8), root, 0)
    return root, root / "sequences" / "00"


@pytest.fixture
def mos_ckpt(tmp_path):
    cfg = build(
        "finetune", "cpu-small", overrides=["model.voxel_size=0.2", "data.window.n_input=2"]
    )
    module = MOSModule(cfg)
    path = tmp_path / "m.ckpt"
    save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


# --- poses and calibration ---------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_nonfinite_pose_refused_by_info_pretrain_preprocess(kitti, tmp_path, bad):
    root, folder = kitti
    lines = (folder / "poses.txt").read_text().splitlines()
    vals = lines[4].split()
    vals[7] = bad
    lines[4] = " ".join(vals)
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    for args in (
        ["info", str(root)],
        ["pretrain", str(root), "--method", "also", "--out", str(tmp_path / "r"),
         "--profile", "cpu-small", "--set", "data.window.n_input=2"],
        ["preprocess", str(root), "--out", str(tmp_path / "c"), "--quiet"],
    ):  # fmt: skip
        line = error_line(runner.invoke(app, args))
        assert f"{folder / 'poses.txt'}:5: pose line holds a non-finite number" in line, args
    assert not (tmp_path / "r").exists()


def test_nonfinite_pose_refused_by_predict(tmp_path, mos_ckpt):
    scans = write_scan_folder(tmp_path / "scans")
    lines = (scans / "poses.txt").read_text().splitlines()
    lines[1] = "nan " + lines[1].split(" ", 1)[1]
    (scans / "poses.txt").write_text("\n".join(lines) + "\n")
    line = error_line(runner.invoke(app, ["predict", str(mos_ckpt), str(scans)]))
    assert f"{scans / 'poses.txt'}:2: pose line holds a non-finite number" in line


def test_bad_calibration_and_non_rigid_pose(kitti):
    root, folder = kitti
    calib = (folder / "calib.txt").read_text()
    tr = next(ln for ln in calib.splitlines() if ln.startswith("Tr:"))
    vals = tr.split()
    (folder / "calib.txt").write_text(calib.replace(tr, " ".join([*vals[:3], "nan", *vals[4:]])))
    with pytest.raises(DatasetError, match=r"calib\.txt:\d+: Tr holds a non-finite number"):
        open_dataset(root).sequence("00").poses()
    (folder / "calib.txt").write_text(calib)
    poses = (folder / "poses.txt").read_text()
    lines = poses.splitlines()
    vals = [float(v) for v in lines[2].split()]
    for i in (0, 1, 2, 4, 5, 6, 8, 9, 10):
        vals[i] *= 3.0  # a scaled rotation is not a sensor pose
    lines[2] = " ".join(map(str, vals))
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:3: the pose's 3x3 part is not a rotation"):
        open_dataset(root).sequence("00").poses()
    (folder / "poses.txt").write_text(poses)
    (folder / "times.txt").write_text("0\n0.1\nnan\n")
    with pytest.raises(DatasetError, match=r"times\.txt:3: time holds a non-finite"):
        open_dataset(root).sequence("00").timestamps()


# --- preprocess: the same one-line errors as info and pretrain (they were tracebacks) ----------


@pytest.mark.parametrize("workers", ["1", "2"])
def test_preprocess_malformed_input_is_one_line(kitti, tmp_path, workers):
    root, folder = kitti
    args = ["preprocess", str(root), "--n-past", "1", "--n-future", "1", "--all-keyframes"]
    args += ["--quiet", "--workers", workers, "--out"]
    velodyne, labels = folder / "velodyne", folder / "labels"
    good = (velodyne / "000003.bin").read_bytes()
    (velodyne / "000003.bin").write_bytes(good[:-6])  # truncated
    assert "000003.bin: file size" in error_line(runner.invoke(app, [*args, str(tmp_path / "a")]))
    (velodyne / "000003.bin").write_bytes(b"")  # empty
    assert "000003.bin: the scan has no points" in error_line(
        runner.invoke(app, [*args, str(tmp_path / "b")])
    )
    (velodyne / "000003.bin").write_bytes(good)
    lab = (labels / "000004.label").read_bytes()
    (labels / "000004.label").write_bytes(lab[:-8])  # label count
    assert "000004.label: " in error_line(runner.invoke(app, [*args, str(tmp_path / "c")]))
    (labels / "000004.label").write_bytes(lab)
    (folder / "poses.txt").unlink()  # missing poses
    assert "poses.txt: poses file missing" in error_line(
        runner.invoke(app, [*args, str(tmp_path / "d")])
    )


# --- point files ---------------------------------------------------------------------------------

PCD_HEAD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT 1\nPOINTS {n}\nDATA {mode}\n"


def _pcd(tmp_path, name, n, w=None, mode="binary", payload_points=None, head=None):
    pts = np.arange(3 * (payload_points or n), dtype="<f4").reshape(-1, 3) + 1
    text = (head or PCD_HEAD).format(w=w if w is not None else n, n=n, mode=mode)
    body = (
        pts.tobytes()
        if mode == "binary"
        else "".join(" ".join(map(str, r)) + "\n" for r in pts).encode()
    )
    (tmp_path / name).write_bytes(text.encode() + body)
    return tmp_path / name


def test_pcd_header_must_agree_with_its_payload(tmp_path):
    ok = _pcd(tmp_path, "ok.pcd", 5)
    assert len(read_points(ok)[0]) == 5
    cases = {
        # POINTS smaller than the payload: was silently truncated to POINTS points
        _pcd(tmp_path, "short.pcd", 3, payload_points=5): "longer than its header says",
        _pcd(tmp_path, "short_ascii.pcd", 3, mode="ascii", payload_points=5): "holds 5 point lines but its header says 3",
        _pcd(tmp_path, "wh.pcd", 5, w=4): "POINTS 5 but WIDTH \\* HEIGHT = 4",
        _pcd(tmp_path, "long.pcd", 7, payload_points=5): "truncated",
        _pcd(tmp_path, "type.pcd", 5, head=PCD_HEAD.replace("TYPE F F F", "TYPE F Q F")): "unknown TYPE 'Q'",
        _pcd(tmp_path, "size.pcd", 5, head=PCD_HEAD.replace("SIZE 4 4 4", "SIZE 4 3 4")): "SIZE 3 is not valid for TYPE F",
        _pcd(tmp_path, "len.pcd", 5, head=PCD_HEAD.replace("COUNT 1 1 1", "COUNT 1 1")): "different lengths",
        _pcd(tmp_path, "mode.pcd", 5, mode="binary_compressed"): "not supported",
        _pcd(tmp_path, "neg.pcd", 5, head=PCD_HEAD.replace("WIDTH {w}", "WIDTH -2")): "non-negative integers",
    }  # fmt: skip
    for path, msg in cases.items():
        with pytest.raises(DatasetError, match=msg) as err:
            read_points(path)
        assert str(path) in str(err.value), path


def test_ply_and_npy_problems_name_the_file(tmp_path):
    head = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float\nproperty float z\nend_header\n"
    (tmp_path / "noname.ply").write_text(head + "1 2 3\n4 5 6\n")
    with pytest.raises(
        DatasetError, match=r"noname\.ply: PLY header line 5: expected 'property <type> <name>'"
    ):
        read_points(tmp_path / "noname.ply")
    (tmp_path / "count.ply").write_text(
        head.replace("property float\n", "property float y\n").replace("vertex 2", "vertex x")
    )
    with pytest.raises(DatasetError, match=r"count\.ply: .*expected 'element <name> <count>'"):
        read_points(tmp_path / "count.ply")
    np.save(tmp_path / "obj.npy", np.array([[1, "a", None]], dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match=r"obj\.npy: \.npy holds Python objects") as err:
        read_points(tmp_path / "obj.npy")
    assert "pickle" not in str(err.value)
    (tmp_path / "junk.npy").write_bytes(b"this is not numpy at all" * 4)
    with pytest.raises(DatasetError, match=r"junk\.npy: not a NumPy \.npy file") as err:
        read_points(tmp_path / "junk.npy")
    assert "pickle" not in str(err.value)
    np.save(tmp_path / "rec.npy", np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")]))
    with pytest.raises(DatasetError, match=r"rec\.npy: \.npy dtype .* is not a plain number"):
        read_points(tmp_path / "rec.npy")
    np.save(tmp_path / "trunc.npy", np.ones((50, 3), np.float32))
    (tmp_path / "trunc.npy").write_bytes((tmp_path / "trunc.npy").read_bytes()[:-7])
    with pytest.raises(DatasetError, match=r"trunc\.npy: \.npy truncated"):
        read_points(tmp_path / "trunc.npy")


def test_folder_named_like_a_scan(tmp_path, kitti):
    scans = write_scan_folder(tmp_path / "scans")
    (scans / "001b.npy").mkdir()
    with pytest.raises(DatasetError, match=r"001b\.npy: a folder named like a scan file"):
        open_dataset(scans)
    root, folder = kitti
    (folder / "velodyne" / "000008.bin").mkdir()
    with pytest.raises(DatasetError, match=r"000008\.bin: a folder named like a scan file"):
        open_dataset(root).sequence("00")


# --- outputs ---------------------------------------------------------------------------------------


def test_output_paths_that_cannot_be_used(kitti, tmp_path, mos_ckpt):
    root, _ = kitti
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [
        ["preprocess", str(root), "--out", str(afile), "--quiet"],
        ["pretrain", str(root), "--method", "also", "--out", str(afile), "--profile", "cpu-small"],
        ["finetune", str(root), "--out", str(afile / "run"), "--profile", "cpu-small"],
        ["simulate", str(afile), "--scans", "1"],
        ["evaluate", str(mos_ckpt), str(root), "--out", str(afile)],
        ["show", str(root), str(tmp_path), "--seq", "00"],
    ]
    for args in cases:
        line = error_line(runner.invoke(app, args))
        assert "is a file" in line or "is a folder" in line, (args, line)
        assert str(afile) in line or str(tmp_path) in line
    assert afile.read_text() == "x"


def test_duplicate_yaml_keys_and_bad_crop(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("train:\n  epochs: 3\n  batch_size: 2\n  epochs: 30\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:4: not valid YAML: duplicate key 'epochs'"):
        build("finetune", "cpu-small", cfg)
    r = runner.invoke(
        app, ["finetune", str(tmp_path), "--out", str(tmp_path / "r"), "--config", str(cfg)]
    )
    assert "duplicate key 'epochs'" in error_line(r)
    with pytest.raises(ConfigError, match="min must be < max"):
        build("finetune", "cpu-small", overrides=["data.window.crop=[[5, -5], [-5, 5], [-1, 1]]"])
    r = runner.invoke(
        app, ["preprocess", str(tmp_path), "--out", str(tmp_path / "c"), "--crop", "5,-5,-5,5,-1,1"]
    )
    assert "min must be < max" in error_line(r) and r.exit_code == 2


# --- nothing overwritten or lost -------------------------------------------------------------------


def test_predict_refuses_duplicate_stems_and_counts_what_it_wrote(tmp_path, mos_ckpt):
    scans = write_scan_folder(tmp_path / "scans", n=3)
    seq = make_sequence(3, seed=4)
    # 001.npy and 001.bin: both masks would be predictions/001.npy
    np.hstack([seq[1].points, np.zeros((len(seq[1]), 1), np.float32)]).astype("<f4").tofile(
        scans / "001.bin"
    )
    lines = (scans / "poses.txt").read_text().splitlines()
    (scans / "poses.txt").write_text("\n".join([*lines, lines[1]]) + "\n")
    line = error_line(runner.invoke(app, ["predict", str(mos_ckpt), str(scans), "--device", "cpu"]))
    assert "001.npy" in line and "001.bin" in line and "same name" in line
    assert not (scans / "predictions").exists()
    (scans / "001.bin").unlink()
    (scans / "poses.txt").write_text("\n".join(lines) + "\n")
    r = runner.invoke(
        app, ["predict", str(mos_ckpt), str(scans), "--device", "cpu", "--threads", "1"]
    )
    assert r.exit_code == 0, r.output
    written = sorted((scans / "predictions").iterdir())
    assert f"wrote {len(written)} masks" in r.output and len(written) == 3
    assert "(1 CPU threads)" in r.output
    assert torch.get_num_threads() == 1  # restored (the test fixture's value)


# --- your own recordings: poses and view go through the same boundary -----------------------------


def test_poses_and_view_errors_are_one_line(tmp_path):
    from tests.helpers.extras import needs_rerun

    scans = write_scan_folder(tmp_path / "scans", n=3)
    # an unknown preset: a ConfigError naming the choices
    line = error_line(runner.invoke(app, ["poses", str(scans), "--preset", "nosuch"]))
    assert "unknown sensor preset 'nosuch'" in line and "kitti" in line
    # poses.txt exists: nothing overwritten without --force (checked before any odometry)
    before = (scans / "poses.txt").read_bytes()
    line = error_line(runner.invoke(app, ["poses", str(scans)]))
    assert f"{scans / 'poses.txt'} exists; pass --force" in line
    assert (scans / "poses.txt").read_bytes() == before
    if needs_rerun.args[0]:  # the viewer extra is missing: view says so in one line
        line = error_line(runner.invoke(app, ["view", str(scans), "--no-spawn"]))
        assert "topmos[viewer]" in line
        return
    # a folder where the recording file goes
    rrd = tmp_path / "out.rrd"
    rrd.mkdir()
    line = error_line(runner.invoke(app, ["view", str(scans), "--out", str(rrd), "--no-spawn"]))
    assert f"{rrd}: is a folder" in line and not list(rrd.iterdir())
    # a scan folder without any sequence
    empty = tmp_path / "empty"
    empty.mkdir()
    line = error_line(runner.invoke(app, ["view", str(empty), "--no-spawn"]))
    assert str(empty) in line
