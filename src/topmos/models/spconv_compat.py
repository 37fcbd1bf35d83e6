"""Workarounds for spconv 2.3.8 (measured in /work/shared/notes/sparse_engines.md, section 1).

Import this module (``topmos.models.engine`` does it) before building any spconv layer. The
patches are applied once per process by :func:`apply` and are idempotent:

1. **Stream lookup on CPU-only torch.** spconv's backward calls ``torch.cuda.current_stream()``,
   which raises ``AssertionError: Torch not compiled with CUDA enabled`` on a CPU torch. The
   lookup returns stream 0 when CUDA is unavailable and the real stream otherwise.
2. **Data race in the CPU scatter-add.** ``SpconvOps.scatter_add_cpu`` shares row pointers between
   OpenMP threads, so with more than one thread outputs and input gradients are silently wrong.
   The call is serialised (one OpenMP thread while it runs; torch's thread count drives spconv's
   pool). GPU kernels are different code and are untouched.
3. **kernel_size=1 uses a wrong weight view.** The engine never builds spconv 1x1 convs: a 1x1
   conv is ``nn.Linear`` on the features (:class:`topmos.models.engine.Linear1x1`);
   :func:`check_kernel_size` rejects k=1 for spconv layers.
4. **Odd spatial shapes drop border voxels** in a k=2/s=2 conv (dense-conv output size
   ``floor((S-2)/2)+1``). :func:`round_spatial_shape` rounds x, y, z up to a multiple of
   ``2**levels``.
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import torch

SPCONV_AVAILABLE: bool = importlib.util.find_spec("spconv") is not None

_STATE: dict[str, Any] = {"applied": False, "orig_stream": None, "orig_scatter": None}


def _stream_or_zero() -> int:
    """CUDA stream handle for spconv; 0 (the default stream / unused) when CUDA is unavailable."""
    if torch.cuda.is_available():
        return torch.cuda.current_stream().cuda_stream
    return 0


def _scatter_add_serial(out: Any, inp: Any, inds: Any) -> None:
    """Run spconv's CPU scatter-add with one OpenMP thread (it races with more than one)."""
    orig = _STATE["orig_scatter"]
    nthreads = torch.get_num_threads()
    if nthreads == 1:
        orig(out, inp, inds)
        return
    torch.set_num_threads(1)
    try:
        orig(out, inp, inds)
    finally:
        torch.set_num_threads(nthreads)


def _spconv_modules_with_stream() -> list[Any]:
    """spconv modules that imported ``get_current_stream`` by name (each needs the patch)."""
    return [
        mod
        for name, mod in list(sys.modules.items())
        if name.startswith("spconv") and mod is not None and hasattr(mod, "get_current_stream")
    ]


def apply() -> bool:
    """Apply workarounds 1 and 2 to the imported spconv; returns False when spconv is missing."""
    if not SPCONV_AVAILABLE:
        return False
    if _STATE["applied"]:
        return True
    import spconv.pytorch  # noqa: F401  (imports ops, cppcore, hash, conv)
    import spconv.pytorch.cppcore as cppcore
    import spconv.pytorch.ops as ops

    _STATE["orig_stream"] = cppcore.get_current_stream
    for mod in _spconv_modules_with_stream():
        if mod.get_current_stream is _STATE["orig_stream"]:
            mod.get_current_stream = _stream_or_zero
    _STATE["orig_scatter"] = ops.SpconvOps.scatter_add_cpu
    ops.SpconvOps.scatter_add_cpu = _scatter_add_serial
    _STATE["applied"] = True
    return True


def is_applied() -> bool:
    """True when the stream and scatter-add patches are in place in the loaded spconv."""
    if not SPCONV_AVAILABLE or not _STATE["applied"]:
        return False
    import spconv.pytorch.ops as ops

    return (
        ops.SpconvOps.scatter_add_cpu is _scatter_add_serial
        and ops.get_current_stream is _stream_or_zero
    )


@contextlib.contextmanager
def unpatched_scatter_add() -> Iterator[None]:
    """Temporarily restore spconv's racy CPU scatter-add (only for tests that show the race)."""
    apply()
    import spconv.pytorch.ops as ops

    ops.SpconvOps.scatter_add_cpu = _STATE["orig_scatter"]
    try:
        yield
    finally:
        ops.SpconvOps.scatter_add_cpu = _scatter_add_serial


def check_kernel_size(kernel_size: int | Sequence[int]) -> None:
    """Reject a spconv conv with kernel size 1 in every dimension (wrong weight view, issue #450)."""
    ks = [kernel_size] if isinstance(kernel_size, int) else list(kernel_size)
    if all(int(k) == 1 for k in ks):
        raise ValueError(
            "spconv's kernel_size=1 path uses a wrong weight view; use "
            "topmos.models.engine.Linear1x1 (nn.Linear on the features) for 1x1 convs"
        )


def round_spatial_shape(shape: Sequence[int], levels: int, strided_dims: int = 3) -> list[int]:
    """Round the first ``strided_dims`` entries of ``shape`` up to a multiple of ``2**levels``.

    ``shape`` is the per-dimension voxel extent, e.g. ``[X, Y, Z, T]``; only x, y, z are strided
    by the (2, 2, 2, 1) down convs, so T is kept.
    """
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    m = 2**levels
    out = [int(s) for s in shape]
    if any(s < 1 for s in out):
        raise ValueError(f"spatial shape must be positive, got {out}")
    for d in range(min(strided_dims, len(out))):
        out[d] = -(-out[d] // m) * m
    return out
