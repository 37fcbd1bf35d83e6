"""4D sine-cosine positional encoding ``f(x, y, z, t)`` (Transformer frequencies, per coordinate).

Each of the 4 coordinates gets ``dim / 4`` channels: ``dim / 8`` sines followed by ``dim / 8``
cosines at angular frequencies ``omega_j = base ** (-2 j / (dim / 4))``, ``j = 0 .. dim / 8 - 1``
(Vaswani et al., with ``pos`` replaced by the scaled coordinate). Channel layout:
``[sin(x w), cos(x w), sin(y w), cos(y w), sin(z w), cos(z w), sin(t w), cos(t w)]``.

Metric coordinates: x, y, z in metres are multiplied by ``scale_xyz`` = 10 (i.e. measured in
0.1 m voxel units, the encoder's quantisation), t (in scans) by ``scale_t`` = 1, and
``base`` = 10000. The fastest frequency then turns 1 rad per 0.1 m, the slowest (dim = 128) has a
period of about 3.5 km, so positions in a +-100 m scene are never aliased.
"""

from __future__ import annotations

import torch
from torch import Tensor


def positional_encoding_4d(
    xyzt: Tensor,
    dim: int,
    *,
    base: float = 10000.0,
    scale_xyz: float = 10.0,
    scale_t: float = 1.0,
) -> Tensor:
    """Encode (K, 4) ``[x, y, z, t]`` (metres, metres, metres, scans) -> (K, dim).

    ``dim`` must be a positive multiple of 8. Computed in at least float32 (sines of large
    arguments are meaningless in half precision); the result has that dtype, so under autocast
    the following Linear casts it as usual.
    """
    if xyzt.ndim != 2 or xyzt.shape[1] != 4:
        raise ValueError(f"positional_encoding_4d: xyzt must be (K, 4), got {tuple(xyzt.shape)}")
    if dim <= 0 or dim % 8 != 0:
        raise ValueError(f"positional_encoding_4d: dim must be a positive multiple of 8, got {dim}")
    dtype = torch.promote_types(xyzt.dtype, torch.float32) if xyzt.is_floating_point() else None
    dtype = dtype or torch.float32
    per = dim // 4
    half = per // 2
    j = torch.arange(half, dtype=dtype, device=xyzt.device)
    omega = base ** (-2.0 * j / per)  # (half,)
    scale = torch.tensor(
        [scale_xyz, scale_xyz, scale_xyz, scale_t], dtype=dtype, device=xyzt.device
    )
    ang = (xyzt.to(dtype) * scale).unsqueeze(2) * omega  # (K, 4, half)
    enc = torch.cat([torch.sin(ang), torch.cos(ang)], dim=2)  # (K, 4, per)
    return enc.reshape(xyzt.shape[0], dim)
