"""One small interface over the two sparse-conv engines: ``spconv`` (patched) and ``torch``.

Layers (all take and return a sparse tensor with ``.features`` (N, C), ``.indices`` (N, 5)
``[b, x, y, z, t]`` and ``.replace_feature``):

* :class:`SubMConv4d`  - submanifold conv, output sites = input sites (3^4, (5, 5, 5, 1), ...).
* :class:`DownConv4d`  - strided conv, kernel = stride = (2, 2, 2, 1).
* :class:`UpConv4d`    - the transposed ("inverse") conv of a :class:`DownConv4d` with the same
  ``indice_key``: returns the finer level's sites in their original order.
* :class:`SparseBatchNorm`, :class:`SparseReLU`, :class:`Linear1x1` (1x1 conv as ``nn.Linear``),
  :func:`sparse_cat` (feature concatenation of two tensors with the same sites and row order).

Both engines store the conv weight as spconv's KRSC ``[C_out, k0, k1, k2, k3, C_in]`` under the
name ``weight``, so one ``state_dict`` loads into either engine.

``engine`` is ``"spconv"``, ``"torch"`` or ``"auto"`` (spconv on CUDA machines where it is
installed, the torch engine on CPU-only machines: it is faster there).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from topmos.models import spconv_compat
from topmos.models.sparse_torch import (
    TorchSparseTensor,
    down_kernel_map,
    sparse_conv,
    subm_kernel_map,
)

EngineName = Literal["spconv", "torch", "auto"]
DOWN_STRIDE = (2, 2, 2, 1)

if spconv_compat.SPCONV_AVAILABLE:
    spconv_compat.apply()  # the four workarounds are in place before any spconv layer exists


def resolve_engine(engine: str) -> Literal["spconv", "torch"]:
    """``auto`` -> ``spconv`` on a CUDA machine with spconv installed, else ``torch`` (on CPU the
    torch engine is the faster one, see docs/engines.md); checks that spconv is installed."""
    if engine == "auto":
        cuda = torch.cuda.is_available()
        return "spconv" if spconv_compat.SPCONV_AVAILABLE and cuda else "torch"
    if engine == "spconv":
        if not spconv_compat.SPCONV_AVAILABLE:
            raise RuntimeError(
                "engine 'spconv' requested but spconv is not installed; install topmos[cpu] or "
                "topmos[cu126], or use engine: torch"
            )
        return "spconv"
    if engine == "torch":
        return "torch"
    raise ValueError(f"unknown sparse engine {engine!r}; expected 'spconv', 'torch' or 'auto'")


def _tuple4(k: int | Sequence[int]) -> tuple[int, int, int, int]:
    t = (k,) * 4 if isinstance(k, int) else tuple(int(v) for v in k)
    if len(t) != 4:
        raise ValueError(f"expected 4 kernel sizes, got {k}")
    return t  # type: ignore[return-value]


def make_sparse_tensor(
    features: Tensor,
    indices: Tensor,
    spatial_shape: Sequence[int],
    batch_size: int,
    engine: str,
) -> Any:
    """Build the engine's sparse tensor from (N, C) features and (N, 5) ``[b, x, y, z, t]`` ints.

    ``spatial_shape`` must already be rounded (see ``spconv_compat.round_spatial_shape``).
    """
    engine = resolve_engine(engine)
    if indices.ndim != 2 or indices.shape[1] != 5:
        raise ValueError(f"indices must be (N, 5) [b, x, y, z, t], got {tuple(indices.shape)}")
    if features.shape[0] != indices.shape[0]:
        raise ValueError(f"{features.shape[0]} feature rows for {indices.shape[0]} sites")
    shape = [int(s) for s in spatial_shape]
    if engine == "spconv":
        import spconv.pytorch as spconv

        return spconv.SparseConvTensor(features, indices.int().contiguous(), shape, batch_size)
    return TorchSparseTensor(features, indices.long(), shape, batch_size, {})


def _init_conv_weight(weight: Tensor) -> None:
    # U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with fan_in = K * C_in, as nn.Conv's default init.
    bound = 1.0 / math.sqrt(weight[0].numel())
    nn.init.uniform_(weight, -bound, bound)


class _Conv(nn.Module):
    """Shared parameter layout: ``weight`` [C_out, k0, k1, k2, k3, C_in], optional ``bias``."""

    def __init__(self, cin: int, cout: int, kernel_size: Sequence[int], bias: bool) -> None:
        super().__init__()
        self.in_channels, self.out_channels = cin, cout
        self.kernel_size = tuple(kernel_size)
        self.weight = nn.Parameter(torch.empty(cout, *self.kernel_size, cin))
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None
        _init_conv_weight(self.weight.data)

    def _add_bias(self, out: Tensor) -> Tensor:
        return out if self.bias is None else out + self.bias.to(out.dtype)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"


class _TorchSubM(_Conv):
    def __init__(self, cin: int, cout: int, kernel_size: Sequence[int], bias: bool, key: str):
        super().__init__(cin, cout, kernel_size, bias)
        self.indice_key = key

    def forward(self, x: TorchSparseTensor) -> TorchSparseTensor:
        cache_key = f"subm:{self.indice_key}:{self.kernel_size}"
        kmap = x.maps.get(cache_key)
        if kmap is None:
            kmap = subm_kernel_map(x.indices, x.spatial_shape, self.kernel_size)
            x.maps[cache_key] = kmap
        elif kmap.n_out != x.indices.shape[0]:
            raise ValueError(
                f"SubMConv4d: indice_key {self.indice_key!r} is shared by tensors with different "
                f"sites ({kmap.n_out} vs {x.indices.shape[0]}); use one key per level"
            )
        return x.replace_feature(self._add_bias(sparse_conv(x.features, self.weight, kmap)))


class _TorchDown(_Conv):
    def __init__(self, cin: int, cout: int, bias: bool, key: str):
        super().__init__(cin, cout, DOWN_STRIDE, bias)
        self.indice_key = key

    def forward(self, x: TorchSparseTensor) -> TorchSparseTensor:
        kmap, coarse, shape = down_kernel_map(x.indices, x.spatial_shape, DOWN_STRIDE)
        x.maps[f"down:{self.indice_key}"] = (kmap, x.indices, x.spatial_shape)
        feats = self._add_bias(sparse_conv(x.features, self.weight, kmap))
        return TorchSparseTensor(feats, coarse, shape, x.batch_size, x.maps)


class _TorchUp(_Conv):
    def __init__(self, cin: int, cout: int, bias: bool, key: str):
        super().__init__(cin, cout, DOWN_STRIDE, bias)
        self.indice_key = key

    def forward(self, x: TorchSparseTensor) -> TorchSparseTensor:
        entry = x.maps.get(f"down:{self.indice_key}")
        if entry is None:
            raise KeyError(
                f"UpConv4d: no DownConv4d with indice_key {self.indice_key!r} ran before"
            )
        kmap, fine_indices, fine_shape = entry
        if kmap.n_out != x.features.shape[0]:
            raise ValueError(
                f"UpConv4d {self.indice_key!r}: {x.features.shape[0]} coarse rows, map has "
                f"{kmap.n_out}"
            )
        tmap = kmap.transposed(fine_indices.shape[0])
        feats = self._add_bias(sparse_conv(x.features, self.weight, tmap))
        return TorchSparseTensor(feats, fine_indices, fine_shape, x.batch_size, x.maps)


def SubMConv4d(
    cin: int,
    cout: int,
    kernel_size: int | Sequence[int] = 3,
    *,
    indice_key: str,
    engine: str = "auto",
    bias: bool = False,
) -> nn.Module:
    """Submanifold 4D conv (odd kernel sizes); layers with the same ``indice_key`` share maps."""
    ks = _tuple4(kernel_size)
    if resolve_engine(engine) == "spconv":
        import spconv.pytorch as spconv

        spconv_compat.check_kernel_size(ks)
        return spconv.SubMConv4d(cin, cout, ks, bias=bias, indice_key=indice_key)
    return _TorchSubM(cin, cout, ks, bias, indice_key)


def DownConv4d(
    cin: int, cout: int, *, indice_key: str, engine: str = "auto", bias: bool = False
) -> nn.Module:
    """Strided 4D conv with kernel = stride = (2, 2, 2, 1): halves x, y, z; keeps t."""
    if resolve_engine(engine) == "spconv":
        import spconv.pytorch as spconv

        return spconv.SparseConv4d(
            cin, cout, DOWN_STRIDE, stride=DOWN_STRIDE, bias=bias, indice_key=indice_key
        )
    return _TorchDown(cin, cout, bias, indice_key)


def UpConv4d(
    cin: int, cout: int, *, indice_key: str, engine: str = "auto", bias: bool = False
) -> nn.Module:
    """Transposed conv of the :func:`DownConv4d` with the same ``indice_key`` (back to its sites)."""
    if resolve_engine(engine) == "spconv":
        import spconv.pytorch as spconv

        return spconv.SparseInverseConv4d(cin, cout, DOWN_STRIDE, indice_key=indice_key, bias=bias)
    return _TorchUp(cin, cout, bias, indice_key)


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the active sites' features (statistics over all sites of the batch)."""

    def forward(self, x: Any) -> Any:  # type: ignore[override]
        return x.replace_feature(super().forward(x.features))


class SparseReLU(nn.Module):
    def forward(self, x: Any) -> Any:
        return x.replace_feature(torch.relu(x.features))


class Linear1x1(nn.Linear):
    """A 1x1 sparse conv done as ``nn.Linear`` on the features (avoids spconv's k=1 bug)."""

    def forward(self, x: Any) -> Any:  # type: ignore[override]
        return x.replace_feature(super().forward(x.features))


def sparse_cat(a: Any, b: Any) -> Any:
    """Concatenate features of two sparse tensors over the same sites in the same row order."""
    if a.indices.shape[0] != b.indices.shape[0]:
        raise ValueError(f"sparse_cat: {a.indices.shape[0]} vs {b.indices.shape[0]} sites")
    return a.replace_feature(torch.cat([a.features, b.features.to(a.features.dtype)], dim=1))
