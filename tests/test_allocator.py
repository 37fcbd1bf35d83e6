"""topmos.allocator: after the setting, a large freed block stays in the heap (no mmap per block)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

glibc = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)

# Allocates and frees a 64 MiB block through malloc, then reports glibc's own counters:
# hblkhd = bytes in mmap'd blocks while it is held, arena = heap bytes, and whether the heap kept
# the freed block (arena after free). Each case runs in a fresh process (the setting is global).
PROBE = r"""
import ctypes, json, sys
sys.path.insert(0, sys.argv[1])
from topmos.allocator import tune_cpu_allocator
ok = tune_cpu_allocator()
libc = ctypes.CDLL("libc.so.6")
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                 "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
n = 64 << 20
p = libc.malloc(n)
ctypes.memset(p, 1, n)
held = libc.mallinfo2()
libc.free(p)
after = libc.mallinfo2()
print(json.dumps({"ok": ok, "mmapped_held": held.hblkhd, "heap_after_free": after.arena}))
"""


def _probe(env: dict[str, str]) -> dict[str, int]:
    src = os.path.join(os.path.dirname(__file__), "..", "src")
    full = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    full.pop("TOPMOS_ALLOCATOR", None)
    out = subprocess.run(
        [sys.executable, "-c", PROBE, os.path.abspath(src)],
        env={**full, **env},
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc
def test_tuned_keeps_large_blocks_in_the_heap() -> None:
    tuned = _probe({"TOPMOS_ALLOCATOR": "tuned"})
    assert tuned["ok"] is True
    assert tuned["mmapped_held"] < 64 << 20  # served from the heap, not a fresh mmap
    assert tuned["heap_after_free"] >= 64 << 20  # and kept there for the next step


@glibc
@pytest.mark.parametrize("env", [{}, {"TOPMOS_ALLOCATOR": "system"}])
def test_default_and_system_keep_glibc_defaults(env: dict[str, str]) -> None:
    system = _probe(env)
    assert system["ok"] is False
    assert system["mmapped_held"] >= 64 << 20  # glibc's default: its own mmap, unmapped on free
    assert system["heap_after_free"] < 64 << 20


@glibc
def test_users_malloc_variables_win() -> None:
    user = _probe({"TOPMOS_ALLOCATOR": "tuned", "MALLOC_TRIM_THRESHOLD_": "131072"})
    assert user["ok"] is False
    assert user["mmapped_held"] >= 64 << 20
