"""`topmos --version` prints the installed package's version; CHANGELOG.md and CITATION.cff name
the version of pyproject.toml (the release it describes), in Keep a Changelog's layout."""

from __future__ import annotations

import re
import tomllib
from importlib.metadata import version
from pathlib import Path

import yaml
from typer.testing import CliRunner

from topmos.cli import app

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def test_version_option_prints_the_package_version():
    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0, res.output
    assert res.output == f"topmos {version('topmos')}\n"
    assert re.fullmatch(r"topmos \d+\.\d+\.\d+\S*\n", res.output)
    # eager: it answers before any command is parsed, and a command still runs without it
    assert CliRunner().invoke(app, ["--version", "simulate"]).output == res.output


def test_changelog_releases_and_the_package_version():
    text = (ROOT / "CHANGELOG.md").read_text()
    assert text.startswith("# Changelog\n") and "## [Unreleased]" in text
    releases = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", text, re.M)
    assert releases, "no '## [X.Y.Z] - YYYY-MM-DD' release heading"
    assert releases[0][0] == PYPROJECT  # the newest release is the version pyproject declares
    numbers = [tuple(map(int, v.split("."))) for v, _ in releases]
    assert numbers == sorted(numbers, reverse=True)  # newest first
    dates = [d for _, d in releases]
    assert dates == sorted(dates, reverse=True)
    sections = set(re.findall(r"^### (\w+)$", text, re.M))
    assert sections <= {"Added", "Changed", "Deprecated", "Removed", "Fixed", "Security"}


def test_citation_file_names_this_version_and_the_paper():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["version"] == PYPROJECT
    assert cff["license"] == "MIT" and cff["authors"]
    paper = cff["preferred-citation"]
    assert "Temporal Overlapping Prediction" in paper["title"]
    assert paper["authors"] and paper["year"] == 2025
