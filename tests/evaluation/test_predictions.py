import numpy as np
import pytest

from topmos.evaluation.kitti_api import kitti_labels_to_mos, kitti_mos_iou
from topmos.evaluation.metrics import MOSMetrics
from topmos.evaluation.predictions import (
    PredictionWriter,
    as_state,
    encode_kitti_prediction,
    evaluate_kitti_predictions,
    kitti_prediction_path,
    moving_mask,
    read_kitti_label_words,
    read_kitti_prediction,
    read_npy_prediction,
    read_prediction,
    write_kitti_prediction,
    write_npy_prediction,
    write_prediction,
)


def test_kitti_label_bit_layout(tmp_path):
    state = np.array([1, 0, -1, 1], np.int8)
    p = write_kitti_prediction(tmp_path / "000000.label", state)
    raw = p.read_bytes()
    assert len(raw) == 16
    # little-endian uint32: 251 = 0xFB, 9, 0; upper 16 bits (instance) are zero
    assert raw == bytes([0xFB, 0, 0, 0, 9, 0, 0, 0, 0, 0, 0, 0, 0xFB, 0, 0, 0])
    words = np.fromfile(p, dtype=np.int32)  # how the api reads them
    assert (words & 0xFFFF).tolist() == [251, 9, 0, 251] and (words >> 16).tolist() == [0] * 4
    assert read_kitti_prediction(p).tolist() == [1, 0, -1, 1]
    assert read_prediction(p, num_points=4).tolist() == [1, 0, -1, 1]
    # a bool mask means every point was predicted
    assert encode_kitti_prediction(np.array([True, False])).tolist() == [251, 9]
    assert list(tmp_path.iterdir()) == [p]  # no temp file left behind


def test_kitti_reader_maps_like_the_api(tmp_path):
    # any moving id reads as moving, static ids as static, 0/1/unmapped as not predicted
    words = np.array([252 | (3 << 16), 40, 1, 12, 9, 0], np.uint32)
    p = tmp_path / "x.label"
    words.tofile(p)
    assert read_kitti_prediction(p).tolist() == [1, 0, -1, -1, 0, -1]
    assert read_kitti_label_words(p).tolist() == words.tolist()


def test_kitti_reader_errors(tmp_path):
    p = tmp_path / "bad.label"
    p.write_bytes(b"\x00" * 6)
    with pytest.raises(ValueError, match="bad.label: size 6 B"):
        read_kitti_prediction(p)
    write_kitti_prediction(tmp_path / "ok.label", np.zeros(3, bool))
    with pytest.raises(ValueError, match="ok.label: has 3 entries but the scan has 5"):
        read_kitti_prediction(tmp_path / "ok.label", num_points=5)
    with pytest.raises(FileNotFoundError, match="missing.label"):
        read_kitti_prediction(tmp_path / "missing.label")
    with pytest.raises(ValueError, match="must end in .label"):
        write_kitti_prediction(tmp_path / "a.bin", np.zeros(3, bool))


def test_npy_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    state = rng.integers(-1, 2, 100).astype(np.int8)
    p = write_npy_prediction(tmp_path / "seq" / "000003.npy", state)
    back = read_npy_prediction(p, num_points=100)
    assert back.dtype == np.int8 and np.array_equal(back, state)
    mask = rng.random(50) < 0.5
    p2 = write_prediction(tmp_path / "m.npy", mask)
    assert np.array_equal(moving_mask(read_prediction(p2)), mask)
    assert read_prediction(p2).min() >= 0  # a bool mask has no "not predicted" points
    np.save(tmp_path / "bad.npy", np.array([0.5, 1.0]))
    with pytest.raises(ValueError, match="bad.npy: must be bool or int"):
        read_npy_prediction(tmp_path / "bad.npy")
    with pytest.raises(ValueError, match="has 100 entries but the scan has 7"):
        read_npy_prediction(p, num_points=7)
    with pytest.raises(ValueError, match="unknown prediction format"):
        write_prediction(tmp_path / "a.txt", mask)


def test_as_state_validation():
    assert as_state(np.array([True, False])).tolist() == [1, 0]
    with pytest.raises(ValueError, match="states must be 1, 0 or -1"):
        as_state(np.array([0, 2]))
    with pytest.raises(ValueError, match="1-D"):
        as_state(np.zeros((2, 2), np.int8))


def test_writer_layouts(tmp_path):
    w = PredictionWriter(tmp_path / "k", layout="kitti")
    p = w.write(8, 12, np.array([True]))
    assert p == tmp_path / "k" / "sequences" / "08" / "predictions" / "000012.label"
    assert kitti_prediction_path(tmp_path, "8", 0).parts[-3] == "08"
    w2 = PredictionWriter(tmp_path / "n", layout="npy")
    assert w2.write("scene-0001", 3, np.array([False])) == tmp_path / "n" / "scene-0001" / (
        "000003.npy"
    )
    assert len(w.written) == 1
    with pytest.raises(ValueError, match="unknown prediction layout"):
        PredictionWriter(tmp_path, layout="csv")


def _make_kitti_split(tmp_path, rng, seqs=(8, 9), scans=3):
    labels, preds = [], []
    pw = PredictionWriter(tmp_path / "pred", layout="kitti")
    for s in seqs:
        d = tmp_path / "data" / "sequences" / f"{s:02d}" / "labels"
        d.mkdir(parents=True)
        for i in range(scans):
            n = int(rng.integers(50, 120))
            sem = rng.choice(np.array([0, 1, 40, 50, 10, 252, 254]), n)
            lab = (sem | (rng.integers(0, 5, n) << 16)).astype(np.uint32)
            lab.tofile(d / f"{i:06d}.label")
            mov = kitti_labels_to_mos(lab) == 1
            state = np.where(rng.random(n) < np.where(mov, 0.6, 0.2), 1, 0).astype(np.int8)
            state[rng.random(n) < 0.1] = -1
            pw.write(s, i, state)
            labels.append(lab)
            preds.append(state)
    return labels, preds


def test_evaluate_kitti_predictions_on_disk(tmp_path):
    rng = np.random.default_rng(7)
    labels, states = _make_kitti_split(tmp_path, rng)
    res = evaluate_kitti_predictions(tmp_path / "data", tmp_path / "pred", [8, "09"])
    ref = kitti_mos_iou(labels, [encode_kitti_prediction(s) for s in states])
    assert np.array_equal(res.conf, ref.conf)
    m = MOSMetrics()
    for lab, s in zip(labels, states, strict=True):
        m.update(moving_mask(s), kitti_labels_to_mos(lab))
    assert m.compute().iou == pytest.approx(res.iou_moving, rel=1e-12)
    # a missing prediction file is an error, not a silent mis-pairing
    (tmp_path / "pred" / "sequences" / "09" / "predictions" / "000001.label").unlink()
    with pytest.raises(ValueError, match=r"missing \['000001.label'\]"):
        evaluate_kitti_predictions(tmp_path / "data", tmp_path / "pred", [8, 9])
    with pytest.raises(FileNotFoundError, match="no .label files"):
        evaluate_kitti_predictions(tmp_path / "data", tmp_path / "pred", [10])
