"""`ModelState`: what the registry knows of one model name, and how changes to its folder update it."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from metric.checkpoint import files_signature, version_path
from service.served import ServedVersion

log = logging.getLogger("dpn.service")


@dataclass
class ModelState:
    """Versions of one model name: loaded (activation order; pinned loads at the end), active, refused, seen."""

    name: str
    loaded: dict[int, ServedVersion] = field(default_factory=dict)
    active: ServedVersion | None = None
    refused: dict[int, str] = field(default_factory=dict)
    seen: set[int] = field(default_factory=set)
    refused_files: dict[int, tuple[tuple[str, int, int], ...]] = field(default_factory=dict)
    """Each refused version's files (name, size, mtime) when refused: a change means look again."""

    def forget_changed(self, repo: Path, present: set[int]) -> None:
        """Forget versions whose folder is gone, so that a number saved again is a new version, and
        look again at refused versions whose files changed (a copy still being written when seen)."""
        for version in (self.seen | set(self.refused) | set(self.loaded)) - present:
            self.seen.discard(version)
            self.refused.pop(version, None)
            self.refused_files.pop(version, None)
            served = self.loaded.get(version)
            if served is not None and served is not self.active:  # the active one keeps answering
                del self.loaded[version]
                log.info("%s: version %d was removed from the repository; unloaded it", self.name, version)
        for version, files in list(self.refused_files.items()):
            if files_signature(version_path(repo, self.name, version)) != files:
                del self.refused[version], self.refused_files[version]
                self.seen.discard(version)
                log.info("%s: refused version %d changed on disk; checking it again", self.name, version)
