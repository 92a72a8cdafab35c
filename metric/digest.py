"""The sha256 of a file, read in chunks: checkpoints (metric.checkpoint) and dataset shards (sim.dataset)
record and verify it. A module of its own in the core every part stands on, so that sim gets the one
definition without metric.checkpoint's torch, and metric still imports no other part."""

from __future__ import annotations

import hashlib
from pathlib import Path


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of the file at `path`, read `chunk` bytes at a time (never whole into memory)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()
