"""A pre-trained encoder's input features travel: export -> fine-tuning -> checkpoint ->
evaluation and prediction; asking for other ones is an error naming both."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers.mos_scene import make_sequence, small_config
from topmos.config.model import INPUT_CHANNELS, EncoderConfig
from topmos.evaluation.predictions import read_npy_prediction
from topmos.models.encoder import SparseUNet4D
from topmos.mos.checkpoint import (
    InitError,
    adopt_input_features,
    init_encoder,
    init_input_features,
    load_mos_checkpoint,
)
from topmos.mos.dataset import MOSCollate, MOSDataset
from topmos.mos.evaluate import evaluate_model
from topmos.pipelines.evaluate import predict_folder
from topmos.training.mos_module import MOSModule


def _with_intensity(seq, seed: int):
    rng = np.random.default_rng(seed)
    for scan in seq.scans:
        scan.intensity = rng.uniform(0, 255, len(scan)).astype(np.float32)
    return seq


def _export(tmp_path, kind: str, cfg) -> str:
    torch.manual_seed(1)
    update = {"input_features": kind, "in_channels": INPUT_CHANNELS[kind]}
    enc = SparseUNet4D(cfg.model.model_copy(update=update))
    path = tmp_path / f"encoder_{kind}.pt"
    torch.save(enc.export(), path)
    return path


def test_input_features_travel_from_export_to_evaluation_and_predict(tmp_path):
    from topmos.training.finetune import fit_mos

    cfg = small_config("train.epochs=1", "augment.enabled=false", "fewshot.val_max_scans=2")
    cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={"plan": "tiny"})})
    assert cfg.model.input_features == "constant"  # left at its default: taken from the file
    export = _export(tmp_path, "xyz_intensity", cfg)
    assert init_input_features(export) == "xyz_intensity"
    train = [_with_intensity(make_sequence(4, seed=1, name="a"), 1)]
    val = [_with_intensity(make_sequence(4, seed=3, name="v"), 3)]
    res = fit_mos(cfg, train, val, tmp_path / "run", init=export)
    assert "input_features: xyz_intensity" in (tmp_path / "run" / "config.yaml").read_text()
    ckpt = res.best["iou_wo"]
    net, loaded = load_mos_checkpoint(ckpt)
    assert loaded.model.input_features == "xyz_intensity" and loaded.model.in_channels == 4
    # a fine-tuning checkpoint is an --init file too: its setting is read back
    assert init_input_features(ckpt) == "xyz_intensity"
    # evaluation batches carry each return's intensity / 255, and the network uses it
    ds = MOSDataset(val, loaded.data, evaluation=True, require_labels=False)
    batch = MOSCollate()([ds[0]])
    n = int(batch["n_current"][0])
    sample = ds.builder(0)[ds.locate(0)[3]]
    np.testing.assert_allclose(batch["intensity"][:n], sample.current.intensity / 255, rtol=1e-6)
    args = [batch[k] for k in ("points", "time_index", "batch_index", "current_index")]
    with torch.no_grad():
        a = net(*args, batch["intensity"])
        b = net(*args, 1.0 - batch["intensity"])
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="needs the points' intensity"):
        net(*args)
    keep = {("v", i) for i in range(4)}
    # prediction from a scan folder (x, y, z, intensity) gives the in-memory evaluation's states
    folder = tmp_path / "scans" / "v"
    folder.mkdir(parents=True)
    rows = []
    for i, scan in enumerate(val[0]):
        np.save(folder / f"c_{i}.npy", np.c_[scan.points, scan.intensity].astype(np.float32))
        rows.append(" ".join(f"{v:.17g}" for v in scan.pose[:3].ravel()))
    (folder / "poses.txt").write_text("\n".join(rows) + "\n")
    out = predict_folder(ckpt, tmp_path / "scans", progress=False, device="cpu")
    _, states, _ = evaluate_model(net, val, loaded.data, keep=keep, progress=False)
    for i, p in enumerate(out.paths):
        assert np.array_equal(read_npy_prediction(p, len(val[0][i])), states[("v", i)])


def test_a_mismatch_names_both_settings(tmp_path):
    cfg = small_config("model.input_features=intensity")
    export = _export(tmp_path, "xyz_intensity", cfg)
    with pytest.raises(InitError) as err:
        adopt_input_features(cfg, export)
    msg = str(err.value)
    assert str(export) in msg and "'xyz_intensity'" in msg and "'intensity'" in msg
    # the encoder itself refuses weights of other inputs, also where the shapes would fit
    const = small_config()
    torch.manual_seed(0)
    src = SparseUNet4D(const.model.model_copy(update={"input_features": "constant"}))
    path = tmp_path / "const.pt"
    torch.save(src.export(), path)
    m = MOSModule(cfg)  # intensity: 1 channel, the same shapes as the constant input
    with pytest.raises(InitError, match="input_features='constant'.*input_features='intensity'"):
        init_encoder(m.net.encoder, path)
    # a pre-training checkpoint records the setting in its config; older files mean constant
    ckpt = tmp_path / "pre.ckpt"
    sd = {f"encoder.{k}": v for k, v in src.state_dict().items()}
    hp = {"config": {"model": EncoderConfig(input_features="intensity").model_dump()}}
    torch.save({"state_dict": sd, "hyper_parameters": hp}, ckpt)
    assert init_input_features(ckpt) == "intensity"
    torch.save({"state_dict": sd, "hyper_parameters": {"config": {"model": {}}}}, ckpt)
    assert init_input_features(ckpt) == "constant"
