"""Voxelization of batched 4D point windows into unique sparse 4D sites ``[b, x, y, z, t]``.

Input: points (M, 3) float in one common metric frame per sample (the current scan's sensor frame),
the scan's time index (M,) int (0 = the current scan t0, others = the older scans of the window,
any sign convention) and the sample's batch index (M,) int in ``[0, B)``.

x, y, z are quantised as ``floor(p / voxel_size)``; t is kept at a resolution of 1 scan. Each
coordinate is shifted by a grid-aligned minimum (a multiple of ``2**levels`` for x, y, z) so all
indices are non-negative while the down-sampling grid stays fixed in the metric frame. Every voxel
gets the constant input feature 0.5 (as 4DMOS and the paper), or, given per-point input features
(:func:`point_features`), the mean of its points' features.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from topmos.models.spconv_compat import round_spatial_shape

INPUT_FEATURE = 0.5


def point_features(kind: str, points: Tensor, intensity: Tensor | None = None) -> Tensor | None:
    """(M, C) per-point encoder input of ``kind`` (``EncoderConfig.input_features``), or None for
    ``constant`` (every voxel 0.5).

    ``intensity``: (M,) in [0, 1] (``Sample4D.input_intensity``); ``xyz_intensity`` puts the
    points themselves first: x, y, z in metres in the frame the encoder sees them in (the current
    sensor frame after the sample's augmentation)."""
    if kind == "constant":
        return None
    if kind not in ("intensity", "xyz_intensity"):
        raise ValueError(f"unknown input_features {kind!r}")
    if intensity is None:
        raise ValueError(
            f"the encoder's input_features={kind!r} needs the points' intensity, and the batch has "
            "none (an item without 'intensity')"
        )
    if intensity.shape != (points.shape[0],):
        raise ValueError(
            f"intensity {tuple(intensity.shape)} does not match points {tuple(points.shape)}"
        )
    inten = intensity.to(points.device, torch.float32).unsqueeze(1)
    if kind == "intensity":
        return inten
    return torch.cat([points.to(torch.float32), inten], dim=1)


@dataclass
class Voxels:
    """Unique sparse 4D sites of a batch.

    * ``indices``: (V, 5) int32 ``[b, x, y, z, t]``, non-negative, unique rows.
    * ``features``: (V, C) input features: the constant 0.5 (C = 1) or the mean of the voxel's
      points' features (dtype chosen by the caller).
    * ``point_to_voxel``: (M,) int64, row of ``indices`` for each input point, so voxel features
      ``f`` (V, C) give per-point features ``f[point_to_voxel]`` (M, C).
    * ``spatial_shape``: [X, Y, Z, T], x, y, z rounded up to a multiple of ``2**levels``.
    * ``batch_size``: B. ``origin``: (4,) int64 shift that was subtracted from ``[x, y, z, t]``.
    """

    indices: Tensor
    features: Tensor
    point_to_voxel: Tensor
    spatial_shape: list[int]
    batch_size: int
    origin: Tensor

    @property
    def num_voxels(self) -> int:
        return int(self.indices.shape[0])


def voxelize(
    points: Tensor,
    time_index: Tensor,
    batch_index: Tensor,
    voxel_size: float = 0.1,
    levels: int = 4,
    batch_size: int | None = None,
    dtype: torch.dtype | None = None,
    features: Tensor | None = None,
) -> Voxels:
    """Quantise (M, 3) points with (M,) time and batch indices into unique 4D voxels.

    ``levels`` is the number of stride-2 down convs the sites will go through (spatial shape
    rounding, see ``spconv_compat``). ``dtype`` of the features defaults to torch's default
    float dtype. ``features`` (M, C): per-point input features, averaged per voxel; None: the
    constant 0.5. Raises ``ValueError`` on malformed input.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"voxelize: points must be (M, 3), got {tuple(points.shape)}")
    m = points.shape[0]
    if time_index.shape != (m,) or batch_index.shape != (m,):
        raise ValueError(
            f"voxelize: time_index {tuple(time_index.shape)} and batch_index "
            f"{tuple(batch_index.shape)} must both be ({m},)"
        )
    if m == 0:
        raise ValueError("voxelize: no points")
    if voxel_size <= 0:
        raise ValueError(f"voxelize: voxel_size must be > 0, got {voxel_size}")
    if points.is_floating_point() and not bool(torch.isfinite(points).all()):
        raise ValueError("voxelize: points contain NaN or inf")
    device = points.device
    b = batch_index.long()
    if int(b.min()) < 0:
        raise ValueError("voxelize: negative batch index")
    nb = int(b.max()) + 1 if batch_size is None else int(batch_size)
    if int(b.max()) >= nb:
        raise ValueError(f"voxelize: batch index {int(b.max())} >= batch_size {nb}")
    # float64 quantisation so that large metric coordinates do not shift voxel boundaries
    # (MPS has no float64: float32 there)
    wide = points.float() if points.device.type == "mps" else points.double()
    q = torch.floor(wide / voxel_size).long()
    grid = torch.cat([q, time_index.long().unsqueeze(1)], dim=1)  # (M, 4) [x, y, z, t]
    align = 2**levels
    origin = grid.min(dim=0).values
    origin[:3] = torch.div(origin[:3], align, rounding_mode="floor") * align
    grid = grid - origin
    extent = (grid.max(dim=0).values + 1).tolist()
    shape = round_spatial_shape(extent, levels)
    coords = torch.cat([b.unsqueeze(1), grid], dim=1)  # (M, 5)
    key = coords[:, 0]
    for d, size in enumerate(shape):
        key = key * size + coords[:, d + 1]
    ukey, inverse = torch.unique(key, sorted=True, return_inverse=True)
    # decode the unique keys back to coordinates (mixed radix)
    rest = ukey.clone()
    cols = []
    for size in reversed(shape):
        cols.append(rest % size)
        rest = torch.div(rest, size, rounding_mode="floor")
    cols.append(rest)
    indices = torch.stack(list(reversed(cols)), dim=1).to(torch.int32)
    feat_dtype = dtype or torch.get_default_dtype()
    n_vox = indices.shape[0]
    if features is None:
        vox_feat = torch.full((n_vox, 1), INPUT_FEATURE, dtype=feat_dtype, device=device)
    else:
        if features.ndim != 2 or features.shape[0] != m:
            raise ValueError(f"voxelize: features must be ({m}, C), got {tuple(features.shape)}")
        f = features.to(device, torch.float64 if wide.dtype == torch.float64 else torch.float32)
        total = f.new_zeros((n_vox, f.shape[1])).index_add_(0, inverse, f)
        count = f.new_zeros(n_vox).index_add_(0, inverse, f.new_ones(m))
        vox_feat = (total / count.unsqueeze(1)).to(feat_dtype)
    return Voxels(indices, vox_feat, inverse, shape, nb, origin)


def current_scan_mask(time_index: Tensor, current: int = 0) -> Tensor:
    """(M,) bool: points of the current scan (time index ``current``, 0 = t0)."""
    return time_index == current


def current_scan_features(
    point_features: Tensor, time_index: Tensor, current: int = 0
) -> tuple[Tensor, Tensor]:
    """Per-point features of the current scan only.

    ``point_features``: (M, C) for all points. Returns ``(features (N_t0, C), point_ids (N_t0,))``
    where ``point_ids`` are the rows of the input points (input order kept).
    """
    if point_features.shape[0] != time_index.shape[0]:
        raise ValueError(
            f"current_scan_features: {point_features.shape[0]} feature rows for "
            f"{time_index.shape[0]} points"
        )
    ids = torch.nonzero(current_scan_mask(time_index, current), as_tuple=False).squeeze(1)
    return point_features.index_select(0, ids), ids
