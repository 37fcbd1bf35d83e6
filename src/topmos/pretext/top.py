"""TOP: temporal overlapping prediction (Sec. 3.3 of the paper) as a :class:`PretextTask`.

Two objectives on the current-point features ``F`` (N_t0, d) of the shared 4D encoder, both
through one shallow decoder ``u = h(f(o, t) + F_i)`` (:class:`topmos.models.heads.OccupancyDecoder`,
4D sine-cosine positional encoding ``f`` plus the feature of the current beam ``i`` that owns the
sample; free / occupied / unknown logits):

* ``L_overlap = 1/M sum_k w_conf,k * w_s[s_k] * CE(u_k, s_k)`` over the temporal overlapping
  samples of the pre-processed cache (each: current beam ``i``, adjacent scan, distance ``s``
  along the beam, label, confidence), on a **class-balanced subsample drawn every iteration**
  (all occupied, ``free_ratio`` x as many free, ``unknown_ratio`` x as many unknown; paper: 5, 1).
  The sample position ``o_k = s d_i`` is recomputed from the current beam, its time is the
  adjacent scan's offset (in scan steps, the unit of the encoder's time axis).
* ``L_recon = 1/(N M') sum_i sum_k w_s[s_k] * CE(v_k, s_k)``: current occupancy reconstruction,
  ``n_recon_occupied`` (5) occupied samples in ``(r_i, r_i - ln(lambda_occ)]`` and
  ``n_recon_free`` (25) free samples in ``(0, r_i)`` per current beam, at time 0.

``w_s = (1, 5, 1)`` for free / occupied / unknown. ``L = L_overlap + L_recon``; each term can be
switched off for the ablation (``use_overlap`` / ``use_recon``).

Augmentation: the targets get the sample's one transform ``aug``: positions are
``aug.along(aug.directions(d_i), s)``, i.e. the same rotation, flips, scale and shift as the input
points (the input jitter is not applied to targets). An occupied reconstruction sample at
distance ``r_i`` therefore sits on the augmented (un-jittered) hit point.

Logged metrics (from the batch's confusion matrices): both losses, and per class accuracy
(= recall) and IoU of the overlap and reconstruction predictions, plus the class fractions
(the prior a constant predictor would reach).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, field_validator

from topmos.geometry.augment import Augmentation
from topmos.geometry.occupancy import balanced_subsample, reconstruction_samples
from topmos.geometry.overlap import FREE, MIN_BEAM_RANGE, OCCUPIED, UNKNOWN
from topmos.models.heads import OCCUPANCY_CLASSES, TOP_DECODER_DIMS, OccupancyDecoder
from topmos.pretext.base import (
    PretextConfig,
    PretextTask,
    concat_with_offsets,
    current_offsets,
)

__all__ = ["FREE", "OCCUPIED", "UNKNOWN", "TOPConfig", "TOPTask", "occupancy_metrics"]


class TOPConfig(PretextConfig):
    """TOP's settings (paper, implementation details)."""

    use_overlap: bool = True  # L_overlap
    use_recon: bool = True  # L_recon
    class_weights: tuple[float, float, float] = (1.0, 5.0, 1.0)  # w_s: free, occupied, unknown
    free_ratio: float = Field(5.0, ge=0.0)  # balanced subsample: free per occupied sample
    unknown_ratio: float = Field(1.0, ge=0.0)  # unknown per occupied sample
    max_overlap_samples: int | None = Field(None, ge=1)  # uniform cap after balancing (memory)
    n_recon_occupied: int = Field(5, ge=0)
    n_recon_free: int = Field(25, ge=0)
    max_recon_beams: int | None = Field(None, ge=1)  # random subset of beams for L_recon (memory)
    lambda_occ: float = Field(
        0.9, gt=0.0, lt=1.0
    )  # occupied band: -ln(lambda_occ) m behind the hit
    decoder_hidden: list[int] = list(TOP_DECODER_DIMS[1:-1])  # 256, 128, 64, 32, 16
    # samples decoded at a time under activation checkpointing (memory; None: all at once)
    decoder_chunk: int | None = Field(262144, ge=1)
    pe_scale_xyz: float = 10.0  # positional encoding: metres -> 0.1 m voxel units
    pe_scale_t: float = 1.0

    @field_validator("decoder_hidden")
    @classmethod
    def _positive(cls, v: list[int]) -> list[int]:
        if any(c < 1 for c in v):
            raise ValueError(f"decoder_hidden widths must be positive, got {v}")
        return v


class TOPTask(PretextTask):
    """Temporal overlapping prediction + current occupancy reconstruction."""

    name: ClassVar[str] = "top"
    config_class: ClassVar[type[PretextConfig]] = TOPConfig
    needs_overlap_cache: ClassVar[bool] = True

    config: TOPConfig

    def __init__(self, feature_dim: int, config: TOPConfig | None = None):
        super().__init__(feature_dim, config)
        cfg = self.config
        if not (cfg.use_overlap or cfg.use_recon):
            raise ValueError("TOP: at least one of use_overlap / use_recon must be enabled")
        if cfg.use_recon and cfg.n_recon_occupied + cfg.n_recon_free == 0:
            raise ValueError("TOP: use_recon needs n_recon_occupied + n_recon_free > 0")
        self.decoder = OccupancyDecoder(
            dim=feature_dim,
            hidden=cfg.decoder_hidden,
            num_classes=3,
            scale_xyz=cfg.pe_scale_xyz,
            scale_t=cfg.pe_scale_t,
            chunk_size=cfg.decoder_chunk,
        )
        self.register_buffer(
            "class_weights", torch.tensor(cfg.class_weights, dtype=torch.float32), persistent=False
        )

    # -- targets (numpy, data-loader workers) -------------------------------------------------
    def make_targets(
        self,
        sample: Any,
        aug: Augmentation,
        rng: np.random.Generator,
        cache_entry: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """Overlap and reconstruction targets of one ``Sample4D``, transformed by ``aug``.

        ``cache_entry``: the keyframe's overlap samples (an object or mapping with
        ``beam_index``, ``slot`` (index into ``sample.adjacent``), ``distance``, ``label``,
        ``confidence``), required when ``use_overlap``.

        Returns (K overlap samples, R reconstruction samples):
        ``overlap_xyzt`` (K, 4) float32 augmented position + time (scan offset),
        ``overlap_beam`` (K,) int32 current-point row, ``overlap_label`` (K,) int8,
        ``overlap_conf`` (K,) float32; ``recon_xyzt`` (R, 4) float32, ``recon_beam`` (R,) int32,
        ``recon_label`` (R,) int8. Compact integers: 21 instead of 32 bytes per sample through the
        loader's shared memory (~1 M reconstruction samples per nuScenes keyframe).
        """
        cfg = self.config
        pts = np.asarray(sample.current.points, dtype=np.float64)
        rng_r = np.linalg.norm(pts, axis=1)
        dirs = pts / np.maximum(rng_r, MIN_BEAM_RANGE)[:, None]
        dirs_aug = aug.directions(dirs)
        out: dict[str, np.ndarray] = {}

        if cfg.use_overlap:
            if cache_entry is None:
                raise ValueError(
                    f"TOP: sample {sample.sequence}/{sample.index} has no overlap cache entry "
                    "(run `topmos preprocess` and pass --cache)"
                )
            ov = overlap_arrays(cache_entry)
            stats = getattr(cache_entry, "stats", None) or {}
            if "n_current" in stats and int(stats["n_current"]) != len(pts):
                raise ValueError(
                    f"TOP: overlap cache entry of {sample.sequence}/{sample.index} was computed "
                    f"on {stats['n_current']} current points but the sample has {len(pts)}: the "
                    "cache was built with other sample-builder settings (crop, min_range); "
                    "rebuild it with the run's data settings"
                )
            if len(ov["beam_index"]) and int(ov["beam_index"].max()) >= len(pts):
                raise ValueError(
                    f"TOP: overlap cache entry of {sample.sequence}/{sample.index} refers to beam "
                    f"{int(ov['beam_index'].max())} but the current scan has {len(pts)} points: "
                    "the cache was built with other sample-builder settings (crop, min_range, "
                    "stride); rebuild it with the run's data settings"
                )
            if len(ov["slot"]) and int(ov["slot"].max()) >= len(sample.adjacent):
                raise ValueError(
                    f"TOP: overlap cache entry of {sample.sequence}/{sample.index} refers to "
                    f"adjacent slot {int(ov['slot'].max())} but the sample has "
                    f"{len(sample.adjacent)} adjacent scans (n_past / n_future differ from the cache)"
                )
            offsets = np.array([a.offset for a in sample.adjacent], dtype=np.float32)
            stored = getattr(cache_entry, "offsets", None)
            if stored is not None and not np.array_equal(np.asarray(stored), offsets):
                raise ValueError(
                    f"TOP: overlap cache entry of {sample.sequence}/{sample.index} has adjacent "
                    f"scan offsets {list(np.asarray(stored))} but the sample has "
                    f"{offsets.astype(int).tolist()}: rebuild the cache with the run's settings"
                )
            keep = balanced_subsample(ov["label"], rng, cfg.free_ratio, cfg.unknown_ratio)
            if cfg.max_overlap_samples is not None and len(keep) > cfg.max_overlap_samples:
                keep = np.sort(rng.choice(keep, cfg.max_overlap_samples, replace=False))
            beam = ov["beam_index"][keep].astype(np.int64)
            xyz = aug.along(dirs_aug[beam], ov["distance"][keep].astype(np.float64))
            t = offsets[ov["slot"][keep]] if len(keep) else np.zeros(0, np.float32)
            out["overlap_xyzt"] = np.concatenate([xyz, t[:, None]], axis=1).astype(np.float32)
            out["overlap_beam"] = beam.astype(np.int32)
            out["overlap_label"] = ov["label"][keep].astype(np.int8)
            out["overlap_conf"] = ov["confidence"][keep].astype(np.float32)

        if cfg.use_recon:
            beams = np.flatnonzero(rng_r >= MIN_BEAM_RANGE)
            if cfg.max_recon_beams is not None and len(beams) > cfg.max_recon_beams:
                beams = np.sort(rng.choice(beams, cfg.max_recon_beams, replace=False))
            rec = reconstruction_samples(
                pts[beams], rng, cfg.n_recon_occupied, cfg.n_recon_free, cfg.lambda_occ
            )
            beam = beams[rec.beam_index]
            label = rec.label
            xyz = aug.along(dirs_aug[beam], rec.distance.astype(np.float64))
            xyzt = np.concatenate([xyz, np.zeros((len(beam), 1))], axis=1)
            out["recon_xyzt"] = xyzt.astype(np.float32)
            out["recon_beam"] = beam.astype(np.int32)
            out["recon_label"] = label.astype(np.int8)
        return out

    def collate(self, targets: list[dict[str, np.ndarray]], n_current: list[int]) -> dict[str, Any]:
        """Concatenate the samples' targets; beam rows shifted into the batched feature matrix."""
        offs = current_offsets(n_current)
        batch: dict[str, Any] = {}
        if self.config.use_overlap:
            batch["overlap_xyzt"] = concat_with_offsets(targets, "overlap_xyzt")
            batch["overlap_beam"] = concat_with_offsets(targets, "overlap_beam", offs)
            batch["overlap_label"] = concat_with_offsets(targets, "overlap_label")
            batch["overlap_conf"] = concat_with_offsets(targets, "overlap_conf")
        if self.config.use_recon:
            batch["recon_xyzt"] = concat_with_offsets(targets, "recon_xyzt")
            batch["recon_beam"] = concat_with_offsets(targets, "recon_beam", offs)
            batch["recon_label"] = concat_with_offsets(targets, "recon_label")
        return batch

    # -- loss (torch, main process) -----------------------------------------------------------
    def log_keys(self) -> tuple[str, ...]:
        keys = ["loss"]
        if self.config.use_overlap:
            keys += ["loss_overlap", *occupancy_metric_names("overlap", with_unknown=True)]
        if self.config.use_recon:
            keys += ["loss_recon", *occupancy_metric_names("recon", with_unknown=False)]
        return tuple(keys)

    def predict(
        self, features: torch.Tensor, xyzt: torch.Tensor, beam: torch.Tensor
    ) -> torch.Tensor:
        """(K, 3) logits for samples ``xyzt`` (K, 4) owned by current-point rows ``beam`` (K,)."""
        return self.decoder(features, xyzt[:, :3], xyzt[:, 3], beam)

    def loss(
        self, features: torch.Tensor, batch: dict[str, Any]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``L = L_overlap + L_recon`` and its metrics, from current-point features (sum N_b, d)."""
        cfg = self.config
        total = features.new_zeros(())
        logs: dict[str, torch.Tensor] = {}
        parts = []
        if cfg.use_overlap:
            parts.append(("overlap", batch["overlap_conf"]))
        if cfg.use_recon:
            parts.append(("recon", None))
        dev = features.device
        # one decoder call for both sample sets (the MLP is per sample): F W1^T once, not twice
        xyzt = torch.cat([batch[f"{key}_xyzt"].to(dev, torch.float32) for key, _ in parts])
        beam = torch.cat([batch[f"{key}_beam"].to(dev) for key, _ in parts])
        sizes = [len(batch[f"{key}_label"]) for key, _ in parts]
        all_logits = self.predict(features, xyzt, beam).float().split(sizes)
        for (key, conf), logits in zip(parts, all_logits, strict=True):
            label = batch[f"{key}_label"].to(dev).long()
            weight = self.class_weights.to(logits.device)[label]
            if conf is not None:
                weight = weight * conf.to(weight.device, weight.dtype)
            ce = F.cross_entropy(logits, label, reduction="none")
            # mean over samples (the paper's 1/M); an empty set still joins the graph (DDP)
            term = (weight * ce).sum() / max(len(label), 1) + 0.0 * logits.sum()
            total = total + term
            logs[f"loss_{key}"] = term.detach()
            logs.update(
                occupancy_metrics(logits.detach(), label, key, with_unknown=key == "overlap")
            )
        logs["loss"] = total.detach()
        return total, logs


# -- target helpers (numpy) -------------------------------------------------------------------
def overlap_arrays(entry: Any) -> dict[str, np.ndarray]:
    """The per-sample arrays of one overlap cache entry as a dict of numpy arrays.

    Accepts a mapping or an object with attributes ``beam_index``, ``slot`` (alias
    ``adjacent_slot``), ``distance``, ``label``, ``confidence``.
    """

    def get(*names: str) -> np.ndarray:
        for n in names:
            v = entry.get(n) if isinstance(entry, dict) else getattr(entry, n, None)
            if v is not None:
                return np.asarray(v)
        raise KeyError(f"overlap cache entry has no {' / '.join(names)} array")

    out = {
        "beam_index": get("beam_index"),
        "slot": get("slot", "adjacent_slot"),
        "distance": get("distance"),
        "label": get("label"),
        "confidence": get("confidence"),
    }
    k = len(out["beam_index"])
    for name, v in out.items():
        if v.shape != (k,):
            raise ValueError(f"overlap cache entry: {name} has shape {v.shape}, expected ({k},)")
    return out


# -- metrics ----------------------------------------------------------------------------------
def confusion_matrix(logits: torch.Tensor, label: torch.Tensor, n: int = 3) -> torch.Tensor:
    """(n, n) counts, rows = true class, columns = predicted class.

    n^2 masked sums rather than ``bincount``: deterministic on CUDA too (``bincount`` is not, and
    ``train.deterministic`` would refuse it).
    """
    pred = logits.argmax(dim=1)
    label = label.long()
    rows = [torch.stack([((label == i) & (pred == j)).sum() for j in range(n)]) for i in range(n)]
    return torch.stack(rows)


def occupancy_metric_names(prefix: str, with_unknown: bool = True) -> list[str]:
    """The names :func:`occupancy_metrics` returns, in its order."""
    names = OCCUPANCY_CLASSES if with_unknown else OCCUPANCY_CLASSES[:2]
    out = [f"{prefix}/{m}_{name}" for name in names for m in ("acc", "iou", "frac")]
    return [*out, f"{prefix}/acc"]


def occupancy_metrics(
    logits: torch.Tensor, label: torch.Tensor, prefix: str, with_unknown: bool = True
) -> dict[str, torch.Tensor]:
    """Per-class accuracy (recall), IoU and class fraction of one batch's predictions.

    A class absent from the batch gets accuracy and IoU 0 (so every step logs the same keys,
    which DDP's metric synchronisation needs).
    """
    cm = confusion_matrix(logits, label).double()
    tp = cm.diag()
    true = cm.sum(1)
    pred = cm.sum(0)
    total = cm.sum().clamp(min=1)
    out: dict[str, torch.Tensor] = {}
    names = OCCUPANCY_CLASSES if with_unknown else OCCUPANCY_CLASSES[:2]
    for c, name in enumerate(names):
        out[f"{prefix}/acc_{name}"] = (tp[c] / true[c].clamp(min=1)).float()
        out[f"{prefix}/iou_{name}"] = (tp[c] / (true[c] + pred[c] - tp[c]).clamp(min=1)).float()
        out[f"{prefix}/frac_{name}"] = (true[c] / total).float()
    out[f"{prefix}/acc"] = (tp.sum() / total).float()
    return out
