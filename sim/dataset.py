"""The random-interaction dataset on disk: compressed `.npz` shards plus a JSON manifest.

Layout of a dataset folder (readable with numpy alone, see docs/data.md)::

    dataset.json          manifest: env, sampling parameters, counts, seed, per-shard sha256
    shard-00000.npz       images uint8 [E,T+1,S,S,3], actions float32 [E,T,A],
    shard-00001.npz       states float32 [E,T+1,D], true_pos float32 [E,T+1,K,2|3] (optional), extras [E,...]

Writes go to a staging folder beside `out` and are swapped in only when complete, so a crash or a
refused `--out` never loses a dataset that was already there.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np

from metric.digest import sha256_file

FORMAT_VERSION = 1
MANIFEST = "dataset.json"
REQUIRED_ARRAYS = {"images": "uint8", "actions": "float32", "states": "float32"}
# Evaluation needs true positions; training does not, so a dataset without them (a gym env without
# --true-pos, imported episodes without true_pos files) is still a dataset.
OPTIONAL_ARRAYS = {"true_pos": "float32"}
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 16, 128  # frame sides (pixels) the envs render and datasets hold


class DatasetError(Exception):
    """A dataset folder that is missing, corrupt or inconsistent; the message names the file."""


@dataclass(frozen=True)
class ShardInfo:
    file: str
    episodes: int
    sha256: str


def _check_arrays(arrays: Mapping[str, np.ndarray]) -> int:
    missing = sorted(set(REQUIRED_ARRAYS) - set(arrays))
    if missing:
        raise ValueError(f"shard arrays lack {missing}")
    for name, dtype in {**REQUIRED_ARRAYS, **OPTIONAL_ARRAYS}.items():
        if name in arrays and arrays[name].dtype != np.dtype(dtype):
            raise ValueError(f"shard array {name!r} must be {dtype}, got {arrays[name].dtype}")
    counts = {name: int(a.shape[0]) for name, a in arrays.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"shard arrays disagree on the episode count: {counts}")
    return next(iter(counts.values()))


def write_shard(directory: Path, index: int, arrays: Mapping[str, np.ndarray]) -> ShardInfo:
    """Write one shard of whole episodes; safe to call from worker processes."""
    episodes = _check_arrays(arrays)
    name = f"shard-{index:05d}.npz"
    path = Path(directory) / name
    # Written by hand rather than with np.savez_compressed so every member has a fixed timestamp:
    # equal arrays then give equal bytes, and a dataset's sha256 is reproducible from its seed.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for key in sorted(arrays):
            member = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            member.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(member, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.ascontiguousarray(arrays[key]), allow_pickle=False)
    return ShardInfo(file=name, episodes=episodes, sha256=sha256_file(path))


def check_size_flag(size: int) -> None:
    """`--size` of `dpn collect` and `dpn import`: a ValueError naming the flag and the range."""
    if not MIN_IMAGE_SIZE <= size <= MAX_IMAGE_SIZE:
        raise ValueError(f"--size must be in [{MIN_IMAGE_SIZE}, {MAX_IMAGE_SIZE}], got {size}")


def check_overwrite(out: Path, overwrite: bool) -> None:
    """`--overwrite` replaces a dataset; refusing other folders keeps a typo such as `--out .` harmless."""
    if overwrite and out.is_dir() and any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise DatasetError(f"{out}: not a dataset folder (no {MANIFEST}), refusing to overwrite it")


class DatasetWriter:
    """Stage shards next to `out`, then move the finished dataset into place in one step."""

    def __init__(self, out: Path, overwrite: bool = False) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise DatasetError(f"{self.out}: exists and is not a folder")
        if self.out.is_dir() and any(self.out.iterdir()) and not overwrite:
            raise DatasetError(f"{self.out}: folder is not empty (pass --overwrite to replace it)")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.staging = self.out.parent / f".{self.out.name}.staging-{os.getpid()}"
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir()
        self._shards: list[ShardInfo] = []
        self._committed = False

    def add(self, info: ShardInfo) -> None:
        self._shards.append(info)

    def commit(self, meta: Mapping[str, Any]) -> Path:
        """Write the manifest and swap the staged dataset into `out`; returns `out`."""
        shards = sorted(self._shards, key=lambda s: s.file)
        if not shards:
            raise DatasetError(f"{self.out}: no shards were written")
        with np.load(self.staging / shards[0].file) as first:
            arrays = {
                k: {"dtype": str(first[k].dtype), "shape": list(first[k].shape[1:])} for k in first.files
            }
        manifest = {
            "format_version": FORMAT_VERSION,
            **dict(meta),
            "episodes": sum(s.episodes for s in shards),
            "arrays": arrays,
            "shards": [asdict(s) for s in shards],
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        (self.staging / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        old = self.out.parent / f".{self.out.name}.old-{os.getpid()}"
        if self.out.exists():
            self.out.rename(old)
        self.staging.rename(self.out)
        shutil.rmtree(old, ignore_errors=True)
        self._committed = True
        return self.out

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._committed:
            shutil.rmtree(self.staging, ignore_errors=True)


class Segment(NamedTuple):
    """A batch of length-H windows `(o_t, a_t..a_{t+H-1}, o_{t+H})` as the paper samples them."""

    obs_start: np.ndarray  # uint8 [B,S,S,3]
    actions: np.ndarray  # float32 [B,H,A]
    obs_end: np.ndarray  # uint8 [B,S,S,3]
    state_start: np.ndarray  # float32 [B,D]
    state_end: np.ndarray  # float32 [B,D]
    true_start: np.ndarray  # float32 [B,K,2|3]; K = 0 in a dataset without true_pos
    true_end: np.ndarray  # float32 [B,K,2|3]


class Dataset:
    """A verified dataset folder. `open` checks the manifest and every shard before anything is read."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = path
        self.manifest = manifest

    @classmethod
    def open(cls, path: str | Path, verify: bool = True) -> Dataset:
        path = Path(path)
        manifest_path = path / MANIFEST
        if not manifest_path.is_file():
            raise DatasetError(f"{manifest_path}: no dataset manifest (is {path} a dataset folder?)")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{manifest_path}: not valid JSON ({exc})") from exc
        for key in ("format_version", "episodes", "length", "image_size", "shards", "arrays"):
            if key not in manifest:
                raise DatasetError(f"{manifest_path}: missing field {key!r}")
        if manifest["format_version"] != FORMAT_VERSION:
            raise DatasetError(
                f"{manifest_path}: format_version {manifest['format_version']} is not {FORMAT_VERSION}"
            )
        total = sum(int(s["episodes"]) for s in manifest["shards"])
        if total != manifest["episodes"]:
            raise DatasetError(
                f"{manifest_path}: 'episodes' is {manifest['episodes']} but the shards hold {total}"
            )
        if verify:
            for shard in manifest["shards"]:
                shard_path = path / shard["file"]
                if not shard_path.is_file():
                    raise DatasetError(f"{shard_path}: shard listed in the manifest is missing")
                if sha256_file(shard_path) != shard["sha256"]:
                    raise DatasetError(f"{shard_path}: sha256 does not match the manifest (corrupt shard)")
        return cls(path, manifest)

    @property
    def fingerprint(self) -> str:
        """sha256 of the manifest: names this exact dataset in model manifests."""
        return sha256_file(self.path / MANIFEST)

    def _iter_shards(self) -> Iterator[tuple[Path, dict[str, np.ndarray]]]:
        for shard in self.manifest["shards"]:
            shard_path = self.path / shard["file"]
            try:
                with np.load(shard_path) as npz:
                    yield shard_path, {k: npz[k] for k in npz.files}
            except (OSError, ValueError, EOFError) as exc:
                raise DatasetError(f"{shard_path}: unreadable shard ({exc})") from exc

    def load(self) -> dict[str, np.ndarray]:
        """All episodes in memory, concatenated over shards, checked against the manifest."""
        parts: dict[str, list[np.ndarray]] = {}
        length, size = int(self.manifest["length"]), int(self.manifest["image_size"])
        for shard_path, arrays in self._iter_shards():
            missing = sorted(set(self.manifest["arrays"]) - set(arrays))
            if missing:
                raise DatasetError(f"{shard_path}: arrays {missing} are missing")
            images = arrays["images"]
            if images.shape[1:] != (length + 1, size, size, 3):
                raise DatasetError(
                    f"{shard_path}: images have shape {images.shape[1:]}, manifest says "
                    f"{(length + 1, size, size, 3)}"
                )
            for name, spec in self.manifest["arrays"].items():
                if list(arrays[name].shape[1:]) != spec["shape"] or str(arrays[name].dtype) != spec["dtype"]:
                    raise DatasetError(f"{shard_path}: array {name!r} does not match the manifest")
                parts.setdefault(name, []).append(arrays[name])
        return {name: np.concatenate(chunks) for name, chunks in parts.items()}

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Episode indices (train, validation), split by whole episodes."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        n = int(self.manifest["episodes"])
        order = np.random.default_rng(seed).permutation(n)
        n_val = max(1, round(n * val_fraction))
        if n_val >= n:
            raise DatasetError(f"{self.path}: {n} episodes are too few to split off a validation set")
        return np.sort(order[n_val:]), np.sort(order[:n_val])


class SegmentSampler:
    """Random length-`horizon` windows of the given episodes."""

    def __init__(self, episodes: Mapping[str, np.ndarray], indices: np.ndarray, horizon: int) -> None:
        length = episodes["actions"].shape[1]
        if not 1 <= horizon <= length:
            raise ValueError(f"horizon must be in [1, {length}] (episode length), got {horizon}")
        if len(indices) == 0:
            raise ValueError("no episodes to sample from")
        self.episodes = episodes
        self.indices = np.asarray(indices)
        self.horizon = horizon
        self.length = length

    def sample(self, batch: int, rng: np.random.Generator) -> Segment:
        ep = self.indices[rng.integers(len(self.indices), size=batch)]
        t = rng.integers(self.length - self.horizon + 1, size=batch)
        return self.at(ep, t)

    def at(self, ep: np.ndarray, t: np.ndarray) -> Segment:
        """The windows starting at step `t` of episodes `ep` (dataset indices)."""
        e, h = self.episodes, self.horizon
        steps = t[:, None] + np.arange(h)[None, :]
        true_pos = e["true_pos"] if "true_pos" in e else np.zeros((*e["states"].shape[:2], 0, 2), np.float32)
        return Segment(
            obs_start=e["images"][ep, t],
            actions=e["actions"][ep[:, None], steps],
            obs_end=e["images"][ep, t + h],
            state_start=e["states"][ep, t],
            state_end=e["states"][ep, t + h],
            true_start=true_pos[ep, t],
            true_end=true_pos[ep, t + h],
        )
