import numpy as np
import pytest
from readers_synth import make_sequence

from topmos.data.readers import DatasetError
from topmos.data.registry import READERS, detect_kind, open_dataset
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.data.writers.nuscenes import write_nuscenes


def test_detects_each_kind(tmp_path):
    seq = make_sequence(n_scans=11, keyframe_every=10)
    write_kitti_sequence(seq, tmp_path / "k", 0)
    write_nuscenes([seq], tmp_path / "n")
    (tmp_path / "c").mkdir()
    np.save(tmp_path / "c" / "0.npy", np.zeros((3, 3)))
    (tmp_path / "c" / "poses.txt").write_text(" ".join(["1 0 0 0 0 1 0 0 0 0 1 0"]) + "\n")
    assert detect_kind(tmp_path / "k") == "kitti"
    assert detect_kind(tmp_path / "n") == "nuscenes"
    assert detect_kind(tmp_path / "c") == "custom"
    k = open_dataset(tmp_path / "k")
    assert k.kind == "kitti" and k.root == tmp_path / "k"
    seqs = k.sequences()
    assert [s.name for s in seqs] == ["00"] and seqs[0].beam_divergence == 0.002
    assert len(seqs[0]) == 2
    c = open_dataset(tmp_path / "c", beam_divergence=0.004)
    assert c.sequences()[0].beam_divergence == 0.004 and c.split_names() == ["all"]


def test_kind_override_options_and_errors(tmp_path):
    seq = make_sequence(n_scans=2, keyframe_every=1)
    write_kitti_sequence(seq, tmp_path, 3)
    ds = open_dataset(tmp_path, kind="kitti", splits={"x": [3]})
    assert [s.name for s in ds.sequences("x")] == ["03"]
    with pytest.raises(DatasetError, match="unknown split 'y'"):
        ds.sequences("y")
    with pytest.raises(DatasetError, match="unknown dataset kind 'lyft'"):
        open_dataset(tmp_path, kind="lyft")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="not a recognised dataset folder"):
        open_dataset(empty)
    with pytest.raises(DatasetError, match="no such folder"):
        open_dataset(tmp_path / "nope")


def test_registry_is_one_dict():
    assert list(READERS) == ["kitti", "nuscenes", "custom"]


def test_cli_info_and_show(tmp_path):
    from typer.testing import CliRunner

    from topmos.cli.app import app

    seq = make_sequence(n_scans=3, keyframe_every=1)
    write_kitti_sequence(seq, tmp_path / "k", 8)
    res = CliRunner().invoke(app, ["info", str(tmp_path / "k")], terminal_width=200)
    assert res.exit_code == 0, res.output
    n_pts = sum(len(s) for s in seq)
    assert f"{n_pts:,}" in res.output  # total points
    rows = [[c.strip() for c in line.split("│")[1:-1]] for line in res.output.splitlines()]
    row = next(r for r in rows if r and r[0] == "08")
    assert row[1] == "3" and row[2] == f"{n_pts:,}"
    moving = sum(int(((s.mos == 1) & ~s.ego_mask).sum()) for s in seq)  # KITTI: ego unlabeled
    assert row[4] == f"{100 * moving / n_pts:.2f}"
    # moving objects by group: vehicle 1 (the driving car), cycle 0, human 1 (the walker)
    assert row[-3:] == ["1", "0", "1"]
    png = tmp_path / "s.png"
    res = CliRunner().invoke(
        app, ["show", str(tmp_path / "k"), str(png), "--seq", "8", "--scan", "1"]
    )
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = CliRunner().invoke(app, ["show", str(tmp_path / "k"), str(png), "--seq", "99"])
    assert res.exit_code == 1 and "unknown sequence '99'" in res.output
