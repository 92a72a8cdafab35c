"""Held-out frames of the dataset folder given as `--inspect-data`, for GET /v1/frames.

The folder is read with numpy alone (docs/data.md: dataset.json plus npz shards), not with sim or
trainer code, which the service never imports. "Held-out" is a model version's own validation
split: its manifest's training_config names val_fraction and split_seed, and the episodes are drawn
exactly as sim.dataset.Dataset.split draws them (tests/ui/test_api_routes.py holds the two equal).
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from metric.checkpoint import Manifest
from metric.digest import sha256_file
from service.errors import ServiceError

MANIFEST = "dataset.json"
# A console needs a few hundred frames to pick from, not a whole dataset in memory.
MAX_FRAMES = 2048
DEFAULT_VAL_FRACTION, DEFAULT_SPLIT_SEED = 0.1, 0


@dataclass(frozen=True)
class Split:
    val_fraction: float
    split_seed: int
    from_manifest: bool  # False: the manifest does not say, the trainer's defaults were used


@dataclass(frozen=True)
class HeldOut:
    """The held-out frames of one split, episode-major: frame i is (episodes[i // T1], i % T1)."""

    split: Split
    episodes: list[int]  # the held-out episodes whose frames are here (at most MAX_FRAMES frames)
    held_out_episodes: int  # how many the split holds out in all
    frames_per_episode: int
    images: np.ndarray  # uint8 [N, S, S, 3]


def split_of(manifest: Manifest) -> Split:
    config = manifest.training_config
    fraction, seed = config.get("val_fraction"), config.get("split_seed")
    if isinstance(fraction, int | float) and isinstance(seed, int) and 0 < fraction < 1:
        return Split(float(fraction), int(seed), True)
    return Split(DEFAULT_VAL_FRACTION, DEFAULT_SPLIT_SEED, False)


def held_out_episodes(episodes: int, split: Split) -> np.ndarray:
    """sim.dataset.Dataset.split's validation episodes, sorted."""
    order = np.random.default_rng(split.split_seed).permutation(episodes)
    n_val = max(1, round(episodes * split.val_fraction))
    if n_val >= episodes:
        raise ValueError(f"{episodes} episodes are too few to split off a validation set")
    return np.sort(order[:n_val])


class FrameSource:
    """The dataset folder, read on first use and cached per split (the folder is taken as fixed)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._meta: dict[str, Any] | None = None
        self.fingerprint = ""
        self._held_out: dict[Split, HeldOut] = {}

    def _fail(self, reason: str) -> ServiceError:
        # The server's configuration, not the request, is at fault; 409 says so without the retry
        # that a 503 invites.
        return ServiceError(409, f"--inspect-data {self.path}: {reason}")

    def meta(self) -> dict[str, Any]:
        with self._lock:
            if self._meta is None:
                file = self.path / MANIFEST
                try:
                    meta = json.loads(file.read_text())
                    shards = [str(s["file"]) for s in meta["shards"]]
                    counts = [int(s["episodes"]) for s in meta["shards"]]
                    int(meta["image_size"]), int(meta["length"])
                except (OSError, ValueError, KeyError, TypeError) as exc:
                    raise self._fail(f"not a readable dataset folder ({type(exc).__name__}: {exc})") from exc
                if any("/" in s or s.startswith(".") for s in shards) or sum(counts) < 2:
                    raise self._fail(f"{MANIFEST} lists odd shard names or fewer than 2 episodes")
                self.fingerprint = sha256_file(file)  # what model manifests name as dataset_fingerprint
                self._meta = meta
            return self._meta

    def held_out(self, split: Split) -> HeldOut:
        """The split's held-out frames (reading the shards that hold them: slow, run off the loop)."""
        meta = self.meta()
        with self._lock:
            cached = self._held_out.get(split)
            if cached is not None:
                return cached
            episodes = int(sum(int(s["episodes"]) for s in meta["shards"]))
            try:
                chosen = held_out_episodes(episodes, split)
            except ValueError as exc:
                raise self._fail(str(exc)) from exc
            per_episode = int(meta["length"]) + 1
            chosen = chosen[: max(1, MAX_FRAMES // per_episode)]
            held = HeldOut(
                split, [int(e) for e in chosen], int(episodes), per_episode, self._read(meta, chosen)
            )
            self._held_out[split] = held
            return held

    def _read(self, meta: dict[str, Any], chosen: np.ndarray) -> np.ndarray:
        parts, first = [], 0
        wanted = set(int(e) for e in chosen)
        for shard in meta["shards"]:
            count = int(shard["episodes"])
            local = [e - first for e in sorted(wanted) if first <= e < first + count]
            first += count
            if not local:
                continue
            try:
                with np.load(self.path / str(shard["file"]), allow_pickle=False) as npz:
                    images = npz["images"]
            except (OSError, ValueError, KeyError) as exc:
                raise self._fail(f"shard {shard['file']} unreadable ({exc})") from exc
            size = int(meta["image_size"])
            if images.dtype != np.uint8 or images.shape[1:] != (int(meta["length"]) + 1, size, size, 3):
                raise self._fail(f"shard {shard['file']} images are {images.dtype} {list(images.shape)}")
            parts.append(images[local])
        frames = np.concatenate(parts)
        return frames.reshape(-1, *frames.shape[2:])
