"""Check that every relative link in README.md and docs/**/*.md points to an existing file or folder.

    .venv/bin/python docs/check_links.py

Anchors (`page.md#section`) are not checked, only the path before them; links inside fenced code
blocks are commands, not links, and are skipped. Exits 1 and prints each broken link otherwise.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"```.*?```", re.S)


def broken_links(root: Path) -> list[str]:
    """`file: target` for every relative Markdown link under `root` whose path does not exist."""
    files = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    bad = []
    for file in files:
        for match in LINK.finditer(FENCE.sub("", file.read_text())):
            target = match.group(1)
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor on the same page
            if not (file.parent / target.split("#", 1)[0]).exists():
                bad.append(f"{file.relative_to(root)}: {target}")
    return bad


def main() -> int:
    root = Path(__file__).resolve().parent.parent
    bad = broken_links(root)
    for line in bad:
        print(line)
    print(f"{len(bad)} broken links")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
