"""CPU memory allocator setting of a topmos process (glibc ``mallopt``).

PyTorch's CPU tensors come from ``malloc``. glibc serves every block above its mmap threshold
(128 KiB, raised dynamically up to 32 MiB) with a fresh ``mmap`` and unmaps it on free, so each
training step touches all of its large activations (TOP's decoder: 122,880 samples x 256 floats
= 126 MB per layer at ``cpu-small``) as new pages, and the kernel zero-fills every 4 KiB page
again. ``TOPMOS_ALLOCATOR=tuned`` makes :func:`tune_cpu_allocator` raise the mmap threshold to
2 GiB and stop trimming the heap, so a freed activation is reused by the next step instead of
being returned to the kernel; the process then keeps its high-water mark of heap memory.

It is opt-in because the evidence is mixed. On the 2-core AMD EPYC VM of docs/benchmarks.md, same
losses to the last digit: beside another job (load 4) the TOP pre-training step went 4.26 ->
2.01 s; on the idle machine one run went 1.76 -> 2.50 s, but 5 interleaved rounds later gave a
median of 1.36 -> 1.24 s, and the encoder was slower with it in 4 of 6 idle runs. The default
(``system``, or unset) keeps glibc's behaviour; ``MALLOC_*_`` variables a user set always win
(this then does nothing).
Not glibc (macOS, musl, Windows): no-op.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform

# mallopt parameters (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
_LIMIT = 2**31 - 1  # mallopt takes an int: 2 GiB


@functools.cache
def tune_cpu_allocator() -> bool:
    """Apply ``TOPMOS_ALLOCATOR=tuned`` once per process; True when it is in effect (module
    docstring); False (glibc's defaults) otherwise."""
    if os.environ.get("TOPMOS_ALLOCATOR", "system").lower() != "tuned":
        return False
    if any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False  # the user's own glibc settings
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    mallopt = libc.mallopt
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, _LIMIT)) and bool(mallopt(M_TRIM_THRESHOLD, _LIMIT))
