"""The encoder's input features (``model.input_features``): what each setting feeds, per voxel."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from topmos.config import build
from topmos.config.model import EncoderConfig
from topmos.data.sample import unit_intensity
from topmos.data.simulator import simulate_keyframes
from topmos.geometry.augment import AugmentConfig
from topmos.models.batch import collate_inputs
from topmos.models.encoder import SparseUNet4D
from topmos.models.voxelize import point_features, voxelize
from topmos.pretext.registry import get_pretext, pretext_settings
from topmos.training.datamodule import PretrainDataset


def _voxel_means(points: np.ndarray, values: np.ndarray, size: float) -> dict[tuple, np.ndarray]:
    """Independent reference: the mean of ``values`` per voxel key ``floor(p / size)``."""
    keys = [tuple(k) for k in np.floor(points.astype(np.float64) / size).astype(np.int64)]
    out: dict[tuple, list] = {}
    for k, v in zip(keys, values, strict=True):
        out.setdefault(k, []).append(v)
    return {k: np.mean(v, axis=0) for k, v in out.items()}


def test_each_setting_gives_its_features_averaged_per_voxel():
    # two points share voxel (0, 0, 0) at 1 m, one is alone in (3, 0, 0)
    pts = torch.tensor([[0.2, 0.3, 0.4], [0.6, 0.1, 0.8], [3.5, 0.5, 0.5]])
    inten = torch.tensor([0.2, 0.6, 1.0])
    t = torch.zeros(3, dtype=torch.long)
    b = torch.zeros(3, dtype=torch.long)
    const = voxelize(pts, t, b, voxel_size=1.0, levels=1)
    assert const.features.shape == (2, 1) and torch.all(const.features == 0.5)
    assert point_features("constant", pts, inten) is None
    for kind, want in (
        ("intensity", [[0.4], [1.0]]),
        ("xyz_intensity", [[0.4, 0.2, 0.6, 0.4], [3.5, 0.5, 0.5, 1.0]]),
    ):
        v = voxelize(pts, t, b, voxel_size=1.0, levels=1, features=point_features(kind, pts, inten))
        order = v.indices[:, 1].argsort()  # voxel x = 0 first
        np.testing.assert_allclose(v.features[order].numpy(), want, atol=1e-6)
    with pytest.raises(ValueError, match="needs the points' intensity"):
        point_features("xyz_intensity", pts, None)


def test_in_channels_follow_the_setting():
    assert [EncoderConfig(input_features=k).in_channels for k in ("constant", "intensity")] == [
        1,
        1,
    ]
    assert EncoderConfig(input_features="xyz_intensity").in_channels == 4
    with pytest.raises(
        ValueError, match="in_channels=1 does not fit input_features='xyz_intensity'"
    ):
        EncoderConfig(input_features="xyz_intensity", in_channels=1)
    enc = SparseUNet4D(EncoderConfig(input_features="xyz_intensity", plan="tiny", engine="torch"))
    assert enc.stem[0].weight.shape[-1] == 4
    assert SparseUNet4D.from_export(enc.export()).config.input_features == "xyz_intensity"


def test_unit_intensity_of_both_layouts():
    np.testing.assert_allclose(unit_intensity(np.array([0, 51, 255.0])), [0, 0.2, 1.0])
    np.testing.assert_allclose(unit_intensity(np.array([0.1, 0.9])), [0.1, 0.9])  # KITTI
    np.testing.assert_allclose(unit_intensity(np.array([10.0, 300.0]), 255.0), [10 / 255, 1.0])


@pytest.mark.parametrize("kind", ["intensity", "xyz_intensity"])
def test_training_items_feed_augmented_xyz_and_the_scans_intensity(kind):
    """Through a pre-training item: the xyz features are the points after the sample's
    augmentation (rotated: not the raw points, same ranges), in metres; the intensity is each
    return's own, 0..255 divided by 255; both averaged per voxel as the reference does."""
    seq = simulate_keyframes("nuscenes-small", 4, seed=2)
    cfg = build(
        "pretrain",
        "cpu-small",
        overrides=[
            "method=also",
            f"model.input_features={kind}",
            "model.plan=tiny",
            "model.engine=torch",
            "data.window.n_input=2",
            "data.window.n_past=0",
            "data.window.n_future=0",
            "data.window.full_window=false",
        ],
    )
    aug = AugmentConfig(flip=False, scale=(1.0, 1.0), jitter_sigma=0.0)
    task = get_pretext("also")(cfg.model.out_dim, pretext_settings(cfg))
    ds = PretrainDataset([seq], task, cfg.data, aug, seed=3)
    item = ds[1]
    sample = ds.builder(0)[ds.locate(1)[3]]
    raw, got = sample.input_points, item["points"]
    assert not np.allclose(raw, got, atol=0.5)  # rotated
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), np.linalg.norm(raw, axis=1), rtol=1e-5)
    n = sample.n_current
    np.testing.assert_allclose(item["intensity"][:n], sample.current.intensity / 255.0, rtol=1e-6)
    batch = collate_inputs([item])
    enc = SparseUNet4D(cfg.model)
    vox = enc.voxelize(
        batch["points"], batch["time_index"], batch["batch_index"], batch["intensity"]
    )
    assert vox.features.shape[1] == (4 if kind == "xyz_intensity" else 1)
    values = (
        np.c_[got, item["intensity"]] if kind == "xyz_intensity" else item["intensity"][:, None]
    )
    # the reference groups by space only: restrict it to the current scan's time slice
    cur = batch["time_index"].numpy() == 0
    ref = _voxel_means(got[cur], values[cur], cfg.model.voxel_size)
    idx = vox.indices.numpy()
    size = cfg.model.voxel_size
    origin = vox.origin.numpy()
    rows = np.flatnonzero(idx[:, 4] + origin[3] == 0)
    assert len(rows) == len(ref)
    for r in rows[:500]:
        key = tuple(idx[r, 1:4] + origin[:3])
        np.testing.assert_allclose(vox.features[r].numpy(), ref[key], rtol=1e-5, atol=1e-5)
    if kind == "xyz_intensity":  # metres: the features span the crop, not a unit range
        assert float(vox.features[:, 0].abs().max()) > 10.0 * size
