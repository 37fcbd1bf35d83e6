"""MLP heads: a generic :class:`MLP` and TOP's :class:`OccupancyDecoder` ``u_k = h(f(o_k) + F_i)``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor, nn
from torch.nn import functional
from torch.utils.checkpoint import checkpoint

from topmos.models.encoding import positional_encoding_4d
from topmos.models.fused_mlp import gather_relu_mlp

TOP_DECODER_DIMS = (128, 256, 128, 64, 32, 16, 3)  # the authors' shallow decoder
OCCUPANCY_CLASSES = ("free", "occupied", "unknown")


class MLP(nn.Module):
    """Linear layers ``dims[0] -> dims[1] -> ... -> dims[-1]`` with ReLU between them.

    ``norm``: ``None``, ``"layer"`` (LayerNorm) or ``"batch"`` (BatchNorm1d) after each hidden
    Linear. The last layer is linear (logits) unless ``final_activation``. Input (K, dims[0]) ->
    (K, dims[-1]).
    """

    def __init__(
        self,
        dims: Sequence[int],
        norm: Literal["layer", "batch"] | None = None,
        dropout: float = 0.0,
        final_activation: bool = False,
    ) -> None:
        super().__init__()
        dims = [int(d) for d in dims]
        if len(dims) < 2 or any(d < 1 for d in dims):
            raise ValueError(f"MLP: need at least two positive widths, got {dims}")
        if norm not in (None, "layer", "batch"):
            raise ValueError(f"MLP: norm must be None, 'layer' or 'batch', got {norm!r}")
        layers: list[nn.Module] = []
        for k, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = k == len(dims) - 2
            layers.append(nn.Linear(a, b))
            if not last or final_activation:
                if norm == "layer":
                    layers.append(nn.LayerNorm(b))
                elif norm == "batch":
                    layers.append(nn.BatchNorm1d(b))
                layers.append(nn.ReLU(inplace=True))
                if dropout > 0:
                    layers.append(nn.Dropout(dropout))
        self.net = nn.Sequential(*layers)
        self.dims = tuple(dims)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class OccupancyDecoder(nn.Module):
    """TOP decoder: ``u_k = h(f(o_k, t_k) + F_{i(k)})`` -> free / occupied / unknown logits.

    ``hidden`` are the widths between ``dim`` and the 3 logits (authors: 256, 128, 64, 32, 16).
    Positional encoding parameters are those of :func:`positional_encoding_4d`.

    ``chunk_size``: decode at most this many samples at a time; with gradients on, each chunk
    runs under activation checkpointing, so only one chunk's positional encodings and MLP
    activations (4.5 KB per sample saved for backward in float32, half under autocast) exist at
    once instead of all of them (a TOP batch of 8 nuScenes keyframes has ~8-9 M samples), for one
    extra forward of each chunk in backward. The result equals the unchunked one (the MLP is per
    sample); ``norm="batch"`` mixes samples and cannot be chunked.

    The first Linear is applied by linearity as ``(F W1^T + b1)[i(k)] + f(o_k, t_k) W1^T`` (same
    parameters, same result): the F product runs on the N beams, not on the K samples. On CPU
    without norm layers the MLP runs in row blocks (:mod:`topmos.models.fused_mlp`).
    """

    def __init__(
        self,
        dim: int = 128,
        hidden: Sequence[int] = TOP_DECODER_DIMS[1:-1],
        num_classes: int = 3,
        norm: Literal["layer", "batch"] | None = None,
        scale_xyz: float = 10.0,
        scale_t: float = 1.0,
        chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        if chunk_size is not None and chunk_size < 1:
            raise ValueError(f"OccupancyDecoder: chunk_size must be >= 1, got {chunk_size}")
        if chunk_size is not None and norm == "batch":
            raise ValueError("OccupancyDecoder: norm='batch' mixes samples; it cannot be chunked")
        self.dim = dim
        self.scale_xyz, self.scale_t = scale_xyz, scale_t
        self.chunk_size = chunk_size
        self.mlp = MLP([dim, *hidden, num_classes], norm=norm)
        # Linear / ReLU only (no norm layers), at least one hidden layer: the CPU path of
        # topmos.models.fused_mlp applies (it puts a ReLU after the first Linear)
        self._plain = len(self.mlp.dims) > 2 and all(
            isinstance(m, nn.Linear | nn.ReLU) for m in self.mlp.net
        )

    def _layers(self) -> list[tuple[Tensor, Tensor]]:
        """(weight, bias) of every Linear after the first."""
        lin = [m for m in self.mlp.net if isinstance(m, nn.Linear)]
        return [(m.weight, m.bias) for m in lin[1:]]

    def forward(
        self, beam_features: Tensor, positions: Tensor, times: Tensor, beam_index: Tensor
    ) -> Tensor:
        """Logits (K, num_classes).

        ``beam_features``: (N, dim) per current-beam (current point) features F.
        ``positions``: (K, 3) sample positions o_k in metres (same frame as the encoder input).
        ``times``: (K,) sample times in scans (the adjacent scan's time index, or 0 for t0).
        ``beam_index``: (K,) int32 or int64 rows of ``beam_features`` owning each sample.
        """
        k = positions.shape[0]
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise ValueError(
                f"OccupancyDecoder: positions must be (K, 3), got {tuple(positions.shape)}"
            )
        if times.shape != (k,) or beam_index.shape != (k,):
            raise ValueError(
                f"OccupancyDecoder: times {tuple(times.shape)} and beam_index "
                f"{tuple(beam_index.shape)} must be ({k},)"
            )
        if beam_features.ndim != 2 or beam_features.shape[1] != self.dim:
            raise ValueError(
                f"OccupancyDecoder: beam_features must be (N, {self.dim}), got "
                f"{tuple(beam_features.shape)}"
            )
        if beam_index.dtype not in (torch.int32, torch.int64):
            beam_index = beam_index.long()
        # Layer 1 by linearity: W1 (pe + F[i]) + b1 = (F W1^T + b1)[i] + pe W1^T. The F product
        # runs on the N beams once (not on the ~10x more samples), so backward's grad-input GEMM
        # for F is N-row and the K x dim gather of F disappears; pe needs no gradient. The bias
        # goes in the N rows: each sample gathers exactly one of them, so it is added once.
        # Computed outside the chunk loop, so checkpointed chunks share it (N, hidden[0]).
        first = self.mlp.net[0]
        proj = functional.linear(beam_features, first.weight, first.bias)
        step = self.chunk_size
        if step is None or k <= step:
            return self._decode(proj, positions, times, beam_index)
        recompute = torch.is_grad_enabled() and (
            proj.requires_grad or any(p.requires_grad for p in self.parameters())
        )
        outs = []
        for s in range(0, k, step):
            part = (proj, positions[s : s + step], times[s : s + step], beam_index[s : s + step])
            if recompute:
                outs.append(checkpoint(self._decode, *part, use_reentrant=False))
            else:
                outs.append(self._decode(*part))
        return torch.cat(outs)

    def _decode(self, proj: Tensor, positions: Tensor, times: Tensor, beam_index: Tensor) -> Tensor:
        """Logits (k, num_classes) of k samples from ``proj`` = (N, hidden[0]) ``F W1^T + b1``."""
        # positions in at least float32 (the encoding's sines need it; see positional_encoding_4d)
        xyzt = torch.cat([positions, times.to(positions.dtype).unsqueeze(1)], dim=1)
        pe = positional_encoding_4d(xyzt, self.dim, scale_xyz=self.scale_xyz, scale_t=self.scale_t)
        if self._plain and proj.device.type == "cpu":
            # the same formula in row blocks, without autograd's full-size gradient tensors
            return gather_relu_mlp(proj, pe, beam_index, self.mlp.net[0].weight, self._layers())
        # pe and W1 in proj's dtype: F's, or the autocast dtype (what autocast's Linear did)
        weight = self.mlp.net[0].weight.to(proj.dtype)
        # accumulate into the gathered rows in place: no third K x hidden[0] buffer (index_select
        # and addmm keep nothing of that tensor for backward)
        h = proj.index_select(0, beam_index).addmm_(pe.to(proj.dtype), weight.t())
        return self.mlp.net[1:](h)
