"""Bird's-eye-view neck of the dense baselines (4DOcc, UnO): the encoder's voxel features of every
input time slice splatted into a dense BEV grid, then 2D convolutions.

4DOcc and UnO query a feature map anywhere in the bounded area, including empty space and future
times. As in the TOP authors' ports, the map is built from the 4D UNet's sparse voxel output over
**all input time slices** (:class:`VoxelFeatures`), not from the current scan's points alone.
Time is kept **as channels** (:class:`TimeSliceSplat`): per BEV cell and time slice the mean
feature of its voxels, ``log(1 + their number)`` and the binary occupancy of each height bin
(the original 4DOcc's input), projected by one 1x1 convolution. TOP's ports sum-pooled over time
instead, which makes the map invariant to permuting the slices: an object moving +x and one
moving -x through the same cells give the same map unless the encoder writes the direction into
every voxel's features. A multi-scale context stage (:class:`_ContextUNet`) then widens the
receptive field before the plain 3x3 stack (``BEVNeck.receptive_radius`` measures it), so that
cells far from any voxel still see features. Only the encoder transfers to fine-tuning; the neck
is discarded.

Layout: ``(B, C, Y, X)``; BEV cell ``(iy, ix)`` covers
``[x_min + ix * cell, x_min + (ix + 1) * cell) x [y_min + iy * cell, ...)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from topmos.models.voxelize import Voxels


@dataclass
class VoxelFeatures:
    """The encoder's output at its sparse 4D sites, all input time slices.

    features: (V, C); xyz: (V, 3) voxel centres in metres (the augmented current frame, at least
    float32); time: (V,) int64 input time index (0 = current scan, -1, -2, ... earlier ones, in
    scan steps); batch: (V,) int64 sample of each voxel; batch_size: B.
    """

    features: torch.Tensor
    xyz: torch.Tensor
    time: torch.Tensor
    batch: torch.Tensor
    batch_size: int

    @classmethod
    def from_voxels(
        cls, voxels: Voxels, features: torch.Tensor, voxel_size: float
    ) -> VoxelFeatures:
        """Voxel centres and time indices of ``voxels`` (``voxelize``'s shifted indices undone)."""
        idx = voxels.indices.long()
        origin = voxels.origin.to(idx.device).long()
        grid = idx[:, 1:] + origin  # (V, 4) [x, y, z, t] in voxel units / scan steps
        xyz = (grid[:, :3].to(torch.float64) + 0.5) * voxel_size
        return cls(features, xyz.to(torch.float32), grid[:, 3], idx[:, 0], voxels.batch_size)

    def with_features(self, features: torch.Tensor) -> VoxelFeatures:
        """The same sites with other features (e.g. detached copies for a decoder benchmark)."""
        return VoxelFeatures(features, self.xyz, self.time, self.batch, self.batch_size)


class TimeSliceSplat(nn.Module):
    """Voxel features of ``time_slices`` input slices -> one BEV map, time as channels.

    Per BEV cell and slice ``s`` (time index ``-s``): the mean feature of the slice's voxels in
    the cell (``in_dim``), ``log(1 + their number)`` (1) and the binary occupancy of the
    ``n_heights`` height bins of ``height_cell`` m from ``z_min`` (voxels outside the bins count in
    the nearest one), i.e. ``T (in_dim + 1 + n_heights)`` channels, then a 1x1 convolution to
    ``out_dim``. Computed without building those channels (at 0.2 m they would be 700 x 700 x 1044
    per sample): the convolution is linear, so each voxel's ``W_s f / n(cell, s)`` and each
    occupied (cell, slice, height) bin's ``E[s, h]`` are scattered into the cells directly.
    Sums are accumulated in at least float32. Voxels outside the area are dropped.

    ``forward(VoxelFeatures) -> (B, out_dim, Y, X)``.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        time_slices: int,
        lower_xy: tuple[float, float],
        cell: float,
        shape_yx: tuple[int, int],
        z_range: tuple[float, float],
        height_cell: float,
    ):
        super().__init__()
        if time_slices < 1:
            raise ValueError(f"TimeSliceSplat: time_slices must be >= 1, got {time_slices}")
        if not z_range[1] > z_range[0] or height_cell <= 0:
            raise ValueError(f"TimeSliceSplat: bad height bins {z_range}, {height_cell} m")
        self.in_dim, self.out_dim, self.time_slices = int(in_dim), int(out_dim), int(time_slices)
        self.lower_xy = (float(lower_xy[0]), float(lower_xy[1]))
        self.cell = float(cell)
        self.shape_yx = (int(shape_yx[0]), int(shape_yx[1]))
        self.z_min, self.height_cell = float(z_range[0]), float(height_cell)
        self.n_heights = max(1, math.ceil((z_range[1] - z_range[0]) / height_cell - 1e-6))
        t, h = self.time_slices, self.n_heights
        # the 1x1 convolution's weight, split by input channel group (nn.Linear's default bound)
        bound = 1.0 / math.sqrt(t * (in_dim + 1 + h))
        self.feature_weight = nn.Parameter(torch.empty(t, out_dim, in_dim).uniform_(-bound, bound))
        self.count_weight = nn.Parameter(torch.empty(t, out_dim).uniform_(-bound, bound))
        self.height_weight = nn.Parameter(torch.empty(t * h, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_dim).uniform_(-bound, bound))

    def slice_of(self, vox: VoxelFeatures) -> torch.Tensor:
        """(V,) int64 slice index ``-time``; raises if a voxel's slice is beyond ``time_slices``."""
        s = -vox.time.long()
        if len(s) and (int(s.min()) < 0 or int(s.max()) >= self.time_slices):
            raise ValueError(
                f"BEV neck: input time indices {int(-s.max())}..{int(-s.min())} do not fit its "
                f"{self.time_slices} time slices (0..{1 - self.time_slices}); set "
                "pretext.time_slices to the run's data.window.n_input"
            )
        return s

    def cells(self, vox: VoxelFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        """``keep`` (V,) bool, inside the area and batch; flat cells ``(b * Y + iy) * X + ix`` of
        the kept voxels."""
        ny, nx = self.shape_yx
        xy = vox.xyz[:, :2].to(torch.float64)
        ix = torch.floor((xy[:, 0] - self.lower_xy[0]) / self.cell).long()
        iy = torch.floor((xy[:, 1] - self.lower_xy[1]) / self.cell).long()
        b = vox.batch.long()
        keep = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (b >= 0) & (b < vox.batch_size)
        return keep, (b[keep] * ny + iy[keep]) * nx + ix[keep]

    def forward(self, vox: VoxelFeatures) -> torch.Tensor:
        f = vox.features
        if f.ndim != 2 or f.shape[1] != self.in_dim:
            raise ValueError(f"BEV neck: features must be (V, {self.in_dim}), got {tuple(f.shape)}")
        n = len(f)
        if vox.xyz.shape != (n, 3) or vox.time.shape != (n,) or vox.batch.shape != (n,):
            raise ValueError(
                f"BEV neck: xyz (V, 3), time (V,), batch (V,) expected for V = {n}, got "
                f"{tuple(vox.xyz.shape)}, {tuple(vox.time.shape)}, {tuple(vox.batch.shape)}"
            )
        t, h = self.time_slices, self.n_heights
        ny, nx = self.shape_yx
        n_cells = vox.batch_size * ny * nx
        acc = torch.promote_types(f.dtype, torch.float32)
        s_all = self.slice_of(vox)
        keep, cell = self.cells(vox)
        s = s_all[keep]
        z = vox.xyz[keep, 2].to(torch.float64)
        ih = torch.floor((z - self.z_min) / self.height_cell).long().clamp_(0, h - 1)
        # voxels per (cell, slice), and the occupied (cell, slice, height) bins
        cs, cs_of, cs_count = torch.unique(cell * t + s, return_inverse=True, return_counts=True)
        csh = torch.unique((cell * t + s) * h + ih)
        out = f.new_zeros(n_cells, self.out_dim, dtype=acc)
        inv_count = 1.0 / cs_count.to(acc)
        for k in range(t):  # per slice: its own projection of the features, mean per cell
            rows = torch.nonzero(s == k, as_tuple=False).squeeze(1)
            if len(rows) == 0:
                continue
            src = torch.nonzero(keep, as_tuple=False).squeeze(1).index_select(0, rows)
            w = self.feature_weight[k]  # (autocast casts both operands to its dtype anyway)
            proj = F.linear(f.index_select(0, src).to(w.dtype), w).to(acc)
            proj = proj * inv_count.index_select(0, cs_of.index_select(0, rows))[:, None]
            out.index_add_(0, cell.index_select(0, rows), proj)
        out.index_add_(
            0, cs // t, torch.log1p(cs_count.to(acc))[:, None] * self.count_weight[cs % t].to(acc)
        )
        out.index_add_(0, csh // (t * h), self.height_weight[csh % (t * h)].to(acc))
        out += self.bias.to(acc)  # in place: at 0.2 m this map is ~1 GB per sample
        return out.view(vox.batch_size, ny, nx, self.out_dim).permute(0, 3, 1, 2).contiguous()


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class _ContextUNet(nn.Module):
    """Residual multi-scale context: ``levels`` stride-2 stages down, bilinear up, skip sums.

    Widens the receptive field of the BEV neck (3x3 convs at 0.2 m see +-1 m after 5 layers) so
    that empty cells far from any voxel get context. (B, C, Y, X) -> (B, C, Y, X); any Y, X.
    """

    def __init__(self, channels: int, levels: int):
        super().__init__()
        self.down = nn.ModuleList(
            [
                nn.Sequential(
                    _conv_bn_relu(channels, channels, 2), _conv_bn_relu(channels, channels)
                )
                for _ in range(levels)
            ]
        )
        self.fuse = nn.ModuleList([_conv_bn_relu(channels, channels) for _ in range(levels)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [x]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips[-1]
        for lvl in range(len(self.down) - 1, -1, -1):
            up = F.interpolate(y, size=skips[lvl].shape[-2:], mode="bilinear", align_corners=False)
            y = self.fuse[lvl](up + skips[lvl])
        return y


def _conv_stack(hidden: int, out_dim: int, n_layers: int, context_levels: int) -> list[nn.Module]:
    """The neck after the splat: the context stage (if any), then ``n_layers`` 3x3 convs."""
    layers: list[nn.Module] = []
    if context_levels:
        layers.append(_ContextUNet(hidden, context_levels))
    for i in range(n_layers):
        last = i == n_layers - 1
        layers.append(nn.Conv2d(hidden, out_dim if last else hidden, 3, padding=1, bias=last))
        if not last:
            layers += [nn.BatchNorm2d(hidden), nn.ReLU(inplace=True)]
    return layers


@functools.cache
def receptive_radius(n_layers: int, context_levels: int) -> int:
    """Guaranteed receptive field of the neck's convolutions, in cells (Chebyshev radius).

    The largest ``r`` such that every cell within ``r`` of an output cell (a (2r+1)^2 square)
    influences it, for every alignment of the cell to the stride-2 grids: measured, not derived,
    as the gradient footprint of a one-channel copy of the stack with positive weights (which
    no cancellation can hide), minimised over the ``2**levels`` alignments.
    """
    stack = nn.Sequential(*_conv_stack(1, 1, n_layers, context_levels)).double().eval()
    with torch.no_grad():
        for m in stack.modules():
            if isinstance(m, nn.Conv2d):
                m.weight.fill_(1.0 / 9.0)
    bound = 3 * 2**context_levels + 2 ** (context_levels + 1) + n_layers + 4
    step = 2**context_levels  # a grid size the stride-2 levels halve exactly
    size = -(-(2 * bound + step + 1) // step) * step
    radius = bound
    for shift in range(2**context_levels):
        x = torch.ones(1, 1, size, size, dtype=torch.float64, requires_grad=True)
        c = bound + shift
        stack(x)[0, 0, c, c].backward()
        reach = x.grad[0, 0] > 0
        r = 0
        while r < bound and bool(reach[c - r - 1 : c + r + 2, c - r - 1 : c + r + 2].all()):
            r += 1
        radius = min(radius, r)
    if radius >= bound:
        raise RuntimeError(f"receptive_radius: footprint reached the test grid edge ({bound})")
    return radius


class BEVNeck(nn.Module):
    """:class:`TimeSliceSplat` to ``hidden`` channels, an optional multi-scale context stage, then
    ``n_layers`` 3x3 convs (BN + ReLU on all but the last) to ``out_dim``.

    ``context_levels``: stride-2 levels of the context stage (0: none, the TOP ports' plain
    stack). ``forward(VoxelFeatures) -> (B, out_dim, Y, X)``.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        lower_xy: tuple[float, float],
        cell: float,
        shape_yx: tuple[int, int],
        hidden: int = 128,
        n_layers: int = 5,
        context_levels: int = 0,
        time_slices: int = 6,
        z_range: tuple[float, float] = (-4.5, 4.5),
        height_cell: float | None = None,
    ):
        super().__init__()
        if n_layers < 1:
            raise ValueError(f"BEVNeck: n_layers must be >= 1, got {n_layers}")
        if context_levels < 0:
            raise ValueError(f"BEVNeck: context_levels must be >= 0, got {context_levels}")
        self.n_layers, self.context_levels = int(n_layers), int(context_levels)
        self.splat = TimeSliceSplat(
            in_dim,
            hidden,
            time_slices,
            lower_xy,
            cell,
            shape_yx,
            z_range,
            height_cell if height_cell is not None else cell,
        )
        self.net = nn.Sequential(*_conv_stack(hidden, out_dim, n_layers, context_levels))

    @property
    def lower_xy(self) -> tuple[float, float]:
        return self.splat.lower_xy

    @property
    def cell(self) -> float:
        return self.splat.cell

    @property
    def shape_yx(self) -> tuple[int, int]:
        return self.splat.shape_yx

    def receptive_radius(self) -> int:
        """Guaranteed receptive field of the convolutions in cells (:func:`receptive_radius`)."""
        return receptive_radius(self.n_layers, self.context_levels)

    def forward(self, vox: VoxelFeatures) -> torch.Tensor:
        return self.net(self.splat(vox))


def uncovered_share(
    query_xy: torch.Tensor,
    query_batch: torch.Tensor,
    site_xy: torch.Tensor,
    site_batch: torch.Tensor,
    batch_size: int,
    lower_xy: tuple[float, float],
    cell: float,
    shape_yx: tuple[int, int],
    radius: int,
) -> float:
    """Share of queries (in the area) whose BEV cell has no site within ``radius`` cells.

    query_xy (Q, 2), site_xy (S, 2) in metres, with their samples' indices; "within" is the
    (2 radius + 1)^2 square of cells around the query's cell (a receptive field of that radius).
    """
    ny, nx = shape_yx

    def index(xy: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ix = torch.floor((xy[:, 0].double() - lower_xy[0]) / cell).long()
        iy = torch.floor((xy[:, 1].double() - lower_xy[1]) / cell).long()
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (b >= 0) & (b < batch_size)
        return ok, (b.long() * ny + iy) * nx + ix

    ok, flat = index(site_xy, site_batch)
    occ = torch.zeros(batch_size * ny * nx)
    occ[flat[ok]] = 1.0
    occ = occ.view(batch_size, 1, ny, nx)
    if radius > 0:
        occ = F.max_pool2d(occ, 2 * radius + 1, stride=1, padding=radius)
    ok, flat = index(query_xy, query_batch)
    if not bool(ok.any()):
        return float("nan")
    return float((occ.reshape(-1)[flat[ok]] == 0).float().mean())


def bilinear_lookup(
    bev: torch.Tensor,
    xy: torch.Tensor,
    batch: torch.Tensor,
    lower_xy: tuple[float, float],
    cell: float,
) -> torch.Tensor:
    """Bilinear read of a BEV map at metric positions (cell centres as samples, zero outside).

    bev: (B, C, Y, X); xy: (Q, 2) metres; batch: (Q,) int64 sample of each query (any order).
    Returns (Q, C). Differentiable w.r.t. both ``bev`` and ``xy``. Uses ``grid_sample`` on the
    queries grouped per sample (its backward keeps no per-corner (Q, C) copies, which matters for
    the millions of UnO queries of a batch). Sampled in at least float32 (a half-precision map is
    cast; the result has that dtype): a float16 grid position is ~0.2 cells coarse at the edge of
    a 350-cell map.
    """
    dt = torch.promote_types(torch.promote_types(bev.dtype, xy.dtype), torch.float32)
    bev, xy = bev.to(dt), xy.to(dt)
    b, c, ny, nx = bev.shape
    q = len(xy)
    if q == 0:
        return bev.new_zeros(0, c)
    batch = batch.long()
    # normalised coordinates, align_corners=False: -1 / +1 are the outer cell edges
    g = torch.stack(
        [
            (xy[:, 0] - lower_xy[0]) / (nx * cell) * 2.0 - 1.0,
            (xy[:, 1] - lower_xy[1]) / (ny * cell) * 2.0 - 1.0,
        ],
        dim=1,
    ).to(dt)
    order = torch.argsort(batch, stable=True)
    sb = batch[order]
    counts = torch.bincount(sb, minlength=b)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(q, device=xy.device) - starts[sb]
    padded = g.new_zeros(b, int(counts.max()), 2)
    padded = padded.index_put((sb, slot), g[order])
    out = F.grid_sample(bev, padded[:, None], mode="bilinear", align_corners=False)  # (B,C,1,Qm)
    vals = out[:, :, 0].permute(0, 2, 1)[sb, slot]  # (Q, C) in sorted order
    return vals.new_empty(q, c).index_put((order,), vals)
