import numpy as np
import pytest

from tests.helpers.readers_synth import make_sequence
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
