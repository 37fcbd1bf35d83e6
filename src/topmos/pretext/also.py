"""ALSO (Boulch et al., CVPR 2023): single-scan surface reconstruction as occupancy.

Targets (per sample, numpy, after the sample's augmentation): ``n_queries`` query points drawn
along the current scan's beams (:func:`topmos.geometry.rays.also_queries`: a third just behind a
return, occupied; a third just in front, free; a third anywhere on the line of sight, free), and
for each query its ``max_neighbors`` nearest current points within ``radius``
(:func:`topmos.geometry.neighbors.radius_neighbors`).

Decoder (the authors' "InterpNet"): every (query, neighbour) pair is one prediction from
``[F_j, q - p_j]`` (the neighbour's encoder feature and the metric offset) through
Linear-ReLU-Linear-ReLU-Linear-Linear, 128 wide, two outputs (occupancy logit, intensity);
loss = mean binary cross-entropy over pairs (each pair carries its query's label)
+ ``intensity_weight`` (1, as the authors) x mean L1 of the intensity over the pairs of
near-surface queries (behind and in front of a return), whose target is their return's intensity
normalised to [0, 1] (nuScenes' 0..255 divided by 255, KITTI remission as it is). A scan whose
intensities are all 0 (a custom format without the field) supervises no intensity;
``intensity_weight: 0`` drops the head (TOP's port).

Deviations from the authors' ports (baselines.md section 1.6), all deliberate:

* queries, neighbour positions and offsets are in the *augmented* frame (the same transform as the
  encoder input; TOP's port used the un-augmented scan, misaligning offsets and features);
* the neighbours are the nearest ones within the radius, not the first 32 in scan order;
* neighbour positions are the augmented current points without the input jitter (<= 5 cm);
* no voxel decimation and no 16k input subsampling: the encoder input is common to all methods.

The encoder input: the paper ran ALSO, like every method, on the constant input feature 0.5.
ALSO's own configs feed the intensity on nuScenes and xyz + intensity on SemanticKITTI and the
other datasets; :data:`ALSO_OWN_INPUTS` / :func:`also_own_inputs` give that choice per dataset
layout as a ``model.input_features`` setting (the "ALSO (own inputs)" variant; everything else
unchanged).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from topmos.geometry.augment import Augmentation
from topmos.geometry.neighbors import neighbor_pairs, radius_neighbors
from topmos.geometry.rays import ALSO_FAR, also_queries
from topmos.models.heads import MLP
from topmos.pretext.base import (
    PretextConfig,
    PretextTask,
    concat_with_offsets,
    current_offsets,
    zero_loss,
)

#: ALSO's own encoder input per dataset layout (its configs: nuScenes ``["intensities"]`` / 255;
#: SemanticKITTI and the others ``["pos", "intensities"]``), as ``model.input_features``
ALSO_OWN_INPUTS: dict[str, str] = {"nuscenes": "intensity", "kitti": "xyz_intensity"}


def also_own_inputs(layout: str) -> str:
    """``model.input_features`` of ALSO's own input choice for a dataset layout (``nuscenes``:
    intensity; ``kitti`` and any other: xyz + intensity)."""
    return ALSO_OWN_INPUTS.get(layout, "xyz_intensity")


def intensity_targets(intensity: np.ndarray, divisor: float | None = None) -> np.ndarray:
    """(N,) float32 intensity in [0, 1] per return, or all -1 (not supervised) for a scan without
    intensity (all 0). ``divisor`` None: 255 if any value exceeds 1 (nuScenes), else 1 (KITTI)."""
    inten = np.asarray(intensity, np.float32)
    if len(inten) == 0 or not np.any(inten != 0):
        return np.full(len(inten), -1.0, np.float32)
    if divisor is None:
        divisor = 255.0 if float(inten.max()) > 1.0 else 1.0
    return np.clip(inten / np.float32(divisor), 0.0, 1.0).astype(np.float32)


class AlsoConfig(PretextConfig):
    """ALSO settings; defaults are the authors' nuScenes values (KITTI-type data: 4096 queries)."""

    n_queries: int = Field(2048, ge=3)
    delta: float = Field(0.1, gt=0)  # m, how far behind / in front of a return
    radius: float = Field(1.0, gt=0)  # m, neighbourhood ball
    max_neighbors: int = Field(32, ge=1)
    hidden: int = Field(128, ge=1)
    # intensity regression with the authors' weight 1 (TOP's port left it out: 0 drops the head)
    intensity_weight: float = Field(1.0, ge=0)
    # intensity -> [0, 1]; None: per scan, 255 if any value exceeds 1 (nuScenes 0..255), else 1
    # (KITTI remission, the simulator's KITTI layout)
    intensity_divisor: float | None = Field(None, gt=0)


class AlsoTask(PretextTask):
    """ALSO's occupancy-of-queries objective on current-point features."""

    name = "also"
    config_class = AlsoConfig
    config: AlsoConfig

    def __init__(self, feature_dim: int, config: AlsoConfig | None = None):
        super().__init__(feature_dim, config)
        h = self.config.hidden
        n_out = 2 if self.config.intensity_weight > 0 else 1
        # Linear-ReLU-Linear-ReLU-Linear, then the output layer with no activation before it
        self.decoder = nn.Sequential(MLP([feature_dim + 3, h, h, h]), nn.Linear(h, n_out))

    def make_targets(
        self,
        sample: Any,
        aug: Augmentation,
        rng: np.random.Generator,
        cache_entry: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """Queries and (query, neighbour) pairs of one sample, in the augmented current frame.

        Returns ``query`` (Q, 3) f32, ``label`` (Q,) f32, ``kind`` (Q,) i8 (0 behind, 1 front,
        2 far), ``pair_query`` (P,) i64 row in ``query``, ``pair_point`` (P,) i64 row in
        ``sample.current.points``, ``pair_offset`` (P, 3) f32 ``q - p``, ``pair_label`` (P,) f32,
        and with intensity on, ``pair_intensity`` (P,) f32 (-1 = not supervised).
        """
        cfg = self.config
        current = sample.current
        if len(current) == 0:
            raise ValueError(f"ALSO: sample {sample.sequence}/{sample.index} has no current points")
        pts = aug.positions(np.asarray(current.points, np.float64))
        origin = aug.positions(np.zeros((1, 3)))[0]  # the current sensor (frame origin)
        q = also_queries(pts, origin, cfg.n_queries, cfg.delta, rng)
        nbr, _ = radius_neighbors(pts, q.xyz, cfg.radius, cfg.max_neighbors)
        qrow, prow = neighbor_pairs(nbr)
        out = {
            "query": q.xyz,
            "label": q.label,
            "kind": q.kind,
            "pair_query": qrow,
            "pair_point": prow,
            "pair_offset": (q.xyz[qrow].astype(np.float64) - pts[prow]).astype(np.float32),
            "pair_label": q.label[qrow],
        }
        if cfg.intensity_weight > 0:
            inten = intensity_targets(current.intensity, cfg.intensity_divisor)[q.source]
            inten = np.where(q.kind == ALSO_FAR, -1.0, inten).astype(np.float32)
            out["pair_intensity"] = inten[qrow]
        return out

    def collate(self, targets: list[dict[str, np.ndarray]], n_current: list[int]) -> dict[str, Any]:
        q_off = current_offsets([len(t["query"]) for t in targets])
        batch = {
            "pair_point": concat_with_offsets(targets, "pair_point", current_offsets(n_current)),
            "pair_query": concat_with_offsets(targets, "pair_query", q_off),
            "pair_offset": concat_with_offsets(targets, "pair_offset"),
            "pair_label": concat_with_offsets(targets, "pair_label"),
            "n_queries": int(sum(len(t["query"]) for t in targets)),
        }
        if self.config.intensity_weight > 0:
            batch["pair_intensity"] = concat_with_offsets(targets, "pair_intensity")
        return batch

    def forward(self, features: torch.Tensor, batch: dict[str, Any]) -> torch.Tensor:
        """(P, 1 or 2) per-pair outputs: occupancy logit (and intensity)."""
        dev = features.device
        f = features.index_select(0, batch["pair_point"].to(dev))
        # the offsets (|q - p| <= radius) go straight into a Linear layer, which autocast runs in
        # half precision anyway: the features' dtype loses nothing (0.5 mm at 1 m in fp16)
        x = torch.cat([f, batch["pair_offset"].to(dev, f.dtype)], dim=1)
        return self.decoder(x)

    def log_keys(self) -> tuple[str, ...]:
        keys = ("loss", "bce", "iou_occupied", "accuracy", "pairs")
        return keys + (("intensity_l1",) if self.config.intensity_weight > 0 else ())

    def loss(
        self, features: torch.Tensor, batch: dict[str, Any]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        out = self(features, batch)
        label = batch["pair_label"].to(out.device, torch.float32)
        if len(label) == 0:  # no query has a neighbour: nothing to learn from this batch
            return zero_loss(self, features), self.zero_logs(features)
        logit = out[:, 0].float()
        rec = F.binary_cross_entropy_with_logits(logit, label)
        loss = rec
        with torch.no_grad():
            pred = logit > 0
            occ = label > 0.5
            inter = (pred & occ).sum()
            union = (pred | occ).sum()
            logs = {
                "bce": rec.detach(),
                "iou_occupied": inter.float() / union.clamp_min(1).float(),
                "accuracy": (pred == occ).float().mean(),
                "pairs": label.new_tensor(float(len(label))),
            }
        if self.config.intensity_weight > 0:
            target = batch["pair_intensity"].to(out.device, torch.float32)
            m = (target >= 0).float()
            # masked mean without a host sync; 0 (and no gradient) when no pair is supervised
            l_int = ((out[:, 1].float() - target).abs() * m).sum() / m.sum().clamp_min(1.0)
            loss = loss + self.config.intensity_weight * l_int
            logs["intensity_l1"] = l_int.detach()
        logs["loss"] = loss.detach()
        return loss, logs
