"""Every relative link in README.md and docs/ points to a file that exists (docs/check_links.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _checker():  # docs/ is not a package: load the script by path
    spec = importlib.util.spec_from_file_location("check_links", ROOT / "docs" / "check_links.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_relative_link_resolves() -> None:
    assert _checker().broken_links(ROOT) == []


def test_a_broken_link_is_reported(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("[ok](docs/page.md) [gone](docs/missing.md#x)\n")
    (tmp_path / "docs" / "page.md").write_text("```\n[not a link](nowhere.md)\n```\n[home](../README.md)\n")
    assert _checker().broken_links(tmp_path) == ["README.md: docs/missing.md#x"]
