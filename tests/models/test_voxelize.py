from __future__ import annotations

import pytest
import torch

from topmos.models.voxelize import INPUT_FEATURE, current_scan_features, voxelize


def test_hand_computed_voxels_and_inverse_map():
    pts = torch.tensor(
        [
            [0.01, 0.02, 0.03],
            [0.09, 0.01, 0.05],
            [0.11, 0.0, 0.0],
            [0.01, 0.02, 0.03],
            [-0.05, 0, 0],
        ]
    )
    t = torch.tensor([0, 0, 0, -1, 0])
    b = torch.tensor([0, 0, 0, 0, 1])
    v = voxelize(pts, t, b, voxel_size=0.1, levels=2)
    # grid [x, y, z, t] = [0,0,0,0], [0,0,0,0], [1,0,0,0], [0,0,0,-1], [-1,0,0,0];
    # origin: x aligned down to a multiple of 4 -> -4, y, z -> 0, t -> -1
    assert v.origin.tolist() == [-4, 0, 0, -1]
    expected = {(0, 4, 0, 0, 1), (0, 5, 0, 0, 1), (0, 4, 0, 0, 0), (1, 3, 0, 0, 1)}
    rows = [tuple(r) for r in v.indices.tolist()]
    assert set(rows) == expected and len(rows) == 4
    # points 0 and 1 share a voxel; point 3 is the same place one scan earlier
    p2v = v.point_to_voxel
    assert p2v[0] == p2v[1] and p2v[0] != p2v[3] and p2v[0] != p2v[2]
    assert rows[p2v[2]] == (0, 5, 0, 0, 1) and rows[p2v[4]] == (1, 3, 0, 0, 1)
    assert v.features.shape == (4, 1) and torch.all(v.features == INPUT_FEATURE)
    assert v.indices.dtype == torch.int32 and v.batch_size == 2
    assert v.spatial_shape[:3] == [8, 4, 4] and v.spatial_shape[3] == 2


def test_random_voxels_are_unique_and_consistent():
    g = torch.Generator().manual_seed(0)
    m = 5000
    pts = (torch.rand(m, 3, generator=g) - 0.5) * torch.tensor([40.0, 40.0, 4.0])
    t = torch.randint(-5, 1, (m,), generator=g)
    b = torch.randint(0, 3, (m,), generator=g)
    v = voxelize(pts, t, b, voxel_size=0.2, levels=4, dtype=torch.float64)
    assert torch.unique(v.indices, dim=0).shape[0] == v.num_voxels
    assert (v.indices >= 0).all()
    for d in range(4):
        assert int(v.indices[:, d + 1].max()) < v.spatial_shape[d]
    assert all(s % 16 == 0 for s in v.spatial_shape[:3])
    # decoding a point's voxel reproduces its own quantised coordinates
    back = v.indices[v.point_to_voxel].long()
    q = torch.floor(pts.double() / 0.2).long()
    assert torch.equal(back[:, 0], b)
    assert torch.equal(back[:, 1:4] + v.origin[:3], q)
    assert torch.equal(back[:, 4] + v.origin[3], t)
    assert v.features.dtype == torch.float64


def test_current_scan_features():
    feats = torch.arange(12.0).reshape(6, 2)
    t = torch.tensor([0, -1, 0, -2, 0, -1])
    f, ids = current_scan_features(feats, t)
    assert ids.tolist() == [0, 2, 4]
    assert torch.equal(f, feats[[0, 2, 4]])
    with pytest.raises(ValueError, match="feature rows"):
        current_scan_features(feats[:3], t)


def test_bad_input():
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        voxelize(torch.zeros(4, 2), torch.zeros(4), torch.zeros(4))
    with pytest.raises(ValueError, match="must both be"):
        voxelize(torch.zeros(4, 3), torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        voxelize(torch.full((2, 3), float("nan")), torch.zeros(2), torch.zeros(2))
    with pytest.raises(ValueError, match="batch_size"):
        voxelize(torch.zeros(2, 3), torch.zeros(2), torch.tensor([0, 2]), batch_size=2)
