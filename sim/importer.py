"""`dpn import`: a folder of episodes recorded elsewhere (a real robot, another simulator) into a dataset.

    SRC/
      meta.json            optional: true_pos_names, dt, action_low, action_high, policy, description
      <episode>/           one folder per episode, taken in name order
        frames.mp4 | frames/*.png | frames.npz     T+1 frames, one image size for the whole folder
        actions.npy | actions.csv                  [T, A], finite
        states.npy | states.csv                    optional, [T+1, D]
        true_pos.npy                               optional, [T+1, K, 2 or 3], for dpn eval-metric

Everything is read and checked before anything is written, and the dataset is staged beside `--out`
and swapped in only when complete, so a bad folder leaves nothing half-written. Actions are stored
scaled to [-1, 1] like collected ones: by meta.json's action_low/action_high when given, else by each
dimension's range over the data; the scale is in the manifest. Frames are centre-cropped to a square
and resized to `--size` with Pillow.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from sim.dataset import DatasetError, DatasetWriter, check_overwrite, check_size_flag, write_shard
from sim.gym_env import RESIZE, scale_actions
from sim.recorded import Recorded, RecordingError, read_episode

META = "meta.json"
META_FIELDS = {"true_pos_names", "dt", "action_low", "action_high", "policy", "description"}


@dataclass(frozen=True)
class ImportConfig:
    """Turn a folder of recorded episodes (videos or PNG frames plus actions) into a dataset folder."""

    src: tyro.conf.Positional[Path]
    """folder of episode folders (layout: docs/data.md, "Episodes recorded elsewhere")"""
    out: Path | None = None
    """dataset folder to create; None: data/<name of src>"""
    size: int = 64
    """side of the square frames, in pixels (16..128)"""
    length: int | None = None
    """actions per dataset episode; None: every recorded episode must have the same length. Given, each
    recording is cut into consecutive windows of this many actions (a shorter tail is dropped)"""
    shard_episodes: int = 250
    """episodes per shard file"""
    action_repeat: int | None = None
    """env steps each recorded action was held for, recorded in the manifest (None: not known, read as 1)"""
    overwrite: bool = False
    """replace `out` if it already holds a dataset"""


def read_meta(src: Path) -> dict[str, Any]:
    path = src / META
    if not path.exists():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{path}: must be a JSON object")
    unknown = sorted(set(meta) - META_FIELDS)
    if unknown:
        raise RecordingError(f"{path}: unknown fields {unknown[:5]} (known: {sorted(META_FIELDS)})")
    return meta


def _same(episodes: list[Recorded], what: str, get: Any, describe: str) -> Any:
    """The value `get` gives every episode; RecordingError naming the first that differs."""
    first = get(episodes[0])
    for ep in episodes[1:]:
        if get(ep) != first:
            raise RecordingError(
                f"{src_file(ep, what)}: {describe} {get(ep)}, but {src_file(episodes[0], what)} has {first}; "
                f"one {describe} for the whole folder"
            )
    return first


def src_file(ep: Recorded, what: str) -> str:
    if what == "frames":
        return str(ep.frames_file)
    if what == "actions":
        return str(ep.actions_file)
    return str(ep.frames_file.parent / what)


def check_folder(episodes: list[Recorded], meta: dict[str, Any], length: int | None) -> dict[str, Any]:
    """Cross-episode checks; returns the sizes and the action scale the dataset will have."""
    image_hw = _same(episodes, "frames", lambda e: e.image_hw, "image size (HxW)")
    action_dim = _same(episodes, "actions", lambda e: e.actions.shape[1], "action size")
    for optional, fname in (("states", "states"), ("true_pos", "true_pos.npy")):
        has = [getattr(e, optional) is not None for e in episodes]
        if any(has) and not all(has):
            missing = episodes[has.index(False)]
            raise RecordingError(
                f"{missing.frames_file.parent}: no {fname}, while other episodes have one: all or none"
            )
    state_dim = 0
    if episodes[0].states is not None:
        state_dim = _same(episodes, "states", lambda e: e.states.shape[1], "state size")
    if episodes[0].true_pos is not None:
        _same(episodes, "true_pos.npy", lambda e: e.true_pos.shape[1:], "true_pos point shape")
        names = meta.get("true_pos_names") or [f"point{i}" for i in range(episodes[0].true_pos.shape[1])]
        if len(names) != episodes[0].true_pos.shape[1]:
            raise RecordingError(
                f"{META}: true_pos_names has {len(names)} names for {episodes[0].true_pos.shape[1]} points"
            )
    elif meta.get("true_pos_names"):
        raise RecordingError(f"{META}: true_pos_names given, but no episode has a true_pos.npy")
    if length is None:
        _same(episodes, "actions", lambda e: len(e.actions), "episode length (actions)")
    all_actions = np.concatenate([e.actions for e in episodes])
    low, high, source = _action_range(meta, all_actions, action_dim, episodes)
    return {
        "image_hw": image_hw,
        "action_dim": action_dim,
        "state_dim": state_dim,
        "low": low,
        "high": high,
        "scale_source": source,
    }


def _action_range(
    meta: dict[str, Any], actions: np.ndarray, action_dim: int, episodes: list[Recorded]
) -> tuple[np.ndarray, np.ndarray, str]:
    if ("action_low" in meta) != ("action_high" in meta):
        raise RecordingError(f"{META}: give both action_low and action_high, or neither")
    if "action_low" not in meta:
        return actions.min(axis=0), actions.max(axis=0), "each dimension's range over the recorded actions"
    try:
        low = np.asarray(meta["action_low"], dtype=np.float64).reshape(-1)
        high = np.asarray(meta["action_high"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise RecordingError(f"{META}: action_low and action_high must be lists of numbers") from None
    if low.shape != (action_dim,) or high.shape != (action_dim,) or not (low <= high).all():
        raise RecordingError(f"{META}: action_low/action_high must be {action_dim} numbers each, low <= high")
    for ep in episodes:
        outside = (ep.actions < low) | (ep.actions > high)
        if outside.any():
            row, col = (int(i[0]) for i in np.nonzero(outside))
            raise RecordingError(
                f"{ep.actions_file}: row {row} dimension {col} is {ep.actions[row, col]:g}, "
                f"outside meta.json's [{low[col]:g}, {high[col]:g}]"
            )
    return low, high, "meta.json's action_low and action_high"


def windows(ep: Recorded, length: int) -> list[dict[str, np.ndarray]]:
    """Consecutive windows of `length` actions (length + 1 frames) of one recording."""
    out = []
    for start in range(0, len(ep.actions) - length + 1, length):
        frames = slice(start, start + length + 1)
        window = {"frames": ep.frames[frames], "actions": ep.actions[start : start + length]}
        if ep.states is not None:
            window["states"] = ep.states[frames]
        if ep.true_pos is not None:
            window["true_pos"] = ep.true_pos[frames]
        out.append(window)
    return out


def import_folder(cfg: ImportConfig) -> dict[str, Any]:
    """Read, check and write the dataset; returns a summary (path, counts, seconds)."""
    started = time.perf_counter()
    src = Path(cfg.src)
    if not src.is_dir():
        raise RecordingError(f"{src}: no such folder")
    if cfg.shard_episodes < 1:
        raise ValueError(f"--shard-episodes must be >= 1, got {cfg.shard_episodes}")
    if cfg.length is not None and cfg.length < 1:
        raise ValueError(f"--length must be >= 1, got {cfg.length}")
    if cfg.action_repeat is not None and cfg.action_repeat < 1:
        raise ValueError(f"--action-repeat must be >= 1, got {cfg.action_repeat}")
    check_size_flag(cfg.size)
    out = (Path("data") / src.resolve().name if cfg.out is None else cfg.out).resolve()
    check_overwrite(out, cfg.overwrite)
    meta = read_meta(src)
    folders = sorted(p for p in src.iterdir() if p.is_dir() and not p.name.startswith("."))
    strays = sorted(p.name for p in src.iterdir() if p.is_file() and p.name != META)
    if strays:
        raise RecordingError(f"{src}: files {strays[:5]} outside episode folders (only {META} may be there)")
    if not folders:
        raise RecordingError(f"{src}: no episode folders")
    episodes = [read_episode(folder, cfg.size) for folder in folders]
    sizes = check_folder(episodes, meta, cfg.length)
    length = cfg.length if cfg.length is not None else len(episodes[0].actions)
    parts = [w for ep in episodes for w in windows(ep, length)]
    if not parts:
        raise RecordingError(f"{src}: no recording has --length {length} actions")
    low, high = sizes["low"], sizes["high"]
    arrays: dict[str, list[np.ndarray]] = {"images": [], "actions": [], "states": [], "true_pos": []}
    for part in parts:
        arrays["images"].append(part["frames"])
        arrays["actions"].append(scale_actions(part["actions"], low, high))
        states = part.get("states", np.zeros((length + 1, 0), np.float32))
        arrays["states"].append(states.astype(np.float32))
        if "true_pos" in part:
            arrays["true_pos"].append(part["true_pos"])
    stacked = {k: np.stack(v) for k, v in arrays.items() if v}
    true_pos = "true_pos" in stacked
    true_names: list[str] = []
    if true_pos:
        true_names = list(
            meta.get("true_pos_names") or [f"point{i}" for i in range(stacked["true_pos"].shape[2])]
        )
    manifest = {
        "env": "import",
        "env_id": None,
        "env_kwargs": {},
        "source": {
            "path": str(src.resolve()),
            "recordings": len(episodes),
            "frames": sorted({e.frames_file.name for e in episodes}),
        },
        "episodes": len(parts),
        "length": length,
        "image_size": cfg.size,
        "rendered_size": list(sizes["image_hw"]),
        "resize": None if sizes["image_hw"] == (cfg.size, cfg.size) else RESIZE,
        "action_dim": int(sizes["action_dim"]),
        "state_dim": int(sizes["state_dim"]),
        "state": "states.npy/.csv of the recordings" if sizes["state_dim"] else "none recorded (D = 0)",
        "action_scale": {
            "low": low.tolist(),
            "high": high.tolist(),
            "source": sizes["scale_source"],
            "to_env": "recorded action = low + (a + 1) / 2 * (high - low)",
        },
        "true_pos_names": true_names,
        "true_pos_dim": int(stacked["true_pos"].shape[3]) if true_pos else None,
        "dt": float(meta["dt"]) if "dt" in meta else None,
        "seed": None,
        **({"action_repeat": cfg.action_repeat} if cfg.action_repeat is not None else {}),
        "shard_episodes": cfg.shard_episodes,
        "policy": str(meta.get("policy", "recorded elsewhere (see source)")),
        "description": str(meta.get("description", "")),
    }
    with DatasetWriter(out, overwrite=cfg.overwrite) as writer:
        for index, start in enumerate(range(0, len(parts), cfg.shard_episodes)):
            shard = {k: v[start : start + cfg.shard_episodes] for k, v in stacked.items()}
            writer.add(write_shard(writer.staging, index, shard))
        path = writer.commit(manifest)
    return {
        "path": str(path),
        "recordings": len(episodes),
        "episodes": len(parts),
        "dropped_actions": sum(len(e.actions) for e in episodes) - len(parts) * length,
        "seconds": time.perf_counter() - started,
    }


def main(argv: list[str]) -> int:
    try:
        cfg = tyro.cli(ImportConfig, args=argv, prog="dpn import", description=__doc__)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed by tyro
        return exc.code if isinstance(exc.code, int) else 2
    try:
        s = import_folder(cfg)
    except (RecordingError, DatasetError, ValueError) as exc:
        print(f"dpn import: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {s['path']}: {s['episodes']} episodes from {s['recordings']} recordings "
        f"({s['dropped_actions']} trailing actions dropped), {s['seconds']:.1f} s"
    )
    from sim.data_check import print_check

    print_check(Path(s["path"]))
    return 0
