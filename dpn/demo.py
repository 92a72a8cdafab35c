"""`dpn demo`: the main job end to end on small embedded defaults.

Stages run in order and each is skipped when its output is already there, so an interrupted demo
resumes where it stopped. Later stages (train, serve, SAC with remote reward, report) are added as
the parts that run them land.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import tyro


@dataclasses.dataclass
class DemoConfig:
    """Collect a small reacher dataset with random actions and report what was written."""

    out: Path = Path("demo")
    """Folder for everything the demo writes (dataset, models, runs)."""
    episodes: int = 200
    """Random-interaction episodes to collect."""
    size: int = 48
    """Image size of the collected frames."""
    workers: int = 2
    """Collection processes."""
    seed: int = 0
    """Seed of the whole demo."""


def _stage(title: str) -> None:
    print(f"\n== {title} ==", flush=True)


def main(argv: list[str]) -> int:
    cfg = tyro.cli(DemoConfig, args=argv, prog="dpn demo")
    from sim import collect
    from sim.dataset import Dataset, DatasetError

    start = time.perf_counter()
    data = cfg.out / "data" / "reacher"
    _stage(f"1. collect random interaction -> {data}")
    try:
        Dataset.open(data)
        print(f"reusing the dataset already at {data}")
    except DatasetError:
        args = ["--env", "reacher", "--episodes", str(cfg.episodes), "--size", str(cfg.size)]
        args += ["--workers", str(cfg.workers), "--seed", str(cfg.seed), "--out", str(data), "--overwrite"]
        code = collect.main(args)
        if code:
            return code
    manifest = Dataset.open(data).manifest
    print(
        f"dataset: {manifest['episodes']} episodes x {manifest['length']} steps, "
        f"{manifest['image_size']}x{manifest['image_size']} frames, {len(manifest['shards'])} shards"
    )
    print(f"\ndemo finished in {time.perf_counter() - start:.1f} s; outputs under {cfg.out}/")
    return 0
