"""Every relative link in README.md and docs/ points to a file that exists (docs/check_links.py)."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from tests.utils.scripts import ROOT, load_script


def _checker() -> ModuleType:  # docs/ is not a package: load the script by path
    return load_script("docs/check_links.py")


def test_every_relative_link_resolves() -> None:
    assert _checker().broken_links(ROOT) == []


def test_a_broken_link_is_reported(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("[ok](docs/page.md) [gone](docs/missing.md#x)\n")
    (tmp_path / "docs" / "page.md").write_text("```\n[not a link](nowhere.md)\n```\n[home](../README.md)\n")
    assert _checker().broken_links(tmp_path) == ["README.md: docs/missing.md#x"]
