"""Bird's-eye-view neck: per-point features splatted into a dense BEV grid, then 2D convolutions.

The dense baselines (4DOcc, UnO) query a feature map anywhere in the bounded area, including
empty space and future times. TOP's ports build it from the 4D UNet's sparse voxel output over all
time slices (strided sparse convs, sum-pooled over z and t). topmos' encoder hands the pre-text
tasks the features of the *current* scan's points only, so this neck scatter-means those features
into BEV cells, adds a ``log(1 + count)`` occupancy channel (so empty cells are distinguishable
from cells with zero-valued features), and propagates them with 3x3 convolutions. This is a
documented deviation from the originals (baselines.md, section 4); only the encoder transfers to
fine-tuning, the neck is discarded.

Layout: ``(B, C, Y, X)``; BEV cell ``(iy, ix)`` covers
``[x_min + ix * cell, x_min + (ix + 1) * cell) x [y_min + iy * cell, ...)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def splat_bev(
    features: torch.Tensor,
    xy: torch.Tensor,
    batch: torch.Tensor,
    batch_size: int,
    lower_xy: tuple[float, float],
    cell: float,
    shape_yx: tuple[int, int],
) -> torch.Tensor:
    """Scatter-mean point features into BEV cells.

    features: (N, C); xy: (N, 2) positions in metres; batch: (N,) int64 sample of each point.
    Points outside the area are dropped. Returns (B, C + 1, Y, X): the mean feature of the points
    in each cell (0 where empty) and, as the last channel, ``log(1 + number of points)``, in at
    least float32: sums and counts are accumulated in float32 even for half-precision features
    (float16 counts stop being exact at 2048, and sums of many features lose their low bits).
    """
    if features.ndim != 2 or xy.shape != (len(features), 2) or batch.shape != (len(features),):
        raise ValueError(
            f"splat_bev: features (N, C), xy (N, 2), batch (N,) expected, got "
            f"{tuple(features.shape)}, {tuple(xy.shape)}, {tuple(batch.shape)}"
        )
    ny, nx = shape_yx
    c = features.shape[1]
    ix = torch.floor((xy[:, 0].to(torch.float64) - lower_xy[0]) / cell).long()
    iy = torch.floor((xy[:, 1].to(torch.float64) - lower_xy[1]) / cell).long()
    keep = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (batch >= 0) & (batch < batch_size)
    flat = (batch[keep].long() * ny + iy[keep]) * nx + ix[keep]
    n_cells = batch_size * ny * nx
    acc = torch.promote_types(features.dtype, torch.float32)
    summed = features.new_zeros(n_cells, c, dtype=acc).index_add_(0, flat, features[keep].to(acc))
    count = features.new_zeros(n_cells, dtype=acc).index_add_(
        0, flat, features.new_ones(len(flat), dtype=acc)
    )
    mean = summed / count.clamp_min(1.0)[:, None]
    out = torch.cat([mean, torch.log1p(count)[:, None]], dim=1)
    return out.view(batch_size, ny, nx, c + 1).permute(0, 3, 1, 2).contiguous()


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class _ContextUNet(nn.Module):
    """Residual multi-scale context: ``levels`` stride-2 stages down, bilinear up, skip sums.

    Widens the receptive field of the BEV neck (3x3 convs at 0.2 m see +-1 m after 5 layers) so
    that empty cells far from any point get context. (B, C, Y, X) -> (B, C, Y, X); any Y, X.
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


class BEVNeck(nn.Module):
    """Splat, a 1x1 projection, an optional multi-scale context stage, then ``n_layers`` 3x3
    convs (BN + ReLU on all but the last).

    ``in_dim``: point-feature width; ``out_dim``: output channels; ``hidden``: width of the 3x3
    stack; ``context_levels``: stride-2 levels of the context stage (0: none, the TOP ports'
    plain stack). ``forward(features, xy, batch, batch_size) -> (B, out_dim, Y, X)``.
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
    ):
        super().__init__()
        if n_layers < 1:
            raise ValueError(f"BEVNeck: n_layers must be >= 1, got {n_layers}")
        if context_levels < 0:
            raise ValueError(f"BEVNeck: context_levels must be >= 0, got {context_levels}")
        self.lower_xy = (float(lower_xy[0]), float(lower_xy[1]))
        self.cell = float(cell)
        self.shape_yx = (int(shape_yx[0]), int(shape_yx[1]))
        layers: list[nn.Module] = [nn.Conv2d(in_dim + 1, hidden, 1)]
        if context_levels:
            layers.append(_ContextUNet(hidden, context_levels))
        for i in range(n_layers):
            last = i == n_layers - 1
            layers.append(nn.Conv2d(hidden, out_dim if last else hidden, 3, padding=1, bias=last))
            if not last:
                layers += [nn.BatchNorm2d(hidden), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*layers)

    def forward(
        self, features: torch.Tensor, xy: torch.Tensor, batch: torch.Tensor, batch_size: int
    ) -> torch.Tensor:
        bev = splat_bev(features, xy, batch, batch_size, self.lower_xy, self.cell, self.shape_yx)
        return self.net(bev)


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
