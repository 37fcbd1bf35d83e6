"""CPU memory allocator setting of a topmos process (glibc ``mallopt``).

PyTorch's CPU tensors come from ``malloc``. glibc serves every block above its mmap threshold
(128 KiB, raised dynamically up to 32 MiB) with a fresh ``mmap`` and unmaps it on free, so each
training step touches all of its large activations (TOP's decoder: 122,880 samples x 256 floats
= 126 MB per layer at ``cpu-small``) as new pages, and the kernel zero-fills every 4 KiB page
again. On a virtual machine a page fault costs far more than on bare metal: on the 2-core AMD
EPYC VM of docs/engines.md the TOP pre-training step went 3.09 -> 2.19 s with the setting below,
the same losses to the last digit (only where memory comes from changes).

:func:`tune_cpu_allocator` raises the mmap threshold to 2 GiB and stops trimming the heap, so a
freed activation is reused by the next step instead of being returned to the kernel. The cost:
the process keeps its high-water mark of heap memory (the peak resident set of one step is
about the same; memory is not given back between steps). ``TOPMOS_ALLOCATOR=system`` keeps
glibc's defaults (and the ``MALLOC_*_`` environment variables a user set win: they are read at
process start, this only runs when neither is set). Not glibc (macOS, musl, Windows): no-op.
"""

from __future__ import annotations

import ctypes
import os
import platform

# mallopt parameters (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
_LIMIT = 2**31 - 1  # mallopt takes an int: 2 GiB

_state: dict[str, bool] = {}


def tune_cpu_allocator() -> bool:
    """Apply the setting once per process; True when it is in effect (module docstring)."""
    if "done" in _state:
        return _state["done"]
    _state["done"] = ok = _apply()
    return ok


def _apply() -> bool:
    if os.environ.get("TOPMOS_ALLOCATOR", "tuned").lower() == "system":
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
