"""The README runs as written: its two commands are the ones CI runs, and the commands of its
code blocks (the pipeline step by step, your own data; the synthetic world's example in
docs/simulator.md) run in order,
shrunken only by documented options (fewer scans, one epoch, a few evaluated scans) so that the
walkthrough takes about a minute or two on 2 cores (marked slow; .ci/run runs it)."""

from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

from topmos.cli import app

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
SIMULATOR = (ROOT / "docs" / "simulator.md").read_text()
DEMO = 'pip install torch==2.13.0 -e ".[cpu,nuscenes]" && topmos demo --out topmos-demo'
TESTS = 'pip install torch==2.13.0 -e ".[cpu,dev]" && python -m pytest -q'

#: documented options appended per command (each must parse, so each exists) to shrink the run
SHRINK = {
    "pretrain": ["--set", "train.epochs=1", "--set", "data.max_samples=2"],
    "finetune": ["--set", "train.epochs=1", "--set", "data.max_samples=4", "--set",
                 "fewshot.val_max_scans=2", "--set", "fewshot.test_max_scans=2"],
    "evaluate": ["--max-scans", "2"],
    "simulate": ["--keyframes-only"],  # the readers use keyframes only; sweeps cost time
}  # fmt: skip
#: fewer scans where the README simulates (the smallest that keeps one full training window)
SCANS = {"20": "15", "100": "24"}  # 15: show-overlap --scan 8 needs 8 + 6 future scans


def bash_blocks(after_heading: str, text: str = README) -> list[str]:
    """The lines of the first ```bash block after the heading ``after_heading`` of ``text``."""
    part = text.split(after_heading, 1)[1]
    block = re.search(r"```bash\n(.*?)```", part, re.S)
    assert block is not None, f"no bash block after {after_heading!r}"
    return [ln for ln in block.group(1).splitlines() if ln.strip()]


def topmos_args(line: str) -> list[str] | None:
    """A README line as the arguments of its `topmos` command (None: not a topmos command),
    comment dropped, shrunken by :data:`SHRINK` / :data:`SCANS`."""
    words = shlex.split(line, comments=True)
    if not words or words[0] != "topmos":
        return None
    args = words[1:]
    if args[0] == "simulate" and "--scans" in args:
        i = args.index("--scans") + 1
        args[i] = SCANS.get(args[i], args[i])
    if args[0] == "evaluate" and "--write-predictions" in args:
        return args  # `view` reads every prediction of the test scene afterwards
    return [*args, *SHRINK.get(args[0], [])]


def test_the_two_commands_are_the_ones_of_the_guide_and_ci():
    blocks = re.findall(r"```bash\n(.*?)```", README.split("## The two commands", 1)[1], re.S)
    assert blocks[0].strip() == DEMO and blocks[1].strip() == TESTS
    assert TESTS in (ROOT / ".ci" / "run").read_text()


def _run(args: list[str]) -> str:
    res = CliRunner().invoke(app, args, terminal_width=100)
    assert res.exit_code == 0, f"topmos {shlex.join(args)}\n{res.output}"
    return res.output


@pytest.mark.slow
def test_readme_walkthrough_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    ran = []
    for line in bash_blocks("## The pipeline, step by step"):
        args = topmos_args(line)
        assert args is not None, f"not a topmos command: {line}"
        if args[0] == "view" and importlib.util.find_spec("rerun") is None:
            continue  # the optional `viewer` extra
        if args[0] == "reproduce":
            continue  # every experiment at --scale smoke: tests/reproduce/test_smoke.py runs it
        out = _run(args)
        ran.append(args[0])
        if args[0] == "finetune":
            assert "next: topmos evaluate" in out
    assert ran.count("finetune") == 2 and ran.count("evaluate") == 2
    assert len(list((tmp_path / "pred").rglob("*.npy"))) == 12  # predict --out, 12 scans
    assert not list((tmp_path / "my_scans").rglob("predictions"))  # the input is left alone
    assert len(list((tmp_path / "eval" / "pictures").glob("*.png"))) >= 1
    # the synthetic world's own example
    (line,) = bash_blocks("# The synthetic world", SIMULATOR)
    _run(topmos_args(line.replace("--scans 20", "--scans 3")))  # type: ignore[arg-type]
    assert (tmp_path / "out" / "sim.png").is_file()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("kiss_icp") is None, reason="extra `odometry`")
def test_readme_own_data_commands_run(tmp_path, monkeypatch):
    """`simulate --format custom --no-poses` then `topmos poses` as in 'Your own data'."""
    monkeypatch.chdir(tmp_path)
    text = README.split("## Your own data", 1)[1].split("## The pipeline", 1)[0]
    sim = re.search(r"`(topmos simulate [^`]*--format custom[^`]*)`", text, re.S)
    assert sim is not None
    _run(topmos_args(" ".join(sim.group(1).split())))  # type: ignore[arg-type]
    poses = next(ln for ln in bash_blocks("## Your own data") if "topmos poses" in ln)
    out = _run(topmos_args(poses))  # type: ignore[arg-type]
    # one poses.txt per sequence folder (simulate writes my_scans/<sequence>/)
    assert list((tmp_path / "my_scans").rglob("poses.txt")) and "poses.txt" in out
