"""4DOcc (Khurana et al., CVPR 2023): forecast future occupancy density, supervised by rendering
the future LiDAR depth through it.

Targets (per sample, numpy, after the sample's augmentation): for each of the ``n_future`` future
sweeps (``sample.adjacent`` with offset 1..n_future; nuScenes keyframes: 0.5 .. 3 s), up to
``rays_per_sweep`` returns chosen uniformly, each a ray from that sweep's sensor origin (in the
current frame) to the return. Returns, origins and the current points are transformed by the
same ``aug`` as the encoder input (TOP's port forgot this for the rays; baselines.md 2.7).

Decoder: the current points' encoder features are splatted into a BEV grid over the bounded area
(:class:`topmos.models.bev.BEVNeck`: scatter-mean + log-count, 1x1 projection, ``head_layers``
3x3 convs with BN + ReLU on all but the last) whose ``T * Z`` output channels are reshaped to a
density grid ``sigma = ReLU(.)`` of shape (B, T, Z, Y, X). Depth along each future ray is
rendered through its step's grid (:func:`topmos.models.render.render_depth`) and compared with
the true range clipped at the grid exit by L1 (metres), mean over valid rays.

Deviation (baselines.md section 4): TOP's port fed the neck the 4D UNet's sparse voxel output
over all six time slices; here it gets the current points' features only (the common interface).
The rendering uses autograd (exact gradient of the logged mean L1) instead of the authors'
hand-written CUDA backward, which summed un-normalised per-ray gradients. Future sensor poses are
used to place the rays: fine for pre-training, and the same as the original.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from pydantic import Field

from topmos.config.window import Box
from topmos.geometry.augment import Augmentation
from topmos.geometry.grid import BoxGrid
from topmos.geometry.rays import choose_rays
from topmos.models.bev import BEVNeck
from topmos.models.render import render_depth
from topmos.pretext.base import (
    PretextConfig,
    PretextTask,
    batch_ids,
    concat_with_offsets,
    coordinate_dtype,
    zero_loss,
)


class Occ4DConfig(PretextConfig):
    """4DOcc settings; defaults: nuScenes 3 s protocol on TOP's 0.2 m grid (the 0.1 m grid the
    paper mentions needs ~4x the memory; set ``cell`` to use it)."""

    area: Box = Box(x=(-70.0, 70.0), y=(-70.0, 70.0), z=(-4.5, 4.5))
    cell: float = Field(0.2, gt=0)  # m, BEV and height cell of the density grid
    n_future: int = Field(6, ge=1)  # future sweeps (nuScenes: 6 keyframes over 3 s)
    rays_per_sweep: int = Field(1000, ge=1)
    head_channels: int | None = Field(None, ge=1)  # width of the 3x3 stack (None: T * Z, as TOP)
    head_layers: int = Field(5, ge=1)
    # stride-2 levels of a multi-scale context stage before the 3x3 stack (0 = TOP's plain stack;
    # the original 4DOcc had a multi-scale 2D encoder, 5 plain layers at 0.2 m see only +-1 m)
    context_levels: int = Field(0, ge=0)
    # render this many rays at a time under checkpointing (saves the (rays x cells) activations,
    # costs one density-sized gradient buffer per chunk); None: all rays at once
    chunk_rays: int | None = Field(None, ge=1)

    def grid(self) -> BoxGrid:
        return BoxGrid(self.area.lower, self.area.upper, self.cell)


class Occ4DTask(PretextTask):
    """4DOcc's future-depth rendering objective on a BEV-splatted density grid."""

    name = "occ4d"
    config_class = Occ4DConfig
    config: Occ4DConfig

    def __init__(self, feature_dim: int, config: Occ4DConfig | None = None):
        super().__init__(feature_dim, config)
        cfg = self.config
        self.grid = cfg.grid()
        z, y, x = self.grid.shape_zyx
        out = cfg.n_future * z
        self.neck = BEVNeck(
            feature_dim,
            out,
            lower_xy=cfg.area.lower[:2],
            cell=cfg.cell,
            shape_yx=(y, x),
            hidden=cfg.head_channels or out,
            n_layers=cfg.head_layers,
            context_levels=cfg.context_levels,
        )

    def make_targets(
        self,
        sample: Any,
        aug: Augmentation,
        rng: np.random.Generator,
        cache_entry: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """Rays of the future sweeps and the current points, in the augmented current frame.

        Returns ``points`` (N, 3) f32 (current points, for the BEV splat), ``ray_origin`` and
        ``ray_end`` (R, 3) f32 (metres), ``ray_step`` (R,) i64 future step 0..n_future-1
        (offset - 1).
        """
        cfg = self.config
        origins, ends, steps = [], [], []
        for adj in sample.adjacent:
            if not 1 <= adj.offset <= cfg.n_future or len(adj.points) == 0:
                continue
            sel = choose_rays(len(adj.points), cfg.rays_per_sweep, rng)
            end = aug.positions(np.asarray(adj.points, np.float64)[sel])
            o = aug.positions(np.asarray(adj.origin, np.float64).reshape(1, 3))
            origins.append(np.repeat(o, len(sel), axis=0))
            ends.append(end)
            steps.append(np.full(len(sel), adj.offset - 1, np.int64))
        if not ends:
            raise ValueError(
                f"4DOcc: sample {sample.sequence}/{sample.index} has no future sweep "
                f"(offsets 1..{cfg.n_future}); build samples with n_future >= 1"
            )
        return {
            "points": aug.positions(np.asarray(sample.current.points, np.float32)),
            "ray_origin": np.concatenate(origins).astype(np.float32),
            "ray_end": np.concatenate(ends).astype(np.float32),
            "ray_step": np.concatenate(steps),
        }

    def collate(self, targets: list[dict[str, np.ndarray]], n_current: list[int]) -> dict[str, Any]:
        for b, (t, n) in enumerate(zip(targets, n_current, strict=True)):
            if len(t["points"]) != n:
                raise ValueError(
                    f"4DOcc collate: sample {b} has {len(t['points'])} points, not {n}"
                )
        return {
            "points": concat_with_offsets(targets, "points"),
            "point_batch": batch_ids(targets, "points"),
            "ray_origin": concat_with_offsets(targets, "ray_origin"),
            "ray_end": concat_with_offsets(targets, "ray_end"),
            "ray_step": concat_with_offsets(targets, "ray_step"),
            "ray_batch": batch_ids(targets, "ray_end"),
            "batch_size": len(targets),
        }

    def density(self, features: torch.Tensor, batch: dict[str, Any]) -> torch.Tensor:
        """(B, T, Z, Y, X) non-negative density per cell length."""
        dev = features.device
        b = int(batch["batch_size"])
        out = self.neck(
            features,
            batch["points"].to(dev, coordinate_dtype(features))[:, :2],
            batch["point_batch"].to(dev),
            b,
        )
        z, y, x = self.grid.shape_zyx
        return torch.relu(out.view(b, self.config.n_future, z, y, x))

    def render(self, features: torch.Tensor, batch: dict[str, Any]):
        """Rendered vs target depth of every ray (:class:`topmos.models.render.RenderedDepth`)."""
        sigma = self.density(features, batch)
        b, t = sigma.shape[:2]
        volume = batch["ray_batch"].to(sigma.device) * t + batch["ray_step"].to(sigma.device)
        return render_depth(
            sigma.reshape(b * t, *sigma.shape[2:]),
            batch["ray_origin"],
            batch["ray_end"],
            self.grid,
            volume=volume,
            chunk_rays=self.config.chunk_rays,
        )

    def log_keys(self) -> tuple[str, ...]:
        return ("loss", "l1", "abs_rel", "valid_rays")

    def loss(
        self, features: torch.Tensor, batch: dict[str, Any]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        r = self.render(features, batch)
        v = r.valid
        if not bool(v.any()):
            return zero_loss(self, features), self.zero_logs(features)
        err = (r.depth[v] - r.target[v]).abs().float()
        loss = err.mean()
        with torch.no_grad():
            logs = {
                "loss": loss.detach(),
                "l1": loss.detach(),
                "abs_rel": (err / r.target[v].float().clamp_min(1e-3)).mean(),
                "valid_rays": v.float().sum(),
            }
        return loss, logs
