"""Every picture the README and docs/ show exists in the repository as a small PNG."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")
PNG = b"\x89PNG\r\n\x1a\n"


def test_shown_pictures_exist_and_are_small_pngs():
    shown = [(page, m) for page in PAGES for m in IMAGE.findall(page.read_text())]
    assert any(page.name == "README.md" for page, _ in shown)  # the README shows one
    for page, target in shown:
        assert not target.startswith(("http:", "https:")), f"{page.name}: {target} is not ours"
        path = (page.parent / target).resolve()
        assert path.is_file(), f"{page.relative_to(ROOT)}: {target} does not exist"
        assert path.read_bytes()[:8] == PNG, f"{target} is not a PNG"
        assert path.stat().st_size < 400_000, f"{target}: keep pictures small"
