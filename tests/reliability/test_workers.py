"""Issue 10, item 5: `preprocess --workers N` killed with -9 leaves no worker behind, and a
rerun completes the cache."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers.pretrain_data import tiny_sequence
from topmos.config import build
from topmos.data.overlap.cache import OverlapCache
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.pipelines.preprocess import DatasetSelection, run_preprocess

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc (Linux)")

CLI = [sys.executable, "-c", "from topmos.cli import main; main()"]
#: heavy enough per keyframe (12 adjacent scans, every free sample) that the run can be caught
ARGS = ["--all-keyframes", "--n-past", "6", "--n-future", "6", "--k-free", "all", "--crop", "none"]


def children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting to be reaped counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def wait_gone(pids: list[int], timeout: float = 15.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def test_kill_9_of_preprocess_leaves_no_worker_and_a_rerun_completes(tmp_path):
    data, cache = tmp_path / "data", tmp_path / "cache"
    seq = tiny_sequence()
    for i in range(3):
        write_kitti_sequence(seq, data, i)  # 3 sequences x 10 keyframes
    proc = subprocess.Popen(
        [*CLI, "preprocess", str(data), "--out", str(cache), "--workers", "2", "--quiet", *ARGS],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # until both workers run and one entry is written
            workers = children(proc.pid)
            written = list((cache / "entries").rglob("*.top")) if cache.is_dir() else []
            if len(workers) >= 2 and written:
                break
            assert proc.poll() is None, f"preprocess ended first: {proc.stderr.read().decode()}"
            time.sleep(0.01)
        else:
            pytest.fail("the workers never started")
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # our own child, by pid
        proc.wait()
    assert len(workers) >= 2
    survivors = wait_gone(workers)
    for pid in survivors:  # never leave them running, even when the test fails
        os.kill(pid, signal.SIGKILL)
    assert survivors == [], "workers survived their parent"
    have = len(OverlapCache(cache).keyframes())
    assert 0 < have < 30
    # a rerun completes the cache (the killed workers' temporary files are swept)
    cfg = build(
        "preprocess",
        "paper",
        overrides=[("window.full_window", False), ("window.n_past", 6), ("window.n_future", 6),
                   ("k_free", None), ("window.crop", None)],
    )  # fmt: skip
    res = run_preprocess(DatasetSelection(data), cache, cfg, progress=False)
    assert res.report.computed == 30 - have and res.report.skipped == have
    assert OverlapCache(cache).verify() == [] and len(OverlapCache(cache).keyframes()) == 30
    assert not list(cache.rglob(".*.tmp*"))


def test_watchdog_ends_an_orphan_without_prctl(tmp_path):
    """The fallback where no parent-death signal exists: the parent-pid watchdog alone."""
    child = (
        "import time; from topmos.data.overlap.workers import die_with_parent; "
        "die_with_parent(use_prctl=False); print('ready', flush=True); time.sleep(60)"
    )
    parent = (
        "import subprocess, sys\n"
        f"p = subprocess.Popen([sys.executable, '-c', {child!r}], stdout=subprocess.PIPE)\n"
        "assert p.stdout.readline().strip() == b'ready'\n"
        "print(p.pid, flush=True)\n"
    )  # the parent exits right after: its child is an orphan
    out = subprocess.run(
        [sys.executable, "-c", parent], capture_output=True, text=True, timeout=60, check=True
    )
    orphan = int(out.stdout.split()[-1])
    survivors = wait_gone([orphan], timeout=10)
    for pid in survivors:
        os.kill(pid, signal.SIGKILL)
    assert survivors == []
