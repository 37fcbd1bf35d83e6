"""Worker processes that die with their parent (``topmos preprocess --workers N``).

A process pool's workers wait on a queue their parent feeds; when the parent is killed with
``SIGKILL`` nothing tells them, and they wait (or keep computing) forever. :func:`die_with_parent`,
run first in every worker, makes a worker end when its parent does, twice over:

1. Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` through ``ctypes``: the kernel kills the worker
   the moment its parent exits, however it exits. (The parent may already have died between the
   fork and this call: the parent pid is checked right after.)
2. Everywhere (and if ``prctl`` is unavailable): a daemon thread that checks every
   ``interval`` seconds whether the parent pid changed (a re-parented orphan) and then ends the
   process with ``os._exit``.

Entries are written atomically, so a worker killed mid-entry leaves at most a hidden temporary
file, which the next run removes; a rerun then completes the cache.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
ORPHAN_EXIT_CODE = 70


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask the Linux kernel to send ``sig`` to this process when its parent exits; True if set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def watch_parent(parent: int, interval: float = 0.5) -> threading.Thread:
    """Start a daemon thread that ends this process once its parent is no longer ``parent``."""

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(ORPHAN_EXIT_CODE)
            time.sleep(interval)

    thread = threading.Thread(target=watch, name="topmos-parent-watchdog", daemon=True)
    thread.start()
    return thread


def die_with_parent(parent: int | None = None, use_prctl: bool = True) -> None:
    """Make this (worker) process end when its parent ends (module docstring).

    parent: the expected parent pid (default: the current one). use_prctl: False skips the
    kernel signal and relies on the watchdog thread alone (tests of the fallback).
    """
    parent = os.getppid() if parent is None else parent
    if use_prctl:
        set_parent_death_signal()
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(ORPHAN_EXIT_CODE)
    watch_parent(parent)
