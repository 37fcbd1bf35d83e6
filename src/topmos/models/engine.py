"""One small interface over the two sparse-conv engines: ``spconv`` (patched) and ``torch``.

Layers (all take and return a sparse tensor with ``.features`` (N, C), ``.indices`` (N, 5)
``[b, x, y, z, t]`` and ``.replace_feature``):

* :class:`SubMConv4d`  - submanifold conv, output sites = input sites (3^4, (5, 5, 5, 1), ...).
* :class:`DownConv4d`  - strided conv, kernel = stride = (2, 2, 2, 1); ``time_kernel=2`` gives the
  TOP authors' 2^4 kernel (stride still (2, 2, 2, 1), MinkowskiEngine's even-kernel offsets
  ``[0, 1]`` in t, output sites unchanged), computed by kernel maps on either engine (spconv's
  dense-conv rule would give other output sites).
* :class:`UpConv4d`    - the transposed ("inverse") conv of a :class:`DownConv4d` with the same
  ``indice_key``: returns the finer level's sites in their original order.
* :class:`SparseBatchNorm`, :class:`SparseReLU`, :class:`Linear1x1` (1x1 conv as ``nn.Linear``),
  :func:`sparse_cat` (feature concatenation of two tensors with the same sites and row order).

Both engines store the conv weight as spconv's KRSC ``[C_out, k0, k1, k2, k3, C_in]`` under the
name ``weight``, so one ``state_dict`` loads into either engine.

``engine`` is ``"spconv"``, ``"torch"`` or ``"auto"`` (spconv on CUDA machines where it is
installed, the torch engine on CPU-only machines: it is faster there).
spconv convs pick their algorithm per input device and mode just before each forward
(:func:`spconv_algo`), so one network trains on CUDA and evaluates on CPU or under autocast.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from topmos.config import ConfigError
from topmos.extras import MissingExtraError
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

#: spconv's own limit: kernel volumes up to 32 default to implicit GEMM on a CUDA build
IMPLICIT_GEMM_MAX_KERNEL_VOLUME = 32


def spconv_algo(
    kernel_volume: int, device: torch.device | str, training: bool
) -> Literal["native", "implicit_gemm"]:
    """The spconv algorithm that is valid for a conv's input ``device`` and mode.

    spconv fixes the algorithm when a layer is built (MaskImplicitGemm for kernel volumes <= 32 on
    a CUDA build, e.g. the (2, 2, 2, 1) down / up convs), and two combinations then fail
    (spconv 2.3.8, ``pytorch/conv.py`` and ``ops.py``):

    * a CPU input: the implicit-GEMM index generation asserts ``indices.is_cuda``, so a CUDA
      wheel cannot run the network on CPU (``evaluate --accelerator cpu``);
    * eval mode: spconv calls ``ops.implicit_gemm`` directly instead of its autograd Function,
      whose ``custom_fwd(cast_inputs=float16)`` casts features and weights under autocast; fp16
      features then meet fp32 weights ("can't find suitable algorithm", spconv issue #563), which
      is what Lightning's validation under ``16-mixed`` does.

    The Native algorithm goes through the casting Functions in both modes and runs on CPU and
    CUDA, so it is used everywhere except CUDA training, which keeps spconv's default.
    """
    if torch.device(device).type == "cuda" and training:
        if kernel_volume <= IMPLICIT_GEMM_MAX_KERNEL_VOLUME:
            return "implicit_gemm"
    return "native"


def _choose_spconv_algo(module: nn.Module, args: tuple[Any, ...]) -> None:
    """Forward pre-hook of every spconv conv: set ``module.algo`` from :func:`spconv_algo`.

    Layers sharing an ``indice_key`` (a down conv and its up conv) decide alike, as spconv
    requires, because they see the same device and mode in one forward pass.
    """
    from spconv.core import ConvAlgo

    algo = spconv_algo(math.prod(module.kernel_size), args[0].features.device, module.training)
    module.algo = ConvAlgo.MaskImplicitGemm if algo == "implicit_gemm" else ConvAlgo.Native


def _per_device_algo(conv: nn.Module) -> nn.Module:
    conv.register_forward_pre_hook(_choose_spconv_algo)
    return conv


def _native() -> Any:
    from spconv.core import ConvAlgo

    return ConvAlgo.Native


def resolve_engine(engine: str) -> Literal["spconv", "torch"]:
    """``auto`` -> ``spconv`` on a CUDA machine with spconv installed, else ``torch`` (on CPU the
    torch engine is the faster one, see docs/engines.md); checks that spconv is installed."""
    if engine == "auto":
        cuda = torch.cuda.is_available()
        return "spconv" if spconv_compat.SPCONV_AVAILABLE and cuda else "torch"
    if engine == "spconv":
        if not spconv_compat.SPCONV_AVAILABLE:
            raise MissingExtraError(
                "engine 'spconv' requested but spconv is not installed; install topmos[cpu] or "
                "topmos[cu126], or use engine: torch"
            )
        return "spconv"
    if engine == "torch":
        return "torch"
    raise ConfigError(f"unknown sparse engine {engine!r}; expected 'spconv', 'torch' or 'auto'")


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


def _down_kernel(time_kernel: int) -> tuple[int, int, int, int]:
    return (*DOWN_STRIDE[:3], time_kernel)  # type: ignore[return-value]


def _map_store(x: Any) -> dict:
    """The kernel-map cache of a sparse tensor of either engine (shared by derived tensors)."""
    return x.maps if isinstance(x, TorchSparseTensor) else x.indice_dict


def _with_sites(x: Any, features: Tensor, indices: Tensor, shape: list[int]) -> Any:
    """A sparse tensor of ``x``'s engine on other sites, sharing ``x``'s map cache."""
    if isinstance(x, TorchSparseTensor):
        return TorchSparseTensor(features, indices, shape, x.batch_size, x.maps)
    import spconv.pytorch as spconv

    return spconv.SparseConvTensor(
        features, indices.int(), shape, x.batch_size, indice_dict=x.indice_dict
    )


class _TorchDown(_Conv):
    """Strided conv by kernel maps: the torch engine, and either engine with ``time_kernel=2``."""

    def __init__(self, cin: int, cout: int, bias: bool, key: str, time_kernel: int = 1):
        super().__init__(cin, cout, _down_kernel(time_kernel), bias)
        self.indice_key = key
        self.time_kernel = time_kernel

    def forward(self, x: Any) -> Any:
        kmap, coarse, shape = down_kernel_map(
            x.indices, x.spatial_shape, DOWN_STRIDE, self.time_kernel
        )
        _map_store(x)[f"down:{self.indice_key}"] = (kmap, x.indices, x.spatial_shape)
        feats = self._add_bias(sparse_conv(x.features, self.weight, kmap))
        return _with_sites(x, feats, coarse, shape)


class _TorchUp(_Conv):
    def __init__(self, cin: int, cout: int, bias: bool, key: str, time_kernel: int = 1):
        super().__init__(cin, cout, _down_kernel(time_kernel), bias)
        self.indice_key = key

    def forward(self, x: Any) -> Any:
        entry = _map_store(x).get(f"down:{self.indice_key}")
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
        return _with_sites(x, feats, fine_indices, fine_shape)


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
        conv = spconv.SubMConv4d(cin, cout, ks, bias=bias, indice_key=indice_key, algo=_native())
        return _per_device_algo(conv)
    return _TorchSubM(cin, cout, ks, bias, indice_key)


def DownConv4d(
    cin: int,
    cout: int,
    *,
    indice_key: str,
    engine: str = "auto",
    bias: bool = False,
    time_kernel: int = 1,
) -> nn.Module:
    """Strided 4D conv with kernel = stride = (2, 2, 2, 1): halves x, y, z; keeps t.
    ``time_kernel=2``: kernel (2, 2, 2, 2), also reading t + 1 (module docstring)."""
    if time_kernel != 1:
        return _TorchDown(cin, cout, bias, indice_key, time_kernel)
    if resolve_engine(engine) == "spconv":
        import spconv.pytorch as spconv

        conv = spconv.SparseConv4d(
            cin,
            cout,
            DOWN_STRIDE,
            stride=DOWN_STRIDE,
            bias=bias,
            indice_key=indice_key,
            algo=_native(),
        )
        return _per_device_algo(conv)
    return _TorchDown(cin, cout, bias, indice_key)


def UpConv4d(
    cin: int,
    cout: int,
    *,
    indice_key: str,
    engine: str = "auto",
    bias: bool = False,
    time_kernel: int = 1,
) -> nn.Module:
    """Transposed conv of the :func:`DownConv4d` with the same ``indice_key`` (back to its sites);
    ``time_kernel`` must be that conv's."""
    if time_kernel != 1:
        return _TorchUp(cin, cout, bias, indice_key, time_kernel)
    if resolve_engine(engine) == "spconv":
        import spconv.pytorch as spconv

        conv = spconv.SparseInverseConv4d(
            cin, cout, DOWN_STRIDE, indice_key=indice_key, bias=bias, algo=_native()
        )
        return _per_device_algo(conv)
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
