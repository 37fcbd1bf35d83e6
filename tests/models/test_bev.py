"""The dense baselines' BEV neck: voxel features of every time slice -> BEV, and its reads."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from topmos.models.bev import (
    BEVNeck,
    TimeSliceSplat,
    VoxelFeatures,
    bilinear_lookup,
    receptive_radius,
    uncovered_share,
)
from topmos.models.voxelize import voxelize


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP spin-waiting on a busy shared CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _vox(feats, xyz, time, batch=None, batch_size=1):
    feats = torch.as_tensor(feats, dtype=torch.float32) if not torch.is_tensor(feats) else feats
    n = len(feats)
    batch = torch.zeros(n, dtype=torch.long) if batch is None else torch.as_tensor(batch)
    return VoxelFeatures(
        feats,
        torch.as_tensor(xyz, dtype=torch.float32),
        torch.as_tensor(time, dtype=torch.long),
        batch.long(),
        batch_size,
    )


def _explicit_time_channels(splat, vox):
    """The splat's definition built literally: per cell and slice the mean feature, log(1 +
    count) and binary height occupancy, concatenated over slices, then a 1x1 convolution."""
    t, h, c = splat.time_slices, splat.n_heights, splat.in_dim
    b_n = vox.batch_size
    ny, nx = splat.shape_yx
    chans = np.zeros((b_n, t, c + 1 + h, ny, nx))
    count = np.zeros((b_n, t, ny, nx))
    f = vox.features.double().numpy()
    for v in range(len(f)):
        x, y, z = vox.xyz[v].double().tolist()
        ix = int(np.floor((x - splat.lower_xy[0]) / splat.cell))
        iy = int(np.floor((y - splat.lower_xy[1]) / splat.cell))
        if not (0 <= ix < nx and 0 <= iy < ny):
            continue
        s, b = -int(vox.time[v]), int(vox.batch[v])
        ih = min(max(int(np.floor((z - splat.z_min) / splat.height_cell)), 0), h - 1)
        chans[b, s, :c, iy, ix] += f[v]
        count[b, s, iy, ix] += 1
        chans[b, s, c + 1 + ih, iy, ix] = 1.0
    chans[:, :, :c] /= np.maximum(count, 1)[:, :, None]
    chans[:, :, c] = np.log1p(count)
    # the 1x1 convolution's weight over the (slice, group) channels, from the module's parts
    w = np.zeros((splat.out_dim, t, c + 1 + h))
    w[:, :, :c] = splat.feature_weight.detach().double().numpy().transpose(1, 0, 2)
    w[:, :, c] = splat.count_weight.detach().double().numpy().T
    w[:, :, c + 1 :] = (
        splat.height_weight.detach().double().numpy().reshape(t, h, -1).transpose(2, 0, 1)
    )
    x = torch.tensor(chans.reshape(b_n, -1, ny, nx))
    weight = torch.tensor(w.reshape(splat.out_dim, -1, 1, 1))
    return F.conv2d(x, weight, splat.bias.detach().double())


def test_splat_is_time_as_channels_then_a_1x1_conv():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = 80
    splat = TimeSliceSplat(3, 5, 3, (-2.0, -1.0), 0.5, (4, 6), (-1.0, 1.0), 0.5)
    xyz = np.stack(
        [rng.uniform(-2.2, 1.2, n), rng.uniform(-1.1, 1.1, n), rng.uniform(-1.3, 1.3, n)], 1
    )  # some outside x/y (dropped) and outside z (nearest height bin)
    vox = _vox(rng.normal(size=(n, 3)), xyz, -rng.integers(0, 3, n), rng.integers(0, 2, n), 2)
    got = splat(vox)
    assert got.shape == (2, 5, 4, 6) and got.dtype == torch.float32
    want = _explicit_time_channels(splat, vox)
    torch.testing.assert_close(got.double(), want, atol=1e-5, rtol=1e-5)
    got.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in splat.parameters())


def test_moving_object_changes_the_bev_features_across_slices():
    """A box of voxels at x = 4 m in slice -1 and x = 5 m in slice 0 (moving +x) and the same
    box moving -x (positions of the two slices swapped): identical voxel features, so only the
    time channels can tell them apart. A time-pooled splat (TOP's ports: sum over t) cannot."""
    torch.manual_seed(0)
    grid = np.stack(np.meshgrid(np.arange(4) * 0.25, np.arange(4) * 0.25, indexing="ij"), -1)
    box = grid.reshape(-1, 2)

    def scene(x_now, x_before):
        xy = np.concatenate([box + [x_now, 0.0], box + [x_before, 0.0]])
        xyz = np.concatenate([xy, np.zeros((len(xy), 1))], 1)
        time = np.r_[np.zeros(len(box)), -np.ones(len(box))]
        return _vox(np.ones((len(xyz), 4)), xyz, time)

    splat = TimeSliceSplat(4, 8, 2, (0.0, -2.0), 1.0, (4, 8), (-1.0, 1.0), 1.0)
    fwd, bwd, static = scene(5.0, 4.0), scene(4.0, 5.0), scene(5.0, 5.0)
    a, b, c = splat(fwd), splat(bwd), splat(static)
    moved = (a - b).abs().sum(1)[0]  # (Y, X)
    assert moved[2, 4] > 1e-3 and moved[2, 5] > 1e-3  # both cells the box crossed differ
    assert float(moved.sum()) == pytest.approx(float(moved[2, 4] + moved[2, 5]), rel=1e-6)
    assert (a - c).abs().sum() > 1e-3  # moving vs static differ too

    # the same input summed over slices (TOP's ports) is the same map for both directions
    def pooled(vox):
        return _vox(vox.features, vox.xyz, torch.zeros_like(vox.time))

    one = TimeSliceSplat(4, 8, 1, (0.0, -2.0), 1.0, (4, 8), (-1.0, 1.0), 1.0)
    torch.testing.assert_close(one(pooled(fwd)), one(pooled(bwd)))
    # and the full neck keeps the difference
    neck = BEVNeck(
        4, 3, (0.0, -2.0), 1.0, (4, 8), hidden=8, n_layers=2, time_slices=2, z_range=(-1.0, 1.0)
    ).eval()
    assert (neck(fwd) - neck(bwd)).abs().sum() > 1e-4


def test_voxel_features_from_voxelize_give_centres_and_times():
    pts = torch.tensor([[0.05, -0.31, 1.02], [3.99, 2.0, -0.5], [0.06, -0.33, 1.01]])
    vox = voxelize(pts, torch.tensor([0, -2, 0]), torch.tensor([0, 1, 0]), voxel_size=0.1)
    vf = VoxelFeatures.from_voxels(vox, torch.arange(vox.num_voxels)[:, None].float(), 0.1)
    assert vf.batch_size == 2 and len(vf.xyz) == 2  # points 0 and 2 share a voxel
    for p, t, b in ((pts[0], 0, 0), (pts[1], -2, 1)):
        k = int(torch.nonzero(vf.batch == b)[0])
        want = (torch.floor(p.double() / 0.1) + 0.5) * 0.1
        torch.testing.assert_close(vf.xyz[k].double(), want, atol=1e-6, rtol=0)
        assert int(vf.time[k]) == t
    assert vf.xyz.dtype == torch.float32


def test_splat_refuses_time_slices_it_has_no_channels_for():
    splat = TimeSliceSplat(2, 3, 2, (0.0, 0.0), 1.0, (2, 2), (0.0, 1.0), 1.0)
    with pytest.raises(ValueError, match="time_slices"):
        splat(_vox(np.ones((1, 2)), [[0.5, 0.5, 0.5]], [-2]))


# -- half-precision inputs (CUDA autocast): accumulated in float32 -----------------------------
def test_splat_accumulates_in_float32():
    """3000 voxels in one cell: a float16 count stops at 2048 (2049 = 2048 + 1 rounds down)."""
    n = 3000
    feats = torch.full((n, 2), 0.1, dtype=torch.float16)
    feats[:, 1] = torch.linspace(-1, 1, n, dtype=torch.float16)
    splat = TimeSliceSplat(2, 3, 1, (0.0, 0.0), 1.0, (2, 2), (0.0, 1.0), 1.0)
    with torch.no_grad():  # output 0, 1: the mean feature; output 2: log(1 + count)
        for p in splat.parameters():
            p.zero_()
        splat.feature_weight[0, :2] = torch.eye(2)
        splat.count_weight[0, 2] = 1.0
    vox = _vox(feats, torch.full((n, 3), 0.5), torch.zeros(n))
    out = splat(vox)
    assert out.dtype == torch.float32
    assert out[0, 2, 0, 0].item() == pytest.approx(np.log1p(n), rel=1e-6)
    # a float16 sum would be off by ~1e-3 here
    torch.testing.assert_close(out[0, :2, 0, 0], feats.float().mean(0), atol=1e-5, rtol=1e-4)
    assert out[0, :, 1, 1].abs().sum() == 0  # empty cells stay 0


# -- neck and receptive field ------------------------------------------------------------------
def test_neck_shapes_and_gradient():
    neck = BEVNeck(4, 6, (0.0, 0.0), 1.0, (3, 5), hidden=8, n_layers=3, time_slices=2)
    f = torch.randn(10, 4, requires_grad=True)
    xyz = torch.cat([torch.rand(10, 2) * 3, torch.zeros(10, 1)], 1)
    out = neck(_vox(f, xyz, torch.randint(0, 2, (10,)).neg()))
    assert out.shape == (1, 6, 3, 5)
    out.sum().backward()
    assert f.grad is not None and f.grad.abs().sum() > 0


def test_context_stage_widens_the_receptive_field():
    torch.manual_seed(0)
    shape = (24, 20)
    for levels, reach in ((0, False), (3, True)):
        neck = BEVNeck(4, 3, (0.0, 0.0), 1.0, shape, hidden=8, n_layers=2, context_levels=levels)
        neck.eval()  # BN with running stats: a change at the voxel is the only signal
        x = torch.randn(1, 4, requires_grad=True)
        out = neck(_vox(x, [[2.5, 2.5, 0.0]], [0]))  # one voxel in cell (2, 2)
        assert out.shape == (1, 3, *shape)
        out[0, :, 20, 17].sum().backward()  # a cell 15+ cells away from the voxel
        assert (x.grad.abs().sum() > 0) == reach


@pytest.mark.parametrize(("layers", "levels"), [(5, 0), (2, 1), (3, 2)])
def test_receptive_radius_is_what_a_full_neck_sees(layers, levels):
    """The real neck (positive random weights, so no ReLU hides a path): a voxel r cells away
    in any direction reaches the output cell."""
    r = receptive_radius(layers, levels)
    if levels == 0:
        assert r == layers  # 3x3 convs: one cell per layer
    torch.manual_seed(1)
    size = 2 * r + 9
    neck = BEVNeck(
        2, 2, (0.0, 0.0), 1.0, (size, size), hidden=6, n_layers=layers, context_levels=levels
    ).eval()
    with torch.no_grad():
        for p in neck.parameters():
            p.abs_()
    c = size // 2
    for dx, dy in ((r, 0), (-r, r), (0, -r), (r, r)):
        x = torch.ones(1, 2, requires_grad=True)
        out = neck(_vox(x, [[c + dx + 0.5, c + dy + 0.5, 0.0]], [0]))
        out[0, :, c, c].sum().backward()
        assert x.grad.abs().sum() > 0, (dx, dy)
    if levels == 0:  # and one cell further nothing (plain convs have a hard edge)
        x = torch.ones(1, 2, requires_grad=True)
        neck(_vox(x, [[c + r + 1.5, c + 0.5, 0.0]], [0]))[0, :, c, c].sum().backward()
        assert x.grad.abs().sum() == 0


def test_uncovered_share_counts_queries_with_no_site_in_reach():
    sites = torch.tensor([[0.5, 0.5], [9.5, 9.5]])
    queries = torch.tensor([[0.5, 0.5], [2.5, 0.5], [3.5, 0.5], [5.5, 5.5], [50.0, 0.0]])
    zero = torch.zeros(5, dtype=torch.long)
    args = (sites, torch.zeros(2, dtype=torch.long), 1, (0.0, 0.0), 1.0, (10, 10))
    # radius 0: only the query in the site's own cell is covered (the last is outside the area)
    assert uncovered_share(queries, zero, *args, radius=0) == pytest.approx(3 / 4)
    assert uncovered_share(queries, zero, *args, radius=2) == pytest.approx(2 / 4)
    assert uncovered_share(queries, zero, *args, radius=4) == pytest.approx(0.0)
    # a site of another sample does not count
    other = (sites, torch.ones(2, dtype=torch.long), 2, (0.0, 0.0), 1.0, (10, 10))
    assert uncovered_share(queries, zero, *other, radius=9) == pytest.approx(1.0)


# -- bilinear reads ----------------------------------------------------------------------------
def _bilinear_reference(bev, x, y, b, lower, cell):
    """Explicit 4-corner interpolation with cell centres at lower + (i + 0.5) cell, 0 outside."""
    _, _, ny, nx = bev.shape
    fx, fy = (x - lower[0]) / cell - 0.5, (y - lower[1]) / cell - 0.5
    x0, y0 = int(np.floor(fx)), int(np.floor(fy))
    out = np.zeros(bev.shape[1])
    for cx, cy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
        w = (1 - abs(fx - cx)) * (1 - abs(fy - cy))
        if 0 <= cx < nx and 0 <= cy < ny:
            out += w * bev[b, :, cy, cx]
    return out


def test_bilinear_matches_explicit_interpolation():
    rng = np.random.default_rng(0)
    bev = torch.tensor(rng.normal(size=(3, 4, 5, 7)))
    lower, cell = (-3.5, -2.5), 1.0
    xy = torch.tensor(rng.uniform(-4.5, 4.5, size=(60, 2)))
    batch = torch.tensor(rng.integers(0, 3, size=60))  # unsorted, uneven counts
    got = bilinear_lookup(bev, xy, batch, lower, cell).numpy()
    for i in range(60):
        ref = _bilinear_reference(bev.numpy(), *xy[i].tolist(), int(batch[i]), lower, cell)
        np.testing.assert_allclose(got[i], ref, atol=1e-12)
    # gradients reach both the map and the query positions (UnO's learned offsets)
    bev.requires_grad_(True)
    xy.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda m, p: bilinear_lookup(m, p, batch, lower, cell), (bev, xy), atol=1e-6
    )


def test_bilinear_lookup_reads_half_maps_at_float32_positions():
    """A ramp map in fp16 read at positions between cell centres: exact to fp16 map values."""
    nx = 400
    ramp = torch.arange(nx, dtype=torch.float32).repeat(4, 1)[None, None]  # value = ix
    xy = torch.tensor([[350.25, 1.5], [399.5 - 0.3, 2.5]], dtype=torch.float32)
    got = bilinear_lookup(ramp.half(), xy, torch.zeros(2, dtype=torch.long), (0.0, 0.0), 1.0)
    assert got.dtype == torch.float32
    # cell centres at ix + 0.5: position x reads value x - 0.5 (fp16 holds integers <= 2048)
    torch.testing.assert_close(got[:, 0], xy[:, 0] - 0.5, atol=1e-3, rtol=0)
