"""``benchmarks/gpu_smoke.py`` without a GPU: a clear exit, its plumbing, and a tiny CPU dry run.

(What it checks on CUDA runs as ``tests/gpu`` under ``python -m pytest -m gpu``.)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "gpu_smoke.py"
sys.path.insert(0, str(SCRIPT.parent))
import gpu_smoke  # noqa: E402


def _run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="", OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_without_cuda_it_says_so_and_exits_2():
    proc = _run()
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "no CUDA device" in proc.stderr and "nothing was checked" in proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr


def test_lists_the_checks_the_issue_asks_for():
    proc = _run("--list")
    assert proc.returncode == 0
    names = proc.stdout.split()
    for want in ("env", "layers", "encoder-train", "encoder-eval", "encoder-cpu", "finetune"):
        assert want in names
    assert {f"pretrain-{m}" for m in ("top", "also", "occ4d", "uno")} <= set(names)
    assert {"evaluate", "memory", "ddp-top", "ddp-also"} <= set(names)
    bad = _run("--only", "nope")
    assert bad.returncode == 2 and "unknown check" in bad.stderr


def test_cpu_dry_run_of_two_checks_prints_one_line_each_and_a_summary(tmp_path):
    out = tmp_path / "r.json"
    proc = _run(
        "--cpu-dry-run", "--only", "env", "layers", "--workdir", str(tmp_path), "--json", str(out)
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln[:4] in ("PASS", "FAIL", "SKIP")]
    assert [ln.split()[1] for ln in lines] == ["env", "layers"]
    assert all(ln.startswith("PASS") for ln in lines), lines
    assert "summary: 2 passed, 0 failed, 0 skipped" in proc.stdout
    assert '"status": "PASS"' in out.read_text()


def test_one_failure_does_not_hide_the_others(tmp_path):
    ctx = gpu_smoke.Context(
        gpu_smoke.parse_args([]), tmp_path, torch.device("cpu"), quick=True, dry=True
    )

    def boom(ctx):
        raise ZeroDivisionError("division by zero")

    def skip(ctx):
        raise gpu_smoke.Skip("not here")

    r = gpu_smoke.run_check(ctx, "boom", boom)
    assert r.status == "FAIL" and "ZeroDivisionError" in r.detail and "boom.log" in r.detail
    assert "Traceback" in (tmp_path / "logs" / "boom.log").read_text()
    assert gpu_smoke.run_check(ctx, "skip", skip).status == "SKIP"
    assert gpu_smoke.run_check(ctx, "ok", lambda ctx: ("fine", {})).status == "PASS"
    calls = []

    def build():
        calls.append(1)
        raise OSError("disk full")

    for _ in range(2):
        with pytest.raises(RuntimeError, match="setup 'data' failed: OSError: disk full"):
            ctx.shared("data", build)
    assert calls == [1]  # a failed setup is not retried by every later check


def test_the_cpu_suite_hides_cuda():
    """tests/conftest.py: without ``-m gpu`` no test sees a GPU, even on a GPU machine."""
    assert os.environ.get("CUDA_VISIBLE_DEVICES") == ""
    assert not torch.cuda.is_available()
