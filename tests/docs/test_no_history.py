"""The user's pages hold no process history: no issue numbers ("issue 15", "#26", "before
issue ..."), no development-session or branch stories, in README.md, every page under docs/ and
every command's --help. What changed when belongs in CHANGELOG.md (not scanned). A reference to
another project's tracker is written ``project#N`` (e.g. ``spconv#563``), which stays allowed."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from topmos.cli import app

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

HISTORY = [
    re.compile(r"\bissues?\s*#?\s*\d+", re.I),  # issue 15, issues 11 and 13, issue #26
    re.compile(r"\b(?:before|after|since)[ -](?:the[ -])?issue\b", re.I),  # before-issue step
    re.compile(r"(?<![\w/.-])#\d+\b"),  # a bare tracker number; `spconv#563` names a project
    re.compile(r"\b(?:this|same|one|next|its|helper|within the|the session's) sessions?\b", re.I),
    re.compile(r"\bthis branch\b", re.I),
    re.compile(r"\b(?:the|this|that) issue's\b", re.I),  # "6 % above the targets"
]


def history(text: str) -> list[str]:
    """The history mentions in ``text`` (each match with a little context)."""
    found = []
    for pattern in HISTORY:
        for m in pattern.finditer(text):
            a, b = max(0, m.start() - 30), min(len(text), m.end() + 30)
            found.append(" ".join(text[a:b].split()))
    return found


def _help_texts() -> dict[str, str]:
    """``topmos [GROUP] COMMAND --help`` for every command and group, as a user sees it."""
    paths: list[list[str]] = []

    def walk(cmd: Any, path: list[str]) -> None:
        paths.append(path)
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    out = {}
    for path in paths:
        res = CliRunner().invoke(app, [*path, "--help"], terminal_width=100)
        assert res.exit_code == 0, res.output
        # rich's panel borders out, lines joined: a phrase wrapped over two lines still matches
        out[" ".join(["topmos", *path])] = " ".join(
            re.sub("[\u2500-\u257f]", " ", res.output).split()
        )
    return out


def test_the_check_finds_history_and_spares_other_projects():
    for text in [
        "as of issue 15",
        "before issue 15 the engine",
        "Issue 11's ego box",
        "issues 11, 13",
        "fixed in #26.",
        "(#3)",
        "the step before-issue",
        "since the issue was fixed",
        "measured in this session",
        "same machine, same session",
        "after this branch",
        "above the issue's targets",
    ]:
        assert history(text), text
    for text in [
        "spconv#563",
        "traveller59/spconv#450",
        "a known issue of spconv",
        "the rerun recording",
        "colour #ff0000",
        "topmos 0.3.0 (`fa9260f`)",
        "a long run must stop",
    ]:
        assert not history(text), text


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pages_hold_no_process_history(page: Path):
    found = history(page.read_text())
    assert not found, f"{page.relative_to(ROOT)}: history belongs in CHANGELOG.md:\n" + "\n".join(
        found
    )


def test_help_texts_hold_no_process_history():
    texts = _help_texts()
    assert {"topmos", "topmos pretrain", "topmos labels nuscenes", "topmos reproduce"} <= set(texts)
    assert "Usage: topmos labels nuscenes [OPTIONS] {dataroot}" in texts["topmos labels nuscenes"]
    bad = [f"{cmd} --help: {m}" for cmd, text in texts.items() for m in history(text)]
    assert not bad, "\n".join(bad)
