"""UnO (Agro et al., CVPR 2024): a 4D occupancy field learned from present and future rays.

Targets (per sample, numpy, after the sample's augmentation): for the current sweep (t = 0,
sensor at the frame origin) and the future sweeps ``sample.adjacent`` with offset 1..n_future,
``rays_per_sweep`` returns chosen uniformly; along each ray ``n_free`` samples uniform on the
segment sensor -> return (free) and ``n_occupied`` uniform in ``[r, r + epsilon]`` behind the
return (occupied), :func:`topmos.geometry.rays.free_occupied_samples`. Every query is
``(x, y, z, t)`` with ``t`` the sweep's time in seconds relative to the current scan. Returns and
origins are transformed by the sample's ``aug`` before sampling (TOP's port did not; baselines.md
3.7), and queries outside the bounded area are dropped so that every label has features.

Decoder (TOP's port of UnO, baselines.md 3.3, with its collapsed residual blocks fixed to
Linear-ReLU-Linear): a BEV feature map ``Z`` (:class:`topmos.models.bev.BEVNeck` over the current
points' features), ``z_q = bilinear(Z, x, y)``; an offset MLP on ``(enc(q), z_q)`` predicts
``n_offsets`` xy offsets (metres) for a second bilinear read; a residual MLP on ``enc(q)`` and
``[z_q, z_offsets]`` gives the occupancy logit; binary cross-entropy, mean over queries.
``enc(q)`` is the 4D sine-cosine encoding :func:`topmos.models.encoding.positional_encoding_4d`
of ``(x, y, z, t)`` (TOP's port fed raw coordinates to a Linear layer).

Deviation (baselines.md section 4): the BEV map comes from the current points' features only,
not the 4D UNet's voxel output over all time slices; future occupancy is decoded from it with
``t`` as an input. Future sensor poses place the future rays (fine for pre-training).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from topmos.config.window import Box
from topmos.geometry.augment import Augmentation
from topmos.geometry.grid import BoxGrid
from topmos.geometry.rays import choose_rays, free_occupied_samples
from topmos.models.bev import BEVNeck, bilinear_lookup
from topmos.models.encoding import positional_encoding_4d
from topmos.pretext.base import (
    PretextConfig,
    PretextTask,
    batch_ids,
    concat_with_offsets,
    coordinate_dtype,
    zero_loss,
)


class UnoConfig(PretextConfig):
    """UnO settings; defaults are TOP's (baselines.md 3.5): 0.4 m BEV, 7 sweeps, 940 rays/sweep."""

    area: Box = Box(x=(-70.0, 70.0), y=(-70.0, 70.0), z=(-5.0, 5.0))
    bev_cell: float = Field(0.4, gt=0)  # m
    n_future: int = Field(6, ge=0)  # future sweeps besides the current one
    rays_per_sweep: int = Field(940, ge=1)
    n_free: int = Field(10, ge=1)
    n_occupied: int = Field(10, ge=1)
    epsilon: float = Field(0.1, gt=0)  # m, occupied buffer behind each return
    bev_channels: int = Field(128, ge=1)
    neck_layers: int = Field(5, ge=1)
    context_levels: int = Field(0, ge=0)  # multi-scale context stage in the neck (0 = TOP's)
    hidden: int = Field(16, ge=1)  # decoder width (TOP: 16)
    n_offsets: int = Field(1, ge=0)  # learned offsets for a second lookup (TOP: 1; 0 disables)
    pos_dim: int = Field(64, ge=8, multiple_of=8)  # width of the (x, y, z, t) encoding
    time_scale: float = Field(2.0, gt=0)  # encoding units per second (2 Hz keyframes: 1 per step)

    def grid(self) -> BoxGrid:
        """The BEV grid (one cell in z spanning the whole height)."""
        (x0, y0, z0), (x1, y1, _) = self.area.lower, self.area.upper
        return BoxGrid((x0, y0, z0), (x1, y1, z0 + self.bev_cell), self.bev_cell)


class _Residual(nn.Module):
    """Linear-ReLU-Linear (TOP's version collapsed to one layer by duplicate OrderedDict keys)."""

    def __init__(self, d: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class UnoDecoder(nn.Module):
    """Implicit occupancy decoder: offsets for a second BEV read, then a residual MLP.

    ``forward(bev (B, C, Y, X), query (Q, 4), batch (Q,)) -> (Q,)`` occupancy logits; query is
    ``(x, y, z, t)`` in metres and seconds.
    """

    def __init__(
        self,
        bev_channels: int,
        lower_xy: tuple[float, float],
        cell: float,
        hidden: int = 16,
        n_offsets: int = 1,
        pos_dim: int = 64,
        time_scale: float = 2.0,
    ):
        super().__init__()
        self.lower_xy, self.cell = lower_xy, cell
        self.n_offsets, self.pos_dim, self.time_scale = n_offsets, pos_dim, time_scale
        h = hidden
        if n_offsets > 0:
            self.off_pos = nn.Linear(pos_dim, h)
            self.off_feat = nn.Linear(bev_channels, h)
            self.off_block = _Residual(h)
            self.off_out = nn.Linear(h, 2 * n_offsets)
            nn.init.zeros_(self.off_out.weight)  # start at the query itself
            nn.init.zeros_(self.off_out.bias)
        self.occ_pos = nn.Linear(pos_dim, h)
        self.occ_feat = nn.Linear(bev_channels * (1 + n_offsets), h)
        self.blocks = nn.ModuleList([_Residual(h) for _ in range(3)])
        self.out = nn.Linear(h, 1)

    def encode(self, query: torch.Tensor) -> torch.Tensor:
        # xyz scaled to 0.1 m units, t to keyframe steps (the encoding's own conventions)
        xyzt = torch.cat([query[:, :3], query[:, 3:4] * self.time_scale], dim=1)
        return positional_encoding_4d(xyzt, self.pos_dim).to(query.dtype)

    def forward(self, bev: torch.Tensor, query: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        # bilinear reads in (at least) float32: cast the map once for both lookups; a half
        # precision sampling grid would be 7 cm coarse at the edge of a 140 m map
        bev = bev.to(torch.promote_types(bev.dtype, torch.float32))
        enc = self.encode(query)
        z_q = bilinear_lookup(bev, query[:, :2], batch, self.lower_xy, self.cell)
        feats = [z_q]
        if self.n_offsets > 0:
            h = self.off_pos(enc) + self.off_feat(z_q)
            h = torch.relu(h + self.off_block(h))
            delta = self.off_out(h).view(-1, self.n_offsets, 2)  # metres
            for k in range(self.n_offsets):
                xy = query[:, :2] + delta[:, k]
                feats.append(bilinear_lookup(bev, xy, batch, self.lower_xy, self.cell))
        a = self.occ_pos(enc)
        b = self.occ_feat(torch.cat(feats, dim=1))
        h = torch.relu(a + b + self.blocks[0](a + b))
        h = torch.relu(h + self.blocks[1](h + b))
        h = torch.relu(h + self.blocks[2](h + b))
        return self.out(h)[:, 0]


class UnoTask(PretextTask):
    """UnO's 4D occupancy-field objective on a BEV map of current-point features."""

    name = "uno"
    config_class = UnoConfig
    config: UnoConfig

    def __init__(self, feature_dim: int, config: UnoConfig | None = None):
        super().__init__(feature_dim, config)
        cfg = self.config
        self.grid = cfg.grid()
        _, ny, nx = self.grid.shape_zyx
        lower_xy = cfg.area.lower[:2]
        self.neck = BEVNeck(
            feature_dim,
            cfg.bev_channels,
            lower_xy=lower_xy,
            cell=cfg.bev_cell,
            shape_yx=(ny, nx),
            hidden=cfg.bev_channels,
            n_layers=cfg.neck_layers,
            context_levels=cfg.context_levels,
        )
        self.decoder = UnoDecoder(
            cfg.bev_channels,
            lower_xy,
            cfg.bev_cell,
            hidden=cfg.hidden,
            n_offsets=cfg.n_offsets,
            pos_dim=cfg.pos_dim,
            time_scale=cfg.time_scale,
        )

    def make_targets(
        self,
        sample: Any,
        aug: Augmentation,
        rng: np.random.Generator,
        cache_entry: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """Balanced free / occupied queries of the present and future sweeps (augmented frame).

        Returns ``points`` (N, 3) f32 (current points, for the BEV splat), ``query`` (Q, 4) f32
        ``(x, y, z, t)`` (metres, seconds), ``label`` (Q,) f32 (1 occupied, 0 free), ``step`` (Q,)
        i8 sweep offset (0 current, 1.. future).
        """
        cfg = self.config
        sweeps = [(np.asarray(sample.current.points), np.zeros(3), 0.0, 0)]
        for adj in sample.adjacent:
            if 1 <= adj.offset <= cfg.n_future:
                sweeps.append(
                    (np.asarray(adj.points), np.asarray(adj.origin), adj.time, adj.offset)
                )
        lo, hi = np.asarray(cfg.area.lower), np.asarray(cfg.area.upper)
        xyz, t, lab, step = [], [], [], []
        for pts, origin, time, offset in sweeps:
            if len(pts) == 0:
                continue
            sel = choose_rays(len(pts), cfg.rays_per_sweep, rng)
            end = aug.positions(pts[sel].astype(np.float64))
            o = aug.positions(np.asarray(origin, np.float64).reshape(1, 3))[0]
            q = free_occupied_samples(end, o, cfg.n_free, cfg.n_occupied, cfg.epsilon, rng)
            keep = np.all((q.xyz >= lo) & (q.xyz < hi), axis=1)
            xyz.append(q.xyz[keep])
            lab.append(q.label[keep])
            t.append(np.full(int(keep.sum()), time, np.float32))
            step.append(np.full(int(keep.sum()), offset, np.int8))
        if not xyz:
            raise ValueError(f"UnO: sample {sample.sequence}/{sample.index} has no points")
        query = np.concatenate([np.concatenate(xyz), np.concatenate(t)[:, None]], axis=1)
        return {
            "points": aug.positions(np.asarray(sample.current.points, np.float32)),
            "query": query.astype(np.float32),
            "label": np.concatenate(lab).astype(np.float32),
            "step": np.concatenate(step),
        }

    def collate(self, targets: list[dict[str, np.ndarray]], n_current: list[int]) -> dict[str, Any]:
        for b, (t, n) in enumerate(zip(targets, n_current, strict=True)):
            if len(t["points"]) != n:
                raise ValueError(f"UnO collate: sample {b} has {len(t['points'])} points, not {n}")
        return {
            "points": concat_with_offsets(targets, "points"),
            "point_batch": batch_ids(targets, "points"),
            "query": concat_with_offsets(targets, "query"),
            "label": concat_with_offsets(targets, "label"),
            "query_batch": batch_ids(targets, "query"),
            "batch_size": len(targets),
        }

    def forward(self, features: torch.Tensor, batch: dict[str, Any]) -> torch.Tensor:
        """(Q,) occupancy logits of the batch's queries (coordinates kept in float32)."""
        dev, dt = features.device, coordinate_dtype(features)
        bev = self.neck(
            features,
            batch["points"].to(dev, dt)[:, :2],
            batch["point_batch"].to(dev),
            int(batch["batch_size"]),
        )
        return self.decoder(bev, batch["query"].to(dev, dt), batch["query_batch"].to(dev))

    def log_keys(self) -> tuple[str, ...]:
        return ("loss", "bce", "accuracy", "iou_occupied", "iou_free", "queries")

    def loss(
        self, features: torch.Tensor, batch: dict[str, Any]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logit = self(features, batch).float()
        label = batch["label"].to(logit.device, torch.float32)
        if len(label) == 0:
            return zero_loss(self, features), self.zero_logs(features)
        loss = F.binary_cross_entropy_with_logits(logit, label)
        with torch.no_grad():
            pred, occ = logit > 0, label > 0.5
            logs = {
                "loss": loss.detach(),
                "bce": loss.detach(),
                "accuracy": (pred == occ).float().mean(),
                "iou_occupied": (pred & occ).sum().float()
                / (pred | occ).sum().clamp_min(1).float(),
                "iou_free": (~pred & ~occ).sum().float()
                / (~pred | ~occ).sum().clamp_min(1).float(),
                "queries": label.new_tensor(float(len(label))),
            }
        return loss, logs
